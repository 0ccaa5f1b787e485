"""The ArduCopter-like vehicle (sim_sitl.ardupilot): its pure core driven by a scripted
pymavlink ground station on a virtual clock, then the flight app flying it through MAVSDK 4
with ``vehicle = "ardupilot"`` over loopback (ports 3xxxx, private to this file)."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M
from test_sitl_px4_client import ScriptedGcs, square_fence

from aircap.sim_sitl.ardupilot import (
    ArduCopterConfig,
    ArduCopterVehicle,
    CopterMode,
    copter_base_mode,
)
from aircap.sim_sitl.kinematic import KinematicVehicle
from aircap.sim_sitl.px4 import GeoOrigin

ACCEPTED, FAILED = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_FAILED
EKF_S = 2.0  # the EKF's GPS delay in these tests (35 s by default)


def make_copter(spawn=(0.0, 0.0, 0.0), yaw=0.0, **cfg) -> ArduCopterVehicle:
    model = KinematicVehicle()
    model.reset(spawn, yaw)
    cfg.setdefault("ekf_gps_delay_s", EKF_S)
    return ArduCopterVehicle(0, model, ArduCopterConfig(**cfg))


def heartbeat(gcs):
    hb = gcs.last("HEARTBEAT")
    assert hb is not None
    return hb


def texts(gcs) -> list[str]:
    return [m.text for m in gcs.of_type("STATUSTEXT")]


def guided_airborne(gcs, alt=5.0):
    gcs.run(EKF_S + 0.1)
    assert gcs.set_mode(CopterMode.GUIDED) == ACCEPTED
    assert gcs.arm() == ACCEPTED
    assert gcs.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == ACCEPTED
    assert gcs.run_until(lambda: gcs.v.state.position_enu_m[2] > alt - 0.3, 20.0)
    gcs.run(1.0)


def ekf_reports(gcs) -> list:
    """EKF_STATUS_REPORT (ardupilotmega dialect) in what the vehicle sent."""
    from pymavlink.dialects.v20 import ardupilotmega as apm

    rx = apm.MAVLink(None)
    out = []
    for d in gcs.raw:
        out += [m for m in rx.parse_buffer(d) or [] if m.get_type() == "EKF_STATUS_REPORT"]
    return out


def param_set(gcs, name: str, value: float, ptype=M.MAV_PARAM_TYPE_INT8):
    gcs.tx.param_set_send(gcs.target, 1, name.encode(), float(value), ptype)
    gcs.run(0.05)


# ---------------------------------------------------------------------------- identity
def test_heartbeat_is_arducopter_and_only_heartbeat_streams_until_asked():
    gcs = ScriptedGcs(make_copter())
    gcs.run(3.0)
    hb = heartbeat(gcs)
    assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.custom_mode == CopterMode.STABILIZE == 0
    # stabilize + manual input + custom mode (GCS_MAVLINK_Copter::base_mode), not armed
    assert hb.base_mode == 16 | 64 | 1
    assert {m.get_type() for m in gcs.msgs} == {"HEARTBEAT"}
    assert 2 <= len(gcs.of_type("HEARTBEAT")) <= 4
    # MAVSDK's set_rate_position: SET_MESSAGE_INTERVAL(GLOBAL_POSITION_INT, 100 ms)
    assert (
        gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100_000)
        == ACCEPTED
    )
    gcs.run(2.0)
    assert 18 <= len(gcs.of_type("GLOBAL_POSITION_INT")) <= 21
    # the deprecated REQUEST_DATA_STREAM still works, by ArduCopter's stream groups
    gcs.tx.request_data_stream_send(gcs.target, 1, M.MAV_DATA_STREAM_EXTRA1, 5, 1)
    gcs.run(2.0)
    assert 8 <= len(gcs.of_type("ATTITUDE")) <= 11
    gcs.tx.request_data_stream_send(gcs.target, 1, M.MAV_DATA_STREAM_EXTRA1, 5, 0)  # stop
    gcs.run(0.1)
    n = len(gcs.of_type("ATTITUDE"))
    gcs.run(1.0)
    assert len(gcs.of_type("ATTITUDE")) == n
    av = None
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == ACCEPTED
    av = gcs.last("AUTOPILOT_VERSION")
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    assert not av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert av.flight_sw_version >> 24 == 4


def test_base_mode_guided_flag_follows_arducopter():
    assert copter_base_mode(CopterMode.GUIDED, True) == 16 | 64 | 1 | 8 | 128
    assert copter_base_mode(CopterMode.LOITER, False) & 8
    assert not copter_base_mode(CopterMode.STABILIZE, False) & 8
    assert not copter_base_mode(CopterMode.LAND, False) & 8


# ---------------------------------------------------------------------------- modes, arming
def test_mode_changes_by_number_and_position_modes_wait_for_the_ekf():
    gcs = ScriptedGcs(make_copter())
    gcs.run(0.5)
    # disarmed, real ArduCopter switches to any mode (the arming checks then refuse)
    assert gcs.set_mode(CopterMode.GUIDED) == ACCEPTED
    assert gcs.arm() == FAILED and "PreArm: EKF attitude is bad" in texts(gcs)
    gcs.run(0.8)  # past the attitude delay (0.6 x the GPS delay), before GPS
    assert gcs.arm() == FAILED and "PreArm: Need Position Estimate" in texts(gcs)
    assert gcs.set_mode(CopterMode.STABILIZE) == ACCEPTED
    assert gcs.arm() == ACCEPTED  # STABILIZE arms without a position, as the real one does
    assert gcs.set_mode(CopterMode.GUIDED) == FAILED  # armed: "requires position"
    assert any("requires position" in t for t in texts(gcs))
    assert gcs.set_mode(CopterMode.ALT_HOLD) == ACCEPTED  # a pilot mode, on the ground
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ACCEPTED and not gcs.v.armed
    gcs.run(EKF_S)
    for mode in (CopterMode.GUIDED, CopterMode.LOITER, CopterMode.BRAKE, CopterMode.LAND):
        assert gcs.set_mode(mode) == ACCEPTED
        gcs.run(1.1)
        assert heartbeat(gcs).custom_mode == mode
    assert gcs.set_mode(CopterMode.AUTO) == FAILED  # no missions in this SITL
    assert gcs.set_mode(99) == FAILED
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 0, CopterMode.GUIDED) == M.MAV_RESULT_UNSUPPORTED
    assert gcs.v.copter_mode is CopterMode.LAND


def test_arming_refused_until_the_ekf_uses_gps_then_accepted():
    gcs = ScriptedGcs(make_copter())
    assert (
        gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_SYS_STATUS, 200_000)
        == ACCEPTED
    )
    # MAVSDK's set_rate_health asks for SYS_STATUS and ArduPilot's EKF_STATUS_REPORT (193)
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 193, 200_000) == ACCEPTED
    gcs.run(0.5)
    prearm = M.MAV_SYS_STATUS_PREARM_CHECK
    assert not gcs.last("SYS_STATUS").onboard_control_sensors_health & prearm
    ekf = ekf_reports(gcs)
    assert ekf and not ekf[-1].flags & 16 and ekf[-1].flags & 128  # no absolute position
    assert gcs.set_mode(CopterMode.GUIDED) == ACCEPTED  # a position mode: needs the EKF
    gcs.run(0.8)
    assert gcs.arm() == FAILED  # ArduPilot answers a refused arm with FAILED
    assert "PreArm: Need Position Estimate" in texts(gcs)
    assert not gcs.v.armed
    gcs.run(EKF_S)
    assert gcs.last("SYS_STATUS").onboard_control_sensors_health & prearm  # MAVSDK is_armable
    assert ekf_reports(gcs)[-1].flags == 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512  # uses GPS
    assert gcs.set_mode(CopterMode.LAND) == ACCEPTED
    assert gcs.arm() == FAILED and "Arm: Mode not armable" in texts(gcs)
    assert gcs.set_mode(CopterMode.GUIDED) == ACCEPTED
    assert gcs.arm() == ACCEPTED and gcs.v.armed
    gcs.run(1.1)
    assert heartbeat(gcs).base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    # armed on the ground and never taking off: DISARM_DELAY (10 s) disarms it
    gcs.run(9.5)
    assert not gcs.v.armed


def test_takeoff_in_guided_only_then_holds_in_guided():
    gcs = ScriptedGcs(make_copter())
    gcs.run(EKF_S + 0.1)
    assert gcs.arm() == ACCEPTED  # armed in STABILIZE (the boot mode)
    # MAVSDK's takeoff_async_apm switches to GUIDED first: in STABILIZE it is refused
    assert gcs.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0) == FAILED
    assert gcs.set_mode(CopterMode.GUIDED) == ACCEPTED
    assert gcs.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0) == ACCEPTED  # param7 rel m
    assert gcs.run_until(lambda: gcs.v.state.position_enu_m[2] > 4.7, 20.0)
    gcs.run(3.0)
    p = gcs.v.state.position_enu_m
    assert abs(p[2] - 5.0) < 0.3 and math.hypot(p[0], p[1]) < 0.3
    assert gcs.v.copter_mode is CopterMode.GUIDED and gcs.v.armed
    assert gcs.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 8.0) == FAILED  # flying


# ---------------------------------------------------------------------------- guided
def test_guided_body_velocity_moves_in_the_right_enu_direction():
    # facing north (ENU yaw pi/2): body forward = north, body right = east
    gcs = ScriptedGcs(make_copter(yaw=math.pi / 2))
    guided_airborne(gcs)
    v = gcs.v
    p0 = np.array(v.state.position_enu_m)
    gcs.run(3.0, lambda: gcs.body_velocity(1.0, 0.0, 0.0))  # MAVSDK set_velocity_body
    p1 = np.array(v.state.position_enu_m)
    assert p1[1] - p0[1] > 2.0 and abs(p1[0] - p0[0]) < 0.3  # north
    gcs.run(3.0, lambda: gcs.body_velocity(0.0, 1.0, 0.0))
    p2 = np.array(v.state.position_enu_m)
    assert p2[0] - p1[0] > 2.0 and abs(p2[1] - p1[1]) < 0.5  # east
    gcs.run(2.0, lambda: gcs.body_velocity(0.0, 0.0, -0.5))  # down -0.5 = up
    assert v.state.position_enu_m[2] - p2[2] > 0.6
    yaw0 = v.state.yaw_rad
    gcs.run(1.0, lambda: gcs.body_velocity(0.0, 0.0, 0.0, 0.5))  # yaw_rate 0.5 rad/s clockwise
    assert v.state.yaw_rad < yaw0 - 0.3  # ENU yaw is counter-clockwise
    # LOCAL_NED velocity: north 1 m/s
    p3 = np.array(v.state.position_enu_m)
    gcs.run(2.0, lambda: gcs.ned_velocity(1.0, 0.0, 0.0))
    assert v.state.position_enu_m[1] - p3[1] > 1.2
    assert v.drops.get("not_guided", 0) == 0


def test_guided_position_targets_in_local_offset_and_body_frames():
    gcs = ScriptedGcs(make_copter(yaw=math.pi / 2))  # facing north
    guided_airborne(gcs)
    v = gcs.v
    pos_only = 56 | 448 | 1024 | 2048  # ignore velocity, acceleration, yaw, yaw rate

    def target(frame, x, y, z, wait=8.0):
        gcs.tx.set_position_target_local_ned_send(
            0, gcs.target, 1, frame, pos_only, x, y, z, 0, 0, 0, 0, 0, 0, 0, 0
        )
        gcs.run(wait)
        return np.array(v.state.position_enu_m)

    # BODY_OFFSET_NED: 3 m forward (north here), 2 m right (east), 1 m up, from where it is
    p0 = np.array(v.state.position_enu_m)
    p1 = target(M.MAV_FRAME_BODY_OFFSET_NED, 3.0, 2.0, -1.0)
    assert np.allclose(p1 - p0, (2.0, 3.0, 1.0), atol=0.3)
    # LOCAL_OFFSET_NED: 2 m north of where it is now
    p2 = target(M.MAV_FRAME_LOCAL_OFFSET_NED, 2.0, 0.0, 0.0)
    assert np.allclose(p2 - p1, (0.0, 2.0, 0.0), atol=0.3)
    # LOCAL_NED: about the EKF origin (the spawn point), z above home
    p3 = target(M.MAV_FRAME_LOCAL_NED, -1.0, 4.0, -5.0)
    assert np.allclose(p3, (4.0, -1.0, 5.0), atol=0.3)
    # position targets never time out (GUID_TIMEOUT is for velocity)
    gcs.run(5.0)
    assert np.allclose(v.state.position_enu_m, (4.0, -1.0, 5.0), atol=0.3)
    assert v.stats.get("guided_timeouts", 0) == 0


def test_setpoints_outside_guided_are_ignored_and_a_bad_frame_stops_guided():
    gcs = ScriptedGcs(make_copter())
    guided_airborne(gcs)
    v = gcs.v
    assert gcs.set_mode(CopterMode.LOITER) == ACCEPTED
    p0 = np.array(v.state.position_enu_m)
    gcs.run(2.0, lambda: gcs.body_velocity(2.0, 0.0, 0.0))
    assert np.linalg.norm(np.array(v.state.position_enu_m) - p0) < 0.2
    assert v.drops["not_guided"] > 100
    assert gcs.set_mode(CopterMode.GUIDED) == ACCEPTED
    gcs.run(1.0, lambda: gcs.body_velocity(2.0, 0.0, 0.0))
    assert v.state.velocity_enu_m_s[0] > 1.0
    # MAV_FRAME_GLOBAL_INT is not a frame ArduCopter takes here: GUIDED stops and holds
    gcs.tx.set_position_target_local_ned_send(
        0, gcs.target, 1, M.MAV_FRAME_GLOBAL_INT, 1479, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 0
    )
    gcs.run(3.0)
    assert abs(v.state.velocity_enu_m_s[0]) < 0.1 and v.drops["unsupported_frame"] == 1
    assert v.copter_mode is CopterMode.GUIDED


def test_guided_velocity_times_out_after_guid_timeout_and_stops():
    gcs = ScriptedGcs(make_copter())
    guided_airborne(gcs)
    v = gcs.v
    gcs.run(1.0, lambda: gcs.body_velocity(1.0, 0.0, 0.0))
    t_last = gcs.t
    gcs.run(2.5)  # no new command for 2.5 s: still flying the last one
    assert v.state.velocity_enu_m_s[0] > 0.8
    gcs.run(2.5)  # past GUID_TIMEOUT (3 s): velocity target zero, stopped, still GUIDED
    assert abs(v.state.velocity_enu_m_s[0]) < 0.05
    x = v.state.position_enu_m[0]
    gcs.run(2.0)
    assert abs(v.state.position_enu_m[0] - x) < 0.05
    assert v.copter_mode is CopterMode.GUIDED and v.armed and v.stats["guided_timeouts"] == 1
    assert gcs.t - t_last > 3.0
    # a steady stream never times out
    gcs.run(6.0, lambda: gcs.body_velocity(1.0, 0.0, 0.0))
    assert v.state.velocity_enu_m_s[0] > 0.8


# ---------------------------------------------------------------------------- fence, land
@pytest.mark.parametrize(
    "action,mode", [(1, CopterMode.RTL), (2, CopterMode.LAND), (4, CopterMode.BRAKE)]
)
def test_fence_uploaded_by_mission_protocol_enforced_when_enabled(action, mode):
    gcs = ScriptedGcs(make_copter())
    v = gcs.v
    assert gcs.upload_fence(square_fence(GeoOrigin(), 10.0)) == M.MAV_MISSION_ACCEPTED
    assert len(v.fence) == 1
    if action != 1:  # FENCE_ACTION's default is 1 (RTL or Land)
        param_set(gcs, "FENCE_ACTION", action)
    guided_airborne(gcs)
    # FENCE_ENABLE defaults to 0: the stored fence is not enforced
    gcs.run(3.0, lambda: gcs.ned_velocity(0.0, 5.0, 0.0))
    assert v.state.position_enu_m[0] > 11.0 and v.copter_mode is CopterMode.GUIDED
    assert v.stats.get("geofence_breaches", 0) == 0
    gcs.run(4.0, lambda: gcs.ned_velocity(0.0, -5.0, 0.0))  # back inside
    param_set(gcs, "FENCE_ENABLE", 1)
    assert v.params["FENCE_ENABLE"] == 1.0
    gcs.run(4.0, lambda: gcs.ned_velocity(0.0, 5.0, 0.0))
    assert v.stats["geofence_breaches"] == 1 and v.copter_mode is mode
    assert any("Fence breach" in t for t in texts(gcs))
    gcs.run(1.1)
    assert heartbeat(gcs).custom_mode == mode


def test_land_descends_disarms_and_stays_in_land():
    gcs = ScriptedGcs(make_copter())
    guided_airborne(gcs, alt=3.0)
    v = gcs.v
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == FAILED  # in the air
    assert gcs.command(M.MAV_CMD_NAV_LAND) == ACCEPTED  # MAVSDK land(): NAV_LAND
    assert v.copter_mode is CopterMode.LAND
    assert gcs.run_until(lambda: not v.armed, 30.0)
    assert v.state.on_ground and v.copter_mode is CopterMode.LAND  # the mode stays
    assert any("Disarming" in t for t in texts(gcs))
    assert gcs.arm() == FAILED  # LAND does not allow arming (MAVSDK switches to LOITER first)


def test_rtl_climbs_to_rtl_alt_returns_and_lands():
    gcs = ScriptedGcs(make_copter(params=(("RTL_ALT", 800),)))  # cm
    guided_airborne(gcs, alt=4.0)
    v = gcs.v
    gcs.run(4.0, lambda: gcs.ned_velocity(2.0, 0.0, 0.0))
    assert gcs.set_mode(CopterMode.RTL) == ACCEPTED
    top = [0.0]
    assert gcs.run_until(
        lambda: not v.armed,
        60.0,
        lambda: top.__setitem__(0, max(top[0], v.state.position_enu_m[2])),
    )
    assert top[0] > 7.5
    assert math.hypot(*v.state.position_enu_m[:2]) < 1.5


# ---------------------------------------------------------------------------- parameters
def test_parameters_are_c_cast_with_arducopter_types():
    gcs = ScriptedGcs(make_copter())
    gcs.tx.param_request_read_send(gcs.target, 1, b"FENCE_ENABLE", -1)
    gcs.run(0.05)
    pv = gcs.last("PARAM_VALUE")
    assert pv.param_id == "FENCE_ENABLE" and pv.param_type == M.MAV_PARAM_TYPE_INT8
    assert pv.param_value == 0.0
    param_set(gcs, "RTL_ALT", 2500, M.MAV_PARAM_TYPE_INT32)  # a cast, not bytewise
    pv = gcs.last("PARAM_VALUE")
    assert pv.param_id == "RTL_ALT" and pv.param_value == 2500.0
    assert gcs.v.params["RTL_ALT"] == 2500.0
    gcs.tx.param_request_read_send(gcs.target, 1, b"GUID_TIMEOUT", -1)
    gcs.run(0.05)
    pv = gcs.last("PARAM_VALUE")
    assert pv.param_type == M.MAV_PARAM_TYPE_REAL32 and pv.param_value == pytest.approx(3.0)
    param_set(gcs, "FENCE_ACTION", 9)  # out of range: refused, the old value echoed
    assert gcs.last("PARAM_VALUE").param_value == 1.0
    n0 = len(gcs.of_type("PARAM_VALUE"))
    gcs.tx.param_request_list_send(gcs.target, 1)
    gcs.run(0.1)
    listed = gcs.of_type("PARAM_VALUE")[n0:]
    assert len(listed) == listed[0].param_count >= 10
    assert {"FENCE_ENABLE", "FENCE_ACTION", "GUID_TIMEOUT", "RTL_ALT"} <= {
        p.param_id for p in listed
    }


def test_random_datagrams_never_crash_the_copter_core():
    rng = np.random.default_rng(7)
    gcs = ScriptedGcs(make_copter())
    v = gcs.v
    for k in range(3000):
        n = int(rng.integers(1, 120))
        data = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        if k % 3 == 0:
            data[0] = 0xFD
        v.receive(bytes(data), gcs.t)
        if k % 100 == 0:
            gcs.run(0.02)
    gcs.run(0.5)
    assert v.drops.get("internal_error", 0) == 0, v.last_internal_error
    assert heartbeat(gcs).autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA


# ---------------------------------------------------------------------------- the app, SITL
def _app_world(tmp_path, base: int, duration_s: float, end: str = "land", params=()):
    """An ArduCopter-like SITL world and a FlightApp config flying it with MAVSDK."""
    from test_flight_sitl import FENCE, hover_policy

    from aircap.core.camera import FIREFLY
    from aircap.flight.config import AppConfig, DroneConfig, FeedConfig, FlightConfig
    from aircap.sim_sitl.world import SitlWorld, VehicleSpec, WorldConfig

    world = SitlWorld(
        WorldConfig(
            vehicles=(VehicleSpec("px4", (8.0, 0.0, 0.0), yaw_rad=math.pi),),
            autopilot="ardupilot",
            ekf_gps_delay_s=4.0,
            ardupilot_params=params,
            dynamics="kinematic",
            mav_client_base_port=base,
            mav_local_base_port=base + 40,
            mocap_addr=("127.0.0.1", base + 60),
            follow_target_addrs=(("127.0.0.1", base + 61),),
            follow_target_on_vehicle_links=False,
        )
    )
    # 1.5 m/s (0.3 of the 5 m/s limit) to the left of a drone facing west: south, -y in ENU
    pol = hover_policy(tmp_path / "left.onnx", camera=FIREFLY, action=(0.0, 0.3, 0.0, 0.0))
    drone = DroneConfig(
        1, "ardupilot", url=f"udpin://127.0.0.1:{base}", log=str(tmp_path / "d1.parquet")
    )
    cfg = AppConfig(
        drones=(drone,),
        flight=FlightConfig(
            policy=str(pol),
            fence=FENCE,
            duration_s=duration_s,
            clock="sim",
            log_dir=str(tmp_path),
            altitude_m=6.0,
            control_socket=str(tmp_path / "s" / "p.sock"),
            takeoff_timeout_s=30.0,
            land_timeout_s=30.0,
            arm_timeout_s=30.0,
            end=end,
        ),
        follow_target=FeedConfig(bind=f"127.0.0.1:{base + 61}"),
    )
    return world, cfg


def _fly_app(world, cfg, timeout_s: float = 50.0) -> int:
    from aircap.flight.app import FlightApp
    from aircap.sim_sitl.cmd_sitl import serve

    async def main():
        stop = asyncio.Event()
        sim = asyncio.create_task(serve(world, speed=2.0, stop=stop))
        app = FlightApp(cfg, say=lambda s: None)
        try:
            return await asyncio.wait_for(app.run(), timeout_s)
        finally:
            stop.set()
            await asyncio.wait_for(sim, 10)

    return asyncio.run(main())


@pytest.mark.sitl
def test_app_flies_the_arducopter_like_vehicle_through_mavsdk(tmp_path):
    """``aircap fly`` (FlightApp in process) with ``vehicle = "ardupilot"``: MAVSDK connects,
    the app asks for its telemetry, uploads and enables the fence, retries the arm until the
    EKF uses GPS, takes off in GUIDED, tracks with body velocity and lands (LAND disarms)."""
    from aircap.flight import exitcodes as X
    from aircap.flight.flightlog import read_events, read_log

    world, cfg = _app_world(tmp_path, 31540, duration_s=6.0)
    v = world.px4[0]
    assert isinstance(v, ArduCopterVehicle)
    t0 = time.monotonic()
    code = _fly_app(world, cfg)
    wall = time.monotonic() - t0
    ev = read_events(tmp_path / "d1.parquet").to_pydict()
    assert code == X.OK, list(zip(ev["kind"], ev["detail"], strict=True))
    k = ev["kind"]
    assert {"fence_uploaded", "arm", "takeoff", "tracking", "land", "landed"} <= set(k)
    assert k.index("tracking") < k.index("land") < k.index("landed")
    # the arm was refused while the EKF had no GPS (it arms in GUIDED, never in STABILIZE,
    # which real ArduCopter arms without a position), then accepted
    armed_at = min(t for t, x in v.events if x == "Arming motors")
    assert armed_at >= 4.0  # the EKF's GPS delay in _app_world
    assert any(x.startswith("PreArm:") for t, x in v.events if t < armed_at)
    # MAVSDK's offboard is GUIDED (mode 4) for ArduPilot; land() is MAV_CMD_NAV_LAND
    assert v.stats["set_mode.GUIDED"] >= 1 and v.stats.get("set_mode.LAND", 0) == 0
    # telemetry flowed only because the app asked for it
    assert v.stats["tx.GLOBAL_POSITION_INT"] > 0 and v.stats["tx.ATTITUDE_QUATERNION"] > 0
    # the fence reached the autopilot by the mission protocol and was enabled
    assert v.stats["rx.MISSION_ITEM_INT"] > 0 and len(v.fence) >= 1
    assert v.params["FENCE_ENABLE"] == 1.0
    # GUIDED body velocity: the drone went south, not east or west, at the full takeoff height
    t = read_log(tmp_path / "d1.parquet").to_pydict()
    assert len(t["t_s"]) >= 25
    e, n, u = (np.array(t[c]) for c in ("pos_e_m", "pos_n_m", "pos_u_m"))
    assert n[-1] - n[0] < -4.0 and abs(e[-1] - e[0]) < 1.0
    assert u.min() > 5.7  # the climb finished before the setpoint stream (GUIDED takeoff)
    assert v.stats["offboard_setpoints"] > 30
    assert not v.armed and v.copter_mode is CopterMode.LAND and v.state.on_ground
    assert wall < 60.0


@pytest.mark.sitl
def test_app_arms_an_arducopter_left_in_land(tmp_path):
    """A vehicle still in LAND from an earlier flight, its EKF not ready yet. MAVSDK 4.1's
    arm() would switch to its Hold (BRAKE on a copter, which cannot arm) and, the switch
    refused, abort the process (std::future_error); the app arms it through GUIDED, flies,
    and returns (RTL to RTL_ALT, back home, land, disarm)."""
    from aircap.flight import exitcodes as X
    from aircap.flight.flightlog import read_events

    # ending with a return: MAVSDK's return_to_launch() is ArduCopter's RTL (mode 6)
    world, cfg = _app_world(
        tmp_path, 33540, duration_s=2.0, end="return", params=(("RTL_ALT", 700),)
    )
    v = world.px4[0]
    assert v._set_copter_mode(CopterMode.LAND, 0.0) == ACCEPTED
    code = _fly_app(world, cfg)
    ev = read_events(tmp_path / "d1.parquet").to_pydict()
    assert code == X.OK, list(zip(ev["kind"], ev["detail"], strict=True))
    assert {"arm", "takeoff", "tracking", "landed"} <= set(ev["kind"])
    # GUIDED is taken while disarmed (as the real one does); the arm in it is refused until
    # the EKF uses GPS, and retried
    assert any("Need Position Estimate" in t or "EKF attitude" in t for _, t in v.events)
    assert min(t for t, x in v.events if x == "Arming motors") >= 4.0
    assert v.stats["set_mode.GUIDED"] >= 3  # each try, then the takeoff's
    assert v.stats["set_mode.BRAKE"] >= 1  # offboard stop = MAVSDK 4.1's Hold for a copter
    assert not any("Mode not armable" in t for _, t in v.events)
    assert v.stats["set_mode.RTL"] >= 1
    assert not v.armed and v.copter_mode is CopterMode.RTL and v.state.on_ground
    assert math.hypot(*(np.array(v.state.position_enu_m[:2]) - v.home_enu[:2])) < 1.5


# ---------------------------------------------------------------------------- selection
def test_world_scenario_and_command_select_the_arducopter_flavour(tmp_path):
    import argparse

    from aircap.sim_sitl import cmd_sitl
    from aircap.sim_sitl.scenario import ScenarioError, load_scenario
    from aircap.sim_sitl.world import SitlWorld, WorldConfig

    sc = tmp_path / "ap.toml"
    sc.write_text(
        '[scenario]\nautopilot = "ardupilot"\ndynamics = "kinematic"\n'
        "[fence]\npolygon_enu_m = [[-30, -30], [30, -30], [30, 30], [-30, 30]]\n"
        'action = "land"\nmax_alt_m = 25.0\n'
    )
    wc = load_scenario(sc).world
    assert wc.mav_client_base_port == 14550  # as --autopilot ardupilot (ArduPilot's port)
    world = SitlWorld(wc)
    v = world.px4[0]
    assert isinstance(v, ArduCopterVehicle) and len(v.fence) == 1
    assert v.params["FENCE_ENABLE"] == 1 and v.params["FENCE_ACTION"] == 2
    assert v.params["FENCE_ALT_MAX"] == 25.0
    assert any(line.startswith("ardupilot 0:") for line in world.describe_endpoints())
    sc.write_text('[scenario]\nautopilot = "apm"\n')
    with pytest.raises(ScenarioError, match="scenario.autopilot"):
        load_scenario(sc)
    with pytest.raises(ValueError, match="ardupilot_params"):
        WorldConfig(autopilot="ardupilot", px4_params=(("GF_ACTION", 5),))
    with pytest.raises(ValueError, match="unknown parameter"):
        SitlWorld(WorldConfig(autopilot="ardupilot", ardupilot_params=(("GF_ACTION", 5),)))
    p = argparse.ArgumentParser()
    cmd_sitl.add_arguments(p)
    cfg, _ = cmd_sitl.build_world_config(
        p.parse_args(["--autopilot", "ardupilot", "--ekf-delay", "3", "--vehicles", "2"])
    )
    assert cfg.autopilot == "ardupilot" and cfg.ekf_gps_delay_s == 3.0
    assert cfg.mav_client_base_port == 14550  # ArduPilot SITL's UDP output port
    cfg, _ = cmd_sitl.build_world_config(p.parse_args(["--vehicles", "1"]))
    assert cfg.autopilot == "px4" and cfg.mav_client_base_port == 14540


def test_random_valid_messages_never_crash_the_copter_core():
    """Structured fuzz: well-formed frames with random commands, frames, masks, values
    (NaN, inf, huge) and parameters, in flight; every one is handled or dropped, none
    raises, and the state stays finite."""
    rng = np.random.default_rng(11)
    gcs = ScriptedGcs(make_copter())
    guided_airborne(gcs)
    v = gcs.v
    specials = [math.nan, math.inf, -math.inf, 1e30, -1e30, 0.0, 1.0, -1.0, 21196.0]
    cmds = [176, 400, 22, 21, 20, 511, 512, 207, 192, 520, 410, 0, 65535]  # no termination

    def val():
        return float(rng.choice(specials)) if rng.random() < 0.3 else float(rng.normal(0, 50))

    names = [p.name.encode() for p in v.PARAM_SPECS] + [b"NOPE", b"", b"SYSID_THISMAV"]
    for k in range(2000):
        r = k % 5
        if r == 0:
            gcs.tx.command_long_send(
                gcs.target, 1, int(rng.choice(cmds)), 0, *[val() for _ in range(7)]
            )
        elif r == 1:
            gcs.tx.set_position_target_local_ned_send(
                0,
                gcs.target,
                1,
                int(rng.integers(0, 22)),
                int(rng.integers(0, 4096)),
                *[val() for _ in range(11)],
            )
        elif r == 2:
            gcs.tx.param_set_send(
                gcs.target,
                1,
                names[int(rng.integers(len(names)))],
                val(),
                int(rng.integers(1, 11)),
            )
        elif r == 3:
            gcs.tx.request_data_stream_send(
                gcs.target,
                1,
                int(rng.integers(0, 256)),
                int(rng.integers(0, 65536)),
                int(rng.integers(0, 2)),
            )
        else:
            gcs.tx.command_int_send(
                gcs.target,
                1,
                int(rng.integers(0, 12)),
                int(rng.choice(cmds)),
                0,
                0,
                *[val() for _ in range(4)],
                int(rng.integers(-(2**31), 2**31)),
                int(rng.integers(-(2**31), 2**31)),
                val(),
            )
        if k % 20 == 0:
            gcs.run(0.05)
    gcs.run(1.0)
    assert v.drops.get("internal_error", 0) == 0, v.last_internal_error
    st = v.state
    assert np.all(np.isfinite(st.position_enu_m)) and np.all(np.isfinite(st.velocity_enu_m_s))
    assert heartbeat(gcs).autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
    # every kind was seen by the core and the bad ones dropped and counted
    for kind in (
        "COMMAND_LONG",
        "COMMAND_INT",
        "SET_POSITION_TARGET_LOCAL_NED",
        "PARAM_SET",
        "REQUEST_DATA_STREAM",
    ):
        assert v.stats["rx." + kind] >= 350, kind
    assert v.drops["bad_param"] + v.drops["unknown_param"] > 50
    assert v.drops["not_guided"] + v.drops["unsupported_frame"] + v.drops["non_finite"] > 50


def test_home_position_only_once_there_is_a_home():
    """Real ArduCopter 4.7 sends HOME_POSITION 18-20 s after boot (GPS at ~35 s), not at
    once as PX4 does: the emulation waits half the EKF's GPS delay."""
    gcs = ScriptedGcs(make_copter())
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HOME_POSITION,
                       100_000) == ACCEPTED
    gcs.run(0.4 * EKF_S)
    assert gcs.last("HOME_POSITION") is None
    gcs.run(0.2 * EKF_S)
    assert gcs.last("HOME_POSITION") is not None
