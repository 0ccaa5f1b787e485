"""Tests of aircap.task.person: the reference walking actor, the gait skeleton, trajectories."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aircap.task import person as P
from aircap.task.person import (
    HELDOUT_SEED_BASE,
    JOINT_NAMES,
    PersonBatch,
    PersonConfig,
    draw_goals,
    draw_speeds,
    evaluation_trajectory,
    heldout_seeds,
    heldout_trajectories,
    record_trajectory,
    skeleton_joints,
    skeleton_joints_fast,
    stride_length,
)

J = {n: i for i, n in enumerate(JOINT_NAMES)}


def _walk(cfg, n, seed, steps, dt=0.1):
    p = PersonBatch(cfg, n, np.random.default_rng(seed))
    for _ in range(steps):
        p.step(dt)
    return p


# -- joints and the skeleton ------------------------------------------------------------
def test_joint_order_is_the_reference_order():
    assert JOINT_NAMES == (
        "pelvis", "head", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_wrist",
        "r_wrist", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle",
    )


def test_standing_pose_when_still():
    pos = np.array([1.0, -2.0, 0.53 * 1.75])
    for phase in (0.0, 1.0, 2.5):  # the phase does not matter at zero speed
        j = skeleton_joints(pos, 0.3, phase, 0.0, 1.75)
        ref = skeleton_joints(pos, 0.3, 0.0, 0.0, 1.75)
        np.testing.assert_allclose(j, ref, atol=1e-12)
    j = skeleton_joints(pos, 0.0, 0.0, 0.0, 1.75)
    np.testing.assert_allclose(j[J["pelvis"]], pos, atol=1e-12)
    for side in ("l", "r"):  # legs straight down below the hips, arms hanging
        hip, knee, ankle = j[J[f"{side}_hip"]], j[J[f"{side}_knee"]], j[J[f"{side}_ankle"]]
        np.testing.assert_allclose(knee[:2], hip[:2], atol=1e-12)
        np.testing.assert_allclose(ankle[:2], hip[:2], atol=1e-12)
        assert hip[2] > knee[2] > ankle[2] > 0.0
        assert j[J[f"{side}_shoulder"]][2] > j[J[f"{side}_elbow"]][2] > j[J[f"{side}_wrist"]][2]
    assert j[J["head"]][2] == pytest.approx(0.93 * 1.75, abs=1e-9)
    # facing +x (yaw 0): left joints have +y
    rel = j - pos
    assert rel[J["l_shoulder"]][1] > 0 > rel[J["r_shoulder"]][1]
    assert rel[J["l_hip"]][1] > 0 > rel[J["r_hip"]][1]


def test_height_scales_the_skeleton():
    pos = np.zeros(3)
    for phase, speed in ((0.0, 0.0), (1.2, 1.4), (4.0, 2.5)):
        a = skeleton_joints(pos, 0.7, phase, speed, 1.75)
        b = skeleton_joints(pos, 0.7, phase, speed, 1.75 * 1.2)
        # the pose angles depend on the height-normalised stride only: the same at any height
        np.testing.assert_allclose(b, a * 1.2, atol=1e-12)


def test_stride_grows_with_speed():
    pos = np.zeros(3)
    phases = np.linspace(0.0, 2 * np.pi, 200)
    excursions = []
    for v in (0.3, 0.7, 1.0, 1.4, 2.0, 2.8):
        j = skeleton_joints(np.broadcast_to(pos, (200, 3)), 0.0, phases, v, 1.75)
        ank = j[:, J["l_ankle"], 0]
        excursions.append(ank.max() - ank.min())
        assert stride_length(v, 1.75) > 0
    assert np.all(np.diff(excursions) > 0)
    assert np.all(np.diff([stride_length(v, 1.75) for v in (0.3, 0.7, 1.4, 2.8)]) > 0)
    # a preferred-speed stride of ~1.5 m for a 1.75 m adult
    assert stride_length(1.4, 1.75) == pytest.approx(1.5, abs=1e-9)


def test_legs_and_arms_alternate():
    pos = np.zeros(3)
    j = skeleton_joints(pos, 0.0, np.pi / 2, 1.4, 1.75)  # left leg furthest forward
    assert j[J["l_ankle"], 0] > 0.1 > -0.1 > j[J["r_ankle"], 0]
    assert j[J["l_wrist"], 0] < j[J["r_wrist"], 0]  # arms swing against the legs


def test_skeleton_rotates_with_yaw():
    pos = np.array([3.0, 4.0, 0.9])
    a = skeleton_joints(pos, 0.0, 1.0, 1.2, 1.75) - pos
    b = skeleton_joints(pos, np.pi / 2, 1.0, 1.2, 1.75) - pos
    np.testing.assert_allclose(b[:, 0], -a[:, 1], atol=1e-12)
    np.testing.assert_allclose(b[:, 1], a[:, 0], atol=1e-12)
    np.testing.assert_allclose(b[:, 2], a[:, 2], atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 50))
def test_fast_skeleton_matches_reference(seed, m):
    r = np.random.default_rng(seed)
    pos = r.normal(0, 5, (m, 3))
    yaw, ph = r.uniform(-7, 7, m), r.uniform(-7, 7, m)
    sp, h = r.uniform(-1, 5, m), r.uniform(0.5, 2.5, m)
    sp[::3] = 0.0  # standing: the gait angles are 0
    # task.fastmath's sin / cos / arcsin are within 2 ulp of numpy's: joints of a few metres
    # agree to ~1e-15 m
    np.testing.assert_allclose(skeleton_joints_fast(pos, yaw, ph, sp, h),
                               skeleton_joints(pos, yaw, ph, sp, h), rtol=1e-12, atol=1e-12)


def test_fast_skeleton_beyond_the_fast_range():
    """A phase or yaw beyond fastmath.TRIG_MAX goes through libm (numpy's numbers); NaN
    gives NaN joints, as the reference."""
    m = 6
    pos = np.tile([1.0, 2.0, 0.9], (m, 1))
    yaw = np.array([1e9, 0.3, -3e7, 0.1, np.nan, 0.2])
    ph = np.array([0.5, 4e12, 1.0, np.inf, 0.4, 1.2])
    sp, h = np.full(m, 1.6), np.full(m, 1.75)
    fast = skeleton_joints_fast(pos, yaw, ph, sp, h)
    with np.errstate(invalid="ignore"):
        ref = skeleton_joints(pos, yaw, ph, sp, h)
    np.testing.assert_allclose(fast, ref, rtol=1e-12, atol=1e-12)  # NaN where ref is NaN
    assert np.isnan(fast[3]).any() and np.isnan(fast[4]).any()
    assert np.isfinite(fast[[0, 1, 2, 5]]).all()


def test_batch_joints_match_pure_function():
    p = _walk(PersonConfig(), 64, 3, 120)
    np.testing.assert_allclose(
        p.joints(), skeleton_joints(p.position, p.yaw, p.phase, p.gait_speed, 1.75), atol=1e-12)
    np.testing.assert_allclose(p.joints()[:, 0], p.position, atol=1e-12)


# -- the actor rules --------------------------------------------------------------------
def test_stands_five_seconds_at_origin_then_walks():
    p = PersonBatch(PersonConfig(), 32, np.random.default_rng(0))
    yaw0 = p.yaw.copy()
    for _ in range(50):  # 5.0 s
        p.step(0.1)
        np.testing.assert_array_equal(p.position[:, :2], 0.0)
        np.testing.assert_array_equal(p.velocity, 0.0)
        np.testing.assert_array_equal(p.yaw, yaw0)
    assert p.position[0, 2] == pytest.approx(0.53 * 1.75)
    for _ in range(100):
        p.step(0.1)
    assert np.all(np.hypot(p.position[:, 0], p.position[:, 1]) > 0.1)


def test_goal_rules_and_walking_speed():
    cfg = PersonConfig()
    n, dt = 64, 0.1
    p = PersonBatch(cfg, n, np.random.default_rng(7))
    assert np.all(np.hypot(*p.goal.T) >= cfg.min_goal_sep_m)  # first goal vs the start
    changes = 0
    for _ in range(1000):
        old_goal, old_speed, old_pos = p.goal.copy(), p.speed.copy(), p.position.copy()
        p.step(dt)
        changed = np.any(p.goal != old_goal, axis=1)
        if changed.any():
            changes += int(changed.sum())
            # a new goal only once within 1 m of the old one, >= 2 m from it, in the arena
            assert np.all(np.hypot(*(p.position[changed, :2] - old_goal[changed]).T) < 1.0)
            assert np.all(np.hypot(*(p.goal[changed] - old_goal[changed]).T) >= 2.0 - 1e-12)
            assert np.all(np.abs(p.goal) <= 10.0)
        moved = np.hypot(*(p.position[:, :2] - old_pos[:, :2]).T)
        walking = moved > 0
        # walks at the goal's speed (or stops on the goal), never faster
        assert np.all(moved <= old_speed * dt + 1e-12)
        np.testing.assert_allclose(np.hypot(*p.velocity[walking, :2].T), moved[walking] / dt)
        assert np.all(p.velocity[:, 2] == 0.0)
    assert changes > 2 * n  # many goals visited in 100 s


def test_turns_on_the_spot():
    cfg = PersonConfig(stand_time_s=0.0)
    p = PersonBatch(cfg, 1, np.random.default_rng(0))
    p.goal[0] = (5.0, 0.0)
    p.yaw[0] = np.pi * 0.9  # facing almost away from the goal
    dt = 0.02
    keep = (1.0 - cfg.turn_fraction) ** (cfg.turn_update_hz * dt)
    err = np.pi * 0.9
    steps = 0
    while err > cfg.turn_threshold_rad and steps < 500:
        pos = p.position.copy()
        p.step(dt)
        steps += 1
        np.testing.assert_array_equal(p.position, pos)  # no translation while turning
        new_err = abs(math.remainder(0.0 - p.yaw[0], 2 * math.pi))
        assert new_err == pytest.approx(err * keep, rel=1e-9)
        err = new_err
    assert 0 < steps < 500
    # ~ 10 % per update: a 162 deg turn takes log(10/162)/log(0.9)/50 Hz ~ 0.53 s
    assert steps * dt == pytest.approx(math.log(10 / 162) / math.log(0.9) / 50, abs=0.05)
    p.step(dt)  # now within 10 deg: faces the goal and walks
    assert p.yaw[0] == pytest.approx(0.0, abs=1e-12)
    assert p.position[0, 0] > 0.0


def test_speed_distribution_moments():
    cfg = PersonConfig()
    v = draw_speeds(cfg, np.random.default_rng(11), 400_000)
    assert v.min() >= cfg.min_speed_m_s and v.max() <= cfg.max_speed_m_s

    # Exact moments of clip(1.15 |N(1.4, 1)|, 0.1, 3.0), integrated on a fine grid.
    def cdf_abs(y):  # P(|N(1.4, 1)| <= y)
        return 0.5 * (math.erf((y - 1.4) / math.sqrt(2)) + math.erf((y + 1.4) / math.sqrt(2)))

    p_lo, p_hi = cdf_abs(0.1 / 1.15), 1.0 - cdf_abs(3.0 / 1.15)
    x = np.linspace(0.1, 3.0, 200_001)
    y = x / 1.15
    dens = (np.exp(-0.5 * (y - 1.4) ** 2) + np.exp(-0.5 * (y + 1.4) ** 2)) / (
        1.15 * math.sqrt(2 * math.pi))
    m1 = 0.1 * p_lo + 3.0 * p_hi + np.trapezoid(x * dens, x)
    m2 = 0.01 * p_lo + 9.0 * p_hi + np.trapezoid(x * x * dens, x)
    assert p_lo + p_hi + np.trapezoid(dens, x) == pytest.approx(1.0, abs=1e-9)
    assert v.mean() == pytest.approx(m1, abs=0.01)
    assert v.std() == pytest.approx(math.sqrt(m2 - m1 * m1), abs=0.01)
    assert np.mean(v == 3.0) == pytest.approx(p_hi, abs=0.005)
    assert np.mean(v == 0.1) == pytest.approx(p_lo, abs=0.002)


def test_draw_goals_separation_even_when_crowded():
    cfg = PersonConfig(arena_half_m=2.5, min_goal_sep_m=2.0)  # rejection often fails here
    prev = np.zeros((5000, 2))
    g = draw_goals(cfg, np.random.default_rng(1), prev)
    assert np.all(np.hypot(*g.T) >= 2.0 - 1e-9)


def test_static_person_never_moves():
    p = PersonBatch(PersonConfig(static=True), 16, np.random.default_rng(2))
    pos0, yaw0 = p.position.copy(), p.yaw.copy()
    assert np.unique(np.round(yaw0, 6)).size == 16  # random standing yaw
    j0 = p.joints().copy()
    for _ in range(300):
        p.step(0.1)
    np.testing.assert_array_equal(p.position, pos0)
    np.testing.assert_array_equal(p.yaw, yaw0)
    np.testing.assert_array_equal(p.velocity, 0.0)
    np.testing.assert_array_equal(p.joints(), j0)


def test_random_start_option():
    p = PersonBatch(PersonConfig(start="random"), 200, np.random.default_rng(4))
    assert np.all(np.abs(p.position[:, :2]) <= 10.0)
    assert np.std(p.position[:, 0]) > 3.0
    q = PersonBatch(PersonConfig(), 200, np.random.default_rng(4))
    np.testing.assert_array_equal(q.position[:, :2], 0.0)


def test_reset_mask_only_touches_selected_scenes():
    p = _walk(PersonConfig(), 8, 5, 100)
    before = p.position.copy()
    mask = np.zeros(8, dtype=bool)
    mask[[1, 6]] = True
    p.reset(mask)
    np.testing.assert_array_equal(p.position[~mask], before[~mask])
    np.testing.assert_array_equal(p.position[mask, :2], 0.0)
    assert np.all(p.stand_left_s[mask] == 5.0)
    with pytest.raises(ValueError):
        p.reset(np.zeros(3, dtype=bool))


def test_bad_dt_is_dropped_and_counted():
    p = PersonBatch(PersonConfig(stand_time_s=0.0), 4, np.random.default_rng(0))
    pos = p.position.copy()
    for dt in (float("nan"), -0.1, 0.0, float("inf")):
        p.step(dt)
    assert p.dropped_steps == 4
    np.testing.assert_array_equal(p.position, pos)


def test_same_seed_same_people_different_seed_different():
    a = _walk(PersonConfig(), 16, 123, 400)
    b = _walk(PersonConfig(), 16, 123, 400)
    c = _walk(PersonConfig(), 16, 124, 400)
    for name in ("position", "velocity", "yaw", "goal", "speed", "phase"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.joints(), b.joints())
    assert not np.array_equal(a.position, c.position)


@pytest.mark.parametrize("kw", [
    {"height_m": 0.0}, {"height_m": 3.0}, {"height_m": float("nan")}, {"speed_scale": -1.0},
    {"min_speed_m_s": 4.0}, {"turn_fraction": 0.0}, {"turn_fraction": 1.5},
    {"start": "moon"}, {"min_goal_sep_m": 20.0}, {"stand_time_s": -1.0},
    {"turn_threshold_rad": 4.0}, {"start_xy_m": (0.0, float("inf"))},
])
def test_config_validation(kw):
    with pytest.raises(ValueError):
        PersonConfig(**kw)


def test_batch_constructor_validation():
    with pytest.raises(ValueError):
        PersonBatch(PersonConfig(), 0, np.random.default_rng(0))
    with pytest.raises(ValueError):
        PersonBatch(PersonConfig(), 4, 123)  # not a Generator


# -- trajectories -----------------------------------------------------------------------
def test_evaluation_trajectory():
    t = evaluation_trajectory("eval-120s")
    assert t.name == "eval-120s" and t.dt_s == 0.1
    assert t.t_s.shape == (1201,) and t.duration_s == pytest.approx(120.0)
    assert t.joints.shape == (1201, 14, 3) and t.position.shape == (1201, 3)
    assert t.seed >= HELDOUT_SEED_BASE
    np.testing.assert_allclose(t.joints[:, 0], t.position)
    assert not t.position.flags.writeable and not t.joints.flags.writeable
    # varying speeds, as in the paper's test: several distinct walking speeds
    sp = np.hypot(t.velocity[:, 0], t.velocity[:, 1])
    walk = np.round(sp[sp > 0.05], 2)
    levels = np.unique(walk)
    assert walk.max() - walk.min() > 1.0 and levels.size >= 4
    # 5 s standing first, then walking; speed == displacement / dt
    assert np.all(sp[:50] == 0.0) and sp[60:].max() > 0.5
    disp = np.hypot(*np.diff(t.position[:, :2], axis=0).T) / t.dt_s
    np.testing.assert_allclose(sp[1:], disp, atol=1e-9)
    # same name, same trajectory (cached or recomputed)
    u = record_trajectory(PersonConfig(), 120.0, 0.1, t.seed)
    np.testing.assert_array_equal(u.joints, t.joints)
    with pytest.raises(ValueError):
        evaluation_trajectory("nope")


def test_trajectory_sample():
    t = record_trajectory(PersonConfig(), 10.0, 0.1, 5)
    pos, vel, yaw, joints = t.sample(7.05)
    np.testing.assert_array_equal(pos, t.position[70])
    np.testing.assert_array_equal(joints, t.joints[70])
    np.testing.assert_array_equal(t.sample(1e9)[0], t.position[-1])


def test_heldout_trajectories_disjoint_from_training():
    seeds = heldout_seeds(50)
    assert len(set(seeds)) == 50
    assert all(s >= 2**31 and not P.is_training_seed(s) for s in seeds)
    assert evaluation_trajectory().seed not in seeds
    assert P.is_training_seed(0) and P.is_training_seed(2**31 - 1)
    hs = heldout_trajectories(3, duration_s=20.0, dt_s=0.1)
    assert [h.seed for h in hs] == seeds[:3]
    assert len({h.position[-1].tobytes() for h in hs}) == 3
    # the same held-out set every time
    hs2 = heldout_trajectories(3, duration_s=20.0, dt_s=0.1)
    for a, b in zip(hs, hs2):
        np.testing.assert_array_equal(a.joints, b.joints)
    # no training seed reproduces a held-out trajectory (spot check of nearby seeds)
    for s in (0, 1, 2, 2**31 - 1):
        tr = record_trajectory(PersonConfig(), 20.0, 0.1, s)
        assert all(not np.array_equal(tr.position, h.position) for h in hs)
    with pytest.raises(ValueError):
        record_trajectory(PersonConfig(), 10.0, 0.1, -1)


def test_state_arrays_are_updated_in_place():
    p = PersonBatch(PersonConfig(stand_time_s=0.5), 8, np.random.default_rng(0))
    refs = {n: getattr(p, n) for n in ("position", "velocity", "yaw", "goal", "speed",
                                       "gait_speed", "phase", "stand_left_s")}
    for _ in range(100):
        p.step(0.1)
    p.reset(np.arange(8) < 4)
    for n, a in refs.items():
        assert getattr(p, n) is a, n


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**32 - 1), st.lists(st.floats(0.01, 0.5), min_size=50, max_size=150),
       st.booleans())
def test_people_stay_in_the_arena_and_under_the_speed_cap(seed, dts, random_start):
    cfg = PersonConfig(start="random" if random_start else "origin")
    p = PersonBatch(cfg, 8, np.random.default_rng(seed))
    for dt in dts:
        p.step(dt)
        assert np.all(np.abs(p.position[:, :2]) <= cfg.arena_half_m + 1e-9)
        assert np.all(np.hypot(*p.velocity[:, :2].T) <= cfg.max_speed_m_s + 1e-9)
        assert np.all(np.abs(p.yaw) <= np.pi)
        np.testing.assert_allclose(p.position[:, 2], cfg.pelvis_height_m)


_STATE = ("position", "velocity", "yaw", "goal", "speed", "gait_speed", "phase", "stand_left_s",
          "goals_reached", "time_s")


def _angle_gap(a, b):
    """|a - b| on the circle."""
    return np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("kind", ["reference", "random_start", "static", "fast_goals"])
def test_step_kernel_equals_the_numpy_reference(seed, kind):
    """PersonBatch.step's numba kernel against its plain numpy reference (use_kernel=False),
    over hundreds of steps with standing, turning on the spot, walking, goals reached, bad
    dts and partial resets: each step from the same state (the reference's, copied into
    the kernel's batch: the kernel's sqrt-for-hypot and fastmath.arctan2 differ from
    numpy's by a few ulp, and such differences would grow over a long rollout), the same
    state after it to 1e-12 (angles on the circle), the same goals reached and the same
    draws from the Generator."""
    cfg = {
        "reference": PersonConfig(),
        "random_start": PersonConfig(start="random", stand_time_s=0.3),
        "static": PersonConfig(static=True),
        # big goal radius and wide speeds: many goals reached, many turns
        "fast_goals": PersonConfig(goal_reach_m=3.0, speed_std_m_s=3.0, stand_time_s=0.0),
    }[kind]
    n = 256
    a = PersonBatch(cfg, n, np.random.default_rng(seed))
    b = PersonBatch(cfg, n, np.random.default_rng(seed), use_kernel=False)
    assert a.use_kernel and not b.use_kernel
    r = np.random.default_rng(1000 + seed)
    turned = walked = 0
    for t in range(300):
        dt = float(r.choice([0.1, 0.05, 0.23])) if t % 7 else 0.1
        if t == 150:
            dt = float("nan")  # dropped and counted by both
        if t in (100, 220):
            mask = r.random(n) < 0.3
            a.reset(mask)
            b.reset(mask)
        for f in _STATE:
            getattr(a, f)[:] = getattr(b, f)
        pos0, yaw0 = b.position.copy(), b.yaw.copy()
        a.step(dt)
        b.step(dt)
        for f in ("goal", "speed", "goals_reached", "stand_left_s", "time_s"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f"{f} step {t}")
        for f in ("position", "velocity", "gait_speed"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=0, atol=1e-12,
                                       err_msg=f"{f} step {t}")
        for f in ("yaw", "phase"):
            assert _angle_gap(getattr(a, f), getattr(b, f)).max() <= 1e-12, f"{f} step {t}"
        assert (np.abs(a.yaw) <= np.pi).all() and (a.phase >= 0).all()
        assert (a.phase < 2 * np.pi).all()
        still = np.all(b.position == pos0, axis=1)
        turned += int(np.sum(still & (b.yaw != yaw0)))
        walked += int(np.sum(~still))
    assert a.dropped_steps == b.dropped_steps == 1
    assert a.rng.bit_generator.state == b.rng.bit_generator.state  # the same draws
    if kind == "static":
        assert turned == walked == 0 and a.goals_reached.sum() == 0
    else:
        # the paths were exercised: turns on the spot, walking and goals reached
        assert turned > 100 and walked > 1000 and a.goals_reached.sum() > 50
    np.testing.assert_allclose(a.joints(), b.joints(), rtol=0, atol=1e-12)


def test_mod_two_pi_is_numpys_remainder():
    """The step kernel's branch-free u % 2 pi: numpy's numbers and signs of zero bit for
    bit on [-2 pi, 4 pi) (where its arguments lie), numpy's to rounding beyond, NaN for
    NaN and inf."""
    from numba import njit

    from aircap.task.person import _mod_two_pi

    @njit
    def mod(u, out):
        for i in range(u.shape[0]):
            out[i] = _mod_two_pi(u[i], 2.0 * np.pi)

    tp = 2.0 * np.pi
    edges = [0.0, -0.0, tp, -tp, 2 * tp, np.nextafter(tp, 0), np.nextafter(2 * tp, 0),
             -np.nextafter(tp, 0), np.nextafter(-tp, -10)]
    rng = np.random.default_rng(0)
    u = np.concatenate([rng.uniform(-tp, 2 * tp, 100_000), edges])
    out = np.empty_like(u)
    mod(u, out)
    np.testing.assert_array_equal(out, u % tp)
    np.testing.assert_array_equal(np.signbit(out), np.signbit(u % tp))
    far = np.concatenate([rng.uniform(-1e3, 1e3, 10_000), [-tp - 1e-9, 2 * tp, 3 * tp]])
    out = np.empty_like(far)
    mod(far, out)
    assert (out >= 0).all() and (out < tp).all()
    np.testing.assert_allclose(out, far % tp, rtol=0, atol=1e-12)
    out = np.empty(3)
    mod(np.array([np.nan, np.inf, -np.inf]), out)
    assert np.isnan(out).all()
