"""SITL speed work: the campaign configuration (telemetry, coarse kinematic ticks with
sub-steps), the fast paths added for speed (inlined kinematic sub-steps, poll with nothing
due, clean links without the fault heap, FOLLOW_TARGET framing) and ``aircap bench sitl``'s
campaign line. Every world here is seeded and bounded in simulated time."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav2

from aircap.sim_sitl import bench, cmd_sitl
from aircap.sim_sitl.feeds import FollowTargetFeed
from aircap.sim_sitl.kinematic import KinematicConfig, KinematicVehicle
from aircap.sim_sitl.px4 import CAMPAIGN_STREAM_RATES_HZ
from aircap.sim_sitl.vehicle_model import Setpoint, SetpointMode
from aircap.sim_sitl.world import SitlWorld, WorldConfig, campaign_config

M = mav2


def _decode(world_outbox, key=None):
    """(endpoint key, message) of every frame in the drained outbox (strict parsing)."""
    out = []
    for k, data, _addr in world_outbox:
        if key is not None and k != key:
            continue
        p = mav2.MAVLink(None)
        p.robust_parsing = False
        for m in p.parse_buffer(data) or []:
            out.append((k, m))
    return out


def _fly_up(w, alt_m=2.5, t_arm=1.0, until=10.0):
    w.step_until(t_arm)
    for core in w.px4:
        w.deliver(("px4", core.instance), bench._command(core.system_id, 400, 1.0),
                  ("127.0.0.1", 1))
    w.step_until(t_arm + 0.5)
    for core in w.px4:
        w.deliver(("px4", core.instance),
                  bench._command(core.system_id, 22, *([math.nan] * 6),
                                 float(w.origin.alt_m + alt_m)), ("127.0.0.1", 1))
    w.step_until(until)


def _campaign_world(n=2, **kw):
    return SitlWorld(campaign_config(cmd_sitl.default_vehicles(n, 0), **kw))


# -- configuration ----------------------------------------------------------------------------

def test_campaign_config_and_validation():
    cfg = campaign_config(cmd_sitl.default_vehicles(2, 0))
    assert (cfg.dynamics, cfg.effective_tick_hz, cfg.telemetry) == ("kinematic", 10.0, "campaign")
    assert cfg.kinematic_substep_s == 0.02 and cfg.mocap_hz == 0.0
    assert campaign_config(cfg.vehicles, mocap_hz=5.0).mocap_hz == 5.0  # overrides apply
    assert WorldConfig().telemetry == "px4" and WorldConfig().kinematic_substep_s == 0.0
    with pytest.raises(ValueError, match="telemetry"):
        WorldConfig(telemetry="fast")
    with pytest.raises(ValueError, match="kinematic_substep_s"):
        WorldConfig(kinematic_substep_s=0.5)
    with pytest.raises(ValueError, match="max_substep_s"):
        KinematicConfig(max_substep_s=-1.0)
    with pytest.raises(ValueError, match="max_substep_s"):
        KinematicConfig(max_substep_s=math.nan)


def test_cmd_sitl_campaign_flags():
    ns = argparse.Namespace(vehicles=2, tello=None, scenario=None, speed=0.0, duration=5.0,
                            dynamics=None, seed=None, person_seed=None, mocap=None,
                            telemetry=None, campaign=True)
    cfg, _ = cmd_sitl.build_world_config(ns)
    assert cfg == campaign_config(cfg.vehicles)
    ns.campaign, ns.telemetry = False, "campaign"
    cfg, _ = cmd_sitl.build_world_config(ns)
    assert cfg.telemetry == "campaign" and cfg.dynamics == "jsbsim"  # streams only
    ns.campaign, ns.dynamics = True, "jsbsim"
    with pytest.raises(ValueError, match="kinematic"):
        cmd_sitl.build_world_config(ns)


# -- campaign telemetry carries what MAVSDK / aircap fly need -----------------------------------

def test_campaign_telemetry_streams_and_rates():
    w = _campaign_world(2)
    _fly_up(w, until=8.0)
    w.drain_outbox()
    t0 = w.t
    w.step_until(t0 + 10.0)
    msgs = _decode(w.drain_outbox())
    want = dict(CAMPAIGN_STREAM_RATES_HZ)
    for inst in (0, 1):
        got = {}
        for k, m in msgs:
            if k == ("px4", inst):
                got.setdefault(m.get_type(), []).append(m)
        for name in ("HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE_QUATERNION", "ATTITUDE",
                     "SYSTEM_TIME", "EXTENDED_SYS_STATE", "SYS_STATUS", "BATTERY_STATUS",
                     "GPS_RAW_INT", "HOME_POSITION", "TIMESYNC"):
            n = len(got.get(name, []))
            assert abs(n - 10.0 * want[name]) <= 1, (inst, name, n)
        assert all(m.get_srcSystem() == inst + 1 for ms in got.values() for m in ms)
        # pose is the vehicle's: 2.5 m above home, armed, in the air
        gpi = got["GLOBAL_POSITION_INT"][-1]
        assert abs(gpi.relative_alt / 1000.0 - 2.5) < 0.05
        assert got["HEARTBEAT"][-1].base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert got["EXTENDED_SYS_STATE"][-1].landed_state == M.MAV_LANDED_STATE_IN_AIR
        q = got["ATTITUDE_QUATERNION"][-1]
        assert abs(q.q1 ** 2 + q.q2 ** 2 + q.q3 ** 2 + q.q4 ** 2 - 1.0) < 1e-5
        # the sim clock: time_boot_ms follows simulated time
        st = got["SYSTEM_TIME"][-1]
        assert abs(st.time_boot_ms / 1000.0 - w.t) <= 1.0
    # FOLLOW_TARGET goes to the flight app only, at 10 Hz; no mocap
    ft = [m for k, m in msgs if m.get_type() == "FOLLOW_TARGET"]
    assert abs(len(ft) - 100) <= 1 and all(k == ("gcs",) for k, m in msgs
                                           if m.get_type() == "FOLLOW_TARGET")
    assert not [m for _, m in msgs if m.get_type() == "ODOMETRY"]
    # the PX4-rate world sends ~7x more per vehicle
    assert sum(k == ("px4", 0) for k, _ in msgs) < 40 * 10


def test_campaign_client_can_ask_for_more():
    """SET_MESSAGE_INTERVAL still works (aircap fly asks its pose at 20 Hz)."""
    w = _campaign_world(1)
    _fly_up(w, until=6.0)
    m = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
    cmd = m.command_long_encode(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 50_000, 0, 0, 0, 0, 0)
    w.deliver(("px4", 0), cmd.pack(m), ("127.0.0.1", 1))
    w.step_until(w.t + 0.2)
    w.drain_outbox()
    t0 = w.t
    w.step_until(t0 + 5.0)
    n = sum(m.get_type() == "GLOBAL_POSITION_INT" for _, m in _decode(w.drain_outbox()))
    # the 10 Hz tick bounds what a stream can reach: every tick carries one
    assert n >= 49


def test_reply_between_streams_is_not_held_back():
    """poll's nothing-due fast path never delays a reply: a PING between two stream times is
    answered on the next tick."""
    w = _campaign_world(1)
    w.step_until(3.0)
    w.drain_outbox()
    m = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
    ping = m.ping_encode(123, 7, 0, 0)
    w.deliver(("px4", 0), ping.pack(m), ("127.0.0.1", 1))
    w.step()
    types = [mm.get_type() for _, mm in _decode(w.drain_outbox(), ("px4", 0))]
    assert "PING" in types


def test_campaign_world_is_deterministic():
    outs = []
    for _ in range(2):
        w = _campaign_world(2, seed=3, person_seed=4)
        _fly_up(w, until=12.0)
        outs.append([(k, d) for k, d, _ in w.drain_outbox()])
    assert outs[0] == outs[1] and len(outs[0]) > 100


# -- coarse ticks with sub-steps fly the fine trajectory ----------------------------------------

def _drive(model, dt, t_end, script):
    """Step a model to t_end with the set point script(t) (piecewise constant per 0.1 s)."""
    traj = []
    t = 0.0
    for _ in range(int(round(t_end / dt))):
        model.step(dt, script(t), True)
        t += dt
        s = model.state
        traj.append((t, s.position_enu_m, s.velocity_enu_m_s, s.yaw_rad))
    return traj


def _script(t):
    k = int(t * 10 + 1e-9)  # a new set point every 0.1 s (the policy's rate)
    if k < 30:
        return Setpoint(SetpointMode.POSITION, (0.0, 0.0, 3.0), 0.5)
    if k < 80:
        return Setpoint(SetpointMode.VELOCITY, velocity_enu_m_s=(2.0 * math.sin(0.3 * k),
                                                                 1.5, 0.3 * math.cos(0.2 * k)),
                        yaw_rate_rad_s=0.4 * math.sin(0.5 * k))
    if k < 110:
        return Setpoint(SetpointMode.POSITION, (6.0, -4.0, 2.0), -1.0)
    return Setpoint(SetpointMode.LAND)


@pytest.mark.parametrize("battery", [False, True])
def test_substeps_equal_fine_steps(battery):
    """step(0.1) in 0.02 s sub-steps == five step(0.02): the same arithmetic, including the
    inlined airborne path, so positions agree to float rounding."""
    from aircap.sim_sitl.faults import Battery, BatteryConfig

    fine = KinematicVehicle()
    coarse = KinematicVehicle(KinematicConfig(max_substep_s=0.02))
    for v in (fine, coarse):
        v.reset((0.0, 0.0, 0.0), 0.0)
        if battery:
            v.battery = Battery(BatteryConfig())
    a = _drive(fine, 0.02, 16.0, _script)[4::5]
    b = _drive(coarse, 0.1, 16.0, _script)
    assert len(a) == len(b) == 160
    for (ta, pa, va, ya), (tb, pb, vb, yb) in zip(a, b):
        assert abs(ta - tb) < 1e-9
        assert np.allclose(pa, pb, atol=1e-9) and np.allclose(va, vb, atol=1e-9)
        assert abs(math.remainder(ya - yb, 2 * math.pi)) < 1e-9
    assert b[-1][1][2] == 0.0 and b[40][1][2] > 2.5  # it flew, and landed at the end
    if battery:
        assert abs(fine.battery.remaining - coarse.battery.remaining) < 1e-9


def test_coarse_euler_without_substeps_stays_close():
    """The 10 Hz Euler step alone (no sub-steps) is first-order accurate: within 0.25 m of
    the 50 Hz trajectory on this flight (why the campaign keeps the sub-steps)."""
    fine = KinematicVehicle()
    coarse = KinematicVehicle()
    a = _drive(fine, 0.02, 16.0, _script)[4::5]
    b = _drive(coarse, 0.1, 16.0, _script)
    err = max(float(np.linalg.norm(np.subtract(pa, pb))) for (_, pa, _, _), (_, pb, _, _)
              in zip(a, b))
    assert 1e-6 < err < 0.25


def test_campaign_world_flies_the_fine_worlds_trajectory():
    """World level: 10 Hz ticks with 50 Hz sub-steps vs a 50 Hz world, same commands (arm,
    takeoff, offboard velocity), same person: the positions agree to float rounding (the
    set points change at 0.1 s tick boundaries in both). Without the autopilot's setpoint
    shaping (WorldConfig.response), which runs at the world's tick, not the model's."""
    def run(**kw):
        w = SitlWorld(WorldConfig(vehicles=cmd_sitl.default_vehicles(1, 0), dynamics="kinematic",
                                  telemetry="campaign", mocap_hz=0.0, response="none", **kw))
        _fly_up(w, until=8.0)
        m = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
        traj = []
        for k in range(60):  # 6 s of 10 Hz offboard velocity set points, then offboard on
            sp = m.set_position_target_local_ned_encode(
                int(w.t * 1000), 1, 1, M.MAV_FRAME_LOCAL_NED, 0b0000_1100_0111,
                0, 0, 0, 1.5 * math.cos(0.2 * k), 1.0, -0.2 * math.sin(0.3 * k),
                0, 0, 0, 0, 0.3)
            w.deliver(("px4", 0), sp.pack(m), ("127.0.0.1", 1))
            if k == 15:
                mode = m.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
                w.deliver(("px4", 0), mode.pack(m), ("127.0.0.1", 1))
            w.step_until(8.0 + 0.1 * (k + 1))
            traj.append(w.px4[0].state.position_enu_m)
        return w, np.array(traj)

    w_fine, fine = run(tick_hz=50.0)
    w_coarse, coarse = run(tick_hz=10.0, kinematic_substep_s=0.02)
    assert w_coarse.px4[0].mode.name == "OFFBOARD" == w_fine.px4[0].mode.name
    assert float(np.abs(fine[-1] - fine[0]).max()) > 3.0  # it moved
    assert float(np.abs(fine - coarse).max()) < 1e-9


# -- fast paths keep the bytes ------------------------------------------------------------------

def test_follow_target_bytes_equal_pymavlink():
    feed = FollowTargetFeed(47.397742, 8.545594, 488.0)
    ref = mav2.MAVLink(None, srcSystem=250, srcComponent=190)
    rng = np.random.default_rng(5)
    for k in range(300):  # across the seq wrap
        p, v, yaw = rng.normal(0, 30, 3), rng.normal(0, 2, 3), float(rng.uniform(-4, 4))
        got = feed.follow_target(k * 0.1, p, v, yaw)
        dec = mav2.MAVLink(None)
        dec.robust_parsing = False
        m = dec.parse_char(got)
        msg = mav2.MAVLink_follow_target_message(
            m.timestamp, m.est_capabilities, m.lat, m.lon, m.alt, m.vel, m.acc, m.attitude_q,
            m.rates, m.position_cov, m.custom_state)
        assert msg.pack(ref) == got
        ref.seq = (ref.seq + 1) % 256
    assert got[4] == 299 % 256  # the sequence wrapped


def test_person_off_keeps_feeds_finite():
    w = SitlWorld(WorldConfig(dynamics="kinematic", person_hz=0.0, mocap_hz=10.0))
    w.step_until(2.0)
    pos, vel, _ = w.person_state()
    assert all(math.isfinite(x) for x in (*pos, *vel))
    types = {m.get_type() for _, m in _decode(w.drain_outbox())}
    assert {"FOLLOW_TARGET", "ODOMETRY"} <= types


def test_clean_link_counters_and_faulty_link_path():
    """Clean links bypass the fault heap but keep its counters; a lossy link still loses."""
    from aircap.sim_sitl.faults import LinkFaultConfig

    w = _campaign_world(1)
    w.step_until(5.0)
    sent = sum(1 for k, _, _ in w.drain_outbox() if k == ("px4", 0))
    c = w.stats()["links"]["px4/0"]["tx"]
    assert c["sent"] == c["delivered"] == sent > 0
    lossy = _campaign_world(1, link=LinkFaultConfig(loss_pct=50.0, latency_ms=30.0), seed=1)
    lossy.step_until(5.0)
    c = lossy.stats()["links"]["px4/0"]["tx"]
    assert 0 < c["lost"] < c["sent"] and c["delivered"] < c["sent"]


# -- the bench ----------------------------------------------------------------------------------

def test_bench_reports_campaign_line(capsys):
    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    args = p.parse_args(["--json", "--no-split", "--no-real", "--sim-seconds", "0.5",
                         "--cases", "2:kinematic,2:kinematic:campaign"])
    assert bench.run(args) == 0
    res = json.loads(capsys.readouterr().out)["results"]
    assert [(r["vehicles"], r["dynamics"], r["telemetry"]) for r in res] == \
        [(2, "kinematic", "px4"), (2, "kinematic", "campaign")]
    assert "CAMPAIGN" in res[1]["label"] and "CAMPAIGN" not in res[0]["label"]
    assert res[1]["sim_s"] == 5.0 and res[1]["tick_hz"] == 10.0
    assert all(r["realtime_factor"] > 0 and r["airborne"] == 2 for r in res)
    assert res[1]["datagrams_per_sim_s"] < res[0]["datagrams_per_sim_s"] / 4
    bad = p.parse_args(["--cases", "2:jsbsim:campaign"])
    assert bench.run(bad) == 2


def test_unrolled_mixer_equals_the_loop_over_mixer():
    """controller.mix is written out motor by motor for speed: the same numbers as the loop
    over MIXER it replaced (reference below), bit for bit."""
    from aircap.sim_sitl.controller import MIXER, MulticopterController, _clip

    c = MulticopterController()
    cfg = c.cfg

    def reference(collective, torque):
        tx, ty, tz = torque
        t = [collective + m[0] * tx + m[1] * ty + m[2] * tz for m in MIXER]
        hi = max(t) - cfg.max_thrust_units
        if hi > 0:
            t = [x - hi for x in t]
        lo = min(t)
        if lo < 0 and collective > 0.05:
            t = [x - lo for x in t]
        return [_clip(cfg.hover_throttle * math.sqrt(x), 0.0, 1.0) if x > 0 else 0.0
                for x in t]

    rng = np.random.default_rng(9)
    for col, *tq in rng.uniform([-1, -1, -1, -1], [7, 1, 1, 1], size=(3000, 4)).tolist():
        assert c.mix(col, tuple(tq)) == reference(col, tuple(tq))


@pytest.mark.parametrize("name", ["HOME_POSITION", "BATTERY_STATUS", "ATTITUDE_QUATERNION",
                                  "FOLLOW_TARGET"])
def test_fast_packer_bytes_with_arrays(name):
    """_FastPacker on messages with array fields (arguments in pymavlink's order, arrays
    placed by wire order) gives pymavlink's bytes, zero truncation and seq wrap included."""
    from aircap.sim_sitl.px4 import _FastPacker

    cls = getattr(M, f"MAVLink_{name.lower()}_message")
    packer = _FastPacker(cls)
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    types = dict(zip(cls.fieldnames, cls.fieldtypes))
    rng = np.random.default_rng(11)
    a = M.MAVLink(None, srcSystem=3, srcComponent=1)
    b = M.MAVLink(None, srcSystem=3, srcComponent=1)

    def one(ftype):
        if rng.random() < 0.3:
            return 0.0 if ftype == "float" else 0
        if ftype == "float":
            return float(np.float32(rng.normal() * 100))
        bits = min(63, int("".join(ch for ch in ftype if ch.isdigit())))
        lo, hi = (0, 2 ** bits) if ftype.startswith("u") else (-2 ** (bits - 1), 2 ** (bits - 1))
        return int(rng.integers(lo, hi))

    for _ in range(300):
        args = [[one(types[f]) for _ in range(lengths[f])] if lengths[f] else one(types[f])
                for f in cls.fieldnames]
        assert packer.pack(a, tuple(args)) == cls(*args).pack(b), name
        b.seq = (b.seq + 1) % 256


