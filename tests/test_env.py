"""BatchedMocapEnv: API, determinism, auto-reset, variants, config validation."""

import dataclasses
import math
import sys
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aircap.core.contracts import build_observation
from aircap.task.env import BatchedMocapEnv, privileged_fields
from aircap.task.variants import VARIANTS, EnvConfig, RewardConfig, make_config

try:  # task.mocap is written in parallel; a private stand-in keeps these tests running.
    from aircap.task import mocap as _mocap  # noqa: F401

    HAVE_MOCAP = True
except ImportError:
    HAVE_MOCAP = False


def _standin_mocap():
    """Truth + small Gaussian noise; joints outside the image missing (test-only)."""
    m = types.ModuleType("aircap.task.mocap")
    m.JOINT_WEIGHTS = np.full(14, 1.0 / 14)
    m.MISSING_JOINT_ERROR_M = 10.0

    @dataclasses.dataclass(frozen=True)
    class MocapModelConfig:
        sigma_m: float = 0.05

    def _vis(camera, joints, cam_pos, r_wc):
        uv, depth = camera.project(joints[:, None], cam_pos, r_wc)
        return uv, camera.in_image(uv, depth)

    def detect_2d(cfg, camera, joints, cam_pos, r_wc, person_yaw, rng):
        uv, vis = _vis(camera, joints, cam_pos, r_wc)
        return uv + rng.normal(0, 1.0, uv.shape), vis

    def triangulate(camera, uv, visible, cam_pos, r_wc):
        n = uv.shape[0]
        return np.zeros((n, 14, 3)), visible.sum(axis=1) >= 2

    def single_view_estimate(cfg, camera, joints, cam_pos, r_wc, person_yaw, rng):
        _, vis = _vis(camera, joints, cam_pos, r_wc)
        est = joints[:, None] + rng.normal(0, cfg.sigma_m, vis.shape + (3,))
        return est, vis

    def multiview_estimate(cfg, camera, joints, cam_pos, r_wc, person_yaw, rng):
        _, vis = _vis(camera, joints, cam_pos, r_wc)
        return joints + rng.normal(0, cfg.sigma_m, joints.shape), vis.any(axis=1)

    def joint_error(est, valid, truth, weights=None):
        e = np.where(valid, np.linalg.norm(est - truth, axis=-1), 10.0)
        w = np.full(14, 1.0 / 14) if weights is None else weights
        return (e * w).sum(-1)

    for f in (MocapModelConfig, detect_2d, triangulate, single_view_estimate,
              multiview_estimate, joint_error):
        setattr(m, f.__name__, f)
    return m


@pytest.fixture(autouse=True)
def _mocap(monkeypatch):
    if not HAVE_MOCAP:
        import aircap.task

        mod = _standin_mocap()
        monkeypatch.setitem(sys.modules, "aircap.task.mocap", mod)
        monkeypatch.setattr(aircap.task, "mocap", mod, raising=False)
    yield


def _rollout(cfg, seed, steps, n=3):
    env = BatchedMocapEnv(cfg, n, seed)
    rng = np.random.default_rng(seed + 1)
    out = [env.reset()]
    for _ in range(steps):
        a = rng.uniform(-1.5, 1.5, (env.num_agents, env.act_dim))
        o, r, te, tr, info = env.step(a)
        out += [o, r, te, tr, env.privileged()]
    return out


@pytest.mark.parametrize("variant", ["1.4", "2.3"])
def test_same_seed_same_rollout_bit_for_bit(variant):
    cfg = make_config(variant, episode_s=3.0)
    a = _rollout(cfg, 7, 40)
    b = _rollout(cfg, 7, 40)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.dtype == y.dtype and np.array_equal(x, y)
    c = _rollout(cfg, 8, 40)
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_reset_with_seed_reproduces():
    env = BatchedMocapEnv(VARIANTS["1.1"], 4, 0)
    o1 = env.reset(seed=5)
    env.step(np.ones((4, 4)))
    o2 = env.reset(seed=5)
    assert np.array_equal(o1, o2)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_variant_builds_and_steps(variant):
    cfg = VARIANTS[variant]
    env = BatchedMocapEnv(cfg, 2, 0)
    obs = env.reset()
    k = cfg.num_drones
    assert obs.shape == (2 * k, cfg.observation.dim) and obs.dtype == np.float32
    assert env.act_dim == (3 if variant in ("2.1", "2.2") else 4)
    assert env.priv_dim == len(privileged_fields(k)) == 42 + 5 * k + 6
    for _ in range(5):
        obs, r, te, tr, info = env.step(np.zeros((env.num_agents, env.act_dim)))
    assert r.shape == (env.num_agents,) and r.dtype == np.float32 and np.isfinite(r).all()
    assert set(info["reward_terms"]) == set(cfg.rewards.names)
    p = env.privileged()
    assert p.shape == (env.num_agents, env.priv_dim) and p.dtype == np.float32
    assert np.isfinite(p).all()


