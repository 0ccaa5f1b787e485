"""Unit tests of the flight app's pure cores (no sockets, scripted time)."""

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav2

from aircap.core.contracts import ActionSpec, ObservationSpec
from aircap.core.messages import DroneState, PersonEstimate, VelocityCommand
from aircap.flight import loop as L
from aircap.flight.clock import SimClockCore
from aircap.flight.config import AppConfig, DroneConfig, FlightConfig, config_from_dict, load_config
from aircap.flight.flightlog import FlightLogWriter, events_path, log_metadata, read_log
from aircap.flight.follow_target import FollowTargetCore
from aircap.flight.mavwire import MavCodec, odometry_from_state, state_from_odometry
from aircap.flight.mocap import MocapCore
from aircap.flight.swarm import SwarmCore
from aircap.flight.tello_client import TelloClient, parse_state, rc_to_velocity, velocity_to_rc
from aircap.flight.watchdog import WatchdogCore

STATE = ("pitch:0;roll:0;yaw:-12;vgx:0;vgy:0;vgz:0;templ:60;temph:62;tof:10;h:0;bat:87;"
         "baro:12.34;time:0;agx:0.00;agy:0.00;agz:-1000.00;\r\n")


# --------------------------------------------------------------------- config
def test_config_defaults_and_errors(tmp_path):
    cfg = config_from_dict({"drone": {"id": 3, "vehicle": "px4"}})
    assert cfg.drones[0].id == 3 and cfg.flight.rate_hz == 10.0
    with pytest.raises(ValueError, match="rate_hz"):
        FlightConfig(rate_hz=80)
    with pytest.raises(ValueError, match="unknown key 'altitud'"):
        config_from_dict({"flight": {"altitud": 5}, "drone": {}})
    with pytest.raises(ValueError, match="mocap"):
        config_from_dict({"drone": {"vehicle": "tello"}})
    with pytest.raises(ValueError, match="unique"):
        AppConfig(drones=(DroneConfig(1), DroneConfig(1)))
    p = tmp_path / "bad.toml"
    p.write_text("[drone\n")
    with pytest.raises(ValueError, match="bad.toml: not valid TOML"):
        load_config(p)


def test_config_swarm_file(tmp_path):
    p = tmp_path / "swarm.toml"
    p.write_text("""
[flight]
policy = "p.onnx"
altitude_m = 7
pose_source = "mocap"
[[drones]]
id = 1
vehicle = "tello"
tello = { address = "127.0.0.2", state_port = 18890 }
[[drones]]
id = 2
vehicle = "kinematic"
start_enu_m = [1, 2, 0]
[swarm]
enabled = true
signing_key_hex = "%s"
""" % ("ab" * 32))
    cfg = load_config(p)
    assert [d.id for d in cfg.drones] == [1, 2]
    assert cfg.drones[0].tello.address == "127.0.0.2" and cfg.drones[0].tello.state_port == 18890
    assert cfg.drones[1].start_enu_m == (1.0, 2.0, 0.0)
    assert cfg.flight.policy == str(tmp_path / "p.onnx")
    assert cfg.swarm.signing_key == bytes.fromhex("ab" * 32)


# --------------------------------------------------------------------- loop core
class FakePolicy:
    def __init__(self, action=(1.0, 0.0, 0.0, 0.1), ok=True):
        self.action, self.ok, self.calls = np.array([action]), ok, 0

    def act(self, now, obs):
        self.calls += 1
        return self.action, np.array([self.ok])


class ClampFilter:
    """Caps horizontal speed at 0.5 m/s and says so."""

    def filter(self, now, own, cmd, teammates, person):
        vx, vy, vz = cmd.velocity_heading_m_s
        s = math.hypot(vx, vy)
        if s <= 0.5:
            return cmd, []
        k = 0.5 / s
        return VelocityCommand(now, (vx * k, vy * k, vz), cmd.yaw_rate_rad_s), [
            type("I", (), {"kind": "speed", "amount": s - 0.5})()]


class FakeFailsafe:
    def __init__(self):
        self.inputs = []

    def update(self, now, fi):
        self.inputs.append(fi)
        if fi["person_age_s"] > 2.0:
            return L.LAND, ["person lost"]
        return L.NONE, []


