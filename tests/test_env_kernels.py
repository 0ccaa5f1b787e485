"""Differential tests: each numba kernel equals the plain implementation it replaces."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aircap.core.camera import FIREFLY, TELLO
from aircap.core.contracts import ObservationSpec, build_observation
from aircap.task import dynamics as dyn
from aircap.task import kernels as kern
from aircap.task import mocap
from aircap.task.env import BatchedMocapEnv
from aircap.task.person import PersonBatch, PersonConfig
from aircap.task.variants import VARIANTS, make_config


def test_integrate_matches_reference_dynamics():
    rng = np.random.default_rng(0)
    b = 601  # the kernel integrates blocks of 256 drones: two full ones and a part
    pos = rng.uniform(-5, 5, (b, 3)) + [0, 0, 6.5]
    vel = rng.uniform(-4, 4, (b, 3))
    yaw = rng.uniform(-np.pi, np.pi, b)
    yaw[::7] = rng.uniform(-40, 40, len(yaw[::7]))  # the wrap beyond one turn
    yaw[1] = np.nextafter(np.pi, 0)  # the edge of [-pi, pi)
    yr = rng.uniform(-1, 1, b)
    cmd = rng.uniform(-6, 6, (b, 3))
    cmd[::5, :2] = vel[::5, :2] + 0.5  # the acceleration limit does not act (5 m/s^2)
    ycmd = rng.uniform(-1, 1, b)
    cfg = dyn.DynamicsConfig()
    p, v, y, r = dyn.step(pos, vel, yaw, yr, cmd, ycmd, 0.1, cfg)
    lo, hi = np.full(3, -1e9), np.full(3, 1e9)
    kp, kv, ky, kr = pos.copy(), vel.copy(), yaw.copy(), yr.copy()
    kern.integrate(kp, kv, ky, kr, cmd, ycmd, 0.1, cfg.substeps, cfg.vel_tau_s,
                   cfg.max_accel_xy_m_s2, cfg.max_accel_z_m_s2, cfg.yaw_tau_s,
                   cfg.max_yaw_accel_rad_s2, lo, hi)
    np.testing.assert_allclose(kp, p, rtol=0, atol=1e-12)
    np.testing.assert_allclose(kv, v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ky, y, rtol=0, atol=1e-12)
    assert (ky >= -np.pi).all() and (ky < np.pi).all()
    np.testing.assert_allclose(kr, r, rtol=0, atol=1e-12)
    # The box clamps and zeroes the velocity into the wall only.
    lo, hi = np.array([-1.0, -1.0, 5.0]), np.array([1.0, 1.0, 8.0])
    kp, kv = pos.copy(), vel.copy()
    kern.integrate(kp, kv, yaw.copy(), yr.copy(), cmd, ycmd, 0.1, 5, 0.25, 5.0, 3.0, 0.1, 10.0,
                   lo, hi)
    assert (kp >= lo).all() and (kp <= hi).all()
    at_lo = kp <= lo + 1e-12
    assert (kv[at_lo & (p < lo)] >= 0).all()


def _obs_ref(spec, pos, yaw, pp, pv, py):
    n, k, _ = pos.shape
    nbr = np.array([[j for j in range(k) if j != i] for i in range(k)]).reshape(k, k - 1)
    args = [spec, pos.reshape(-1, 3), yaw.reshape(-1), np.repeat(pp, k, 0), np.repeat(pv, k, 0),
            np.repeat(py, k)]
    if k > 1:
        args += [pos[:, nbr].reshape(n * k, k - 1, 3), yaw[:, nbr].reshape(n * k, k - 1)]
    return build_observation(*args).astype(np.float32)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(st.integers(1, 4), st.booleans(), st.integers(0, 2**32 - 1))
def test_observe_matches_build_observation(k, vel, seed):
    rng = np.random.default_rng(seed)
    n = 7
    pos = rng.uniform(-20, 20, (n, k, 3))
    if k > 2:
        pos[0, 2, :2] = pos[0, 1, :2]  # a distance tie: stable order by index
    yaw = rng.uniform(-4, 4, (n, k))
    pp, pv = rng.uniform(-10, 10, (n, 3)), rng.uniform(-2, 2, (n, 3))
    py = rng.uniform(-4, 4, n)
    spec = ObservationSpec(num_drones=k, include_velocity=vel)
    out = np.empty((n * k, spec.dim), np.float32)
    kern.observe(pos, yaw, pp, pv, py, vel, out)
    # the kernel's cos / sin (task.fastmath) are within 2 ulp of numpy's in float64: after
    # the rounding to float32, at most 1 float32 ulp apart (and almost always equal)
    ref = _obs_ref(spec, pos, yaw, pp, pv, py)
    np.testing.assert_array_max_ulp(out, ref, maxulp=1)
    assert (out == ref).mean() > 0.99


def _scene_around_person(n, k, seed, person_seed, steps, rad_lo, z_lo, yaw_spread):
    """n scenes of a walked person with k drones around it (range rad_lo..15 m, height
    z_lo..9 m) roughly facing it (+-yaw_spread rad); returns (rng, person, joints, pos, yaw,
    rad), rad the drawn horizontal ranges."""
    rng = np.random.default_rng(seed)
    person = PersonBatch(PersonConfig(), n, np.random.default_rng(person_seed))
    for _ in range(steps):
        person.step(0.1)
    joints = np.ascontiguousarray(person.joints())
    ang = rng.uniform(-np.pi, np.pi, (n, k))
    rad = rng.uniform(rad_lo, 15, (n, k))
    pos = np.stack([person.position[:, None, 0] + rad * np.cos(ang),
                    person.position[:, None, 1] + rad * np.sin(ang),
                    rng.uniform(z_lo, 9, (n, k))], -1)
    yaw = ang + np.pi + rng.uniform(-yaw_spread, yaw_spread, (n, k))
    return rng, person, joints, pos, yaw, rad


def _view_buffers(n, k, d_px):
    """kern.view's output arrays, in its argument order (d_px pre-filled)."""
    return dict(cam_pos=np.zeros((n, k, 3)), r_wc=np.zeros((n, k, 3, 3)),
                d_px=np.full((n, k), d_px), fully=np.zeros((n, k), bool),
                partly=np.zeros((n, k), bool), horiz=np.zeros((n, k)), pdist=np.zeros(n),
                d_h=np.zeros((n, k, k)), d_3=np.zeros((n, k, k)))