def test_static_person_variants_do_not_move():
    env = BatchedMocapEnv(VARIANTS["2.1"], 3, 1)
    env.reset()
    p0 = env.person.position.copy()
    for _ in range(80):
        env.step(np.zeros((env.num_agents, 3)))
    assert np.array_equal(env.person.position, p0)


def test_observation_is_build_observation():
    cfg = VARIANTS["2.3"]
    env = BatchedMocapEnv(cfg, 3, 2)
    obs = env.reset()
    env.step(np.full((6, 4), 0.3))
    obs = env._observe()
    k = 2
    ref = []
    for s in range(3):
        for i in range(k):
            j = 1 - i
            ref.append(build_observation(
                cfg.observation, env.pos[s, i][None], env.yaw[s, i][None],
                env.person.position[s][None], env.person.velocity[s][None],
                env.person.yaw[s][None], env.pos[s, j][None, None], env.yaw[s, j][None, None])[0])
    np.testing.assert_array_equal(obs, np.array(ref, dtype=np.float32))


def test_truncation_auto_resets_and_keeps_final_obs():
    cfg = make_config("1.1", episode_s=0.5)  # 5 steps
    env = BatchedMocapEnv(cfg, 2, 0)
    env.reset()
    a = np.tile([2.0, 0.0, 0.0, 0.0], (2, 1))
    for i in range(5):
        obs, r, te, tr, info = env.step(a)
        if i < 4:
            assert not tr.any() and info["final_privileged"] is None
    assert tr.all() and not te.any()
    assert info["final_obs"].shape == obs.shape
    assert not np.array_equal(info["final_obs"], obs)  # obs is the fresh episode's
    assert info["final_privileged"].shape == (2, env.priv_dim)
    assert np.isfinite(info["final_privileged"]).all()  # every scene ended
    assert (env.steps == 0).all()
    # Fresh start: drones back on the 8 m circle at 8 m.
    rel = env.pos[:, 0, :2] - env.person.position[:, :2]
    np.testing.assert_allclose(np.hypot(*rel.T), 8.0)
    np.testing.assert_allclose(env.pos[..., 2], 8.0)


@pytest.mark.parametrize("use_kernels", [True, False])
def test_final_privileged_holds_the_ended_scenes_rows_before_the_reset(use_kernels):
    # some scenes end (three at their time limit): their agents' rows are the full
    # privileged vector of the state before the reset (captured as the reset starts), the
    # other rows NaN; privileged(scenes) gives the rows of those scenes
    cfg = make_config("2.3", episode_s=30.0)
    env = BatchedMocapEnv(cfg, 8, 3, use_kernels=use_kernels)
    env.reset()
    captured = []
    reset = env._reset_scenes

    def spy(done):
        captured.append(env.privileged())
        reset(done)

    env._reset_scenes = spy
    a = np.random.default_rng(1).uniform(-1, 1, (env.num_agents, env.act_dim))
    obs, r, te, tr, info = env.step(a * cfg.action.high)
    assert not info["done_scenes"].any() and info["final_privileged"] is None
    env.steps[[1, 4, 5]] = env.episode_steps - 1
    obs, r, te, tr, info = env.step(a * cfg.action.high)
    done = info["done_scenes"]
    assert done[[1, 4, 5]].all() and not done[[0, 2, 3, 6, 7]].any()
    fp = info["final_privileged"]
    agents = np.repeat(done, env.num_drones)
    assert np.isnan(fp[~agents]).all()
    np.testing.assert_array_equal(fp[agents], captured[0][agents])
    idx = np.array([6, 0, 3])
    rows = (idx[:, None] * env.num_drones + np.arange(env.num_drones)).reshape(-1)
    np.testing.assert_array_equal(env.privileged(idx), env.privileged()[rows])


def test_crash_terminates_scene():
    cfg = make_config("2.3", rewards=RewardConfig(terms=(("continuous_collision", 1.0),)))
    env = BatchedMocapEnv(cfg, 1, 0)
    env.reset()
    env.pos[0, 1] = env.pos[0, 0] + [0.2, 0.0, 0.0]
    r, crash = env._evaluate_state()
    assert crash.all()
    assert (r <= -0.9).all()  # continuous collision: -v_pot, clamped to 1