SPEC1 = ObservationSpec(1)


def _core(policy=None, spec=SPEC1, safety=None, failsafe=None):
    return L.FlightLoop(1, spec, ActionSpec(), policy or FakePolicy(), safety, failsafe,
                        (lambda **kw: kw) if failsafe else None)


OWN = DroneState(10.0, 1, (0.0, 0.0, 6.0), yaw_rad=0.0)
PERSON = PersonEstimate(10.0, (8.0, 0.0, 1.0))


def test_loop_pipeline_filter_has_last_word():
    core = _core(safety=ClampFilter(), failsafe=FakeFailsafe())
    out = core.tick(L.TickInputs(10.0, OWN, 0.05, (), PERSON, 0.9))
    assert out.failsafe == L.NONE
    assert out.command.velocity_heading_m_s == pytest.approx((0.5, 0.0, 0.0))
    assert out.row["proposed_vx_m_s"] == pytest.approx(1.0)
    assert out.row["waypoint_e_m"] == pytest.approx(0.1)  # x + R v dt with dt = 0.1
    assert out.row["interventions"].startswith("speed:")
    assert out.row["obs"][:3] == pytest.approx([8.0, 0.0, -5.0])


@pytest.mark.parametrize("bad", ["nan_state", "no_person", "nan_action", "raises", "not_ok"])
def test_loop_bad_input_holds_and_never_raises(bad):
    pol = FakePolicy()
    own, person = OWN, PERSON
    if bad == "nan_state":
        own = DroneState(10.0, 1, (math.nan, 0.0, 6.0))
    elif bad == "no_person":
        person = None
    elif bad == "nan_action":
        pol.action[0, 0] = math.nan
    elif bad == "not_ok":
        pol.ok = False
    elif bad == "raises":
        pol.act = lambda now, obs: 1 / 0
    core = _core(pol)
    out = core.tick(L.TickInputs(10.0, own, 0.05, (), person))
    assert out.command.velocity_heading_m_s == (0.0, 0.0, 0.0)
    assert out.failsafe == L.HOLD and not out.row["policy_ok"]


def test_loop_failsafe_gets_ages_and_its_action_wins():
    fs = FakeFailsafe()
    core = _core(failsafe=fs)
    mate = DroneState(9.0, 2, (5.0, 5.0, 6.0))
    old_person = PersonEstimate(7.0, (8.0, 0.0, 1.0))
    out = core.tick(L.TickInputs(10.0, OWN, 0.3, ((mate, 1.0),), old_person))
    assert fs.inputs[-1]["person_age_s"] == pytest.approx(3.0)
    assert fs.inputs[-1]["teammate_ages_s"] == (1.0,)
    assert out.failsafe == L.LAND and out.command.velocity_heading_m_s == (0.0, 0.0, 0.0)
    assert out.row["failsafe"] == "land" and "person lost" in out.row["reasons"]


def test_loop_needs_teammates_for_a_team_policy_and_takes_nearest():
    core = _core(spec=ObservationSpec(2))
    out = core.tick(L.TickInputs(10.0, OWN, 0.0, (), PERSON))
    assert out.failsafe == L.HOLD and "teammate" in out.row["reasons"]
    far, near = DroneState(9.0, 3, (30.0, 0.0, 6.0)), DroneState(9.0, 2, (0.0, 4.0, 6.0))
    out = core.tick(L.TickInputs(10.0, OWN, 0.0, ((far, 0.1), (near, 0.1)), PERSON))
    assert out.failsafe == L.NONE
    assert out.row["obs"][8:11] == pytest.approx([0.0, 4.0, 0.0])
    assert out.row["min_teammate_dist_m"] == pytest.approx(4.0)


def test_loop_face_person_yaw():
    core = L.FlightLoop(1, ObservationSpec(1), ActionSpec(yaw_mode="face_person"),
                        FakePolicy((0.0, 0.0, 0.0)), None, None, None)
    person_left = PersonEstimate(10.0, (0.0, 8.0, 1.0))
    out = core.tick(L.TickInputs(10.0, OWN, 0.0, (), person_left))
    assert out.command.yaw_rate_rad_s == pytest.approx(1.0)  # clipped at max (CCW = left)