@pytest.mark.parametrize("cam", [FIREFLY, TELLO], ids=["firefly", "tello"])
def test_view_matches_camera_model(cam):
    n, k = 40, 3
    rng, person, joints, pos, yaw, rad = _scene_around_person(n, k, 1, 2, 70, 2.0, 1.0, 1.5)
    out = _view_buffers(n, k, d_px=0.0)
    kern.view(joints, pos, yaw, person.position, np.ascontiguousarray(cam.r_body_cam),
              np.array(cam.offset_flu_m), cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px,
              float(cam.width_px), float(cam.height_px), *out.values())
    cp, r = cam.pose_world(pos, yaw)
    np.testing.assert_allclose(out["cam_pos"], cp, atol=1e-12)
    np.testing.assert_allclose(out["r_wc"], r, atol=1e-12)
    box, fully, partly = cam.bounding_box(joints[:, None], cp, r)
    centre = 0.5 * (box[..., :2] + box[..., 2:])
    d_px = np.hypot(centre[..., 0] - cam.width_px / 2, centre[..., 1] - cam.height_px / 2)
    np.testing.assert_allclose(out["d_px"], d_px, rtol=1e-9, equal_nan=True)
    assert np.array_equal(out["fully"], fully) and np.array_equal(out["partly"], partly)
    assert fully.any() and (~partly).any()  # both cases exercised
    np.testing.assert_allclose(out["horiz"], rad, rtol=1e-9)
    dj = np.linalg.norm(joints[:, None] - pos[:, :, None], axis=-1).min(axis=(1, 2))
    np.testing.assert_allclose(out["pdist"], dj, rtol=1e-12)
    diff = pos[:, :, None] - pos[:, None]
    np.testing.assert_allclose(out["d_3"], np.linalg.norm(diff, axis=-1), atol=1e-12)
    np.testing.assert_allclose(out["d_h"], np.hypot(diff[..., 0], diff[..., 1]), atol=1e-12)
    # view's (cos, sin, yaw) cache, used by commands, observe and privileged where the yaw
    # is the same float: the same numbers as their own cos / sin, stale entries ignored
    cs = np.full((n, k, 3), np.nan)
    kern.view(joints, pos, yaw, person.position, np.ascontiguousarray(cam.r_body_cam),
              np.array(cam.offset_flu_m), cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px,
              float(cam.width_px), float(cam.height_px), *out.values(), True, cs)
    # (task.fastmath's cos / sin: within 2 ulp of numpy's)
    np.testing.assert_array_max_ulp(cs, np.stack([np.cos(yaw), np.sin(yaw), yaw], -1), 2)
    assert np.array_equal(cs[..., 2], yaw)
    stale = cs.copy()
    stale[::3, 0] = (0.3, 0.4, 0.0)  # an entry for another yaw ...
    yaw[::3, 0] = np.nextafter(0.0, 1.0)  # ... next to this one
    stale[1, 1] = (1.0, 0.0, 0.0)
    yaw[1, 1] = -0.0  # sin(-0.0) is -0.0: == alone would take the +0.0 entry
    for cache in (cs, stale):
        for vel in (True, False):
            d = (6 if vel else 3) + 2 + 5 * (k - 1)
            a, b = np.zeros((n * k, d), np.float32), np.zeros((n * k, d), np.float32)
            kern.observe(pos, yaw, person.position, person.velocity, person.yaw, vel, a)
            kern.observe(pos, yaw, person.position, person.velocity, person.yaw, vel, b, cache)
            np.testing.assert_array_equal(a, b)
        steps = np.arange(n, dtype=np.int64)
        p_dim = 3 * joints.shape[1] + 5 * k + 6
        a, b = np.zeros((n * k, p_dim), np.float32), np.zeros((n * k, p_dim), np.float32)
        kern.privileged(joints, pos, yaw, person.position, person.velocity, person.yaw, steps,
                        100.0, a)
        kern.privileged(joints, pos, yaw, person.position, person.velocity, person.yaw, steps,
                        100.0, b, cache)
        np.testing.assert_array_equal(a, b)
        act = rng.uniform(-3, 3, (n * k, 4))
        high = np.array([1.0, 1.0, 0.5, 1.2, 1.2])
        res = []
        for c in (None, cache.reshape(-1, 3)):
            ac, cmd, ycmd = act.copy(), np.zeros((n * k, 3)), np.zeros(n * k)
            args = (ac, yaw.reshape(-1), pos.reshape(-1, 3), person.position, k, False, 1.0,
                    high, cmd, ycmd)
            kern.commands(*args) if c is None else kern.commands(*args, c)
            res.append(cmd)
        np.testing.assert_array_equal(res[0], res[1])
    assert np.signbit(np.sin(yaw[1, 1]))  # the -0.0 case was there