def test_bad_actions_are_dropped_and_counted():
    env = BatchedMocapEnv(VARIANTS["1.1"], 2, 0)
    env.reset()
    a = np.zeros((2, 4))
    a[1, 2] = np.nan
    obs, r, *_ = env.step(a)
    assert env.bad_actions == 1 and np.isfinite(obs).all() and np.isfinite(r).all()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((3, 4)))


def test_action_limits_and_box():
    cfg = make_config("1.1", episode_s=30.0)
    env = BatchedMocapEnv(cfg, 2, 0)
    env.reset()
    a = np.tile([100.0, 0.0, 100.0, 0.0], (2, 1))  # clipped to 5 m/s and 1 m/s
    for _ in range(120):
        env.step(a)
    assert np.hypot(env.vel[..., 0], env.vel[..., 1]).max() <= 5.0 + 1e-9
    assert env.pos[..., 2].max() <= 8.0 and env.pos[..., :2].max() <= 20.0 + 1e-9
    assert np.abs(env.pos[..., :2]).max() == pytest.approx(20.0)


def test_face_person_yaw_controller_turns_to_person():
    env = BatchedMocapEnv(VARIANTS["2.2"], 2, 3)
    env.reset()
    env.yaw += 1.0  # look away
    for _ in range(30):
        env.step(np.zeros((4, 3)))
    d = env.person.position[:, None, :2] - env.pos[..., :2]
    err = (np.arctan2(d[..., 1], d[..., 0]) - env.yaw + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(err).max() < 0.05


def test_potential_field_keeps_24_drones_apart():
    cfg = make_config("2.4", rewards=RewardConfig(terms=(("centering", 1.0),)))
    env = BatchedMocapEnv(cfg, 1, 0)
    env.reset()
    # Fly both drones at each other.
    for _ in range(60):
        d = env.pos[0, 1] - env.pos[0, 0]
        h = [math.atan2(d[1], d[0]) - env.yaw[0, 0], math.atan2(-d[1], -d[0]) - env.yaw[0, 1]]
        a = np.array([[3 * math.cos(x), 3 * math.sin(x), 0.0, 0.0] for x in h])
        env.step(a)
    assert env.last_metrics["min_separation_m"][0] > 1.5


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(num_drones=0), "num_drones"),
        (dict(altitude_band_m=(8.0, 5.0)), "altitude_band_m"),
        (dict(policy_rate_hz=-1.0), "policy_rate_hz"),
        (dict(reset_altitude_m=30.0), "reset_altitude_m"),
        (dict(episode_s=math.nan), "episode_s"),
    ],
)
def test_config_validation(kw, msg):
    with pytest.raises(ValueError, match=msg):
        make_config("1.1", **kw)


def test_config_validation_misc():
    with pytest.raises(ValueError, match="unknown variant"):
        make_config("9.9")
    with pytest.raises(ValueError, match="unknown fields"):
        make_config("1.1", colour="red")
    with pytest.raises(ValueError, match="need num_drones >= 2"):
        make_config("2.3", num_drones=1)
    with pytest.raises(ValueError, match="unknown term"):
        RewardConfig(terms=(("fun", 1.0),))
    with pytest.raises(ValueError, match="twice"):
        RewardConfig(terms=(("centering", 1.0), ("centering", 2.0)))
    with pytest.raises(ValueError, match="observation is for"):
        dataclasses.replace(VARIANTS["2.3"], num_drones=3)
    with pytest.raises(ValueError, match="num_scenes"):
        BatchedMocapEnv(VARIANTS["1.1"], 0, 0)
    with pytest.raises(ValueError, match="EnvConfig"):
        BatchedMocapEnv("1.1", 1, 0)


def test_three_drone_team_steps():
    cfg = make_config("2.3", num_drones=3)
    env = BatchedMocapEnv(cfg, 2, 0)
    obs = env.reset()
    assert obs.shape == (6, cfg.observation.dim) and cfg.observation.dim == 8 + 10
    obs, r, *_ = env.step(np.zeros((6, 4)))
    assert np.isfinite(r).all()


def test_sha256_is_stable_and_sensitive():
    a = make_config("2.3")
    assert a.sha256() == make_config("2.3").sha256()
    assert len(a.sha256()) == 64
    assert a.sha256() != make_config("2.3", episode_s=31.0).sha256()
    assert VARIANTS["1.4"].sha256() != VARIANTS["tello-1"].sha256()
    assert isinstance(a.to_dict()["camera"], dict)
    assert isinstance(a, EnvConfig)