# --------------------------------------------------------------------- Tello
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3, 3), st.floats(-3, 3))
@settings(max_examples=60, deadline=None)
def test_rc_mapping_signs_and_bounds(vx, vy, vz, w):
    rc = velocity_to_rc((vx, vy, vz), w, 1.0, 1.7)
    assert all(-100 <= s <= 100 for s in rc)
    if abs(vy) > 0.01:
        assert np.sign(rc[0]) == -np.sign(vy)  # +a is right, +vy is left
    if abs(vx) > 0.01:
        assert np.sign(rc[1]) == np.sign(vx)
    if abs(w) > 0.01:
        assert np.sign(rc[3]) == -np.sign(w)  # +d is clockwise, +yaw rate is CCW
    if max(abs(vx), abs(vy), abs(vz)) <= 1.0 and abs(w) <= 1.7:
        v, wr = rc_to_velocity(rc, 1.0, 1.7)
        assert v == pytest.approx((vx, vy, vz), abs=0.006) and wr == pytest.approx(w, abs=0.01)


def test_tello_state_parsing():
    s = parse_state(STATE)
    assert s["bat"] == 87 and s["yaw"] == -12 and s["baro"] == pytest.approx(12.34)
    for bad in ("", "pitch:0;roll", "pitch:x;roll:0;yaw:0;bat:1;h:0;", "pitch:0;", "\x00\xff"):
        assert parse_state(bad) is None
    c = TelloClient()
    assert c.receive_state(1.0, STATE.encode()) is not None
    assert c.receive_state(1.1, b"garbage") is None and c.receive_state(1.2, b"\xff\xfe") is None
    assert c.counters.states == 1 and c.counters.bad_states == 2


def test_tello_commands_timeouts_retries_keepalive():
    c = TelloClient()
    c.send("command")
    c.send("takeoff")
    assert c.poll(0.0) == [b"command"]
    assert c.poll(0.5) == []  # one outstanding command at a time
    c.receive_reply(0.6, b"ok")
    assert c.poll(0.6) == [b"takeoff"]
    assert c.poll(1.7) == [b"takeoff"]  # retry after the 1 s timeout
    assert c.poll(2.8) == [b"takeoff"]
    c.poll(3.9)
    res = c.results()
    assert [r.reply for r in res] == ["ok", "timeout"] and not res[1].ok
    assert c.counters.retries == 2 and c.counters.timeouts == 1
    c.rc(4.0, (0, 200, 0, -5))
    assert c.poll(4.0) == [b"rc 0 100 0 -5"]  # rc goes at once, clamped, no reply
    assert c.poll(6.9) == []
    assert c.poll(7.0) == [b"command"]  # keep-alive after 3 s of silence
    c.receive_reply(7.1, b"error Not joystick")
    assert not c.results()[0].ok


# --------------------------------------------------------------------- MAVLink channels
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(0, 30), st.floats(-3.1, 3.1))
@settings(max_examples=40, deadline=None)
def test_odometry_round_trip(x, y, z, yaw):
    s = DroneState(1.0, 2, (x, y, z), (0.5, -0.2, 0.1), yaw)
    msg = odometry_from_state(s, 1_000_000)
    back = state_from_odometry(msg, 2, 5.0)
    assert back.position_enu_m == pytest.approx(s.position_enu_m, abs=1e-4)
    assert back.velocity_enu_m_s == pytest.approx(s.velocity_enu_m_s, abs=1e-5)
    assert math.cos(back.yaw_rad - yaw) == pytest.approx(1.0, abs=1e-6)