@pytest.mark.parametrize("cam", [FIREFLY, TELLO], ids=["firefly", "tello"])
def test_view_from_the_mocap_pass_matches_camera_model(cam):
    """kern.view(project=False) + mocap.scene_errors(view=...) (the environment's fused
    path) give the camera model's centering quantities, like kern.view alone."""
    n, k = 60, 2
    rng, person, joints, pos, yaw, _ = _scene_around_person(n, k, 3, 4, 50, 0.5, 0.3, 2.0)
    out = _view_buffers(n, k, d_px=-1.0)
    kern.view(joints, pos, yaw, person.position, np.ascontiguousarray(cam.r_body_cam),
              np.array(cam.offset_flu_m), cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px,
              float(cam.width_px), float(cam.height_px), *out.values(), False)
    assert (out["d_px"] == -1.0).all()  # not projected
    cp, r = cam.pose_world(pos, yaw)
    np.testing.assert_allclose(out["cam_pos"], cp, atol=1e-12)
    dj = np.linalg.norm(joints[:, None] - pos[:, :, None], axis=-1).min(axis=(1, 2))
    np.testing.assert_allclose(out["pdist"], dj, rtol=1e-12)
    mocap.scene_errors(mocap.MocapModelConfig(), cam, joints, out["cam_pos"], out["r_wc"],
                       person.yaw, False, True, True, rng=np.random.default_rng(0),
                       view=(out["d_px"], out["fully"], out["partly"]))
    box, fully, partly = cam.bounding_box(joints[:, None], cp, r)
    centre = 0.5 * (box[..., :2] + box[..., 2:])
    d_px = np.hypot(centre[..., 0] - cam.width_px / 2, centre[..., 1] - cam.height_px / 2)
    np.testing.assert_allclose(out["d_px"], d_px, rtol=1e-9, equal_nan=True)
    assert np.isnan(d_px).any() and np.isfinite(d_px).any()  # a joint behind, and not
    assert np.array_equal(out["fully"], fully) and np.array_equal(out["partly"], partly)
    assert fully.any() and (~partly).any() and (partly & ~fully).any()
    with pytest.raises(ValueError):  # the view arrays are written in place: exact types
        mocap.scene_errors(mocap.MocapModelConfig(), cam, joints, out["cam_pos"],
                           out["r_wc"], person.yaw, False, True, True,
                           rng=np.random.default_rng(0),
                           view=(out["d_px"], out["fully"].astype(float), out["partly"]))


