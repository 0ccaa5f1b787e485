"""The walking person of the task model: the reference's Gazebo actor, vectorised.

``PersonBatch`` moves N independent people on the ground plane with the rules of the
reference actor plugin (docs: /work/shared/reference/aircaprl.md, "Person"):

- the first ``stand_time_s`` (5 s) the person stands at the start point (the origin);
- when within ``goal_reach_m`` (1 m) of its goal it draws a new goal uniformly in
  [-10, 10]^2 m, at least ``min_goal_sep_m`` (2 m) from the previous goal, and a new
  walking speed 1.15 x |N(1.4, 1)| m/s;
- while the heading error to the goal exceeds ``turn_threshold_rad`` (10 deg) it turns on the
  spot, removing ``turn_fraction`` (10 %) of the error per actor update, and does not walk;
  otherwise it faces the goal and walks straight at its speed.

``skeleton_joints`` animates a 14-joint skeleton (reference joint order, see JOINT_NAMES)
with a walking gait whose stride follows the speed, and the standing pose at zero speed.
``record_trajectory`` / ``evaluation_trajectory`` / ``heldout_trajectories`` give replayable
trajectories; held-out seeds (>= 2**31) are disjoint from training seeds (< 2**31).

Frames: world ENU, metres, radians; ``yaw`` is the facing direction, CCW from east.
Everything random comes from the injected ``numpy.random.Generator``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "head", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_wrist", "r_wrist",
    "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle",
)
NUM_JOINTS = len(JOINT_NAMES)
JOINT_INDEX: dict[str, int] = {n: i for i, n in enumerate(JOINT_NAMES)}

# Training code draws person seeds below this; held-out / evaluation trajectories at or above.
HELDOUT_SEED_BASE = 2**31

# --- Anthropometry, as fractions of body height H -------------------------------------
# Segment heights from Winter, "Biomechanics and Motor Control of Human Movement" (4th ed.,
# fig. 4.1, after Drillis & Contini): shoulder 0.818 H, elbow 0.630 H, wrist 0.485 H,
# hip (greater trochanter) 0.530 H, knee 0.285 H, ankle 0.039 H, eye 0.936 H; biacromial
# width 0.259 H. The pelvis point (joint 0) is put at 0.53 H; the hip joint centres a little
# below and +-0.055 H to the side; the head joint at the head's centre (0.93 H).
PELVIS_HEIGHT_FRAC = 0.530
_HEAD_DZ = 0.930 - PELVIS_HEIGHT_FRAC
_SHOULDER_DZ = 0.818 - PELVIS_HEIGHT_FRAC
_SHOULDER_DY = 0.110  # shoulder joint centres, a bit inside the acromia (0.259 / 2)
_HIP_DZ = -0.030
_HIP_DY = 0.055
_UPPER_ARM = 0.818 - 0.630
_FOREARM = 0.630 - 0.485
_THIGH = (PELVIS_HEIGHT_FRAC + _HIP_DZ) - 0.285
_SHANK = 0.285 - 0.039
_LEG = _THIGH + _SHANK

# --- Gait ----------------------------------------------------------------------------
# Stride length (two steps) grows like sqrt(speed) (Grieve & Gear 1966; Dean 1965: stride
# length ~ speed^0.5 over walking speeds), anchored at 1.50 m for a 1.75 m person at the
# preferred 1.4 m/s (stride frequency 0.93 Hz, i.e. 112 steps/min, a typical cadence).
_STRIDE_AT_REF = 1.50 / 1.75  # fraction of height at 1.4 m/s
_REF_SPEED = 1.4
_MAX_STRIDE_FRAC = 1.4  # stride cap (fraction of height), reached only near running speeds
# Knee flexion at peak swing ~ 60 deg for a 25 deg hip excursion (Perry, "Gait Analysis"),
# hence 2.4 x the hip amplitude; arm swing about 0.6 x the hip's; elbows slightly bent.
_KNEE_GAIN = 2.4
_ARM_GAIN = 0.6
_ELBOW_STAND = 0.10
_ELBOW_GAIN = 0.6


def stride_length(speed, height_m):
    """Stride length (m) of a walker at ``speed`` (m/s): 0 at rest, grows like sqrt(speed)."""
    speed = np.maximum(np.asarray(speed, dtype=float), 0.0)
    h = np.asarray(height_m, dtype=float)
    return np.minimum(_STRIDE_AT_REF * np.sqrt(speed / _REF_SPEED), _MAX_STRIDE_FRAC) * h


def gait_phase_rate(speed, height_m):
    """d(phase)/dt (rad/s) of the gait: 2 pi x stride frequency = 2 pi v / stride(v)."""
    speed = np.maximum(np.asarray(speed, dtype=float), 0.0)
    s = stride_length(speed, height_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(s > 1e-9, 2.0 * np.pi * speed / np.where(s > 1e-9, s, 1.0), 0.0)


def skeleton_joints(position, yaw, phase, speed, height_m) -> np.ndarray:
    """The 14 joints (..., 14, 3) ENU of people at ``position`` (pelvis point, (..., 3)).

    yaw (...): facing direction; phase (...): gait phase (rad; the left leg is furthest
    forward at phase pi/2); speed (...): walking speed that sets the stride (0 = standing
    pose: legs straight, arms hanging); height_m: scalar or (...). Pure and vectorised.
    Joint 0 is exactly ``position``.
    """
    position = np.asarray(position, dtype=float)
    lead = position.shape[:-1]
    yaw = np.broadcast_to(np.asarray(yaw, dtype=float), lead)
    phase = np.broadcast_to(np.asarray(phase, dtype=float), lead)
    speed = np.broadcast_to(np.asarray(speed, dtype=float), lead)
    h = np.broadcast_to(np.asarray(height_m, dtype=float), lead)

    stride_frac = stride_length(speed, 1.0)
    a_hip = np.arcsin(np.clip(stride_frac / (4.0 * _LEG), 0.0, 0.8))  # foot +-stride/4
    a_knee = _KNEE_GAIN * a_hip
    a_arm = _ARM_GAIN * a_hip
    elbow = _ELBOW_STAND + _ELBOW_GAIN * a_hip
    s, c = np.sin(phase), np.cos(phase)

    # Body-frame offsets (x forward, y left, z up), in units of H, shape lead + (14, 3).
    out = np.zeros(lead + (NUM_JOINTS, 3))
    out[..., 1, 2] = _HEAD_DZ
    for side, sign in ((0, 1.0), (1, -1.0)):  # left, right (two-iteration unroll, not a hot loop)
        ph = sign  # the right limbs run half a cycle behind: sin/cos change sign
        # Hip flexion (+ = thigh forward) and knee flexion (> 0 during swing, when the thigh
        # moves forward: d(theta)/dt ~ cos(phase)).
        theta = ph * a_hip * s
        swing = 0.5 * (1.0 + ph * c)
        kappa = a_knee * swing * swing
        hip = (0.0, sign * _HIP_DY, _HIP_DZ)
        knee_x = hip[0] + _THIGH * np.sin(theta)
        knee_z = hip[2] - _THIGH * np.cos(theta)
        ank_x = knee_x + _SHANK * np.sin(theta - kappa)
        ank_z = knee_z - _SHANK * np.cos(theta - kappa)
        out[..., 8 + side, 1] = hip[1]
        out[..., 8 + side, 2] = hip[2]
        out[..., 10 + side, 0] = knee_x
        out[..., 10 + side, 1] = hip[1]
        out[..., 10 + side, 2] = knee_z
        out[..., 12 + side, 0] = ank_x
        out[..., 12 + side, 1] = hip[1]
        out[..., 12 + side, 2] = ank_z
        # Arms swing against the leg of the same side; the forearm bends forward.
        alpha = -ph * a_arm * s
        sh_y = sign * _SHOULDER_DY
        el_x = _UPPER_ARM * np.sin(alpha)
        el_z = _SHOULDER_DZ - _UPPER_ARM * np.cos(alpha)
        wr_x = el_x + _FOREARM * np.sin(alpha + elbow)
        wr_z = el_z - _FOREARM * np.cos(alpha + elbow)
        out[..., 2 + side, 1] = sh_y
        out[..., 2 + side, 2] = _SHOULDER_DZ
        out[..., 4 + side, 0] = el_x
        out[..., 4 + side, 1] = sh_y
        out[..., 4 + side, 2] = el_z
        out[..., 6 + side, 0] = wr_x
        out[..., 6 + side, 1] = sh_y
        out[..., 6 + side, 2] = wr_z
    out *= h[..., None, None]
    cy, sy = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    bx, by = out[..., 0].copy(), out[..., 1].copy()
    out[..., 0] = cy * bx - sy * by
    out[..., 1] = sy * bx + cy * by
    out += position[..., None, :]
    return out


# Fast path for PersonBatch.joints: the same formulas as skeleton_joints in one numba pass
# (numpy's temporaries cost ~2-5 ms per call at N = 4096). The 8 sin/cos pairs and the
# arcsin of a person are task.fastmath's branch-free ones, computed for a block of people
# in a loop the compiler vectorises (libm's, called per element, cost ~4x more and block
# SIMD); a second loop writes the joints. tests/test_person.py checks it against
# skeleton_joints (to 1e-12 m: fastmath differs from libm by <= 2 ulp).
from numba import njit  # noqa: E402 - a core dependency

from aircap.task import fastmath as fm  # noqa: E402

_SKEL_BLOCK = 256  # people per block: the block's 14 work rows stay in L1
# rows of the work block
(_W_SY, _W_CY, _W_STA, _W_CTA, _W_SAA, _W_CAA, _W_SKL, _W_CKL, _W_SKR, _W_CKR, _W_SEL,
 _W_CEL, _W_SER, _W_CER) = range(14)


@njit(cache=True, inline="always")
def _put_joint(out, i, j, bx, by, bz, h, cy, sy, px, py, pz):
    """Joint j of person i from its body-frame offset (units of H): scaled, yawed, moved."""
    x = bx * h
    y = by * h
    out[i, j, 0] = cy * x - sy * y + px
    out[i, j, 1] = sy * x + cy * y + py
    out[i, j, 2] = bz * h + pz


@njit(cache=True, inline="always")
def _put_skeleton(out, i, h, cy, sy, px, py, pz, st_a, ct_a, sa_a, ca_a, skl, ckl, skr, ckr,
                  sel, cel, ser, cer):
    """The 14 joints of person i from the sin / cos of its limb angles (skeleton_joints'
    names; l / r = left / right: theta - kappa of the legs, alpha + elbow of the arms)."""
    _put_joint(out, i, 0, 0.0, 0.0, 0.0, h, cy, sy, px, py, pz)
    _put_joint(out, i, 1, 0.0, 0.0, _HEAD_DZ, h, cy, sy, px, py, pz)
    # theta and alpha change sign between the sides (sign x a x s is exact negation), and
    # sin is odd, cos even, bit for bit (libm's and fastmath's): their sin / cos once per
    # person, not per side
    for side in range(2):
        sign = 1.0 if side == 0 else -1.0
        hy = sign * _HIP_DY
        knee_x = _THIGH * (sign * st_a)
        knee_z = _HIP_DZ - _THIGH * ct_a
        sk = skl if side == 0 else skr
        ck = ckl if side == 0 else ckr
        _put_joint(out, i, 8 + side, 0.0, hy, _HIP_DZ, h, cy, sy, px, py, pz)
        _put_joint(out, i, 10 + side, knee_x, hy, knee_z, h, cy, sy, px, py, pz)
        _put_joint(out, i, 12 + side, knee_x + _SHANK * sk, hy, knee_z - _SHANK * ck, h, cy,
                   sy, px, py, pz)
        sh_y = sign * _SHOULDER_DY
        el_x = _UPPER_ARM * (-sign * sa_a)
        el_z = _SHOULDER_DZ - _UPPER_ARM * ca_a
        se = sel if side == 0 else ser
        ce = cel if side == 0 else cer
        _put_joint(out, i, 2 + side, 0.0, sh_y, _SHOULDER_DZ, h, cy, sy, px, py, pz)
        _put_joint(out, i, 4 + side, el_x, sh_y, el_z, h, cy, sy, px, py, pz)
        _put_joint(out, i, 6 + side, el_x + _FOREARM * se, sh_y, el_z - _FOREARM * ce, h, cy,
                   sy, px, py, pz)


@njit(cache=True, inline="always")
def _hip_sine(speed):
    """sin(a_hip) of skeleton_joints at a walking speed (foot +-stride / 4)."""
    sf = min(_STRIDE_AT_REF * math.sqrt(max(speed, 0.0) / _REF_SPEED), _MAX_STRIDE_FRAC)
    return min(max(sf / (4.0 * _LEG), 0.0), 0.8)


@njit(cache=True)
def _skeleton_one_libm(position, yaw, phase, speed, height, out, i):
    """Person i through libm (math.sin ...): the people whose phase or yaw is beyond
    fastmath.TRIG_MAX (or not finite), where the fast reduction is not accurate."""
    a_hip = math.asin(_hip_sine(speed[i]))
    a_knee = _KNEE_GAIN * a_hip
    a_arm = _ARM_GAIN * a_hip
    elbow = _ELBOW_STAND + _ELBOW_GAIN * a_hip
    s = math.sin(phase[i])
    c = math.cos(phase[i])
    t_a = a_hip * s
    al_a = a_arm * s
    kl = a_knee * (0.5 * (1.0 + c)) * (0.5 * (1.0 + c))
    kr = a_knee * (0.5 * (1.0 - c)) * (0.5 * (1.0 - c))
    _put_skeleton(out, i, height[i], math.cos(yaw[i]), math.sin(yaw[i]), position[i, 0],
                  position[i, 1], position[i, 2], math.sin(t_a), math.cos(t_a),
                  math.sin(al_a), math.cos(al_a), math.sin(t_a - kl), math.cos(t_a - kl),
                  math.sin(-t_a - kr), math.cos(-t_a - kr), math.sin(-al_a + elbow),
                  math.cos(-al_a + elbow), math.sin(al_a + elbow), math.cos(al_a + elbow))


@njit(cache=True)
def _skeleton_loop(position, yaw, phase, speed, height, out):
    m = position.shape[0]
    w = np.empty((14, _SKEL_BLOCK))  # (a constant shape: LLVM then knows the strides)
    for i0 in range(0, m, _SKEL_BLOCK):
        nb = min(_SKEL_BLOCK, m - i0)
        # 1. the limb angles' sin / cos, person by person: no branch, no call (vectorised)
        for t in range(nb):
            i = i0 + t
            a_hip = fm.arcsin(_hip_sine(speed[i]))
            a_knee = _KNEE_GAIN * a_hip
            a_arm = _ARM_GAIN * a_hip
            elbow = _ELBOW_STAND + _ELBOW_GAIN * a_hip
            s, c = fm.sincos(phase[i])
            w[_W_SY, t], w[_W_CY, t] = fm.sincos(yaw[i])
            t_a = a_hip * s  # theta of the left leg; -t_a of the right
            al_a = a_arm * s  # -alpha of the left arm; alpha of the right
            w[_W_STA, t], w[_W_CTA, t] = fm.sincos(t_a)
            w[_W_SAA, t], w[_W_CAA, t] = fm.sincos(al_a)
            sw = 0.5 * (1.0 + c)  # the swing of the left leg; the right's is 0.5 (1 - c)
            w[_W_SKL, t], w[_W_CKL, t] = fm.sincos(t_a - a_knee * sw * sw)
            sw = 0.5 * (1.0 - c)
            w[_W_SKR, t], w[_W_CKR, t] = fm.sincos(-t_a - a_knee * sw * sw)
            w[_W_SEL, t], w[_W_CEL, t] = fm.sincos(-al_a + elbow)
            w[_W_SER, t], w[_W_CER, t] = fm.sincos(al_a + elbow)
        # 2. the joints (the other angles are bounded by those two: |a_hip| <= 0.93)
        for t in range(nb):
            i = i0 + t
            if not (fm.in_trig_range(phase[i]) and fm.in_trig_range(yaw[i])):
                _skeleton_one_libm(position, yaw, phase, speed, height, out, i)
                continue
            _put_skeleton(out, i, height[i], w[_W_CY, t], w[_W_SY, t], position[i, 0],
                          position[i, 1], position[i, 2], w[_W_STA, t], w[_W_CTA, t],
                          w[_W_SAA, t], w[_W_CAA, t], w[_W_SKL, t], w[_W_CKL, t],
                          w[_W_SKR, t], w[_W_CKR, t], w[_W_SEL, t], w[_W_CEL, t],
                          w[_W_SER, t], w[_W_CER, t])


_skeleton_kernel = _skeleton_loop


@njit(cache=True, inline="always")
def _mod_two_pi(u, two_pi):
    """numpy's u % two_pi, branch-free (selects: no libm fmod, so the step loop is
    vectorised). Bit for bit numpy's for u in [-2 pi, 4 pi), where the kernel's arguments
    lie (a wrapped yaw or phase plus less than a turn): u in [0, 2 pi) is itself, in
    [2 pi, 4 pi) u - 2 pi is exact (Sterbenz) as fmod is, in [-2 pi, 0) numpy adds 2 pi
    to fmod(u) = u, the same rounded sum (-0.0 gives +0.0). Beyond, u - 2 pi floor(u / 2
    pi), equal to rounding while |u| is moderate; NaN and inf give NaN."""
    rf = u - two_pi * np.floor(u / two_pi)
    rf = rf - two_pi if rf >= two_pi else rf
    rf = rf + two_pi if rf < 0.0 else rf
    r = u + two_pi if (u < 0.0 and u >= -two_pi) else rf
    r = u - two_pi if (u >= two_pi and u < 2.0 * two_pi) else r
    return u + 0.0 if (u >= 0.0 and u < two_pi) else r


_STEP_BLOCK = 256  # people per block of the step loop (its work rows stay in L1)


@njit(cache=True, error_model="numpy")  # no ZeroDivisionError check: it blocks SIMD
def _step_loop(position, velocity, yaw, goal, speed, gait_speed, phase, stand_left, time_s,
               dt, turn_threshold, keep, gait_gain, height, goal_reach, reached):
    """PersonBatch.step without the draws, one pass: fills ``reached`` (N,) and returns its
    count; the caller draws the new goals and speeds in numpy (the same stream as before).

    The same operations in the same order as PersonBatch._step_numpy (the reference),
    except that the distances are sqrt(dx^2 + dy^2) instead of libm's hypot and the
    heading is fastmath.arctan2 (both within a few ulp): a block of people is copied
    into rows and stepped in a branch-free loop that the compiler vectorises (the libm
    calls cost ~4x more and blocked SIMD). tests/test_person.py compares single steps
    with the reference from the same state.
    """
    two_pi = 2.0 * np.pi
    n_reached = 0
    # one buffer, the loop's only memory (no alias checks), of a constant shape (LLVM then
    # knows the strides)
    w = np.empty((13, _STEP_BLOCK))
    px, py, gx, gy, mxs, mys, hits = w[0], w[1], w[2], w[3], w[4], w[5], w[6]
    ys, sls, sps, gss, phs, tss = w[7], w[8], w[9], w[10], w[11], w[12]
    for i0 in range(0, position.shape[0], _STEP_BLOCK):
        nb = min(_STEP_BLOCK, position.shape[0] - i0)
        for t in range(nb):
            i = i0 + t
            px[t], py[t] = position[i, 0], position[i, 1]
            gx[t], gy[t] = goal[i, 0], goal[i, 1]
            ys[t], sls[t], sps[t] = yaw[i], stand_left[i], speed[i]
            gss[t], phs[t], tss[t] = gait_speed[i], phase[i], time_s[i]
        for t in range(nb):  # vectorised: selects, no calls
            tss[t] += dt
            standing = sls[t] > 0.0
            sls[t] = max(sls[t] - dt, 0.0)
            active = not standing
            dx = gx[t] - px[t]
            dy = gy[t] - py[t]
            dist = math.sqrt(dx * dx + dy * dy)
            heading = fm.arctan2(dy, dx)
            y0 = ys[t]
            err = _mod_two_pi(heading - y0 + np.pi, two_pi) - np.pi
            turning = active and abs(err) > turn_threshold
            walking = active and not turning
            new_yaw = y0 + err * (1.0 - keep) if turning else y0
            new_yaw = heading if walking else new_yaw
            ys[t] = _mod_two_pi(new_yaw + np.pi, two_pi) - np.pi
            step_len = min(sps[t] * dt, dist) if walking else 0.0
            den = max(dist, 1e-12)
            far = dist > 1e-12
            mx = dx / den * step_len if far else 0.0
            my = dy / den * step_len if far else 0.0
            nx = px[t] + mx
            ny = py[t] + my
            px[t] = nx
            py[t] = ny
            mxs[t] = mx
            mys[t] = my
            ex = gx[t] - nx
            ey = gy[t] - ny
            hits[t] = 1.0 if (active and math.sqrt(ex * ex + ey * ey) < goal_reach) else 0.0
            # gait: the lagged speed drives the stride and the phase rate (gait_phase_rate)
            v = step_len / dt
            g = gss[t] + (v - gss[t]) * gait_gain
            gss[t] = g
            sp = max(g, 0.0)
            stride = min(_STRIDE_AT_REF * math.sqrt(sp / _REF_SPEED), _MAX_STRIDE_FRAC) * height
            rate = two_pi * sp / stride if stride > 1e-9 else 0.0
            phs[t] = _mod_two_pi(phs[t] + rate * dt, two_pi)
        for t in range(nb):
            i = i0 + t
            position[i, 0] = px[t]
            position[i, 1] = py[t]
            velocity[i, 0] = mxs[t] / dt
            velocity[i, 1] = mys[t] / dt
            velocity[i, 2] = 0.0
            yaw[i], stand_left[i], gait_speed[i] = ys[t], sls[t], gss[t]
            phase[i], time_s[i] = phs[t], tss[t]
            hit = hits[t] != 0.0
            reached[i] = hit
            n_reached += 1 if hit else 0
    return n_reached


_step_kernel = _step_loop


def skeleton_joints_fast(position, yaw, phase, speed, height_m) -> np.ndarray:
    """skeleton_joints for flat batches (M, 3) / (M,) through the numba kernel."""
    position = np.ascontiguousarray(position, dtype=np.float64)
    m = position.shape[0]

    def vec(a):
        return np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=np.float64), (m,)))

    out = np.empty((m, NUM_JOINTS, 3))
    _skeleton_kernel(position, vec(yaw), vec(phase), vec(speed), vec(height_m), out)
    return out


@dataclass(frozen=True)
class PersonConfig:
    """The walking actor. Defaults are the reference's (see module docstring)."""

    static: bool = False  # stands still all episode, random yaw (networks 2.1/2.2)
    height_m: float = 1.75
    stand_time_s: float = 5.0  # standing at the start before the first goal
    arena_half_m: float = 10.0  # goals uniform in [-a, a]^2
    goal_reach_m: float = 1.0
    min_goal_sep_m: float = 2.0
    speed_scale: float = 1.15  # speed = scale * |N(mean, std)|
    speed_mean_m_s: float = 1.4
    speed_std_m_s: float = 1.0
    # Not in the reference: |N(1.4, 1)| x 1.15 has no upper bound (11 % of draws exceed 3 m/s,
    # a jog) and can be ~0 (a person who never reaches the goal). Clip to a plausible range.
    min_speed_m_s: float = 0.1
    max_speed_m_s: float = 3.0
    turn_threshold_rad: float = math.radians(10.0)
    turn_fraction: float = 0.10  # of the heading error removed per actor update
    # The actor plugin applies the fraction once per update; we make it rate-independent by
    # assuming 50 updates/s: a 180 deg turn then takes ~0.55 s, a brisk human turn.
    turn_update_hz: float = 50.0
    # Walking speed that drives the gait follows the actual speed with this lag, so that the
    # pose does not snap when the person stops to turn.
    gait_tau_s: float = 0.3
    start: str = "origin"  # "origin" (reference) or "random" (uniform in the arena)
    start_xy_m: tuple[float, float] = (0.0, 0.0)  # the "origin" start point (not for "random")

    def __post_init__(self):
        for name in ("height_m", "arena_half_m", "goal_reach_m", "speed_scale",
                     "speed_std_m_s", "max_speed_m_s", "turn_update_hz", "gait_tau_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"PersonConfig.{name} must be finite and > 0, got {v!r}")
        for name in ("stand_time_s", "min_goal_sep_m", "min_speed_m_s", "speed_mean_m_s",
                     "turn_threshold_rad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"PersonConfig.{name} must be finite and >= 0, got {v!r}")
        if not 0.5 <= self.height_m <= 2.5:
            raise ValueError(f"PersonConfig.height_m must be in [0.5, 2.5] m, got {self.height_m}")
        if self.min_speed_m_s > self.max_speed_m_s:
            raise ValueError("PersonConfig.min_speed_m_s must be <= max_speed_m_s")
        if not 0.0 < self.turn_fraction <= 1.0:
            raise ValueError("PersonConfig.turn_fraction must be in (0, 1]")
        if self.turn_threshold_rad >= math.pi:
            raise ValueError("PersonConfig.turn_threshold_rad must be < pi")
        if self.min_goal_sep_m >= self.arena_half_m:
            raise ValueError("PersonConfig.min_goal_sep_m must be < arena_half_m")
        if self.start not in ("origin", "random"):
            raise ValueError(f"PersonConfig.start must be 'origin' or 'random', got {self.start!r}")
        if len(self.start_xy_m) != 2 or not all(math.isfinite(v) for v in self.start_xy_m):
            raise ValueError("PersonConfig.start_xy_m must be 2 finite numbers")

    @property
    def pelvis_height_m(self) -> float:
        return PELVIS_HEIGHT_FRAC * self.height_m

    @property
    def turn_keep_per_s(self) -> float:
        """Fraction of heading error left after 1 s of turning on the spot."""
        return (1.0 - self.turn_fraction) ** self.turn_update_hz


def draw_speeds(cfg: PersonConfig, rng: np.random.Generator, n: int) -> np.ndarray:
    """n walking speeds: scale * |N(mean, std)|, clipped to [min, max] m/s."""
    v = cfg.speed_scale * np.abs(rng.normal(cfg.speed_mean_m_s, cfg.speed_std_m_s, size=n))
    return np.clip(v, cfg.min_speed_m_s, cfg.max_speed_m_s)


def draw_goals(cfg: PersonConfig, rng: np.random.Generator, previous: np.ndarray) -> np.ndarray:
    """New goals (n, 2) uniform in the arena, each >= min_goal_sep_m from ``previous`` (n, 2).

    Rejection sampling, vectorised; a rejection has probability <= pi 2^2 / 20^2 ~ 3 %, so
    after 32 rounds (p < 1e-48) any straggler is pushed out radially (never reached).
    """
    previous = np.asarray(previous, dtype=float).reshape(-1, 2)
    n = previous.shape[0]
    a = cfg.arena_half_m
    goals = rng.uniform(-a, a, size=(n, 2))
    for _ in range(32):
        bad = np.hypot(*(goals - previous).T) < cfg.min_goal_sep_m
        nb = int(bad.sum())
        if nb == 0:
            return goals
        goals[bad] = rng.uniform(-a, a, size=(nb, 2))
    bad = np.hypot(*(goals - previous).T) < cfg.min_goal_sep_m
    if bad.any():
        d = goals[bad] - previous[bad]
        nrm = np.maximum(np.hypot(*d.T), 1e-9)[:, None]
        goals[bad] = previous[bad] + d / nrm * cfg.min_goal_sep_m
    return goals


class PersonBatch:
    """N independent walking people, vectorised (see module docstring for the rules).

    Public state (arrays, updated in place by ``reset``/``step``, so references stay live): ``position`` (N, 3) ENU m
    (pelvis point, joint 0), ``velocity`` (N, 3) ENU m/s, ``yaw`` (N,) rad, ``goal`` (N, 2),
    ``speed`` (N,) walking speed for the current goal, ``gait_speed`` (N,) the lagged speed
    that drives the gait, ``phase`` (N,) gait phase, ``stand_left_s`` (N,),
    ``goals_reached`` (N,) counter. ``dropped_steps`` counts step() calls with a bad dt.
    ``use_kernel=False`` steps with the plain numpy reference instead of the numba kernel.
    """

    def __init__(self, cfg: PersonConfig, num_scenes: int, rng: np.random.Generator,
                 use_kernel: bool = True):
        if not isinstance(cfg, PersonConfig):
            raise ValueError("PersonBatch needs a PersonConfig")
        if not (isinstance(num_scenes, (int, np.integer)) and num_scenes >= 1):
            raise ValueError(f"num_scenes must be an int >= 1, got {num_scenes!r}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError("PersonBatch needs a numpy.random.Generator")
        self.cfg = cfg
        self.num_scenes = n = int(num_scenes)
        self.rng = rng
        self.position = np.zeros((n, 3))
        self.velocity = np.zeros((n, 3))
        self.yaw = np.zeros(n)
        self.goal = np.zeros((n, 2))
        self.speed = np.zeros(n)
        self.gait_speed = np.zeros(n)
        self.phase = np.zeros(n)
        self.stand_left_s = np.zeros(n)
        self.goals_reached = np.zeros(n, dtype=np.int64)
        self.time_s = np.zeros(n)
        self.dropped_steps = 0
        # step() through the numba kernel (default) or the plain numpy reference: the same
        # numbers to rounding (a few ulp per step) and the same draws from rng
        self.use_kernel = bool(use_kernel)
        self._reached = np.zeros(n, dtype=np.bool_)
        self._height = np.full(n, float(cfg.height_m))
        self.reset()

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Restart the people selected by ``mask`` (N,) bool (None = all)."""
        cfg = self.cfg
        if mask is None:
            idx = np.arange(self.num_scenes)
        else:
            mask = np.asarray(mask, dtype=bool).reshape(-1)
            if mask.shape[0] != self.num_scenes:
                raise ValueError(f"reset mask must have shape ({self.num_scenes},)")
            idx = np.flatnonzero(mask)
        m = idx.size
        if m == 0:
            return
        rng = self.rng
        # Fixed draw order for determinism: start, yaw, goal, speed.
        if cfg.start == "random":
            a = cfg.arena_half_m
            start = rng.uniform(-a, a, size=(m, 2))
        else:
            start = np.broadcast_to(np.asarray(cfg.start_xy_m, dtype=float), (m, 2)).copy()
        yaw = rng.uniform(-np.pi, np.pi, size=m)
        self.position[idx, :2] = start
        self.position[idx, 2] = cfg.pelvis_height_m
        self.velocity[idx] = 0.0
        self.yaw[idx] = yaw
        self.phase[idx] = 0.0
        self.gait_speed[idx] = 0.0
        self.goals_reached[idx] = 0
        self.time_s[idx] = 0.0
        if cfg.static:
            self.goal[idx] = start
            self.speed[idx] = 0.0
            self.stand_left_s[idx] = np.inf
            return
        self.goal[idx] = draw_goals(cfg, rng, start)
        self.speed[idx] = draw_speeds(cfg, rng, m)
        self.stand_left_s[idx] = cfg.stand_time_s

    def step(self, dt: float) -> None:
        """Advance every person by dt seconds (a bad dt is dropped and counted)."""
        if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and dt > 0):
            self.dropped_steps += 1
            return
        dt = float(dt)
        if not self.use_kernel:
            self._step_numpy(dt)
            return
        cfg = self.cfg
        if cfg.static:
            self.time_s += dt
            self.velocity[:] = 0.0
            return
        # the scalar factors computed as _step_numpy computes them (Python floats)
        keep = (1.0 - cfg.turn_fraction) ** (cfg.turn_update_hz * dt)
        gain = 1.0 - math.exp(-dt / cfg.gait_tau_s)
        nr = _step_kernel(self.position, self.velocity, self.yaw, self.goal, self.speed,
                          self.gait_speed, self.phase, self.stand_left_s, self.time_s, dt,
                          cfg.turn_threshold_rad, keep, gain, float(cfg.height_m),
                          cfg.goal_reach_m, self._reached)
        if nr:
            # the few people who reached their goal, by index: one pass over the mask
            # instead of four boolean indexings (the same elements in the same order)
            reached = np.flatnonzero(self._reached)
            self.goal[reached] = draw_goals(cfg, self.rng, self.goal[reached])
            self.speed[reached] = draw_speeds(cfg, self.rng, int(nr))
            self.goals_reached[reached] += 1

    def _step_numpy(self, dt: float) -> None:
        """Plain numpy reference of the step kernel (tests/test_person.py compares them)."""
        cfg = self.cfg
        self.time_s += dt
        self.velocity[:] = 0.0
        if cfg.static:
            return
        standing = self.stand_left_s > 0.0
        np.maximum(self.stand_left_s - dt, 0.0, out=self.stand_left_s)
        active = ~standing

        d = self.goal - self.position[:, :2]
        dist = np.hypot(d[:, 0], d[:, 1])
        heading = np.arctan2(d[:, 1], d[:, 0])
        err = (heading - self.yaw + np.pi) % (2.0 * np.pi) - np.pi
        turning = active & (np.abs(err) > cfg.turn_threshold_rad)
        walking = active & ~turning

        # Turn on the spot: the error decays geometrically at turn_update_hz updates/s.
        keep = (1.0 - cfg.turn_fraction) ** (cfg.turn_update_hz * dt)
        new_yaw = np.where(turning, self.yaw + err * (1.0 - keep), self.yaw)
        # Walking: face the goal and move straight at the goal's speed (not past the goal).
        new_yaw = np.where(walking, heading, new_yaw)
        self.yaw[:] = (new_yaw + np.pi) % (2.0 * np.pi) - np.pi
        step_len = np.where(walking, np.minimum(self.speed * dt, dist), 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            unit = np.where(dist[:, None] > 1e-12, d / np.maximum(dist, 1e-12)[:, None], 0.0)
        move = unit * step_len[:, None]
        self.position[:, :2] += move
        self.velocity[:, :2] = move / dt

        # Goal reached: new goal (>= min sep from the old one) and a new speed.
        reached = active & (np.hypot(*(self.goal - self.position[:, :2]).T) < cfg.goal_reach_m)
        nr = int(reached.sum())
        if nr:
            self.goal[reached] = draw_goals(self.cfg, self.rng, self.goal[reached])
            self.speed[reached] = draw_speeds(self.cfg, self.rng, nr)
            self.goals_reached[reached] += 1

        # Gait: lagged speed drives stride amplitude and phase rate.
        v = step_len / dt
        self.gait_speed += (v - self.gait_speed) * (1.0 - math.exp(-dt / cfg.gait_tau_s))
        self.phase[:] = (self.phase + gait_phase_rate(self.gait_speed, cfg.height_m) * dt) % (
            2.0 * np.pi
        )

    def joints(self) -> np.ndarray:
        """(N, 14, 3) ENU joint positions of every person now."""
        # the kernel on the state arrays directly (C-contiguous float64 by construction):
        # skeleton_joints_fast's argument checks and broadcasts cost ~1/4 of the kernel's time
        out = np.empty((self.num_scenes, NUM_JOINTS, 3))
        _skeleton_kernel(self.position, self.yaw, self.phase, self.gait_speed, self._height, out)
        return out


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class PersonTrajectory:
    """A recorded, replayable trajectory of one person. Arrays are read-only.

    t_s (T,) s; position (T, 3) ENU m (pelvis); velocity (T, 3) ENU m/s; yaw (T,) rad;
    joints (T, 14, 3) ENU m; sampled every dt_s from t = 0.
    """

    t_s: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    yaw: np.ndarray
    joints: np.ndarray
    dt_s: float
    name: str
    seed: int
    speed: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (T,) gait speed

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1]) if self.t_s.size else 0.0

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        """(position, velocity, yaw, joints) at time t: nearest earlier sample (held)."""
        i = int(np.clip(math.floor(t / self.dt_s + 1e-9), 0, self.t_s.size - 1))
        return self.position[i], self.velocity[i], float(self.yaw[i]), self.joints[i]


def record_trajectory(cfg: PersonConfig, duration_s: float, dt_s: float, seed: int,
                      name: str | None = None) -> PersonTrajectory:
    """Simulate one person for duration_s at dt_s with rng seed ``seed`` and record it."""
    if not (math.isfinite(duration_s) and duration_s > 0 and math.isfinite(dt_s) and dt_s > 0):
        raise ValueError("record_trajectory: duration_s and dt_s must be finite and > 0")
    if not (isinstance(seed, (int, np.integer)) and seed >= 0):
        raise ValueError("record_trajectory: seed must be an int >= 0")
    steps = int(round(duration_s / dt_s))
    p = PersonBatch(cfg, 1, np.random.default_rng(int(seed)))
    pos = np.empty((steps + 1, 3))
    vel = np.empty((steps + 1, 3))
    yaw = np.empty(steps + 1)
    spd = np.empty(steps + 1)
    jts = np.empty((steps + 1, NUM_JOINTS, 3))
    for i in range(steps + 1):
        if i:
            p.step(dt_s)
        pos[i], vel[i], yaw[i], spd[i] = p.position[0], p.velocity[0], p.yaw[0], p.gait_speed[0]
        jts[i] = p.joints()[0]
    return PersonTrajectory(
        t_s=_frozen(np.arange(steps + 1) * dt_s), position=_frozen(pos), velocity=_frozen(vel),
        yaw=_frozen(yaw), joints=_frozen(jts), dt_s=float(dt_s),
        name=name or f"seed-{int(seed)}", seed=int(seed), speed=_frozen(spd),
    )


# Named evaluation trajectories: name -> (seed, duration_s, dt_s). Seeds are in the held-out
# range. The seed of "eval-120s" was picked (first of HELDOUT_SEED_BASE + 120 ...) so that
# the 120 s holds several goals with clearly different speeds, as in the paper's test.
EVALUATION_TRAJECTORIES: dict[str, tuple[int, float, float]] = {
    "eval-120s": (HELDOUT_SEED_BASE + 120, 120.0, 0.1),
}
# Held-out trajectories for evaluation start here (above the named ones).
_HELDOUT_LIST_BASE = HELDOUT_SEED_BASE + 1_000_000


@lru_cache(maxsize=8)
def evaluation_trajectory(name: str = "eval-120s") -> PersonTrajectory:
    """The named, seeded evaluation trajectory (reference person config)."""
    try:
        seed, duration, dt = EVALUATION_TRAJECTORIES[name]
    except KeyError:
        raise ValueError(
            f"unknown evaluation trajectory {name!r}; known: {sorted(EVALUATION_TRAJECTORIES)}"
        ) from None
    return record_trajectory(PersonConfig(), duration, dt, seed, name=name)


def heldout_seeds(n: int) -> list[int]:
    """Seeds of the first n held-out trajectories (all >= 2**31, never used in training)."""
    if not (isinstance(n, (int, np.integer)) and n >= 0):
        raise ValueError("heldout_seeds: n must be an int >= 0")
    return [_HELDOUT_LIST_BASE + i for i in range(int(n))]


def is_training_seed(seed: int) -> bool:
    """Training may use seeds in [0, 2**31)."""
    return 0 <= int(seed) < HELDOUT_SEED_BASE


def heldout_trajectories(n: int, duration_s: float = 120.0, dt_s: float = 0.1,
                         cfg: PersonConfig | None = None) -> list[PersonTrajectory]:
    """n held-out trajectories (seeds >= 2**31, disjoint from every training seed)."""
    cfg = cfg or PersonConfig()
    return [record_trajectory(cfg, duration_s, dt_s, s, name=f"heldout-{i}")
            for i, s in enumerate(heldout_seeds(n))]