def test_swarm_channel_signed_and_garbage():
    key = bytes(range(32))
    a, b = SwarmCore(1, key), SwarmCore(2, key)
    evil = SwarmCore(3, bytes(32))  # wrong key
    unsigned = SwarmCore(4)
    s1 = DroneState(0.0, 1, (1.0, 2.0, 6.0), yaw_rad=0.5)
    assert b.receive(a.encode(s1, 10.0), now=10.0) == 1
    assert b.receive(evil.encode(DroneState(0, 3, (0.0, 0.0, 1.0)), 10.0), now=10.0) == 0
    assert b.receive(unsigned.encode(DroneState(0, 4, (0.0, 0.0, 1.0)), 10.0), now=10.0) == 0
    assert b.receive(b"\xfd\x00garbage" * 3, now=10.0) == 0
    assert b.receive(b.encode(DroneState(0, 2, (0, 0, 0)), 10.1), now=10.1) == 0  # own echo
    mates = b.teammates(12.5)
    assert len(mates) == 1 and mates[0][0].drone_id == 1 and mates[0][1] == pytest.approx(2.5)
    assert mates[0][0].position_enu_m == pytest.approx((1.0, 2.0, 6.0), abs=1e-5)
    assert b.bad_packets >= 2


def test_mocap_and_follow_target():
    tx = MavCodec(1)
    m = MocapCore(person_id=0)
    m.receive(tx.pack(odometry_from_state(DroneState(0, 1, (3.0, 4.0, 2.0)), 0)), 5.0)
    tx0 = MavCodec(0)
    m.receive(tx0.pack(odometry_from_state(DroneState(0, 0, (1.0, 1.0, 1.0)), 0)), 5.1)
    m.receive(b"junk", 5.2)
    assert m.body(1).position_enu_m == pytest.approx((3.0, 4.0, 2.0), abs=1e-5)
    assert m.person().position_enu_m == pytest.approx((1.0, 1.0, 1.0), abs=1e-5)
    assert m.person().t_s == 5.1
    origin = (47.397742, 8.545594, 488.0)
    ft = FollowTargetCore(origin, sysid=250)
    gcs = MavCodec(250, 1)
    lat, lon = int(47.397742e7 + 900), int(8.545594e7)  # ~10 m north
    msg = mav2.MAVLink_follow_target_message(0, 3, lat, lon, 489.0, [1.0, 0.0, 0.0], [0] * 3,
                                             [1, 0, 0, 0], [0] * 3, [0] * 3, 0)
    ft.receive(gcs.pack(msg), 7.0)
    ft.receive(MavCodec(9).pack(msg), 7.1)  # wrong system: ignored
    p = ft.person()
    assert p.t_s == 7.0 and p.position_enu_m[1] == pytest.approx(10.0, abs=0.1)
    assert p.velocity_enu_m_s == pytest.approx((0.0, 1.0, 0.0))
    assert p.yaw_rad == pytest.approx(math.pi / 2)  # walking north
    assert ft.updates == 1 and ft.codec.counters.ignored == 1


# --------------------------------------------------------------------- log, clock, watchdog
def test_flight_log_row_groups_and_events(tmp_path):
    core = _core(safety=ClampFilter())
    path = tmp_path / "d1.parquet"
    w = FlightLogWriter(path, {"policy_sha256": "abc"}, rows_per_group=7)
    for i in range(20):
        row = core.tick(L.TickInputs(10.0 + 0.1 * i, OWN, 0.0, (), PERSON)).row
        row.update(tick=i, tick_late_s=0.0, phase="track")
        w.append(row)
        if w.due:
            w.flush()
        assert w.buffered < 7  # bounded in memory
    w.append({"t_s": 1.0})  # wrong keys: dropped, counted
    w.event(11.0, "swap", "new.onnx")
    w.close()
    t = read_log(path)
    assert t.num_rows == 20 and w.dropped == 1
    assert t.column("tick").to_pylist() == list(range(20))
    assert log_metadata(path)["policy_sha256"] == "abc"
    import pyarrow.parquet as pq

    assert pq.ParquetFile(path).num_row_groups == 3
    assert pq.read_table(events_path(path)).column("kind").to_pylist() == ["swap"]
    with pytest.raises(ValueError, match="not"):
        read_log(events_path(path))


