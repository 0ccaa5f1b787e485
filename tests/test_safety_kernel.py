"""The compiled safety filter (aircap.safety.kernel, SafetyFilter's default backend) against
the pure-Python reference (``backend="python"``): the same command (to 1e-9), the same
intervention kinds, amounts (to 1e-9) and details, the same holds and invalid_count, over
random fences, states, teammates, person estimates and adversarial commands, and over
closed-loop bench episodes (which reach the escape planes, the active-set solve and the
infeasible priority order). Plus the backend's construction: warm-up, fallback, growth."""

from __future__ import annotations

import logging
import math
import sys
from decimal import Decimal

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_safety_props import T, fences, fly

from aircap.core.messages import DroneState, PersonEstimate, VelocityCommand
from aircap.safety import Geofence, SafetyConfig, SafetyFilter
from aircap.safety import filter as filter_mod
from aircap.safety.bench import make_episode, run_batch

CFG = SafetyConfig()
NOPF = SafetyConfig(potential_enabled=False)
DIFF = settings(max_examples=120, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


def pair(cfg, fence):
    c = SafetyFilter(cfg, fence)
    p = SafetyFilter(cfg, fence, backend="python")
    assert c.backend == "compiled", "the compiled filter did not set up (see the warning)"
    assert c._hot is not None  # (what filter() runs the kernel with)
    assert p.backend == "python"
    return c, p


def assert_same(a, b, where=""):
    (ca, ia), (cb, ib) = a, b
    va = (ca.t_s, *ca.velocity_heading_m_s, ca.yaw_rate_rad_s)
    vb = (cb.t_s, *cb.velocity_heading_m_s, cb.yaw_rate_rad_s)
    assert all(math.isfinite(x) for x in va), where
    np.testing.assert_allclose(va, vb, rtol=0, atol=1e-9, err_msg=where)
    assert [(i.kind, i.detail) for i in ia] == [(i.kind, i.detail) for i in ib], where
    # (amounts to 1e-9, or relatively to 1e-12 for absurd commands: math.hypot in CPython
    # and in numba (libm) may differ in the last bit)
    np.testing.assert_allclose([i.amount for i in ia], [i.amount for i in ib], rtol=1e-12,
                               atol=1e-9, err_msg=where)


# ----------------------------------------------------------------- random single calls
coord = st.floats(-40.0, 40.0)
vel = st.tuples(st.floats(-6.0, 6.0), st.floats(-6.0, 6.0), st.floats(-3.0, 3.0))
adversarial = st.one_of(st.floats(-15.0, 15.0), st.sampled_from([0.0, 1e6, -1e300, 1e300]))
teammate = st.tuples(st.tuples(st.floats(-6.0, 6.0), st.floats(-6.0, 6.0),
                               st.floats(-3.0, 3.0)),  # offset from own position
                     vel, st.floats(-0.5, 3.0), st.integers(0, 5))
person_st = st.one_of(st.none(), st.tuples(
    st.tuples(st.floats(-8.0, 8.0), st.floats(-8.0, 8.0), st.floats(-3.0, 1.0)), vel,
    st.floats(0.0, 1.5), st.sampled_from([math.nan, 0.0, 0.1, 0.3, math.inf])))


@st.composite
def calls(draw):
    """One filter input: the own state inside or near the fence (a fraction of the time
    exactly on a teammate, or pressed against an edge), teammates around it, a person."""
    p = (draw(coord), draw(coord), draw(st.floats(-1.0, 16.0)))
    mates = []
    for off, v, age, i in draw(st.lists(teammate, max_size=4)):
        if draw(st.integers(0, 9)) == 0:
            off = (0.0, 0.0, 0.0)  # coincident (the split by id)
        mates.append((DroneState(0.0, i, (p[0] + off[0], p[1] + off[1], p[2] + off[2]), v),
                      age))
    person = draw(person_st)
    if person is not None:
        off, v, age, std = person
        person = PersonEstimate(1.0 - age, (p[0] + off[0], p[1] + off[1], p[2] + off[2] - 1.0),
                                v, 0.0, std)
    own = DroneState(1.0, draw(st.integers(0, 5)), p, draw(vel), draw(st.floats(-4.0, 4.0)))
    cmd = VelocityCommand(1.0, (draw(adversarial), draw(adversarial), draw(adversarial)),
                          draw(st.floats(-5.0, 5.0)))
    return own, cmd, mates, person


@DIFF
@given(fence=st.one_of(st.none(), fences()), cfg=st.sampled_from([CFG, NOPF]),
       inputs=st.lists(calls(), min_size=1, max_size=8))
def test_compiled_filter_equals_the_python_filter(fence, cfg, inputs):
    c, p = pair(cfg, fence)
    for own, cmd, mates, person in inputs:
        assert_same(c.filter(1.0, own, cmd, mates, person),
                    p.filter(1.0, own, cmd, mates, person), f"{own} {cmd} {mates} {person}")
    assert c.invalid_count == p.invalid_count


anyf = st.floats(allow_nan=True, allow_infinity=True, width=64)
vec = st.tuples(anyf, anyf, anyf)


BAD_PAIR = pair(CFG, Geofence(inclusion_polygons=(((-50, -50), (50, -50), (50, 50), (-50, 50)),),
                              max_alt_m=30.0))


@settings(max_examples=150, deadline=None, derandomize=True)
@given(pos=vec, v=vec, yaw=anyf, c=vec, w=anyf, now=anyf, mp=vec, age=anyf, pp=vec, std=anyf,
       with_person=st.booleans())
def test_bad_input_gives_the_same_hold_in_both(pos, v, yaw, c, w, now, mp, age, pp, std,
                                               with_person):
    fc, fp = BAD_PAIR
    fc.invalid_count = fp.invalid_count = 0
    person = PersonEstimate(0.0, pp, position_std_m=std) if with_person else None
    args = (now, DroneState(0.0, 0, pos, v, yaw), VelocityCommand(0.0, c, w),
            [(DroneState(0.0, 1, mp), age)], person)
    assert_same(fc.filter(*args), fp.filter(*args), str(args))
    assert fc.invalid_count == fp.invalid_count


@pytest.mark.parametrize("bad", [
    None, "state", (1.0, 2.0), {"x": 1},
])
def test_malformed_objects_give_the_same_hold(bad):
    fc, fp = pair(CFG, None)
    own = DroneState(0.0, 0, (0.0, 0.0, 5.0))
    cmd = VelocityCommand(0.0, (1.0, 0.0, 0.0), 0.0)
    for args in ((0.0, bad, cmd, [], None), (0.0, own, bad, [], None),
                 (0.0, own, cmd, [bad], None), (0.0, own, cmd, [(bad, 0.1)], None),
                 (0.0, own, cmd, [], bad if bad is not None else 3)):
        (a, ia), (b, ib) = fc.filter(*args), fp.filter(*args)
        assert a == b and ia == ib and ia[0].kind == "invalid_input"
    assert fc.invalid_count == fp.invalid_count == 5


def test_odd_values_inside_the_messages_give_the_same_hold():
    """Non-numbers and wrong shapes inside otherwise well-formed messages: the compiled
    filter (which packs the inputs with struct) holds exactly where, and as, the Python
    filter does."""
    fc, fp = pair(CFG, None)
    fc.invalid_count = fp.invalid_count = 0
    own = DroneState(0.0, 0, (0.0, 0.0, 5.0))
    cmd = VelocityCommand(0.0, (1.0, 0.0, 0.0), 0.0)
    mate = DroneState(0.0, 1, (1.0, 1.0, 5.0))
    person = PersonEstimate(0.0, (3.0, 0.0, 4.0))
    cases = [
        (0.0, own, cmd, None, None),
        (0.0, DroneState(0.0, 0, ("a", 0.0, 5.0)), cmd, [], None),
        (0.0, DroneState(0.0, 0, (0.0, 0.0)), cmd, [], None),
        (0.0, own, VelocityCommand(0.0, (1.0, 0.0, 0.0, 0.0), 0.0), [], None),
        (0.0, own, cmd, [(DroneState(0.0, 1, (1.0, None, 5.0)), 0.1)], None),
        (0.0, own, cmd, [(mate, "x")], None),
        (0.0, own, cmd, [(mate, "0.1")], person),
        (0.0, own, cmd, [(mate, 0.1)], PersonEstimate(0.0, (3.0, 0.0))),
        (math.nan, own, cmd, [(DroneState(0.0, 1, ("a", 1.0, 5.0)), 0.1)], None),
        ("now", own, cmd, [], None),
        (0.0, DroneState(0.0, 0, (Decimal(1), 0.0, 5.0)), cmd, [], None),  # no float +
        (0.0, own, cmd, [(DroneState(0.0, 1, (1.0, 1.0, 5.0), (1j, 0.0, 0.0)), 0.1)], None),
        (True, own, cmd, [(mate, 1)], person),
        # a 4-vector, which the Python filter reads the first 3 of (no hold in either)
        (0.0, own, cmd, [(DroneState(0.0, 1, (1.0, 1.0, 5.0, 9.0)), 0.1)],
         PersonEstimate(0.0, (3.0, 0.0, 4.0, 1.0))),
    ]
    for args in cases:
        a, b = fc.filter(*args), fp.filter(*args)
        assert a[0] == b[0] and a[1] == b[1], args
    assert fc.invalid_count == fp.invalid_count == 11


# ----------------------------------------------------------------- closed loop
@pytest.fixture
def reached(monkeypatch):
    """Counts of the reference's rare paths taken (escape planes, the active-set solve,
    the exact projection): the differential tests below must reach them."""
    counts = {"escape": 0, "kkt": 0, "exact": 0}
    orig_m = SafetyFilter._escape_plane

    def escape(self, *a):
        counts["escape"] += 1
        return orig_m(self, *a)

    monkeypatch.setattr(SafetyFilter, "_escape_plane", escape)
    for name, key in (("_kkt", "kkt"), ("_exact_projection", "exact")):
        orig_f = getattr(filter_mod, name)

        def counted(*a, _o=orig_f, _k=key):
            counts[_k] += 1
            return _o(*a)

        monkeypatch.setattr(filter_mod, name, counted)
    return counts


class Both:
    """A filter that runs the compiled and the Python filter on every call and checks that
    they agree (it flies the compiled one's command)."""

    def __init__(self, cfg, fence):
        self.c, self.p = pair(cfg, fence)
        self.backend = "compiled"
        self.n = 0

    def filter(self, now, own, cmd, mates, person):
        a = self.c.filter(now, own, cmd, mates, person)
        assert_same(a, self.p.filter(now, own, cmd, mates, person),
                    f"call {self.n}: {now} {own} {cmd} {mates} {person}")
        self.n += 1
        return a


def test_closed_loop_bench_episodes_agree_call_by_call(reached):
    rng = np.random.default_rng(7)
    eps = [make_episode(rng, CFG, 3) for _ in range(6)]
    assert all(ep.filt.backend == "compiled" for ep in eps)
    for ep in eps:
        ep.filt = Both(CFG, ep.fence)
    r = run_batch(eps, 100, CFG, np.random.default_rng(8), time_calls=False)
    assert sum(ep.filt.n for ep in eps) == 6 * 3 * 100
    ivs = r["interventions"]
    for kind in ("fence", "altitude", "separation", "person_keepout", "potential_field",
                 "accel_shaping", "speed_xy", "speed_z", "yaw_rate"):
        assert ivs.get(kind, 0) > 0, kind
    assert reached["kkt"] > 0


@pytest.mark.parametrize("speed", [1.4, 3.0])
def test_pinned_at_the_fence_reaches_escape_planes_and_agrees(reached, speed):
    # test_safety_props' head-on case: the person walks at a drone held against a wall
    # (escape planes, conflicts, the infeasible priority order)
    fence = Geofence(inclusion_polygons=(((-10, -10), (10, -10), (10, 10), (-10, 10)),),
                     min_alt_m=1.0, max_alt_m=8.0)
    v = np.array([speed, 0.0, 0.0])
    p0 = np.array([9.4 - 4.0 * speed, 0.0, 0.93])
    f = Both(CFG, fence)
    fly([f], [(9.4, 0.0, 1.35)], lambda *_: (8.0, 0.0, -2.0, 0.0), 60,
        person=lambda k: (p0 + v * k * T, v), person_sigma=0.3)
    assert f.n == 60
    assert reached["escape"] > 0 and reached["kkt"] + reached["exact"] > 0


def test_infeasible_ticks_agree(reached):
    # cornered: the person (assumed to close at 3 m/s) pins the drone in a fence corner
    fence = Geofence(inclusion_polygons=(((-10, -10), (10, -10), (10, 10), (-10, 10)),),
                     min_alt_m=1.0, max_alt_m=3.0)
    f = Both(NOPF, fence)
    kinds = set()
    for k in range(40):
        d = 2.0 + 0.1 * k
        person = PersonEstimate(0.0, (9.0 - d, 9.0 - d, 0.93), (1.0, 1.0, 0.0), 0.0, 0.3)
        out, ivs = f.filter(0.1 * k, DroneState(0.0, 0, (9.3, 9.3, 1.4), (0.5, 0.5, 0.0)),
                            VelocityCommand(0.0, (5.0, 5.0, -2.0), 0.0), [], person)
        kinds |= {iv.kind for iv in ivs}
    assert "infeasible" in kinds and reached["exact"] > 0


# ----------------------------------------------------------------- construction
def test_more_teammates_than_preallocated_grow_the_buffers():
    fc, fp = pair(NOPF, None)
    k = filter_mod._TEAMMATES_PREALLOCATED + 5
    rng = np.random.default_rng(3)
    own = DroneState(0.0, 0, (0.0, 0.0, 5.0), (1.0, 0.0, 0.0))
    mates = [(DroneState(0.0, i + 1, tuple(rng.uniform(-3, 3, 3) + (0, 0, 5)),
                         tuple(rng.uniform(-2, 2, 3))), 0.1 * (i % 3)) for i in range(k)]
    cmd = VelocityCommand(0.0, (4.0, 1.0, 0.0), 0.0)
    a, b = fc.filter(0.0, own, cmd, mates, None), fp.filter(0.0, own, cmd, mates, None)
    assert_same(a, b)
    assert sum(iv.kind.startswith("separation") for iv in a[1]) > 0
    assert fc._cap >= k  # grown, not fallen back
    assert fc.backend == "compiled"


def test_the_kernel_is_compiled_at_construction_not_in_the_first_tick():
    from aircap.safety import kernel

    f = SafetyFilter(CFG, None)
    assert f.backend == "compiled"
    sigs = list(kernel.filter_kernel.signatures)
    assert len(sigs) == 1  # compiled (or loaded from the cache) by __init__'s warm-up
    f.filter(0.0, DroneState(0.0, 0, (0.0, 0.0, 5.0)), VelocityCommand(0.0, (1, 0, 0), 0),
             [], None)
    assert list(kernel.filter_kernel.signatures) == sigs  # the tick compiled nothing


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="backend"):
        SafetyFilter(CFG, None, backend="fast")