@pytest.mark.parametrize("dt", [0.1, 0.5, 1.0])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scalar_person_step_equals_the_reference(dt, seed):
    """The world's one-person stepper against aircap.task.person.PersonBatch.step: the same
    state after every step (goals drawn from the same random stream), walking, turning and
    standing phases included."""
    from aircap.sim_sitl.world import _step_one_person
    from aircap.task.person import PersonBatch, PersonConfig

    cfg = PersonConfig()
    ref = PersonBatch(cfg, 1, np.random.default_rng(seed))
    twin = PersonBatch(cfg, 1, np.random.default_rng(seed))
    for _ in range(int(600 / dt)):
        ref.step(dt)
        _step_one_person(twin, dt)
        for name in ("position", "velocity", "yaw", "goal", "speed", "gait_speed", "phase",
                     "stand_left_s", "time_s"):
            assert np.allclose(getattr(ref, name), getattr(twin, name), rtol=0, atol=1e-9), name
        assert int(ref.goals_reached[0]) == int(twin.goals_reached[0])
    assert ref.goals_reached[0] >= 5  # it walked to several goals
    _step_one_person(twin, math.nan)
    assert twin.dropped_steps == 1


# -- MAVSDK over loopback with campaign telemetry -----------------------------------------------

def test_mavsdk_flies_with_campaign_telemetry():
    """MAVSDK 4 (what aircap fly uses) gets everything it needs from the campaign streams:
    autopilot discovery, health (armable, global and home position ok), position, attitude
    quaternion, in_air, flight mode; arms, takes off and lands. Physics at 10 Hz with 50 Hz
    sub-steps, as campaign_config. Instance 175 (UDP 14715 / 14755) belongs to this test;
    every wait is bounded in wall time."""
    import asyncio

    mavsdk = pytest.importorskip("mavsdk")
    del mavsdk
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import FlightMode as MavsdkFlightMode
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    from aircap.sim_sitl.mav_udp import Px4UdpRunner
    from aircap.sim_sitl.px4 import Px4Config, Px4Vehicle

    inst = 175
    model = KinematicVehicle(KinematicConfig(max_substep_s=0.02))
    model.reset((0.0, 0.0, 0.0), 0.0)
    v = Px4Vehicle(inst, model, Px4Config(physics_dt_s=0.1,
                                          stream_rates_hz=CAMPAIGN_STREAM_RATES_HZ))

    async def call(coro, t=10.0):
        return await asyncio.wait_for(coro, t)

    async def until(getter, pred, tries=80):
        """MAVSDK's latest value, polled (bounded) until pred holds; returns the last."""
        x = None
        for _ in range(tries):
            x = await call(getter())
            if pred(x):
                break
            await asyncio.sleep(0.05)
        return x

    async def main():
        async with Px4UdpRunner([v], speed=2.0, tick_s=0.1) as runner:
            cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
            async with Mavsdk(cfg) as mv:
                await call(mv.add_any_connection(f"udpin://127.0.0.1:{14540 + inst}"))
                system = await call(mv.first_autopilot(8.0))
                assert system is not None
                tel, act = TelemetryAsync(system), ActionAsync(system)
                assert await until(tel.health_all_ok, bool, 100)
                pos = await until(tel.position, lambda p: abs(p.latitude_deg) > 1.0)
                assert abs(pos.latitude_deg - 47.397742) < 1e-4
                q = await until(tel.attitude_quaternion,
                                lambda q: abs(q.w ** 2 + q.x ** 2 + q.y ** 2 + q.z ** 2 - 1) < 1e-3)
                assert abs(q.w ** 2 + q.x ** 2 + q.y ** 2 + q.z ** 2 - 1.0) < 1e-3
                assert await call(tel.in_air()) is False
                await call(act.arm())
                await call(act.set_takeoff_altitude(3.0))
                await call(act.takeoff())
                assert await runner.wait_until(1e9, lambda: v.state.position_enu_m[2] > 2.7, 15.0)
                assert await until(tel.in_air, bool)  # EXTENDED_SYS_STATE at 2 Hz simulated
                assert await until(tel.flight_mode, lambda m: m == MavsdkFlightMode.HOLD) == \
                    MavsdkFlightMode.HOLD
                rel = await until(tel.position, lambda p: p.relative_altitude_m > 2.5)
                assert 2.5 < rel.relative_altitude_m < 3.5
                await call(act.land())
                assert await runner.wait_until(1e9, lambda: not v.armed, 20.0)

    asyncio.run(main())
    assert v.drops["internal_error"] == 0