def test_flight_log_staggered_groups_written_off_the_caller(tmp_path):
    """first_group_rows staggers the first flush; groups are written by the writer's thread,
    in order, and close() waits for all of them."""
    import pyarrow.parquet as pq

    core = _core(safety=ClampFilter())
    path = tmp_path / "d2.parquet"
    with pytest.raises(ValueError, match="first_group_rows"):
        FlightLogWriter(path, rows_per_group=7, first_group_rows=8)
    w = FlightLogWriter(path, rows_per_group=7, first_group_rows=3)
    for i in range(20):
        row = core.tick(L.TickInputs(10.0 + 0.1 * i, OWN, 0.0, (), PERSON)).row
        row.update(tick=i, tick_late_s=0.0, phase="track")
        w.append(row)
        assert w.due == (i in (2, 9, 16))
        if w.due:
            w.flush()
    assert w._thread is not None and w._thread.name == "aircap-flightlog"
    w.close()
    f = pq.ParquetFile(path)
    assert [f.metadata.row_group(g).num_rows for g in range(f.num_row_groups)] == [3, 7, 7, 3]
    assert read_log(path).column("tick").to_pylist() == list(range(20))
    assert w.rows_written == 20 and w.write_errors == 0 and w.dropped_backlog == 0


def test_sim_clock_follows_samples():
    c = SimClockCore(max_extrapolate_s=0.5)
    assert math.isnan(c.now(0.0))
    for i in range(50):  # simulator at 4x real time
        c.update(i * 0.4, i * 0.1)
    assert c.speed == pytest.approx(4.0, rel=1e-3)
    assert c.now(4.95) == pytest.approx(19.6 + 0.2, abs=1e-3)
    assert c.now(100.0) == pytest.approx(19.6 + 0.5)  # a paused simulator freezes it
    assert c.mono_wait_for(20.6, 4.9) > 0
    c.update(3.0, 5.0)  # backwards: rejected
    assert c.rejected == 1 and c.now(5.0) >= 19.6


def test_watchdog_core_trips_once_per_stall():
    w = WatchdogCore(0.5)
    assert not w.check(100.0)  # not started
    w.beat(0.0)
    assert not w.check(0.4)
    assert w.check(0.6) and not w.check(0.9)
    w.beat(1.0)
    assert not w.check(1.2) and w.check(1.6)
    assert w.trips == 2


@given(st.floats(-3.1, 3.1), st.floats(-1.4, 1.4), st.floats(-3.1, 3.1))
@settings(max_examples=60, deadline=None)
def test_fast_attitude_matches_reference(roll, pitch, yaw):
    from aircap.core.frames import (
        quaternion_from_rotation,
        rotation_enu_flu_to_ned_frd,
        rotation_from_euler,
    )
    from aircap.flight.mavwire import attitude_enu_from_q_ned, attitude_enu_from_q_ned_reference

    q = quaternion_from_rotation(rotation_enu_flu_to_ned_frd(rotation_from_euler(roll, pitch, yaw)))
    fast = attitude_enu_from_q_ned(q)
    ref = attitude_enu_from_q_ned_reference(q)
    for a, b in zip(fast, ref):
        assert math.cos(a - b) == pytest.approx(1.0, abs=1e-9)
    assert fast[1] == pytest.approx(pitch, abs=1e-6)
    assert math.cos(fast[2] - yaw) == pytest.approx(1.0, abs=1e-9)


def test_loop_keeps_the_policy_altitude_band():
    core = L.FlightLoop(1, ObservationSpec(1), ActionSpec(), FakePolicy((0.0, 0.0, 1.0, 0.0)),
                        None, None, None, altitude_band_m=(5.0, 8.0))
    hi = DroneState(10.0, 1, (0.0, 0.0, 7.9))
    out = core.tick(L.TickInputs(10.0, hi, 0.0, (), PERSON))
    assert out.command.velocity_heading_m_s[2] == pytest.approx(0.1)  # slows at the top
    above = DroneState(10.0, 1, (0.0, 0.0, 9.0))
    out = core.tick(L.TickInputs(10.0, above, 0.0, (), PERSON))
    assert out.command.velocity_heading_m_s[2] == pytest.approx(-1.0)  # comes back down
    mid = DroneState(10.0, 1, (0.0, 0.0, 6.0))
    assert core.tick(L.TickInputs(10.0, mid, 0.0, (), PERSON)).command.velocity_heading_m_s[2] == 1.0
    assert core.counters.altitude_band == 2