def test_a_broken_kernel_falls_back_to_python_with_a_warning(monkeypatch, caplog):
    from aircap.safety import kernel

    def broken(*_a):
        raise RuntimeError("no kernel today")

    monkeypatch.setattr(kernel, "filter_kernel", broken)
    with caplog.at_level(logging.WARNING, logger="aircap.safety.filter"):
        f = SafetyFilter(CFG, None)
    assert f.backend == "python"
    assert "no kernel today" in caplog.text and "Python filter" in caplog.text
    out, ivs = f.filter(0.0, DroneState(0.0, 0, (0.0, 0.0, 5.0)),
                        VelocityCommand(0.0, (9.0, 0.0, 0.0), 0.0), [], None)
    assert [iv.kind for iv in ivs] == ["speed_xy", "accel_shaping"] and f.invalid_count == 0


def test_numba_missing_falls_back_to_python(monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "aircap.safety.kernel", None)  # import fails
    with caplog.at_level(logging.WARNING, logger="aircap.safety.filter"):
        f = SafetyFilter(CFG, None)
    assert f.backend == "python" and "compiled filter unavailable" in caplog.text


# ----------------------------------------------------------------- the records' labels
def test_labels_with_ever_new_ages_wrap_the_label_table_and_stay_exact():
    """A teammate's and the person's details carry the state's age: with a new age every
    call the kernel's label table (kernel.LAB_M rows) fills and starts over, and every
    detail still equals the Python filter's, negative zero age included."""
    from aircap.safety import kernel

    fc, fp = pair(NOPF, None)
    own = DroneState(0.0, 0, (0.0, 0.0, 5.0), (1.0, 0.0, 0.0))
    cmd = VelocityCommand(0.0, (4.0, 0.0, 0.0), 0.0)
    labelled = 0
    details = set()
    for k in range(3 * kernel.LAB_M):
        age = 0.003 * max(k - 1, 0)
        now = -0.0 if k == 0 else 0.0  # the person's age -0.0, then 0.0: "-0.00", "0.00"
        mates = [(DroneState(0.0, 1, (1.6, 0.1, 5.0), (-1.0, 0.0, 0.0)), age)]
        person = PersonEstimate(0.0 - age, (2.5, -1.0, 4.0), (0.0, 0.0, 0.0), 0.0, 0.1)
        a, b = fc.filter(now, own, cmd, mates, person), fp.filter(now, own, cmd, mates, person)
        details |= {iv.detail for iv in a[1]}
        assert_same(a, b, f"call {k}")
        labelled += sum("age" in iv.detail for iv in a[1])
    assert labelled > 2 * kernel.LAB_M  # the table wrapped (more labels than rows)
    assert {"person envelope (age -0.00 s)", "person envelope (age 0.00 s)"} <= details
    assert fc.backend == "compiled" and fc.invalid_count == 0