@pytest.mark.parametrize("k", [1, 2, 3])
@pytest.mark.parametrize("variant", ["2.3", "2.2", "tello-2"])
def test_geometry_terms_match_rewards(k, variant):
    """kern.geometry_terms equals the rewards functions: centering (with and without the
    gate, NaN box), collision and continuous collision (near field included)."""
    from aircap.task import rewards as rw
    from aircap.task.variants import RewardConfig

    rng = np.random.default_rng(k)
    n = 400
    d_px = rng.uniform(0, 900, (n, k))
    d_px[::7, 0] = np.nan  # a joint behind the camera
    horiz = rng.uniform(0, 20, (n, k))
    pos = rng.uniform(-6, 6, (n, k, 3))
    if k > 1:
        pos[::5, 1] = pos[::5, 0] + rng.uniform(-0.8, 0.8, (len(pos[::5]), 3))  # near field
        pos[::11, 1] = pos[::11, 0] + [30.0, 0.0, 0.0]  # far
    diff = pos[:, :, None] - pos[:, None]
    d3 = np.linalg.norm(diff, axis=-1)
    dh = np.hypot(diff[..., 0], diff[..., 1])
    base = make_config(variant).rewards
    for rc in (base, RewardConfig(terms=base.terms, center_gate_m=None,
                                  concol_potential=base.concol_potential)):
        out = [np.full((n, k), np.nan) for _ in range(3)]
        kern.geometry_terms(d_px, horiz, dh, d3, kern.geometry_term_params(rc), True, True,
                            True, *out)
        np.testing.assert_allclose(out[0], rw.centering_reward(d_px, horiz, rc), rtol=1e-12,
                                   atol=1e-15)
        col = rw.pairwise_mean(lambda d, rc=rc: rw.collision_reward(d, rc), dh, k)
        cc = rw.pairwise_mean(lambda d, rc=rc: rw.continuous_collision_reward(d, rc), d3, k)
        np.testing.assert_array_equal(out[1], col)
        np.testing.assert_allclose(out[2], cc, rtol=1e-12, atol=1e-15)
        if k > 1:
            assert (cc < -0.3).any() and (cc == rc.concol_far).any()  # near field and far