def test_loop_is_deterministic():
    rows = []
    for _ in range(2):
        core = _core(safety=ClampFilter(), failsafe=FakeFailsafe())
        rng = np.random.default_rng(7)
        out = []
        for i in range(30):
            p = tuple(rng.normal(0, 5, 3))
            own = DroneState(10.0 + i, 1, (p[0], p[1], 6.0), yaw_rad=float(rng.uniform(-3, 3)))
            out.append(core.tick(L.TickInputs(10.0 + i, own, 0.0, (), PERSON)).row)
        rows.append(out)
    assert rows[0] == rows[1]


def test_sim_clock_sleep_yields_before_start():
    import asyncio
    import time as _t

    from aircap.flight.clock import SimClock

    async def main():
        c = SimClock()
        ticks = 0

        async def other():
            nonlocal ticks
            for _ in range(5):
                ticks += 1
                await asyncio.sleep(0)

        task = asyncio.create_task(other())
        t0 = _t.monotonic()
        for _ in range(3):
            await c.sleep_until(c.now() + 0.1)  # NaN before any sample: must still wait
        await task
        return _t.monotonic() - t0, ticks

    dt, ticks = asyncio.run(main())
    assert ticks == 5 and dt >= 0.1


def test_config_safety_tables():
    cfg = config_from_dict({"drone": {}, "safety": {"fence_margin_m": 1.5},
                            "failsafe": {"link_land_s": 5.0}})
    assert cfg.safety_config().fence_margin_m == 1.5
    assert cfg.safety_config().tick_s == pytest.approx(0.1)
    assert cfg.failsafe_config().link_land_s == 5.0
    with pytest.raises(ValueError, match=r"\[safety\].*fence_margn_m"):
        config_from_dict({"drone": {}, "safety": {"fence_margn_m": 1.5}})


def test_mavsdk_edge_conversion():
    from aircap.flight.mavsdk_link import command_to_body_frd

    # forward 1, left 2, up 0.5, turning left (CCW) 0.1 rad/s -> FRD and CW deg/s
    f, r, d, yd = command_to_body_frd(VelocityCommand(0.0, (1.0, 2.0, 0.5), 0.1))
    assert (f, r, d) == (1.0, -2.0, -0.5)
    assert yd == pytest.approx(-math.degrees(0.1))


def test_person_lost_holds_and_searches_and_the_hold_is_filtered():
    """Real failsafe machine and safety filter: with the person gone the drone holds and
    turns to search; a teammate closing in still gets the hold pushed away from it."""
    from aircap.safety import FailsafeInputs, FailsafeMachine, SafetyConfig, SafetyFilter

    fsm = FailsafeMachine()
    core = L.FlightLoop(1, ObservationSpec(2), ActionSpec(), FakePolicy(),
                        SafetyFilter(SafetyConfig(), None), fsm, FailsafeInputs)
    mate = DroneState(0.0, 2, (0.9, 0.0, 6.0), velocity_enu_m_s=(-1.0, 0.0, 0.0))
    own = DroneState(0.0, 1, (0.0, 0.0, 6.0), velocity_enu_m_s=(0.0, 0.0, 0.0), yaw_rad=0.0)
    now = 0.0
    out = core.tick(L.TickInputs(now, own, 0.05, ((mate, 0.0),), PersonEstimate(0.0, (8.0, 0, 1)),
                                 0.9))
    for _ in range(60):  # then 6 s without a person
        now += 0.1
        own = DroneState(now, 1, own.position_enu_m, yaw_rad=0.0)
        mate = DroneState(now, 2, (0.9, 0.0, 6.0), velocity_enu_m_s=(-1.0, 0.0, 0.0))
        out = core.tick(L.TickInputs(now, own, 0.05, ((mate, 0.0),), None, 0.9))
    assert out.failsafe == L.HOLD
    assert fsm.searching
    assert out.command.yaw_rate_rad_s == pytest.approx(fsm.cfg.search_yaw_rate_rad_s)
    # The filtered hold moves away from the teammate 0.9 m ahead (inside the 1 m minimum).
    assert out.command.velocity_heading_m_s[0] < 0.0
    assert "hold and search" in out.row["reasons"]