def test_more_labels_in_one_call_than_the_table_holds_is_reported():
    """The kernel's record rewrite (kernel._ids) on more labelled records than the label
    table's rows: it says so (RET_LABELS_OVERFLOW; SafetyFilter then runs the Python
    filter for that call) instead of reusing a row the same call refers to."""
    from aircap.safety import kernel as K

    fc, _ = pair(NOPF, None)
    fpa, ipa = fc._fp.copy(), fc._ip.copy()
    lab = int(ipa[K.I_LAB])
    fpa[lab] = 0.0
    def records(n):  # separation records: (code, amount, teammate index, age)
        out = np.zeros(K.OUT_REC + K.REC_W * n)
        for i in range(n):
            out[K.OUT_REC + K.REC_W * i:K.OUT_REC + K.REC_W * (i + 1)] = (K.K_SEP, 0.5, i, 0.1)
        return out

    n = K.LAB_M + 3
    assert K._ids(fpa, ipa, records(n), n) == n + K.RET_LABELS_OVERFLOW
    # within the table's size: ids into the label rows, the amounts kept, new rows flagged
    fpa[lab] = 0.0
    m = K.LAB_M - 1
    out = records(m)
    r = K._ids(fpa, ipa, out, m)
    assert r == m + K.RET_NEW_LABELS
    ids = out[K.OUT_REC:K.OUT_REC + 2 * m].view(np.int64)[0::2]
    assert list(ids) == [int(ipa[K.I_LAB_GID]) + i for i in range(m)]
    assert np.all(out[K.OUT_REC + 1:K.OUT_REC + 2 * m:2] == 0.5)
    assert int(fpa[lab]) == m and int(fpa[lab + 1]) == 0