def test_privileged_layout():
    cfg = VARIANTS["2.3"]
    env = BatchedMocapEnv(cfg, 2, 4)
    env.reset()
    env.step(np.zeros((4, 4)))
    p = env.privileged()
    f = privileged_fields(2)
    s, i = 1, 1  # scene 1, drone 1 -> agent 3
    row = dict(zip(f, p[s * 2 + i]))
    rel = env.person.joints()[s, 0] - env.pos[s, i]
    c, sn = math.cos(env.yaw[s, i]), math.sin(env.yaw[s, i])
    assert row["joint0_x"] == pytest.approx(c * rel[0] + sn * rel[1], abs=1e-5)
    assert row["joint0_z"] == pytest.approx(rel[2], abs=1e-5)
    own = env.pos[s, 1] - env.person.position[s]
    other = env.pos[s, 0] - env.person.position[s]
    assert row["drone0_x"] == pytest.approx(own[0], abs=1e-5)  # own drone first
    assert row["drone1_y"] == pytest.approx(other[1], abs=1e-5)
    assert row["drone1_yaw_sin"] == pytest.approx(math.sin(env.yaw[s, 0]), abs=1e-6)
    assert row["time_frac"] == pytest.approx(1 / 300)
    # The policy's observation does not carry the privileged joints.
    assert env.obs_dim == 13 < env.priv_dim


def test_crash_does_not_terminate_when_disabled():
    cfg = make_config("2.3", crash_terminates=False)
    env = BatchedMocapEnv(cfg, 1, 0)
    env.reset()
    env.pos[0, 1] = env.pos[0, 0] + [0.1, 0.0, 0.0]
    obs, r, te, tr, info = env.step(np.zeros((2, 4)))
    assert not te.any() and info["metrics"]["crash"].all()


@settings(max_examples=15, deadline=None, derandomize=True)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["1.1", "2.4", "tello-2"]))
def test_drones_never_leave_the_box(seed, variant):
    cfg = make_config(variant, rewards=RewardConfig(terms=(("centering", 1.0),)),
                      episode_s=4.0)
    env = BatchedMocapEnv(cfg, 3, seed)
    env.reset()
    rng = np.random.default_rng(seed)
    lo, hi = cfg.altitude_band_m
    for _ in range(50):
        a = rng.uniform(-50, 50, (env.num_agents, env.act_dim))  # far past the limits
        obs, *_ = env.step(a)
        assert (env.pos[..., 2] >= lo).all() and (env.pos[..., 2] <= hi).all()
        assert (np.abs(env.pos[..., :2]) <= cfg.arena_half_m).all()
        assert np.isfinite(obs).all()
        # the action is clipped per axis in the heading frame (kernels.commands), so the
        # horizontal speed is bounded by sqrt(2) x the per-axis limit in any frame
        vmax = math.sqrt(2.0) * cfg.action.max_vxy_m_s
        assert (np.hypot(env.vel[..., 0], env.vel[..., 1]) <= vmax + 1e-9).all()


@pytest.mark.parametrize("use_kernels", [True, False])
def test_reused_joints_and_reset_rows_equal_fresh_computation(use_kernels):
    """privileged() reuses the joints of the step's evaluation, observation and privileged
    state the yaws' cos / sin of its view kernel, and the auto-reset rows are observed scene
    by scene: all equal a computation from scratch, bit for bit, also on steps with
    terminations and truncations."""
    cfg = make_config("2.3", num_drones=2, episode_s=1.0)  # 10 steps: truncations
    env = BatchedMocapEnv(cfg, 24, 5, use_kernels=use_kernels)
    rng = np.random.default_rng(5)
    done_steps = 0
    for _ in range(25):
        a = rng.uniform(-1.0, 1.0, (env.num_agents, env.act_dim)) * cfg.action.high
        obs, _, te, tr, info = env.step(a)
        done_steps += int((te | tr).any())
        if info["final_privileged"] is not None:
            assert env._eval_joints is None  # the reset scenes moved: nothing stale reused
        priv = env.privileged()
        env._eval_joints = None  # force the joints and yaw cos / sin from the state
        env._cs[:] = np.nan
        np.testing.assert_array_equal(obs, env._observe())
        np.testing.assert_array_equal(priv, env.privileged())
    assert done_steps >= 2