@settings(max_examples=200, deadline=None)
@given(st.floats(-80.0, 80.0), st.floats(-179.0, 179.0), st.floats(-400.0, 4000.0),
       st.floats(-3000.0, 3000.0), st.floats(-3000.0, 3000.0), st.floats(-100.0, 500.0))
def test_geodetic_to_enu_matches_pymap3d(lat0, lon0, alt0, e, n, u):
    """The link's exact converter against pymap3d, for points up to 3 km from the origin."""
    import pymap3d

    from aircap.flight.mavsdk_link import GeodeticToEnu

    lat, lon, alt = pymap3d.enu2geodetic(e, n, u, lat0, lon0, alt0)
    got = GeodeticToEnu(lat0, lon0, alt0)(float(lat), float(lon), float(alt))
    ref = pymap3d.geodetic2enu(lat, lon, alt, lat0, lon0, alt0)
    assert np.allclose(got, [float(x) for x in ref], atol=1e-6, rtol=0)
    assert np.allclose(got, [e, n, u], atol=1e-5, rtol=0)


@pytest.mark.parametrize("team", [1, 3])
def test_begin_batch_equals_one_drone_at_a_time(team):
    """The app's vectorised observation build gives every drone the row (and the reasons and
    counters) its own begin() gives, drones without a valid state or teammates included."""
    rng = np.random.default_rng(7)
    spec = ObservationSpec(team)
    states = [DroneState(10.0, i + 1, tuple(rng.uniform(-20, 20, 3)), yaw_rad=rng.uniform(-3, 3))
              for i in range(6)]
    states[2] = DroneState(10.0, 3, (math.nan, 0.0, 6.0))  # no valid own state
    person = PersonEstimate(10.0, (1.0, 2.0, 1.0), (0.5, -0.2, 0.0), yaw_rad=0.3)
    inps = []
    for i, own in enumerate(states):
        mates = tuple((s, 0.1) for s in states if s is not own)
        if i == 4:
            mates = mates[:1]  # too few teammates for team = 3
        inps.append(L.TickInputs(10.0, own, 0.0, mates, None if i == 5 else person))
    single = [_core(spec=spec) for _ in states]
    batch = [_core(spec=spec) for _ in states]
    one = [c.begin(inp) for c, inp in zip(single, inps)]
    many = L.begin_batch(batch, inps)
    for (o1, r1), (o2, r2), c1, c2 in zip(one, many, single, batch):
        assert r1 == r2 and c1.counters == c2.counters
        assert (o1 is None) == (o2 is None)
        if o1 is not None:
            assert o2.shape == (1, spec.dim) and np.array_equal(o1, o2)
    assert sum(o is not None for o, _ in many) == (3 if team == 3 else 4)


class _FakeTelemetry:
    """MAVSDK's synchronous getters: the newest sample of each message, NaN before any."""

    def __init__(self):
        from types import SimpleNamespace as NS

        self.NS = NS
        self.pos = NS(latitude_deg=math.nan, longitude_deg=math.nan, absolute_altitude_m=math.nan)
        self.vel = NS(north_m_s=0.0, east_m_s=0.0, down_m_s=0.0)
        self.q = NS(w=math.nan, x=math.nan, y=math.nan, z=math.nan, timestamp_us=0)
        self.calls = 0

    def position(self):
        self.calls += 1
        return self.pos

    def velocity_ned(self):
        return self.vel

    def attitude_quaternion(self):
        return self.q

    def armed(self):
        return True

    def in_air(self):
        return True

    def battery(self):
        return self.NS(remaining_percent=80.0)

    def health(self):
        return None

    def flight_mode(self):
        return "OFFBOARD"