def test_joint_errors_match_mocap():
    rng = np.random.default_rng(3)
    truth = rng.normal(size=(20, 14, 3))
    est = truth[:, None] + rng.normal(0, 0.3, (20, 2, 14, 3))
    valid = rng.random((20, 2, 14)) > 0.2
    est[0, 0, 3] = np.nan
    d_j, d_w = np.empty((20, 2)), np.empty((20, 2))
    w = np.ascontiguousarray(mocap.JOINT_WEIGHTS, dtype=float)
    kern.joint_errors_mean(est, valid, truth, w, mocap.MISSING_JOINT_ERROR_M, d_j, d_w)
    np.testing.assert_allclose(d_j, mocap.joint_error(est, valid, truth), rtol=1e-12)
    np.testing.assert_allclose(d_w, mocap.joint_error(est, valid, truth, mocap.JOINT_WEIGHTS),
                               rtol=1e-12)


@pytest.mark.parametrize("variant", ["1.4", "2.1", "2.3", "2.4", "tello-2"])
def test_env_kernel_path_equals_numpy_path(variant):
    """Whole rollouts: the fused path and the plain numpy path agree (auto-resets included)."""
    cfg = make_config(variant, episode_s=2.0)
    envs = [BatchedMocapEnv(cfg, 4, 5, use_kernels=u) for u in (True, False)]
    obs = [e.reset() for e in envs]
    np.testing.assert_array_equal(obs[0], obs[1])
    rng = np.random.default_rng(9)
    for i in range(45):
        a = rng.uniform(-4, 4, (envs[0].num_agents, envs[0].act_dim))
        if i == 3:
            a[1, 0] = math.nan
        o1, r1, te1, tr1, i1 = envs[0].step(a)
        o2, r2, te2, tr2, i2 = envs[1].step(a)
        np.testing.assert_allclose(o1, o2, atol=1e-5)
        np.testing.assert_allclose(r1, r2, atol=1e-5)
        assert np.array_equal(te1, te2) and np.array_equal(tr1, tr2)
        for key, v in i1["metrics"].items():
            np.testing.assert_allclose(v, i2["metrics"][key], atol=1e-6, equal_nan=True)
    assert envs[0].bad_actions == envs[1].bad_actions == 1
    np.testing.assert_allclose(envs[0].privileged(), envs[1].privileged(), atol=1e-5)


def test_commands_face_person():
    cfg = VARIANTS["2.2"]
    env = BatchedMocapEnv(cfg, 2, 0)
    env.reset()
    a = np.zeros((4, 3))
    cmd, ycmd = np.zeros((4, 3)), np.zeros(4)
    env.yaw[:] += 0.3
    kern.commands(a, env.yaw.reshape(-1), env.pos.reshape(-1, 3), env.person.position, 2, True,
                  cfg.face_person_gain, env._high_ext, cmd, ycmd)
    np.testing.assert_allclose(ycmd, env._face_person_rate().reshape(-1), atol=1e-12)


def test_tanh_scores_match_rewards():
    """kern.tanh_scores equals rewards.tanh_score: a drone's own error (N, K) and a scene's
    error (N, 1) given to every drone; NaN (no estimate) scores 0."""
    from aircap.task import rewards as rw

    rng = np.random.default_rng(4)
    n, k = 300, 3
    err = rng.exponential(0.5, (n, k))
    err[::9, 1] = np.nan
    err[::13, 2] = np.inf
    for e in (err, err[:, :1]):
        out = np.full((n, k), -5.0)
        kern.tanh_scores(np.ascontiguousarray(e), 2.5, out)
        np.testing.assert_allclose(out, np.broadcast_to(rw.tanh_score(e, 2.5), (n, k)),
                                   rtol=1e-12, atol=1e-15)
        assert (out >= 0).all() and (out <= 1).all()
    assert (out[:, 1] == out[:, 0]).all()  # the scene's error repeated
    kern.tanh_scores(err, 2.5, out)
    assert (out[::9, 1] == 0.0).all() and (out[::13, 2] == 0.0).all()
