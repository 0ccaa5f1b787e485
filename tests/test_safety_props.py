"""Property tests: integrating filtered adversarial commands with the task model's dynamics
never leaves the fence, never brings two filtered drones closer than the minimum
separation and never enters the person keep-out. Plus the closed-loop bench itself."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aircap.core.messages import DroneState, PersonEstimate, VelocityCommand
from aircap.safety import Geofence, SafetyConfig, SafetyFilter
from aircap.safety.bench import make_episode, run_batch
from aircap.task.dynamics import DynamicsConfig, substep

CFG = SafetyConfig()
DYN = DynamicsConfig()
T = CFG.tick_s
PROP = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

finite = st.floats(-12.0, 12.0, allow_nan=False)
command = st.tuples(finite, finite, st.floats(-5.0, 5.0), st.floats(-4.0, 4.0))


def fly(filters, starts, commands, ticks, person=None, mates_delay=0, check=None,
        use_filter=True, yaw0=None, vel0=None, person_delay=0, person_sigma=math.nan):
    """Fly len(filters) drones for ``ticks``; ``commands(k, i, pos, vel, yaw)`` gives the
    adversary's heading-frame (vx, vy, vz, yaw_rate); ``person(k) -> (pos, vel)`` the true
    person (k may be negative: before the start), estimated ``person_delay`` ticks late
    with ``person_sigma`` declared. ``check(pos (K, 3), person_pos)`` runs at every
    dynamics substep."""
    K = len(starts)
    pos = np.array(starts, dtype=float)
    vel = np.zeros((K, 3)) if vel0 is None else np.array(vel0, dtype=float)
    yaw = np.zeros(K) if yaw0 is None else np.array(yaw0, dtype=float)
    yr = np.zeros(K)
    hist = []
    for k in range(ticks):
        now = k * T
        hist.append((pos.copy(), vel.copy()))
        pp0 = pv0 = None
        est = None
        if person is not None:
            pp0, pv0 = person(k)
            pp1, _ = person(k + 1)
            ep, ev = person(k - person_delay)
            est = PersonEstimate(now - person_delay * T, tuple(map(float, ep)),
                                 tuple(map(float, ev)), 0.0, person_sigma)
        cw = np.zeros((K, 3))
        cr = np.zeros(K)
        for i in range(K):
            own = DroneState(now, i, tuple(map(float, pos[i])), tuple(map(float, vel[i])),
                             float(yaw[i]))
            d = min(mates_delay, k)
            hp, hv = hist[k - d]
            mates = [(DroneState(now - d * T, j, tuple(map(float, hp[j])),
                                 tuple(map(float, hv[j]))), d * T) for j in range(K) if j != i]
            vx, vy, vz, w = commands(k, i, pos, vel, yaw)
            cmd = VelocityCommand(now, (vx, vy, vz), w)
            out = filters[i].filter(now, own, cmd, mates, est)[0] if use_filter else cmd
            hx, hy, hz = out.velocity_heading_m_s
            c, s = math.cos(yaw[i]), math.sin(yaw[i])
            cw[i] = (c * hx - s * hy, s * hx + c * hy, hz)
            cr[i] = out.yaw_rate_rad_s
        for sidx in range(DYN.substeps):
            pos, vel, yaw, yr = substep(pos, vel, yaw, yr, cw, cr, T / DYN.substeps, DYN)
            if check is not None:
                pp = None if pp0 is None else pp0 + (pp1 - pp0) * (sidx + 1) / DYN.substeps
                check(pos, pp)
    return pos


def toward(target_fn, speed=8.0, jitter=None):
    """Adversary: full speed at a target (world frame), converted to the heading frame."""
    def cmd(k, i, pos, vel, yaw):
        d = target_fn(k, i, pos) - pos[i]
        d = d / max(np.linalg.norm(d), 1e-9) * speed
        if jitter is not None:
            d = d + jitter(k, i)
        c, s = math.cos(yaw[i]), math.sin(yaw[i])
        return (c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2], 1.0)
    return cmd


# --------------------------------------------------------------------------- fence
@st.composite
def fences(draw):
    n = draw(st.integers(4, 9))
    radii = draw(st.lists(st.floats(6.0, 30.0), min_size=n, max_size=n))
    jit = draw(st.lists(st.floats(-0.35, 0.35), min_size=n, max_size=n))
    rot = draw(st.floats(0.0, 2 * math.pi))
    poly = tuple((r * math.cos(rot + 2 * math.pi * (k + j) / n),
                  r * math.sin(rot + 2 * math.pi * (k + j) / n))
                 for k, (r, j) in enumerate(zip(radii, jit)))
    lo = draw(st.floats(0.0, 3.0))
    hi = lo + draw(st.floats(3.0, 15.0))
    excl = ()
    if draw(st.booleans()):
        a = draw(st.floats(0.0, 2 * math.pi))
        excl = ((4.0 * math.cos(a), 4.0 * math.sin(a), draw(st.floats(0.5, 2.0))),)
    polys = [poly]
    if draw(st.booleans()):  # a second, overlapping inclusion rectangle (union)
        x0, y0 = draw(st.floats(-4, 4)), draw(st.floats(-4, 4))
        w, h = draw(st.floats(5, 25)), draw(st.floats(3, 10))
        polys.append(((x0, y0), (x0 + w, y0), (x0 + w, y0 + h), (x0, y0 + h)))
    excl_p = ()
    if draw(st.booleans()):  # a small exclusion square
        x0, y0 = draw(st.floats(-8, 8)), draw(st.floats(-8, 8))
        excl_p = (((x0, y0), (x0 + 2, y0), (x0 + 2, y0 + 2), (x0, y0 + 2)),)
    inc_c = ()
    if draw(st.integers(0, 3)) == 0:  # sometimes an inclusion circle instead of the star
        polys = polys[1:]
        inc_c = ((draw(st.floats(-2, 2)), draw(st.floats(-2, 2)), draw(st.floats(7, 30))),)
    return Geofence(inclusion_polygons=tuple(polys), exclusion_polygons=excl_p,
                    inclusion_circles=inc_c, exclusion_circles=excl, min_alt_m=lo,
                    max_alt_m=hi)


@PROP
@given(fence=fences(), start=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(0, 1)),
       cmds=st.lists(command, min_size=15, max_size=15))
def test_filtered_commands_never_leave_the_fence(fence, start, cmds):
    # start at rest at a point of the fence with some clearance (scaled into the polygon)
    p = None
    for scale in (1.0, 0.6, 0.3, 0.1, 0.0):
        q = np.array([start[0] * 6 * scale, start[1] * 6 * scale,
                      fence.min_alt_m + 0.5 + start[2] * (fence.max_alt_m - fence.min_alt_m - 1)])
        if fence.contains(q) and fence.distance_to_boundary_xy(q[0], q[1]) > 1.0:
            p = q
            break
    if p is None:
        return  # no room to start (tiny fence or circle at the origin): nothing to prove

    def check(pos, _pp):
        assert fence.contains(pos[0]), f"left the fence at {pos[0]}"

    fly([SafetyFilter(CFG, fence)], [p], lambda k, i, *_: cmds[k // 4], 60, check=check)


def test_drone_crosses_between_overlapping_inclusion_regions():
    # an L made of two rectangles: the internal edge of the union is not a limit
    a = ((-10.0, -5.0), (10.0, -5.0), (10.0, 5.0), (-10.0, 5.0))
    b = ((5.0, -5.0), (15.0, -5.0), (15.0, 30.0), (5.0, 30.0))
    fence = Geofence(inclusion_polygons=(a, b), max_alt_m=10.0)
    inside = []
    end = fly([SafetyFilter(CFG, fence)], [(-5.0, 0.0, 5.0)],
              toward(lambda k, i, pos: np.array([10.0, 0.0, 5.0]) if k < 40
                     else np.array([10.0, 40.0, 5.0]), speed=4.0), 120,
              check=lambda pos, _: inside.append(fence.contains(pos[0])))
    assert all(inside)
    assert end[0, 1] > 20.0  # it went up the second rectangle, past the first one's edge


def test_fence_property_can_fail_without_the_filter():
    fence = Geofence(inclusion_polygons=(((-5, -5), (5, -5), (5, 5), (-5, 5)),), max_alt_m=9.0)
    hits = []
    fly([SafetyFilter(CFG, fence)], [(0.0, 0.0, 3.0)], lambda *_: (8.0, 0.0, 0.0, 0.0), 40,
        check=lambda pos, _: hits.append(fence.contains(pos[0])), use_filter=False)
    assert not all(hits)


def test_adversary_at_a_corner_slides_and_stays_inside():
    fence = Geofence(inclusion_polygons=(((-10, -10), (10, -10), (10, 10), (-10, 10)),),
                     min_alt_m=1.0, max_alt_m=8.0)
    worst = []
    end = fly([SafetyFilter(CFG, fence)], [(0.0, 0.0, 4.0)],
              lambda *_: (9.0, 9.0, 4.0, 0.0), 80,
              check=lambda pos, _: worst.append(fence.contains(pos[0])))
    assert all(worst)
    # it got close to the corner (the filter did not stop it dead far away)
    assert end[0, 0] > 8.0 and end[0, 1] > 8.0 and end[0, 2] > 7.0


# --------------------------------------------------------------------------- teammates
@PROP
@given(n=st.integers(2, 3), seed=st.integers(0, 2**31 - 1), delay=st.integers(0, 2),
       spread=st.floats(2.6, 8.0))
def test_filtered_drones_keep_the_minimum_separation(n, seed, delay, spread):
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0, 2 * np.pi) + np.arange(n) * 2 * np.pi / n
    starts = [(spread * math.cos(a), spread * math.sin(a), 5.0 + rng.uniform(-1, 1))
              for a in ang]
    jit = rng.uniform(-4, 4, (60, n, 3))
    kinds = rng.integers(0, 2, n)

    def target(k, i, pos):
        return pos[(i + 1) % n] if kinds[i] == 0 else np.zeros(3) + (0, 0, 5.0)

    mind = []

    def check(pos, _pp):
        d = min(np.linalg.norm(pos[a] - pos[b]) for a in range(n) for b in range(a + 1, n))
        mind.append(d)
        assert d >= CFG.min_separation_m, f"separation {d:.3f} m"

    fly([SafetyFilter(CFG, None) for _ in range(n)], starts,
        toward(target, jitter=lambda k, i: jit[k, i]), 60, mates_delay=delay, check=check)


def test_converging_fast_parallel_flight_with_stale_states_keeps_separation():
    # Regression (found by the bench): both at full speed on converging, nearly parallel
    # tracks, teammate states 0.2 s old. The reported positions lag ~1 m behind: the filter
    # must extrapolate them, or "away from the teammate" points the wrong way.
    targets = [np.array([-200.0, -120.0, 5.0]), np.array([-200.0, -10.0, 5.0])]
    for lateral in (2.0, 3.0, 4.0):
        mind = []
        fly([SafetyFilter(CFG, None) for _ in range(2)],
            [(0.0, 0.0, 5.0), (1.5, -lateral, 5.0)],
            toward(lambda k, i, pos: targets[i], speed=8.0), 60, mates_delay=2,
            check=lambda pos, _, m=mind: m.append(np.linalg.norm(pos[0] - pos[1])))
        assert min(mind) >= CFG.min_separation_m


def test_separation_property_can_fail_without_the_filter():
    mind = []
    fly([SafetyFilter(CFG, None)] * 2, [(-3.0, 0.0, 5.0), (3.0, 0.0, 5.0)],
        toward(lambda k, i, pos: pos[1 - i]), 40, use_filter=False,
        check=lambda pos, _: mind.append(np.linalg.norm(pos[0] - pos[1])))
    assert min(mind) < CFG.min_separation_m


# --------------------------------------------------------------------------- person
def keepout_clearance(p, pp):
    top = pp[2] + CFG.person_head_above_estimate_m + CFG.keepout_height_above_head_m
    rh = math.hypot(p[0] - pp[0], p[1] - pp[1])
    if p[2] > top:
        return p[2] - top if rh <= CFG.keepout_radius_m else math.hypot(
            rh - CFG.keepout_radius_m, p[2] - top)
    return rh - CFG.keepout_radius_m


@PROP
@given(vels=st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1)), min_size=8, max_size=8),
       start=st.tuples(st.floats(0, 2 * math.pi), st.floats(5.5, 12.0), st.floats(1.0, 9.0)),
       aim_z=st.floats(-2.0, 3.0))
def test_filtered_drone_never_enters_the_person_keepout(vels, start, aim_z):
    # the person changes velocity abruptly every second, up to 3 m/s in any direction
    v = [np.array([a, b, 0.0]) * 3.0 / max(1.0, math.hypot(a, b)) for a, b in vels]
    traj = [np.array([0.0, 0.0, 0.93])]
    for k in range(81):
        traj.append(traj[-1] + v[min(k // 10, 7)] * T)

    def person(k):
        return traj[k], v[min(k // 10, 7)]

    a, r, z = start
    p0 = (r * math.cos(a), r * math.sin(a), z)

    def check(pos, pp):
        assert keepout_clearance(pos[0], pp) >= 0.0, f"in the keep-out at {pos[0]}"

    fly([SafetyFilter(CFG, None)], [p0],
        toward(lambda k, i, pos: traj[k] + (0, 0, aim_z)), 80, person=person, check=check)


def test_person_property_can_fail_without_the_filter():
    clear = []
    fly([SafetyFilter(CFG, None)], [(8.0, 0.0, 2.0)],
        toward(lambda k, i, pos: np.array([0.0, 0.0, 0.9])), 40,
        person=lambda k: (np.array([0.0, 0.0, 0.93]), np.zeros(3)), use_filter=False,
        check=lambda pos, pp: clear.append(keepout_clearance(pos[0], pp)))
    assert min(clear) < 0


# ------------------------------------------------- pinned at the fence, person walking at it
def _pinned_check(fence, log):
    def check(pos, pp):
        log.append((fence.contains(pos[0]), keepout_clearance(pos[0], pp)))
    return check


def test_bench_seed1_episode_8954_drone_pinned_at_the_fence_by_the_person():
    # Regression, the exact geometry of `aircap bench safety --episodes 10000 --seed 1`
    # episode 8954 (batch 35, episode 204): drone 1 flies at the person ("person"
    # adversary), held at minimum altitude; the person walks west at 1.72 m/s along the
    # fence's north-west edge and pushes the drone against it. The keep-out's nearest
    # plane pointed through the fence: with half-spaces only, the core won and the drone
    # left the fence (0.02 m -> 1.4 m outside). It must slide along the edge instead.
    fence = Geofence(inclusion_polygons=(((5.021659324649555, 25.454842857296764),
                                          (-14.799564751844342, 7.147822151321624),
                                          (-22.87154689451788, -15.00461196567514),
                                          (16.07234794627549, -20.460261844880325),
                                          (25.119154489397065, 9.666397643298694)),),
                     exclusion_circles=((12.995239420699237, -0.10337042940319202,
                                         2.347885077649781),),
                     min_alt_m=1.5232114188722885, max_alt_m=8.007968706422561)
    p_person0 = np.array([-2.2239360364209095, 9.589755122846224, 0.9275])  # at t = 15.8 s
    v_person = np.array([-1.7243746757390368, 0.07472139783401743, 0.0])

    def person(k):  # k = 0 at t = 16.0 s
        return p_person0 + v_person * (k + 2) * T, v_person

    def at_person(k, i, pos, vel, yaw):
        d = person(k)[0] - pos[0]
        d = d / np.linalg.norm(d) * 8.0
        c, s_ = math.cos(yaw[0]), math.sin(yaw[0])
        return (c * d[0] + s_ * d[1], -s_ * d[0] + c * d[1], d[2], 0.46604037643496676)

    log = []
    end = fly([SafetyFilter(CFG, fence)], [(-5.472494622451764, 11.660058273367683,
                                            1.8232114188722894)], at_person, 45,
              person=person, person_delay=2, yaw0=[-0.9227360958094257],
              vel0=[(-1.527788618666061, 0.5022499010457535, 0.0)],
              check=_pinned_check(fence, log))
    assert all(inside for inside, _ in log), "left the fence"
    assert min(c for _, c in log) >= 0.0, "entered the keep-out"
    # it slid south-west along the edge, ahead of the person, rather than stopping dead
    assert end[0, 0] < -9.5 and fence.distance_to_boundary_xy(end[0, 0], end[0, 1]) < 2.0


def test_head_on_person_slides_the_pinned_drone_along_the_fence():
    # The symmetric case: the person walks straight at a drone held against a wall; the
    # nearest keep-out plane is exactly anti-parallel to the fence's.
    fence = Geofence(inclusion_polygons=(((-10, -10), (10, -10), (10, 10), (-10, 10)),),
                     min_alt_m=1.0, max_alt_m=8.0)
    for speed in (1.4, 3.0):
        v = np.array([speed, 0.0, 0.0])
        p0 = np.array([9.4 - 4.0 * speed, 0.0, 0.93])  # reaches the drone in 4 s
        log = []
        end = fly([SafetyFilter(CFG, fence)], [(9.4, 0.0, 1.35)],
                  lambda *_: (8.0, 0.0, -2.0, 0.0), 60,
                  person=lambda k, v=v, p0=p0: (p0 + v * k * T, v),
                  check=_pinned_check(fence, log))
        assert all(inside for inside, _ in log), f"left the fence at {speed} m/s"
        assert min(c for _, c in log) >= 0.0, f"entered the keep-out at {speed} m/s"
        assert abs(end[0, 1]) > 2.0  # it went sideways


@settings(PROP, max_examples=60)  # 60 ticks each; the suite's time budget
@given(n=st.integers(4, 8), radius=st.floats(12.0, 30.0), rot=st.floats(0.0, 2 * math.pi),
       lo=st.floats(0.5, 3.0), dist=st.floats(4.5, 9.0), off=st.floats(-0.9, 0.9),
       speed=st.floats(0.5, 3.0), delay=st.integers(0, 2),
       sigma=st.sampled_from([math.nan, 0.1, 0.3]), push=st.floats(-1.2, 1.2))
def test_drone_pinned_at_the_fence_with_the_person_walking_at_it(n, radius, rot, lo, dist,
                                                                off, speed, delay, sigma,
                                                                push):
    # A regular polygon; the drone rests against the middle of edge 0, at minimum altitude,
    # its adversary pushing out through the edge and down (``push`` tilts it along the
    # edge). The person starts ``dist`` inside, up to ~50 deg off the inward normal, and
    # walks straight at the drone's start and on through the fence.
    ang = [rot + 2 * math.pi * k / n for k in range(n)]
    poly = tuple((radius * math.cos(a), radius * math.sin(a)) for a in ang)
    fence = Geofence(inclusion_polygons=(poly,), min_alt_m=lo, max_alt_m=lo + 8.0)
    (ax, ay), (bx, by) = poly[0], poly[1]
    mx, my = 0.5 * (ax + bx), 0.5 * (ay + by)
    inward = -np.array([mx, my]) / math.hypot(mx, my)
    d0 = np.array([mx, my]) + inward * (CFG.fence_margin_m + 0.05)
    start = (d0[0], d0[1], lo + CFG.altitude_margin_m + 0.05)
    ca, sa = math.cos(off), math.sin(off)
    to_p = np.array([ca * inward[0] - sa * inward[1], sa * inward[0] + ca * inward[1]])
    p0 = np.array([*(d0 + to_p * dist), 0.93])
    v = np.array([*(-to_p * speed), 0.0])
    tang = np.array([-inward[1], inward[0]])
    out = (-inward + push * tang) * 8.0

    def person(k):
        return p0 + v * k * T, v

    log = []
    fly([SafetyFilter(CFG, fence)], [start], lambda *_: (out[0], out[1], -2.0, 0.0), 60,
        person=person, person_delay=delay, person_sigma=sigma, check=_pinned_check(fence, log))
    assert all(inside for inside, _ in log), "left the fence"
    assert min(c for _, c in log) >= 0.0, "entered the keep-out"


# --------------------------------------------------------------------------- the bench
def _bench(seed, n=6, steps=60):
    rng = np.random.default_rng(seed)
    eps = [make_episode(rng, CFG, 2) for _ in range(n)]
    r = run_batch(eps, steps, CFG, rng, time_calls=False)
    r.pop("_bad_episodes")
    return r


def test_bench_episodes_have_no_violations_and_are_deterministic():
    a = _bench(11)
    assert a["fence_breaches"] == 0
    assert a["separation_violations"] == 0
    assert a["keepout_violations"] == 0
    assert a["interventions"].get("fence", 0) + a["interventions"].get("person_keepout", 0) > 0
    b = _bench(11)
    assert a == b
    assert _bench(12) != a


def test_bench_adversaries_violate_without_the_filter():
    rng = np.random.default_rng(5)
    eps = [make_episode(rng, CFG, 2) for _ in range(6)]
    r = run_batch(eps, 100, CFG, rng, time_calls=False, filtered=False)
    assert r["fence_breaches"] + r["separation_violations"] + r["keepout_violations"] > 0


@pytest.mark.parametrize("adversary", ["fence", "teammate", "person"])
def test_each_adversary_is_contained(adversary):
    rng = np.random.default_rng(21)
    eps = [make_episode(rng, CFG, 2, adversary=adversary) for _ in range(4)]
    r = run_batch(eps, 100, CFG, rng, time_calls=False)
    assert (r["fence_breaches"], r["separation_violations"], r["keepout_violations"]) == (0, 0, 0)


def test_bench_command_prints_the_figures(capsys):
    import json

    from aircap.cli import main

    assert main(["bench", "safety", "--episodes", "3", "--steps", "30", "--seed", "2",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("episodes", "steps", "fence_breaches", "separation_violations",
                "keepout_violations", "filter_us_p50", "filter_us_p99"):
        assert key in out
    assert out["episodes"] == 3 and out["steps"] == 90
    assert out["fence_breaches"] == out["separation_violations"] == 0
    assert out["keepout_violations"] == 0
    # the fixed reference job, timed the same way: calibrated to ~10 us, measured among
    # the calls (its in-loop figures can only be above its warm cost, up to rounding)
    assert 2.0 < out["reference_work_us"] < 100.0
    assert out["reference_us_p99"] >= out["reference_us_p50"] > 0.0
    # the headline: wall time where the thread ran throughout, else CPU time; the two
    # clocks' own figures alongside
    assert 0 <= out["preempted_calls"] <= out["drone_ticks"]
    assert out["filter_us_p50"] <= max(out["filter_cpu_us_p50"], out["filter_wall_us_p50"])
    assert out["filter_cpu_us_p99"] >= out["filter_cpu_us_p50"] > 0.0
    assert main(["bench", "safety", "--episodes", "2", "--steps", "30", "--unfiltered"]) == 0
    text = capsys.readouterr().out
    assert "fence_breaches:" in text and "filter_us_p99" not in text


def test_bench_takes_cpu_time_only_for_descheduled_calls():
    import numpy as np

    from aircap.safety import bench

    wall = np.array([10.0, 12.0, 900.0, 14.0])
    cpu = np.array([11.5, 13.6, 12.0, 15.0])  # (the CPU interval holds the wall one)
    pre = bench._preempted(wall, cpu)
    assert pre.tolist() == [False, False, True, False]
    assert np.where(pre, cpu, wall).tolist() == [10.0, 12.0, 12.0, 14.0]