def test_mavsdk_link_polls_latest_samples_and_ages_a_frozen_link():
    """No stream: the pose is read from MAVSDK's latest values; the link is heard only when a
    sample changed, so a link whose values stop changing ages out."""
    pytest.importorskip("pymap3d")
    import pymap3d

    from aircap.flight.mavsdk_link import MavsdkLink

    class Clock:
        is_sim = False
        t = 100.0

        def now(self):
            return self.t

    clock = Clock()
    fl = FlightConfig()
    link = MavsdkLink(DroneConfig(1, "px4", url="udpin://127.0.0.1:1"), fl, clock)
    tel = link._tel = _FakeTelemetry()
    assert link.state() is None and link.link_age(clock.t) == math.inf  # no fix yet
    lat, lon, alt = pymap3d.enu2geodetic(3.0, -4.0, 6.0, *fl.origin_lla)
    tel.pos = tel.NS(latitude_deg=float(lat), longitude_deg=float(lon), absolute_altitude_m=float(alt))
    tel.q = tel.NS(w=1.0, x=0.0, y=0.0, z=0.0, timestamp_us=1000)
    tel.vel = tel.NS(north_m_s=1.0, east_m_s=2.0, down_m_s=-0.5)
    link._polled_mono = -math.inf
    s = link.state()
    assert s.position_enu_m == pytest.approx((3.0, -4.0, 6.0), abs=1e-6)
    assert s.velocity_enu_m_s == pytest.approx((2.0, 1.0, 0.5))
    assert s.yaw_rad == pytest.approx(math.pi / 2)  # NED yaw 0 (north) is ENU yaw +90 deg
    assert link.link_age(clock.t) == 0.0
    clock.t = 101.5  # the same sample again: not heard
    link._polled_mono = -math.inf
    assert link.link_age(clock.t) == pytest.approx(1.5)
    tel.q = tel.NS(w=1.0, x=0.0, y=0.0, z=0.0, timestamp_us=2000)  # a new message
    link._polled_mono = -math.inf
    assert link.link_age(clock.t) == 0.0
    n = tel.calls
    link.state(), link.state(), link.link_age(clock.t)  # within POLL_MIN_S: one read
    assert tel.calls - n <= 1
    link._poll_status()
    assert link.armed and link.in_air and link.battery_remaining == pytest.approx(0.8)
    assert link.vehicle_mode == "OFFBOARD"


def test_mavsdk_link_sender_thread_latest_wins_and_counts_slow_calls():
    import threading

    pytest.importorskip("mavsdk")
    from aircap.flight.mavsdk_link import MavsdkLink

    class Offboard:
        def __init__(self):
            self.sent = []
            self.gate = threading.Event()
            self.gate.set()

        def set_velocity_body(self, v):
            self.gate.wait(5.0)
            self.sent.append((v.forward_m_s, v.right_m_s, v.down_m_s, v.yawspeed_deg_s))

    class Clock:
        is_sim = False

        def now(self):
            return 0.0

    link = MavsdkLink(DroneConfig(1, "px4", url="udpin://127.0.0.1:1"),
                      FlightConfig(setpoint_timeout_s=0.05), Clock())
    off = link._off = Offboard()
    link.mode = "offboard"
    link._sender_thread = threading.Thread(target=link._send_loop, daemon=True)
    link._sender_thread.start()
    try:
        link.set_command(VelocityCommand(0.0, (1.0, 2.0, 0.5), 0.1))
        for _ in range(200):
            if off.sent:
                break
            time.sleep(0.01)
        assert off.sent == [pytest.approx((1.0, -2.0, -0.5, -math.degrees(0.1)))]
        off.gate.clear()  # the next call hangs: later commands wait, the newest wins
        link.set_command(VelocityCommand(0.1, (0.3, 0.0, 0.0), 0.0))
        for _ in range(500):  # until the sender is inside the (hanging) call
            if not math.isnan(link._send_t0):
                break
            time.sleep(0.01)
        time.sleep(0.1)
        link.set_command(VelocityCommand(0.2, (0.4, 0.0, 0.0), 0.0))
        link.set_command(VelocityCommand(0.3, (0.5, 0.0, 0.0), 0.0))
        assert link.setpoint_timeouts == 2
        off.gate.set()
        for _ in range(200):
            if len(off.sent) >= 3:
                break
            time.sleep(0.01)
        assert [s[0] for s in off.sent] == pytest.approx([1.0, 0.3, 0.5])
        assert link.setpoints_sent == 3 and len(link.send_latency_s) == 3
    finally:
        link._closing = True
        link._cmd_wake.set()
        link._sender_thread.join(2.0)
    assert not link._sender_thread.is_alive()
