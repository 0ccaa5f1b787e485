"""numba kernels fused over the batch for the environment's hot loop (one core).

numpy alone spends most of a 4096 x 2 step on temporaries (a few ms per (N, K, 14, 3)
expression), so the per-step work the environment owns is fused here, one pass per stage,
writing into preallocated arrays:

- :func:`commands`: action sanitising and clipping, heading -> world velocity, the
  face-person yaw controller;
- :func:`integrate`: the reference dynamics (``aircap.task.dynamics``), sub-stepped, then
  the box (altitude band, arena);
- :func:`view`: camera poses (``CameraConfig.pose_world`` for level flight), projection of
  the 14 joints, box centre error, in-view flags, and the distances of the metrics and
  collision terms;
- :func:`observe`: the policy observation (``core.contracts.build_observation``), float32;
- :func:`joint_errors_mean`: the MoCap errors d_J and d_W (``mocap.joint_error``) at once;
- :func:`privileged`: the critic's privileged vector (``env.privileged_fields``);
- :func:`geometry_terms`: the centering, collision and continuous-collision reward terms
  (``aircap.task.rewards``) in one pass, constants from :func:`geometry_term_params`.

Each kernel has a differential test against the plain implementation it replaces
(``tests/test_env_kernels.py``). No random draws happen here.

Speed (one core): numba calls libm per element for sin / cos / tanh, and a loop with a
call (or a ZeroDivisionError check, or strided AoS loads) is not vectorised. The hot
loops therefore take ``aircap.task.fastmath``'s branch-free functions (within 2 ulp of
libm's; libm beyond their range) and run over contiguous rows: a flat cos / sin pass per
kernel, integrate's substeps over blocks of drones, geometry_terms drone column by drone
column, with ``error_model="numpy"`` where a division sits in the loop.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from aircap.task import fastmath as fm

_TWO_PI = 2.0 * math.pi


@njit(cache=True, inline="always")
def _sincos1(y):
    """(sin y, cos y) of one angle: fastmath's in its range, libm's beyond (the same
    numbers as _sincos_flat gives, so that view's cos / sin cache stays exact)."""
    if fm.in_trig_range(y):
        return fm.sincos(y)
    return math.sin(y), math.cos(y)


@njit(cache=True)
def _sincos_flat(ang, base=None):
    """cos and sin (N K,) of ang (N, K), or of base[n] - ang[n, k] with ``base`` (N,),
    flat in scene-major order, through fastmath: the loop has no libm call and runs over
    contiguous memory, so it is vectorised (~5x faster per element than libm). Angles
    beyond fastmath's range then go through libm (_sincos1's numbers)."""
    n_s, k_n = ang.shape
    n_a = n_s * k_n
    a = np.empty(n_a)
    for n in range(n_s):
        for k in range(k_n):
            a[n * k_n + k] = ang[n, k] if base is None else base[n] - ang[n, k]
    c = np.empty(n_a)
    s = np.empty(n_a)
    for i in range(n_a):
        s[i], c[i] = fm.sincos(a[i])
    for i in range(n_a):
        if not fm.in_trig_range(a[i]):
            s[i], c[i] = math.sin(a[i]), math.cos(a[i])
    return c, s


@njit(cache=True)
def _wrap(a):
    return (a + math.pi) % _TWO_PI - math.pi


@njit(cache=True, inline="always")
def _cs_hit(cached_yaw, y):
    """Whether a cos/sin cache entry made for ``cached_yaw`` holds cos/sin of ``y``: the
    same float bit for bit (== and the sign of zero: sin(-0.0) is -0.0)."""
    return cached_yaw == y and math.copysign(1.0, cached_yaw) == math.copysign(1.0, y)


@njit(cache=True)
def commands(act, yaw, pos, person_pos, k, face_person, face_gain, high, cmd, yaw_cmd,
             cs=None):
    """Sanitise actions (A, D) in place, fill cmd (A, 3) world velocity and yaw_cmd (A,).

    Non-finite rows become zero (hover); element i is clipped to +-high[i]; high has D + 1
    entries, the last the yaw-rate limit. With ``face_person`` the yaw rate is face_gain x
    the bearing error to the person of scene a // k, clipped to that limit; otherwise it is
    act[:, 3]. Returns the number of non-finite rows. ``cs`` (A, 3): the cos / sin cache
    that :func:`view` fills (cos, sin, yaw), used for the rows whose yaw is the same.
    """
    a_n, d = act.shape
    bad = 0
    for a in range(a_n):
        ok = True
        for i in range(d):
            if not np.isfinite(act[a, i]):
                ok = False
        if not ok:
            bad += 1
            for i in range(d):
                act[a, i] = 0.0
        for i in range(d):
            h = high[i]
            if act[a, i] > h:
                act[a, i] = h
            elif act[a, i] < -h:
                act[a, i] = -h
        hit = False
        if cs is not None:
            hit = _cs_hit(cs[a, 2], yaw[a])
        if hit:
            c = cs[a, 0]
            s = cs[a, 1]
        else:
            s, c = _sincos1(yaw[a])
        vx = act[a, 0]
        vy = act[a, 1]
        cmd[a, 0] = c * vx - s * vy
        cmd[a, 1] = s * vx + c * vy
        cmd[a, 2] = act[a, 2]
        if face_person:
            sc = a // k
            bearing = math.atan2(person_pos[sc, 1] - pos[a, 1], person_pos[sc, 0] - pos[a, 0])
            r = face_gain * _wrap(bearing - yaw[a])
            lim = high[d]  # the caller appends the yaw-rate limit
            yaw_cmd[a] = min(max(r, -lim), lim)
        else:
            yaw_cmd[a] = act[a, 3]
    return bad


_INT_BLOCK = 256  # drones per block of integrate: their 12 state / command rows stay in L1


@njit(cache=True, error_model="numpy")  # no ZeroDivisionError check: it blocks SIMD
def integrate(pos, vel, yaw, yaw_rate, cmd, yaw_cmd, step_dt, substeps, vel_tau, amax_xy,
              amax_z, yaw_tau, amax_yaw, box_lo, box_hi):
    """``dynamics.step`` (semi-implicit Euler, same formulas) then the box, in place.

    The substeps of one drone are a chain of dependent operations (latency bound), so the
    drones go through them side by side: a block of drones is copied into rows (one per
    state variable), each substep is one branch-free pass over the block that the compiler
    vectorises (4 drones a register), then the block is stored through the box. Equal to
    the reference to rounding (tested to 1e-12): divisions by the time constants are
    multiplications by their inverses; the acceleration limit scales by amax / sqrt(a^2)
    only where it acts (1 elsewhere, exactly); the yaw wraps only when it leaves
    [-pi, pi), by y + pi - 2 pi floor((y + pi) / 2 pi) - pi instead of the % (which calls
    libm's fmod).
    """
    dt = step_dt / substeps
    ivt = 1.0 / vel_tau
    iyt = 1.0 / yaw_tau
    a2 = amax_xy * amax_xy
    inv_2pi = 1.0 / _TWO_PI
    n_a = pos.shape[0]
    w = np.empty((12, _INT_BLOCK))  # (a constant shape: LLVM then knows the strides)
    px, py, pz, vx, vy, vz = w[0], w[1], w[2], w[3], w[4], w[5]
    y, yr, cx, cy, cz, cyr = w[6], w[7], w[8], w[9], w[10], w[11]
    for a0 in range(0, n_a, _INT_BLOCK):
        nb = min(_INT_BLOCK, n_a - a0)
        for t in range(nb):
            a = a0 + t
            px[t], py[t], pz[t] = pos[a, 0], pos[a, 1], pos[a, 2]
            vx[t], vy[t], vz[t] = vel[a, 0], vel[a, 1], vel[a, 2]
            y[t], yr[t] = yaw[a], yaw_rate[a]
            cx[t], cy[t], cz[t], cyr[t] = cmd[a, 0], cmd[a, 1], cmd[a, 2], yaw_cmd[a]
        for _ in range(substeps):
            for t in range(nb):  # vectorised: selects, no calls
                ax = (cx[t] - vx[t]) * ivt
                ay = (cy[t] - vy[t]) * ivt
                az = (cz[t] - vz[t]) * ivt
                ah2 = ax * ax + ay * ay
                sc = amax_xy / math.sqrt(ah2) if ah2 > a2 else 1.0
                ax *= sc
                ay *= sc
                az = min(max(az, -amax_z), amax_z)
                vxt = vx[t] + ax * dt
                vyt = vy[t] + ay * dt
                vzt = vz[t] + az * dt
                vx[t], vy[t], vz[t] = vxt, vyt, vzt
                px[t] += vxt * dt
                py[t] += vyt * dt
                pz[t] += vzt * dt
                ya = min(max((cyr[t] - yr[t]) * iyt, -amax_yaw), amax_yaw)
                yrt = yr[t] + ya * dt
                yr[t] = yrt
                yt = y[t] + yrt * dt
                u = yt + math.pi
                wrapped = u - _TWO_PI * np.floor(u * inv_2pi) - math.pi
                wrapped = wrapped - _TWO_PI if wrapped >= math.pi else wrapped
                wrapped = wrapped + _TWO_PI if wrapped < -math.pi else wrapped
                y[t] = wrapped if (yt >= math.pi or yt < -math.pi) else yt
        for t in range(nb):
            a = a0 + t
            _store_boxed(pos, vel, a, 0, px[t], vx[t], box_lo, box_hi)
            _store_boxed(pos, vel, a, 1, py[t], vy[t], box_lo, box_hi)
            _store_boxed(pos, vel, a, 2, pz[t], vz[t], box_lo, box_hi)
            yaw[a] = y[t]
            yaw_rate[a] = yr[t]


@njit(cache=True, inline="always")
def _store_boxed(pos, vel, a, i, x, v, box_lo, box_hi):
    """Axis i of drone a: position clamped to the box, velocity into a wall zeroed."""
    lo = box_lo[i]
    hi = box_hi[i]
    v = max(v, 0.0) if x < lo else v
    v = min(v, 0.0) if x > hi else v
    pos[a, i] = min(max(x, lo), hi)
    vel[a, i] = v


@njit(cache=True, error_model="numpy")  # (1 / zc only where zc > 1e-9: no check needed)
def view(joints, pos, yaw, person_pos, r_bc, offset, fx, fy, cx, cy, w, h,
         cam_pos, r_wc, d_px, fully, partly, horiz, person_dist, d_h, d_3, project=True,
         cs=None):
    """Camera poses, projection of the joints, centering error, in-view flags, distances.

    joints (N, J, 3); pos (N, K, 3); yaw (N, K); person_pos (N, 3); r_bc (3, 3) camera ->
    body; offset (3,) FLU. Outputs: cam_pos (N, K, 3), r_wc (N, K, 3, 3), d_px (N, K) box
    centre to image centre (NaN if a joint is behind the camera), fully / partly (N, K),
    horiz (N, K) horizontal drone-person (pelvis point) distance, person_dist (N,) nearest
    drone-joint 3-D distance, d_h / d_3 (N, K, K) horizontal / 3-D inter-drone distances.
    ``project=False`` skips the projection (d_px, fully, partly are not written): the
    environment does that when ``mocap.scene_errors`` projects the joints anyway and fills
    them (the same formulas; tests/test_env_kernels.py). ``cs`` (N, K, 3), if given,
    receives (cos, sin, yaw) of each drone: a cache that :func:`commands`, :func:`observe`
    and :func:`privileged` use wherever the yaw is still the same float (the same numbers:
    fastmath's, as theirs).
    """
    n_s, k_n, _ = pos.shape
    n_j = joints.shape[1]
    cos_y, sin_y = _sincos_flat(yaw)
    for n in range(n_s):
        pd = np.inf
        for k in range(k_n):
            c = cos_y[n * k_n + k]
            s = sin_y[n * k_n + k]
            if cs is not None:
                cs[n, k, 0] = c
                cs[n, k, 1] = s
                cs[n, k, 2] = yaw[n, k]
            # R_world_body = Rz(yaw) (level flight); R_world_cam = Rz r_bc. Kept in locals
            # for the joint loops (the stores to r_wc may alias the outputs for LLVM, so
            # reading it back would load 9 numbers per joint)
            r00 = c * r_bc[0, 0] - s * r_bc[1, 0]
            r10 = s * r_bc[0, 0] + c * r_bc[1, 0]
            r20 = r_bc[2, 0]
            r01 = c * r_bc[0, 1] - s * r_bc[1, 1]
            r11 = s * r_bc[0, 1] + c * r_bc[1, 1]
            r21 = r_bc[2, 1]
            r02 = c * r_bc[0, 2] - s * r_bc[1, 2]
            r12 = s * r_bc[0, 2] + c * r_bc[1, 2]
            r22 = r_bc[2, 2]
            r_wc[n, k, 0, 0], r_wc[n, k, 1, 0], r_wc[n, k, 2, 0] = r00, r10, r20
            r_wc[n, k, 0, 1], r_wc[n, k, 1, 1], r_wc[n, k, 2, 1] = r01, r11, r21
            r_wc[n, k, 0, 2], r_wc[n, k, 1, 2], r_wc[n, k, 2, 2] = r02, r12, r22
            ox, oy, oz = offset[0], offset[1], offset[2]
            px, py, pz = pos[n, k, 0], pos[n, k, 1], pos[n, k, 2]
            cpx = px + (c * ox - s * oy)
            cpy = py + (s * ox + c * oy)
            cpz = pz + oz
            cam_pos[n, k, 0] = cpx
            cam_pos[n, k, 1] = cpy
            cam_pos[n, k, 2] = cpz
            for j in range(n_j):
                dx = joints[n, j, 0] - px
                dy = joints[n, j, 1] - py
                dz = joints[n, j, 2] - pz
                dd = dx * dx + dy * dy + dz * dz  # squared; the root is taken once below
                pd = dd if dd < pd else pd
            u0 = np.inf
            u1 = -np.inf
            v0 = np.inf
            v1 = -np.inf
            behind = False
            n_in = 0
            for j in range(n_j if project else 0):
                qx = joints[n, j, 0] - cpx
                qy = joints[n, j, 1] - cpy
                qz = joints[n, j, 2] - cpz
                xc = r00 * qx + r10 * qy + r20 * qz
                yc = r01 * qx + r11 * qy + r21 * qz
                zc = r02 * qx + r12 * qy + r22 * qz
                if zc > 1e-9:
                    iz = 1.0 / zc
                    u = fx * xc * iz + cx
                    v = fy * yc * iz + cy
                    u0 = min(u0, u)
                    u1 = max(u1, u)
                    v0 = min(v0, v)
                    v1 = max(v1, v)
                    n_in += 1 if (u >= 0.0 and u <= w and v >= 0.0 and v <= h) else 0
                else:
                    behind = True
            if project:
                if behind:
                    d_px[n, k] = np.nan
                else:
                    ex = 0.5 * (u0 + u1) - 0.5 * w
                    ey = 0.5 * (v0 + v1) - 0.5 * h
                    d_px[n, k] = math.sqrt(ex * ex + ey * ey)
                fully[n, k] = n_in == n_j
                partly[n, k] = n_in > 0
            # sqrt(x^2 + y^2) rather than libm's hypot (~3x slower; guards against an
            # overflow that metres cannot reach; equal to rounding, tested)
            ex = person_pos[n, 0] - pos[n, k, 0]
            ey = person_pos[n, 1] - pos[n, k, 1]
            horiz[n, k] = math.sqrt(ex * ex + ey * ey)
            d_h[n, k, k] = 0.0
            d_3[n, k, k] = 0.0
            for m in range(k):  # symmetric: the lower triangle, mirrored
                ex = pos[n, k, 0] - pos[n, m, 0]
                ey = pos[n, k, 1] - pos[n, m, 1]
                ez = pos[n, k, 2] - pos[n, m, 2]
                dh = math.sqrt(ex * ex + ey * ey)
                d3 = math.sqrt(ex * ex + ey * ey + ez * ez)
                d_h[n, k, m] = dh
                d_h[n, m, k] = dh
                d_3[n, k, m] = d3
                d_3[n, m, k] = d3
        person_dist[n] = math.sqrt(pd)


@njit(cache=True)
def observe(pos, yaw, person_pos, person_vel, person_yaw, include_velocity, out, cs=None):
    """Per-drone observation (A = N K rows) into out (A, D) float32, as build_observation.

    Teammates are ordered by horizontal distance, nearest first (stable: index order on
    ties), as build_observation's stable argsort. ``cs``: :func:`view`'s cos / sin cache
    (used where the yaw is the same float).
    """
    n_s, k_n, _ = pos.shape
    order = np.empty(max(k_n - 1, 1), dtype=np.int64)
    dist = np.empty(max(k_n - 1, 1))
    # cos / sin (N K,) of the person's yaw relative to each drone's, once per drone (each
    # is also a teammate's entry of the others: the same numbers), in a vectorised pass
    crel, srel = _sincos_flat(yaw, person_yaw)
    for n in range(n_s):
        for k in range(k_n):
            a = n * k_n + k
            hit = False
            if cs is not None:
                hit = _cs_hit(cs[n, k, 2], yaw[n, k])
            if hit:
                c = cs[n, k, 0]
                s = cs[n, k, 1]
            else:
                s, c = _sincos1(yaw[n, k])
            rx = person_pos[n, 0] - pos[n, k, 0]
            ry = person_pos[n, 1] - pos[n, k, 1]
            rz = person_pos[n, 2] - pos[n, k, 2]
            out[a, 0] = c * rx + s * ry
            out[a, 1] = -s * rx + c * ry
            out[a, 2] = rz
            col = 3
            if include_velocity:
                vx, vy = person_vel[n, 0], person_vel[n, 1]
                out[a, 3] = c * vx + s * vy
                out[a, 4] = -s * vx + c * vy
                out[a, 5] = person_vel[n, 2]
                col = 6
            out[a, col] = crel[a]
            out[a, col + 1] = srel[a]
            col += 2
            # Teammates in index order, then a stable insertion sort by horizontal distance.
            m = 0
            for j in range(k_n):
                if j != k:
                    dx = pos[n, j, 0] - pos[n, k, 0]
                    dy = pos[n, j, 1] - pos[n, k, 1]
                    dj = dx * dx + dy * dy
                    i = m
                    while i > 0 and dist[i - 1] > dj:
                        dist[i] = dist[i - 1]
                        order[i] = order[i - 1]
                        i -= 1
                    dist[i] = dj
                    order[i] = j
                    m += 1
            for i in range(k_n - 1):
                j = order[i]
                dx = pos[n, j, 0] - pos[n, k, 0]
                dy = pos[n, j, 1] - pos[n, k, 1]
                out[a, col] = c * dx + s * dy
                out[a, col + 1] = -s * dx + c * dy
                out[a, col + 2] = pos[n, j, 2] - pos[n, k, 2]
                out[a, col + 3] = crel[n * k_n + j]
                out[a, col + 4] = srel[n * k_n + j]
                col += 5


@njit(cache=True)
def joint_errors_mean(est, valid, truth, weights, missing_m, d_j, d_w):
    """d_J and d_W of ``mocap.joint_error`` in one pass (no temporaries).

    est (N, K, J, 3); valid (N, K, J); truth (N, J, 3); weights (J,). A missing or
    non-finite joint counts ``missing_m``. Writes d_j, d_w (N, K): mean and weighted mean
    (sum w e / sum w), summed in joint order (equal to numpy's to rounding; tested).
    """
    n_s, k_n, n_j, _ = est.shape
    wsum = 0.0
    for j in range(n_j):
        wsum += weights[j]
    for n in range(n_s):
        for k in range(k_n):
            s = 0.0
            sw = 0.0
            for j in range(n_j):
                dx = est[n, k, j, 0] - truth[n, j, 0]
                dy = est[n, k, j, 1] - truth[n, j, 1]
                dz = est[n, k, j, 2] - truth[n, j, 2]
                e = math.sqrt(dx * dx + dy * dy + dz * dz)
                if not (valid[n, k, j] and np.isfinite(e)):
                    e = missing_m
                s += e
                sw += e * weights[j]
            d_j[n, k] = s / n_j
            d_w[n, k] = sw / wsum


@njit(cache=True)
def privileged(joints, pos, yaw, person_pos, person_vel, person_yaw, steps, episode_steps, out,
               cs=None):
    """The critic's privileged vector (A, P) float32; layout: ``env.privileged_fields``.
    ``cs``: :func:`view`'s cos / sin cache (used where the yaw is the same float)."""
    n_s, k_n, _ = pos.shape
    n_j = joints.shape[1]
    cy = np.empty(k_n)  # the scene's drone yaws' cos / sin, computed once per scene
    sy = np.empty(k_n)
    for n in range(n_s):
        spy, cpy = _sincos1(person_yaw[n])
        tf = steps[n] / episode_steps
        for k in range(k_n):
            hit = False
            if cs is not None:
                hit = _cs_hit(cs[n, k, 2], yaw[n, k])
            if hit:
                cy[k] = cs[n, k, 0]
                sy[k] = cs[n, k, 1]
            else:
                sy[k], cy[k] = _sincos1(yaw[n, k])
        for k in range(k_n):
            a = n * k_n + k
            c = cy[k]
            s = sy[k]
            col = 0
            for j in range(n_j):
                dx = joints[n, j, 0] - pos[n, k, 0]
                dy = joints[n, j, 1] - pos[n, k, 1]
                out[a, col] = c * dx + s * dy
                out[a, col + 1] = -s * dx + c * dy
                out[a, col + 2] = joints[n, j, 2] - pos[n, k, 2]
                col += 3
            # Own drone first, then teammates in index order.
            for i in range(k_n):
                m = k if i == 0 else (i - 1 if i - 1 < k else i)
                for ax in range(3):
                    out[a, col + ax] = pos[n, m, ax] - person_pos[n, ax]
                col += 3
            for i in range(k_n):
                m = k if i == 0 else (i - 1 if i - 1 < k else i)
                out[a, col] = cy[m]
                out[a, col + 1] = sy[m]
                col += 2
            for ax in range(3):
                out[a, col + ax] = person_vel[n, ax]
            out[a, col + 3] = cpy
            out[a, col + 4] = spy
            out[a, col + 5] = tf


# Indices into geometry_term_params' vector.
(_G_C1, _G_GATE, _G_GLO, _G_GHI, _G_GF, _G_CLO, _G_CHI, _G_CIN, _G_COUT, _G_LOW, _G_HIGH,
 _G_MID, _G_FAR, _G_PGAIN, _G_PTHR, _G_PINF, _G_PCLAMP, _G_PZMIN) = range(18)


def geometry_term_params(rc) -> np.ndarray:
    """The constants of :func:`geometry_terms` from a ``RewardConfig``."""
    gate = rc.center_gate_m
    p = rc.concol_potential
    return np.array([
        rc.c_center, 0.0 if gate is None else 1.0, 0.0 if gate is None else gate[0],
        0.0 if gate is None else gate[1], rc.center_gate_factor, rc.collision_band_m[0],
        rc.collision_band_m[1], rc.collision_inside, rc.collision_outside, rc.concol_low_m,
        rc.concol_high_m, rc.concol_mid, rc.concol_far, p.gain, p.d_thr_m, p.d_inf_m,
        p.clamp, p.z_min,
    ], dtype=np.float64)


@njit(cache=True, inline="always")
def _concol_term(d, prm, half_pi, span, pfac):
    """``rewards.continuous_collision_reward`` of one distance (the potential near)."""
    if d <= prm[_G_LOW]:  # the potential field (rare)
        if d < prm[_G_PTHR]:
            z = max(half_pi * (d - prm[_G_PINF]) / span, prm[_G_PZMIN])
            z = min(z, half_pi)
            v = max(pfac * (1.0 / math.tan(z) + z - half_pi), 0.0)
        else:
            v = 0.0
        return -min(v, prm[_G_PCLAMP])
    if d <= prm[_G_HIGH]:
        return prm[_G_MID]
    return prm[_G_FAR]


@njit(cache=True, error_model="numpy")  # no ZeroDivisionError check: it blocks SIMD
def geometry_terms(d_px, horiz, d_h, d_3, prm, do_center, do_col, do_concol, center, col,
                   concol):
    """``rewards.centering_reward`` (d_px, horiz (N, K)), ``rewards.pairwise_mean`` of
    ``collision_reward`` (d_h (N, K, K)) and of ``continuous_collision_reward`` (d_3) into
    center / col / concol (N, K), those requested; the same formulas (1 - tanh is
    fastmath's 2 / (1 + e^2x), within ~1e-16 of numpy's 1 - tanh; tested to 1e-12). One
    pass instead of ~20 numpy temporaries over (N, K, K): drone column by drone column,
    the loops over scenes are branch-free and vectorised; the scenes with a pair inside
    the potential field's range (rare: it calls tan) are then redone one by one."""
    n_s, k_n = d_px.shape
    half_pi = 0.5 * math.pi
    span = prm[_G_PTHR] - prm[_G_PINF]
    pfac = prm[_G_PGAIN] * half_pi / span
    c1 = prm[_G_C1]
    gated = prm[_G_GATE] != 0.0
    glo, ghi, gf = prm[_G_GLO], prm[_G_GHI], prm[_G_GF]
    clo, chi, cin, cout = prm[_G_CLO], prm[_G_CHI], prm[_G_CIN], prm[_G_COUT]
    low, high, mid, far = prm[_G_LOW], prm[_G_HIGH], prm[_G_MID], prm[_G_FAR]
    acc = np.empty(n_s)
    if do_center:  # flat: contiguous loads and stores (columns of stride K vectorise badly)
        dpf = d_px.ravel()
        hf = horiz.ravel()
        cf = center.reshape(-1)  # a view (the output arrays are C-contiguous)
        for i in range(n_s * k_n):
            r = fm.one_minus_tanh(c1 * dpf[i])
            r = r if r == r else 0.0  # NaN (box undefined) scores 0
            h = hf[i]
            r = r if (not gated or (h >= glo and h <= ghi)) else gf * r
            cf[i] = r
    for k in range(k_n):
        if k_n < 2:
            if do_col:
                for n in range(n_s):
                    col[n, k] = 0.0
            if do_concol:
                for n in range(n_s):
                    concol[n, k] = 0.0
            continue
        if do_col:
            acc[:] = 0.0
            for m in range(k_n):
                if m != k:
                    for n in range(n_s):
                        d = d_h[n, k, m]
                        acc[n] += cin if (d >= clo and d < chi) else cout
            for n in range(n_s):
                col[n, k] = acc[n] / (k_n - 1)
        if do_concol:
            acc[:] = 0.0
            for m in range(k_n):
                if m != k:
                    for n in range(n_s):
                        d = d_3[n, k, m]
                        acc[n] += mid if d <= high else far  # the near field: below
            for n in range(n_s):
                concol[n, k] = acc[n] / (k_n - 1)
    if do_concol and k_n > 1:
        for n in range(n_s):
            near = False
            for k in range(k_n):
                for m in range(k_n):
                    if m != k and d_3[n, k, m] <= low:
                        near = True
            if near:
                for k in range(k_n):
                    s = 0.0
                    for m in range(k_n):
                        if m != k:
                            s += _concol_term(d_3[n, k, m], prm, half_pi, span, pfac)
                    concol[n, k] = s / (k_n - 1)


@njit(cache=True, error_model="numpy")  # no ZeroDivisionError check: it blocks SIMD
def tanh_scores(err, c, out):
    """``rewards.tanh_score`` (1 - tanh(c e); NaN -> 0) of err (N, M) into out (N, K),
    M = K (a drone's own error) or M = 1 (a scene's error, repeated to every drone):
    fastmath's 1 - tanh in a vectorised pass (within ~1e-16 of numpy's; tested)."""
    n_s, k_n = out.shape
    m = err.shape[1]
    of = out.reshape(-1)  # a view (the output arrays are C-contiguous)
    if m == k_n:
        ef = err.ravel()
        for i in range(n_s * k_n):
            r = fm.one_minus_tanh(c * ef[i])
            of[i] = r if r == r else 0.0
    else:
        for n in range(n_s):
            r = fm.one_minus_tanh(c * err[n, 0])
            r = r if r == r else 0.0
            for k in range(k_n):
                out[n, k] = r