def test_filters_share_the_fixed_details_and_keep_their_own_labels():
    """The record id tables are shared by all compiled filters (filter._TABLE_*): two
    filters with different fences give their own fence and teammate details, the same ids
    for the same fixed details; a collected filter's label rows go to the next filter,
    which formats its own labels there."""
    import gc

    box = Geofence(inclusion_polygons=(((-10, -10), (10, -10), (10, 10), (-10, 10)),),
                   max_alt_m=20.0)
    circ = Geofence(inclusion_circles=((0.0, 0.0, 12.0),), max_alt_m=20.0)
    own = DroneState(0.0, 0, (9.0, 0.0, 5.0), (2.0, 0.0, 0.0))
    cmd = VelocityCommand(0.0, (4.0, 0.0, 0.0), 0.0)
    out, blocks, alive = {}, {}, []
    for name, fence, age in (("box", box, 0.25), ("circ", circ, 0.3)):
        fc, fp = pair(NOPF, fence)
        mates = [(DroneState(0.0, 1, (9.0, 3.5, 5.0), (0.0, -2.0, 0.0)), age)]
        a, b = fc.filter(0.0, own, cmd, mates, None), fp.filter(0.0, own, cmd, mates, None)
        assert_same(a, b, name)
        out[name] = {iv.kind: iv.detail for iv in a[1]}
        blocks[name] = fc._lab_gid
        alive.append(fc)
    assert out["box"]["fence"].startswith("inclusion polygon 0")
    assert out["circ"]["fence"].startswith("inclusion circle 0")
    assert out["box"]["separation"] == "teammate 0 (age 0.25 s)"
    assert out["circ"]["separation_hard"] == "teammate 0 (age 0.30 s)"
    assert out["box"]["accel_shaping"] == out["circ"]["accel_shaping"]
    assert list(filter_mod._TABLE_IDS).count(("accel_shaping", out["box"]["accel_shaping"])) == 1
    assert len(set(blocks.values())) == 2  # (while both live)
    del alive, fc, fp
    gc.collect()
    assert set(blocks.values()) <= set(filter_mod._TABLE_FREE)  # collected: rows free
    fc, fp = pair(NOPF, None)
    mates = [(DroneState(0.0, 1, (9.0, 3.5, 5.0), (0.0, -2.0, 0.0)), 0.35)]
    a, b = fc.filter(0.0, own, cmd, mates, None), fp.filter(0.0, own, cmd, mates, None)
    assert_same(a, b)
    assert "teammate 0 (age 0.35 s)" in [iv.detail for iv in a[1]]


