"""The safety filter's individual rules, its config and the potential field."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aircap.core.frames import heading_to_world, world_to_heading
from aircap.core.messages import DroneState, PersonEstimate, VelocityCommand
from aircap.safety import Geofence, Intervention, SafetyConfig, SafetyFilter, potential
from aircap.safety.potential import potential_batch
from aircap.task.dynamics import DynamicsConfig

CFG = SafetyConfig()
NOPF = SafetyConfig(potential_enabled=False)
BOX = Geofence(inclusion_polygons=(((-50, -50), (50, -50), (50, 50), (-50, 50)),),
               min_alt_m=1.0, max_alt_m=30.0)


def state(p, v=(0.0, 0.0, 0.0), yaw=0.0, i=0, t=0.0):
    return DroneState(t, i, tuple(map(float, p)), tuple(map(float, v)), float(yaw))


def world(out: VelocityCommand, yaw: float) -> np.ndarray:
    return heading_to_world(np.array(out.velocity_heading_m_s), yaw)


def kinds(ivs):
    return {iv.kind for iv in ivs}


# --------------------------------------------------------------------------- pass-through
def test_free_space_command_passes_unchanged_in_any_heading():
    f = SafetyFilter(CFG, BOX)
    for yaw in (0.0, 0.7, -2.5, 3.1):
        v_world = np.array([1.0, -0.5, 0.3])
        own = state((0, 0, 10), v_world, yaw)
        h = world_to_heading(v_world, yaw)
        out, ivs = f.filter(0.0, own, VelocityCommand(0.0, tuple(h), 0.2), [], None)
        assert ivs == []
        np.testing.assert_allclose(out.velocity_heading_m_s, h, atol=1e-12)
        assert out.yaw_rate_rad_s == 0.2


def test_heading_frame_conversion_matches_core_frames():
    f = SafetyFilter(SafetyConfig(max_speed_xy_m_s=2.0), None)
    yaw = 1.1
    h = np.array([4.0, 1.0, 0.0])  # above the 2 m/s limit: scaled, direction kept
    own = state((0, 0, 10), heading_to_world(h, yaw) * 0.5, yaw)
    out, _ = f.filter(0.0, own, VelocityCommand(0.0, tuple(h), 0.0), [], None)
    w = world(out, yaw)
    expect = heading_to_world(h, yaw) * 2.0 / np.linalg.norm(h)
    np.testing.assert_allclose(w, expect, atol=1e-9)


# --------------------------------------------------------------------------- invalid input
NAN = math.nan


@pytest.mark.parametrize("where", ["pos", "vel", "yaw", "cmd", "rate", "now", "mate", "age",
                                   "person", "inf"])
def test_nan_anywhere_gives_a_hold(where):
    f = SafetyFilter(CFG, BOX)
    own = state((0, 0, 10), (1, 0, 0), 0.3)
    cmd = VelocityCommand(0.0, (1.0, 0.0, 0.0), 0.1)
    mates = [(state((5, 0, 10), i=1), 0.1)]
    person = PersonEstimate(0.0, (10.0, 10.0, 0.9))
    now = 0.0
    if where == "pos":
        own = state((NAN, 0, 10))
    elif where == "vel":
        own = state((0, 0, 10), (0, NAN, 0))
    elif where == "yaw":
        own = state((0, 0, 10), yaw=NAN)
    elif where == "cmd":
        cmd = VelocityCommand(0.0, (1.0, NAN, 0.0), 0.0)
    elif where == "rate":
        cmd = VelocityCommand(0.0, (1.0, 0.0, 0.0), NAN)
    elif where == "now":
        now = NAN
    elif where == "mate":
        mates = [(state((5, NAN, 10), i=1), 0.1)]
    elif where == "age":
        mates = [(state((5, 0, 10), i=1), NAN)]
    elif where == "person":
        person = PersonEstimate(0.0, (10.0, 10.0, 0.9), (NAN, 0.0, 0.0))
    elif where == "inf":
        cmd = VelocityCommand(0.0, (math.inf, 0.0, 0.0), 0.0)
    out, ivs = f.filter(now, own, cmd, mates, person)
    assert out.velocity_heading_m_s == (0.0, 0.0, 0.0) and out.yaw_rate_rad_s == 0.0
    assert [iv.kind for iv in ivs] == ["invalid_input"]
    assert f.invalid_count == 1


@pytest.mark.parametrize("bad", [None, "x", 3, object()])
def test_malformed_inputs_never_raise(bad):
    f = SafetyFilter(CFG, BOX)
    own = state((0, 0, 10))
    cmd = VelocityCommand(0.0, (1.0, 0.0, 0.0), 0.0)
    for args in ((bad, cmd, [], None), (own, bad, [], None), (own, cmd, bad, None),
                 (own, cmd, [(bad, 0.1)], None), (own, cmd, [], bad if bad is not None else 5)):
        out, ivs = f.filter(0.0, *args)
        assert out.velocity_heading_m_s == (0.0, 0.0, 0.0)
        assert ivs[0].kind == "invalid_input"


# --------------------------------------------------------------------------- limits
def test_speed_and_yaw_rate_limits_are_reported():
    f = SafetyFilter(NOPF, None)
    own = state((0, 0, 10), (5.0, 0, 2.0))
    out, ivs = f.filter(0.0, own, VelocityCommand(0.0, (8.0, 0.0, 3.0), -2.0), [], None)
    assert out.velocity_heading_m_s[0] == pytest.approx(CFG.max_speed_xy_m_s)
    assert out.velocity_heading_m_s[2] == pytest.approx(CFG.max_speed_z_m_s)
    assert out.yaw_rate_rad_s == -CFG.max_yaw_rate_rad_s
    by = {iv.kind: iv for iv in ivs}
    assert by["speed_xy"].amount == pytest.approx(3.0)
    assert by["speed_z"].amount == pytest.approx(1.0)
    assert by["yaw_rate"].amount == pytest.approx(0.5)
    assert all(isinstance(iv, Intervention) for iv in ivs)
    assert Intervention("speed_xy", 3.0, by["speed_xy"].detail) == by["speed_xy"]
    assert by["speed_z"]._asdict() == {"kind": "speed_z", "amount": by["speed_z"].amount,
                                       "detail": by["speed_z"].detail}


def test_interventions_are_values_equal_only_to_interventions():
    """Intervention is a NamedTuple (built in C by the compiled filter): immutable, equal and
    hashed by its fields, equal to no plain tuple and unordered, as the frozen dataclass it
    replaced; the compiled and the Python filter build the same class."""
    a = Intervention("speed_xy", 3.0, "limit 5.0 m/s")
    b = Intervention(kind="speed_xy", amount=3.0, detail="limit 5.0 m/s")
    assert a == b and not (a != b) and hash(a) == hash(b) and len({a, b}) == 1
    assert a != Intervention("speed_xy", 3.5, "limit 5.0 m/s")
    assert a != Intervention("speed_z", 3.0, "limit 5.0 m/s")
    t = ("speed_xy", 3.0, "limit 5.0 m/s")
    assert a != t and t != a and not a == t and not t == a
    assert repr(a) == "Intervention(kind='speed_xy', amount=3.0, detail='limit 5.0 m/s')"
    with pytest.raises(AttributeError):
        a.kind = "yaw_rate"
    with pytest.raises(AttributeError):
        a.extra = 1
    with pytest.raises(TypeError):
        _ = a < b
    assert a.kind == "speed_xy" and a.amount == 3.0 and a.detail == "limit 5.0 m/s"
    own = state((0, 0, 10), (5.0, 0, 2.0))
    cmd = VelocityCommand(0.0, (8.0, 0.0, 3.0), -2.0)
    for backend in ("compiled", "python"):
        _, ivs = SafetyFilter(NOPF, None, backend=backend).filter(0.0, own, cmd, [], None)
        assert ivs and all(iv.__class__ is Intervention for iv in ivs), backend
        (iv,) = (i for i in ivs if i.kind == "speed_xy")
        assert Intervention("speed_xy", iv.amount, iv.detail) == iv


def test_command_is_kept_within_accel_tau_of_the_velocity():
    f = SafetyFilter(NOPF, None)
    out, ivs = f.filter(0.0, state((0, 0, 10)), VelocityCommand(0.0, (5.0, 0.0, 2.0), 0.0),
                        [], None)
    assert out.velocity_heading_m_s[0] == pytest.approx(CFG.shaping_radius_xy_m_s)
    assert out.velocity_heading_m_s[2] == pytest.approx(CFG.shaping_radius_z_m_s)
    assert "accel_shaping" in kinds(ivs)


# --------------------------------------------------------------------------- fence
def wall_case(d, v):
    """Drone at distance d from the east wall of BOX, moving east at v, commanding 5 east."""
    f = SafetyFilter(NOPF, BOX)
    own = state((50.0 - d, 0.0, 10.0), (v, 0.0, 0.0))
    return f.filter(0.0, own, VelocityCommand(0.0, (v + 1.0, 0.0, 0.0), 0.0), [], None)


def test_fence_cap_follows_the_stopping_distance_law():
    lag = CFG.lag_s
    for d, v in ((8.0, 4.0), (4.0, 3.0), (2.0, 1.5), (1.0, 0.6)):
        out, ivs = wall_case(d, v)
        D = d + lag * (-v) - CFG.fence_margin_m  # n points west (inward): n.v = -v
        cap = min(math.sqrt(2 * CFG.brake_accel_xy_m_s2 * D), D / CFG.tick_s)
        assert out.velocity_heading_m_s[0] == pytest.approx(min(cap, v + 1.0), abs=1e-9)
        if cap < v + 1.0:
            assert "fence" in kinds(ivs)
            iv = next(i for i in ivs if i.kind == "fence")
            assert iv.amount == pytest.approx(v + 1.0 - cap) and "edge" in iv.detail
    # far from the wall: untouched
    out, ivs = wall_case(30.0, 3.0)
    assert out.velocity_heading_m_s[0] == pytest.approx(4.0) and "fence" not in kinds(ivs)


def test_fence_slides_along_the_wall():
    f = SafetyFilter(NOPF, BOX)
    own = state((49.2, 0.0, 10.0), (0.5, 3.0, 0.0))
    out, ivs = f.filter(0.0, own, VelocityCommand(0.0, (1.2, 3.5, 0.0), 0.0), [], None)
    w = world(out, 0.0)
    assert w[1] == pytest.approx(3.5)  # tangential kept
    D = 0.8 - CFG.lag_s * 0.5 - CFG.fence_margin_m
    assert w[0] == pytest.approx(math.sqrt(2 * CFG.brake_accel_xy_m_s2 * D))  # normal cut
    assert "fence" in kinds(ivs)


def test_inside_the_margin_pushes_back_and_outside_reports_breach():
    f = SafetyFilter(NOPF, BOX)
    out, _ = f.filter(0.0, state((49.6, 0, 10)), VelocityCommand(0.0, (1.0, 0, 0), 0.0), [],
                      None)
    assert world(out, 0.0)[0] < 0.0
    f = SafetyFilter(NOPF, BOX)
    out, _ = f.filter(0.0, state((49.9, 0, 10)), VelocityCommand(0.0, (0.0, 0, 0), 0.0), [], None)
    assert world(out, 0.0)[0] < 0.0
    out, ivs = f.filter(0.0, state((51.0, 0, 10)), VelocityCommand(0.0, (1.0, 0, 0), 0.0), [],
                        None)
    assert "fence_breach" in kinds(ivs)
    assert f.fence_breached((51.0, 0.0, 10.0)) and not f.fence_breached((0.0, 0.0, 10.0))


def test_altitude_limits_cap_climb_and_descent():
    f = SafetyFilter(NOPF, BOX)
    b2 = 2 * CFG.brake_accel_z_m_s2
    out, ivs = f.filter(0.0, state((0, 0, 29.4), (0, 0, 1.0)),
                        VelocityCommand(0.0, (0, 0, 1.5), 0.0), [], None)
    D = 30.0 - (29.4 + CFG.lag_s * 1.0) - CFG.altitude_margin_m
    assert out.velocity_heading_m_s[2] == pytest.approx(math.sqrt(b2 * D))
    assert "altitude" in kinds(ivs)
    out, ivs = f.filter(0.0, state((0, 0, 1.6), (0, 0, -1.0)),
                        VelocityCommand(0.0, (0, 0, -1.5), 0.0), [], None)
    D = (1.6 - CFG.lag_s * 1.0) - 1.0 - CFG.altitude_margin_m
    assert out.velocity_heading_m_s[2] == pytest.approx(-math.sqrt(b2 * D))
    assert "altitude" in kinds(ivs)


def test_exclusion_circle_blocks_the_approach():
    fence = Geofence(inclusion_polygons=BOX.inclusion_polygons, exclusion_circles=((10, 0, 2),),
                     max_alt_m=30.0)
    f = SafetyFilter(NOPF, fence)
    out, ivs = f.filter(0.0, state((6.0, 0, 10), (3.0, 0, 0)),
                        VelocityCommand(0.0, (4.0, 0, 0), 0.0), [], None)
    assert out.velocity_heading_m_s[0] < 3.0
    assert any(iv.kind == "fence" and "exclusion circle 0" in iv.detail for iv in ivs)


# --------------------------------------------------------------------------- teammates
def head_on(age=0.0, gap=4.0, v=2.0):
    f = SafetyFilter(NOPF, None)
    a = state((-gap / 2, 0, 10), (v, 0, 0), i=0)
    b = state((gap / 2, 0, 10), (-v, 0, 0), i=1)
    b_facing_a = state((gap / 2, 0, 10), (-v, 0, 0), math.pi, 1)
    oa, ia = f.filter(0.0, a, VelocityCommand(0.0, (v + 1, 0, 0), 0.0), [(b, age)], None)
    ob, ib = f.filter(0.0, b_facing_a, VelocityCommand(0.0, (v + 1, 0, 0), 0.0), [(a, age)],
                      None)
    return oa, ia, ob, ib


def test_reciprocal_avoidance_is_symmetric_and_half_each():
    oa, ia, ob, ib = head_on()
    # B faces west (yaw pi): its forward speed equals A's forward speed
    assert oa.velocity_heading_m_s[0] == pytest.approx(ob.velocity_heading_m_s[0], abs=1e-9)
    assert "separation" in kinds(ia) and "separation" in kinds(ib)
    # each drone's closing speed is half the relative cap
    lag = CFG.lag_s
    D = 4.0 + lag * (-4.0) - CFG.min_separation_m - CFG.separation_margin_m
    cap = min(math.sqrt(2 * CFG.brake_accel_xy_m_s2 * D), D / CFG.tick_s)
    assert oa.velocity_heading_m_s[0] == pytest.approx(0.5 * cap, abs=1e-9)


def test_older_teammate_state_means_a_larger_keepout():
    speeds = [head_on(age=a, gap=6.0)[0].velocity_heading_m_s[0] for a in (0.0, 0.1, 0.3, 0.6)]
    assert all(s1 > s2 for s1, s2 in zip(speeds, speeds[1:]))


def test_below_hard_minimum_the_closing_component_is_removed():
    f = SafetyFilter(NOPF, None)
    a = state((0, 0, 10), (0.5, 0.2, 0), i=0)
    b = state((0.8, 0, 10), i=1)
    out, ivs = f.filter(0.0, a, VelocityCommand(0.0, (1.0, 0.8, 0), 0.0), [(b, 0.0)], None)
    w = world(out, 0.0)
    assert w[0] <= 1e-9  # no closing towards +x
    assert "separation_hard" in kinds(ivs)


def test_potential_field_pushes_drones_apart():
    f = SafetyFilter(CFG, None)
    a = state((0, 0, 10), i=0)
    b = state((2.5, 0, 10), i=1)
    out, ivs = f.filter(0.0, a, VelocityCommand(0.0, (0.0, 0.0, 0.0), 0.0), [(b, 0.0)], None)
    assert world(out, 0.0)[0] < 0.0
    assert "potential_field" in kinds(ivs)
    # the push never takes a full-speed command over the speed limit
    fast = state((0, 0, 10), (0, -5.0, 0), i=0)
    out, _ = f.filter(0.0, fast, VelocityCommand(0.0, (0.0, -5.0, 0.0), 0.0), [(b, 0.0)], None)
    assert math.hypot(*out.velocity_heading_m_s[:2]) <= CFG.max_speed_xy_m_s + 1e-9


# --------------------------------------------------------------------------- person
def test_person_keepout_stops_a_drone_flying_at_the_person():
    f = SafetyFilter(NOPF, None)
    person = PersonEstimate(0.0, (0.0, 0.0, 0.93), (0.0, 0.0, 0.0))
    own = state((3.5, 0, 1.5), (-1.0, 0, 0))
    out, ivs = f.filter(0.0, own, VelocityCommand(0.0, (-2.0, 0, 0), 0.0), [], person)
    assert world(out, 0.0)[0] > -1.0  # decelerating or backing off
    assert "person_keepout" in kinds(ivs)
    # far above the keep-out, horizontal motion over the person is free
    own = state((3.0, 0, 12.0), (-1.0, 0, 0))
    out, ivs = f.filter(0.0, own, VelocityCommand(0.0, (-1.0, 0, 0), 0.0), [], person)
    assert "person_keepout" not in kinds(ivs)


def test_person_uncertainty_and_age_enlarge_the_keepout():
    f = SafetyFilter(NOPF, None)
    own = state((6.0, 0, 1.5), (-1.0, 0, 0))
    cmd = VelocityCommand(1.0, (-1.5, 0, 0), 0.0)

    def speed(std, t):
        p = PersonEstimate(t, (0.0, 0.0, 0.93), position_std_m=std)
        return world(f.filter(1.0, own, cmd, [], p)[0], 0.0)[0]

    base = speed(math.nan, 1.0)
    assert speed(0.5, 1.0) > base  # less closing allowed (less negative)
    assert speed(math.nan, 0.7) > base  # an older estimate, too


# --------------------------------------------------------------------------- config
def test_config_validation():
    with pytest.raises(ValueError, match="brake_accel_xy"):
        SafetyConfig(brake_accel_xy_m_s2=6.0)
    with pytest.raises(ValueError, match="finite"):
        SafetyConfig(min_separation_m=math.nan)
    with pytest.raises(ValueError, match="> 0"):
        SafetyConfig(tick_s=0.0)
    with pytest.raises(ValueError, match="unknown key"):
        SafetyConfig.from_dict({"max_speed": 3.0})
    assert SafetyConfig.from_dict({"max_speed_xy_m_s": 3.0}).max_speed_xy_m_s == 3.0
    with pytest.raises(ValueError):
        SafetyFilter("cfg", None)  # type: ignore[arg-type]


def test_check_dynamics_refuses_a_vehicle_that_cannot_honour_the_assumptions():
    CFG.check_dynamics(DynamicsConfig())
    with pytest.raises(ValueError, match="max_accel_xy"):
        CFG.check_dynamics(DynamicsConfig(max_accel_xy_m_s2=3.0))
    with pytest.raises(ValueError, match="vel_tau_s"):
        CFG.check_dynamics(DynamicsConfig(vel_tau_s=0.5))
    with pytest.raises(ValueError, match="control period"):
        CFG.check_dynamics(DynamicsConfig(), tick_s=0.2)
    with pytest.raises(ValueError, match="substep"):
        CFG.check_dynamics(DynamicsConfig(substeps=10))
    SafetyConfig(vehicle_substep_s=0.0).check_dynamics(DynamicsConfig(substeps=10))


def test_load_safety_toml(tmp_path):
    from pathlib import Path

    from aircap.safety import FailsafeAction, load_safety_toml

    ex = Path(__file__).resolve().parents[1] / "docs" / "examples" / "safety.toml"
    sc, fc = load_safety_toml(ex)
    assert sc.min_separation_m == 1.0 and fc.latch_from == FailsafeAction.LAND
    bad = tmp_path / "s.toml"
    bad.write_text("[safety]\nmax_speed = 3\n")
    with pytest.raises(ValueError, match="s.toml.*\\[safety\\].*unknown key"):
        load_safety_toml(bad)
    bad.write_text("[failsafe]\nlink_hold_s = 9.0\n")
    with pytest.raises(ValueError, match="failsafe.*link_hold_s must be <"):
        load_safety_toml(bad)


# --------------------------------------------------------------------------- potential
def test_reference_potential_shape():
    d_thr, d_inf, g, c = 3.0, 1.5, 50.0, 12.0
    assert potential(3.0, d_thr, d_inf, g, c) == 0.0
    assert potential(5.0, d_thr, d_inf, g, c) == 0.0
    assert potential(1.5, d_thr, d_inf, g, c) == c  # clamped at d_inf
    assert potential(0.2, d_thr, d_inf, g, c) == c
    assert potential(math.nan, d_thr, d_inf, g, c) == 0.0
    ds = np.linspace(1.55, 2.99, 50)
    vals = [potential(d, d_thr, d_inf, g, c) for d in ds]
    assert all(a >= b for a, b in zip(vals, vals[1:])) and vals[-1] > 0
    np.testing.assert_allclose(potential_batch(ds, d_thr, d_inf, g, c), vals)
    # the formula itself at one point: z = pi/2 * 0.75 / 1.5
    z = math.pi / 4
    assert potential(2.25, d_thr, d_inf, g, 1e9) == pytest.approx(
        g * (math.pi / 2) / 1.5 * (1 / math.tan(z) + z - math.pi / 2))


def test_filter_is_pure_and_deterministic():
    f1, f2 = SafetyFilter(CFG, BOX), SafetyFilter(CFG, BOX)
    rng = np.random.default_rng(0)
    for _ in range(50):
        own = state(rng.uniform(-45, 45, 3) * (1, 1, 0.3) + (0, 0, 15), rng.uniform(-5, 5, 3),
                    rng.uniform(-3, 3))
        cmd = VelocityCommand(0.0, tuple(rng.uniform(-8, 8, 3)), float(rng.uniform(-3, 3)))
        mates = [(state(rng.uniform(-45, 45, 3) * (1, 1, 0.3) + (0, 0, 15), i=1), 0.1)]
        person = PersonEstimate(0.0, tuple(rng.uniform(-10, 10, 3)))
        assert f1.filter(1.0, own, cmd, mates, person) == f2.filter(1.0, own, cmd, mates,
                                                                    person)


def test_coincident_teammates_split_in_opposite_directions():
    f = SafetyFilter(NOPF, None)
    a = state((0, 0, 10), i=0)
    b = state((0, 0, 10), i=1)
    oa, _ = f.filter(0.0, a, VelocityCommand(0.0, (0, 0, 0), 0.0), [(b, 0.0)], None)
    ob, _ = f.filter(0.0, b, VelocityCommand(0.0, (0, 0, 0), 0.0), [(a, 0.0)], None)
    assert world(oa, 0.0)[0] * world(ob, 0.0)[0] < 0.0


# --------------------------------------------------------------------------- fuzz
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

anyf = st.floats(allow_nan=True, allow_infinity=True, width=64)
vec = st.tuples(anyf, anyf, anyf)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(p=vec, v=vec, yaw=anyf, c=vec, w=anyf, now=anyf, mp=vec, age=anyf, pp=vec, std=anyf,
       with_person=st.booleans())
def test_filter_never_raises_and_output_is_finite_and_bounded(p, v, yaw, c, w, now, mp, age,
                                                              pp, std, with_person):
    f = SafetyFilter(CFG, BOX)
    person = PersonEstimate(0.0, pp, position_std_m=std) if with_person else None
    out, ivs = f.filter(now, DroneState(0.0, 0, p, v, yaw), VelocityCommand(0.0, c, w),
                        [(DroneState(0.0, 1, mp), age)], person)
    vals = (*out.velocity_heading_m_s, out.yaw_rate_rad_s)
    assert all(math.isfinite(x) for x in vals)
    assert abs(out.yaw_rate_rad_s) <= CFG.max_yaw_rate_rad_s
    # within the speed limits, or (inside a keep-out margin) pushing out at a bounded speed
    assert math.hypot(*out.velocity_heading_m_s[:2]) <= 2 * CFG.max_speed_xy_m_s
    assert abs(out.velocity_heading_m_s[2]) <= 2 * CFG.max_speed_z_m_s
    assert all(isinstance(iv, Intervention) and math.isfinite(iv.amount) for iv in ivs)


def test_inclusion_circle_between_arc_and_chord_pushes_inward():
    fence = Geofence(inclusion_circles=((0.0, 0.0, 50.0),), max_alt_m=30.0)
    f = SafetyFilter(NOPF, fence)
    # on the x axis the inscribed 32-gon has a vertex at 50 m; between two vertices the
    # chord lies inside the arc: at angle pi/32 the chord is at 50 cos(pi/32) = 49.76 m
    a = math.pi / 32
    p = (49.9 * math.cos(a), 49.9 * math.sin(a), 10.0)
    assert fence.contains(p)
    out, ivs = f.filter(0.0, state(p), VelocityCommand(0.0, (0.0, 0.0, 0.0), 0.0), [], None)
    w = world(out, 0.0)
    assert w[0] * math.cos(a) + w[1] * math.sin(a) < 0.0  # radially inward
    assert "fence" in kinds(ivs)


def test_beside_an_exclusion_square_corner_no_spurious_push():
    fence = Geofence(inclusion_polygons=BOX.inclusion_polygons,
                     exclusion_polygons=(((0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0)),),
                     max_alt_m=30.0)
    f = SafetyFilter(NOPF, fence)
    # right of the square, level with it: only the right edge may act, pushing +x or
    # limiting -x; nothing pushes along y
    out, _ = f.filter(0.0, state((3.0, 1.0, 10.0)), VelocityCommand(0.0, (0.0, 0.0, 0.0), 0.0),
                      [], None)
    np.testing.assert_allclose(world(out, 0.0), 0.0, atol=1e-12)
    out, _ = f.filter(0.0, state((3.0, 2.5, 10.0)), VelocityCommand(0.0, (0.0, 0.0, 0.0), 0.0),
                      [], None)
    np.testing.assert_allclose(world(out, 0.0), 0.0, atol=1e-12)


def test_safety_imports_no_policy_runtime_training_or_torch():
    import subprocess
    import sys

    code = ("import sys, aircap.safety, aircap.safety.filter, aircap.safety.failsafe, "
            "aircap.safety.fence_io; bad = [m for m in sys.modules if m.split('.')[0] in "
            "('torch', 'stable_baselines3', 'asyncio', 'socket') or m.startswith("
            "('aircap.training', 'aircap.runtime', 'aircap.flight'))]; print(bad); "
            "sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_person_envelope_yields_to_the_fence_but_the_core_does_not():
    f = SafetyFilter(NOPF, BOX)
    own = state((49.4, 0.0, 1.5))  # 0.6 m from the east wall, low (beside the person)
    cmd = VelocityCommand(0.0, (0.0, 0.0, 0.0), 0.0)
    d_f = 0.6 - CFG.fence_margin_m
    fence_cap = min(math.sqrt(2 * CFG.brake_accel_xy_m_s2 * d_f), d_f / CFG.tick_s)
    # 4.7 m to the west, sigma 0.3: the envelope's nearest plane would push the drone east
    # through the wall; a plane turned along the wall leaves a command: slide sideways,
    # the fence holds and nothing conflicts
    far = PersonEstimate(0.0, (44.7, 0.0, 0.93), position_std_m=0.3)
    out, ivs = f.filter(0.0, own, cmd, [], far)
    assert world(out, 0.0)[0] <= fence_cap + 1e-9
    assert abs(world(out, 0.0)[1]) > 1.0
    assert "infeasible" not in kinds(ivs) and "person_keepout" in kinds(ivs)
    # (without the wall the same person is met by backing straight away from it)
    out, ivs = SafetyFilter(NOPF, None).filter(0.0, own, cmd, [], far)
    assert abs(world(out, 0.0)[1]) < 1e-9 and world(out, 0.0)[0] > 1.0
    # 2.6 m away: no plane leaves a command (the person, assumed to close at 3 m/s, is
    # 0.3 m from the core): the core binds and wins over the fence (the documented
    # priority when nothing satisfies both)
    near = PersonEstimate(0.0, (46.8, 0.0, 0.93), position_std_m=0.3)
    out, ivs = f.filter(0.0, own, cmd, [], near)
    assert world(out, 0.0)[0] > fence_cap + 1.0
    assert any(iv.kind == "person_keepout" and "core" in iv.detail for iv in ivs)