def test_the_generated_readers_build_the_records_the_kernel_wrote():
    """filter._reader(n): the command and n (id, amount) records from the kernel's output
    layout, as Interventions from the shared tables, for every n from 0 up (one reader
    per n, made once)."""
    from aircap.safety import kernel as K

    rng = np.random.default_rng(3)
    n_ids = len(filter_mod._TABLE_KINDS)
    for n in range(0, 12):
        out = np.zeros(K.OUT_REC + 2 * n)
        out[:4] = rng.normal(size=4)
        ids = rng.integers(0, n_ids, n)
        amounts = rng.uniform(0.0, 5.0, n)
        out[K.OUT_REC:].view(np.int64)[0::2] = ids
        out[K.OUT_REC + 1::2] = amounts
        hx, hy, uz, wr, ivs = filter_mod._reader(n)(memoryview(out))
        assert (hx, hy, uz, wr) == tuple(out[:4])
        assert ivs == [filter_mod.Intervention(filter_mod._TABLE_KINDS[i], float(a),
                                               filter_mod._TABLE_DETAILS[i])
                       for i, a in zip(ids, amounts)]
        assert all(iv.__class__ is filter_mod.Intervention for iv in ivs)
        assert filter_mod._reader(n) is filter_mod._reader(n)


def test_the_shared_label_texts_stay_bounded_and_exact(monkeypatch):
    """The (kind, detail) texts of the labels (filter._LABEL_TEXT, shared by the filters)
    are dropped when the cache is full; the details stay the Python filter's, -0.0 and
    0.0 ages apart."""
    monkeypatch.setattr(filter_mod, "_LABEL_TEXT", {})
    monkeypatch.setattr(filter_mod, "_LABEL_TEXT_MAX", 8)
    fc, fp = pair(NOPF, None)
    fc2, _ = pair(NOPF, None)
    own = DroneState(0.0, 0, (0.0, 0.0, 5.0), (1.0, 0.0, 0.0))
    cmd = VelocityCommand(0.0, (4.0, 0.0, 0.0), 0.0)
    details = set()
    for k in range(40):
        age = 0.01 * (k % 20)  # ages that recur: the second filter finds most texts made
        now = -0.0 if k == 0 else 0.0  # the person age -0.0 at k 0, 0.0 at k 20
        mates = [(DroneState(0.0, 1, (1.6, 0.1, 5.0), (-1.0, 0.0, 0.0)), age)]
        person = PersonEstimate(0.0 - age, (2.5, -1.0, 4.0), (0.0, 0.0, 0.0), 0.0, 0.1)
        args = (now, own, cmd, mates, person)
        ref = fp.filter(*args)
        assert_same(fc.filter(*args), ref, f"call {k}")
        assert_same(fc2.filter(*args), ref, f"call {k} (second filter)")
        assert len(filter_mod._LABEL_TEXT) <= 8
        details |= {iv.detail for iv in ref[1]}
    assert {"person envelope (age -0.00 s)", "person envelope (age 0.00 s)",
            "teammate 0 (age 0.19 s)"} <= details
