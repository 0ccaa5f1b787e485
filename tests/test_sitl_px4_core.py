"""The PX4-like vehicle's pure core, driven by a scripted pymavlink ground station on a
virtual clock (no sockets): modes, commands, offboard rules, fence, params, signing, time."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import common as M
from test_sitl_px4_client import ScriptedGcs, make_vehicle, square_fence

from aircap.sim_sitl import mav_signing
from aircap.sim_sitl.px4 import GeoOrigin, Px4Config
from aircap.sim_sitl.px4_modes import (
    FlightMode,
    MainMode,
    decode_custom_mode,
    encode_custom_mode,
    mode_from_command,
)

ACCEPTED, DENIED = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED


def airborne(gcs: ScriptedGcs, alt: float = 2.5) -> None:
    assert gcs.arm() == ACCEPTED
    assert gcs.takeoff() == ACCEPTED
    assert gcs.run_until(lambda: gcs.v.mode is FlightMode.HOLD and
                         gcs.v.state.position_enu_m[2] > alt - 0.3, 15.0)


def start_offboard(gcs: ScriptedGcs, send) -> None:
    gcs.run(1.2, send)  # PX4: stream > 2 Hz seen for > 1 s before the switch
    gcs.tx.command_long_send(gcs.target, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, MainMode.OFFBOARD, 0,
                             0, 0, 0, 0)
    gcs.run(0.05, send)
    assert gcs.acks(M.MAV_CMD_DO_SET_MODE)[-1] == ACCEPTED
    assert gcs.v.mode is FlightMode.OFFBOARD


# ---------------------------------------------------------------------------- modes
def test_custom_mode_encoding_matches_px4():
    assert encode_custom_mode(FlightMode.OFFBOARD) == 6 << 16
    assert encode_custom_mode(FlightMode.HOLD) == (4 << 16) | (3 << 24)
    assert encode_custom_mode(FlightMode.LAND) == (4 << 16) | (6 << 24)
    for mode in FlightMode:
        if mode is not FlightMode.TERMINATED:
            assert decode_custom_mode(encode_custom_mode(mode)) is mode
    assert mode_from_command(4, 5) is FlightMode.RTL
    assert mode_from_command(99, 0) is None
    assert mode_from_command(float("nan"), 0) is None


def test_heartbeat_identifies_px4_quadrotor_and_mode():
    gcs = ScriptedGcs(make_vehicle(instance=3))
    gcs.run(1.5)
    hb = gcs.last("HEARTBEAT")
    assert hb.get_srcSystem() == 4 and hb.get_srcComponent() == 1
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.base_mode & 1 and not hb.base_mode & 128
    assert decode_custom_mode(hb.custom_mode) is FlightMode.HOLD
    assert gcs.arm() == ACCEPTED
    gcs.run(1.1)
    assert gcs.last("HEARTBEAT").base_mode & 128


def test_stream_rates_follow_px4_defaults_and_set_message_interval():
    gcs = ScriptedGcs(make_vehicle())
    gcs.run(2.0)
    n_att = len(gcs.of_type("ATTITUDE"))
    n_gpi = len(gcs.of_type("GLOBAL_POSITION_INT"))
    assert 190 <= n_att <= 201 and 95 <= n_gpi <= 101  # 100 Hz and 50 Hz
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE,
                       100_000) == ACCEPTED  # 10 Hz
    k0 = len(gcs.of_type("ATTITUDE"))
    gcs.run(2.0)
    assert 18 <= len(gcs.of_type("ATTITUDE")) - k0 <= 21
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1) == ACCEPTED
    k1 = len(gcs.of_type("ATTITUDE"))
    gcs.run(1.0)
    assert len(gcs.of_type("ATTITUDE")) == k1
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == DENIED


def test_request_message_autopilot_version_and_home():
    gcs = ScriptedGcs(make_vehicle(spawn=(3.0, -4.0, 0.0)))
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == ACCEPTED
    av = gcs.last("AUTOPILOT_VERSION")
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == ACCEPTED
    home = gcs.last("HOME_POSITION")
    o = GeoOrigin()
    lat, lon, _ = pymap3d.enu2geodetic(3.0, -4.0, 0.0, o.lat_deg, o.lon_deg, o.alt_m)
    assert abs(home.latitude - lat * 1e7) <= 1 and abs(home.longitude - lon * 1e7) <= 1
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, 12345) == M.MAV_RESULT_UNSUPPORTED
    assert gcs.command(4242) == M.MAV_RESULT_UNSUPPORTED


def test_global_position_matches_pymap3d_and_local_is_ned_from_spawn():
    v = make_vehicle(spawn=(120.0, -35.0, 0.0))
    gcs = ScriptedGcs(v)
    airborne(gcs)
    gcs.run(0.2)
    gp, lp = gcs.last("GLOBAL_POSITION_INT"), gcs.last("LOCAL_POSITION_NED")
    e, n, u = v.state.position_enu_m
    o = GeoOrigin()
    lat, lon, alt = pymap3d.enu2geodetic(e, n, u, o.lat_deg, o.lon_deg, o.alt_m)
    assert abs(gp.lat - lat * 1e7) <= 2 and abs(gp.lon - lon * 1e7) <= 2
    assert abs(gp.alt - alt * 1000) <= 20
    assert abs(gp.relative_alt - u * 1000) <= 20
    # local origin = spawn point: north/east ~ 0, down = -altitude
    assert abs(lp.x) < 0.05 and abs(lp.y) < 0.05 and abs(lp.z + u) < 0.05


def test_attitude_is_ned_frd():
    v = make_vehicle(yaw=math.pi / 2)  # ENU yaw 90 deg: facing north = NED yaw 0
    gcs = ScriptedGcs(v)
    gcs.run(0.2)
    att = gcs.last("ATTITUDE")
    assert abs(att.yaw) < 1e-3
    v2 = make_vehicle(yaw=0.0)  # facing east = NED yaw +90 deg
    gcs2 = ScriptedGcs(v2)
    gcs2.run(0.2)
    assert abs(gcs2.last("ATTITUDE").yaw - math.pi / 2) < 1e-3
    q = gcs2.last("ATTITUDE_QUATERNION")
    assert abs(2 * math.atan2(q.q4, q.q1) - math.pi / 2) < 1e-3


def test_system_time_and_timesync_carry_simulated_time():
    gcs = ScriptedGcs(make_vehicle())
    gcs.run(3.0)
    st = gcs.last("SYSTEM_TIME")
    assert 2000 <= st.time_boot_ms <= 3000
    gcs.tx.timesync_send(0, 123456789)
    gcs.run(0.02)
    reply = [m for m in gcs.of_type("TIMESYNC") if m.ts1 == 123456789]
    assert reply and abs(reply[-1].tc1 - 3.0e9) < 0.05e9


# ---------------------------------------------------------------------------- arming
def test_arming_checks_and_auto_disarm():
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    v.model.step  # noqa: B018 - the model exists
    v.state.extra["gps_fix"] = False  # simulated GPS dropout (the world's hook)
    assert gcs.arm() == DENIED and not v.armed
    assert any("GPS" in t for _, t in v.events)
    assert gcs.arm(force=True) == ACCEPTED and v.armed
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ACCEPTED and not v.armed
    v.model._state = None  # drop the injected dropout
    assert gcs.arm() == ACCEPTED
    gcs.run(10.5)  # COM_DISARM_PRFLT 10 s without takeoff
    assert not v.armed


def test_takeoff_to_mis_takeoff_alt_then_hold_and_land_disarms():
    v = make_vehicle(config=Px4Config(params=(("MIS_TAKEOFF_ALT", 4.0),)))
    gcs = ScriptedGcs(v)
    airborne(gcs, 4.0)
    gcs.run(2.0)
    assert abs(v.state.position_enu_m[2] - 4.0) < 0.3
    assert gcs.last("EXTENDED_SYS_STATE").landed_state == M.MAV_LANDED_STATE_IN_AIR
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == DENIED  # not in the air
    assert gcs.command(M.MAV_CMD_NAV_LAND) == ACCEPTED
    assert gcs.run_until(lambda: not v.armed, 15.0)
    assert v.state.position_enu_m[2] < 0.05


def test_takeoff_altitude_from_param7_amsl():
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    assert gcs.arm() == ACCEPTED
    assert gcs.takeoff(GeoOrigin().alt_m + 6.0) == ACCEPTED
    assert gcs.run_until(lambda: v.mode is FlightMode.HOLD, 15.0)
    assert abs(v.state.position_enu_m[2] - 6.0) < 0.4


def test_rtl_climbs_returns_and_lands():
    v = make_vehicle(config=Px4Config(params=(("RTL_RETURN_ALT", 5.0),)))
    gcs = ScriptedGcs(v)
    airborne(gcs)
    start_offboard(gcs, lambda: gcs.ned_velocity(0.0, 3.0, 0.0))
    gcs.run(4.0, lambda: gcs.ned_velocity(0.0, 3.0, 0.0))
    assert v.state.position_enu_m[0] > 8.0
    assert gcs.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ACCEPTED
    peak = 0.0
    for _ in range(400):
        gcs.run(0.1)
        peak = max(peak, v.state.position_enu_m[2])
        if not v.armed:
            break
    assert not v.armed and peak > 4.5
    assert math.hypot(*v.state.position_enu_m[:2]) < 1.0


# ---------------------------------------------------------------------------- offboard
def test_offboard_needs_a_stream_for_one_second_first():
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    airborne(gcs)
    send = lambda: gcs.body_velocity(1.0, 0.0, 0.0)  # noqa: E731
    gcs.run(0.5, send)
    gcs.tx.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, MainMode.OFFBOARD, 0, 0, 0, 0, 0)
    gcs.run(0.05, send)
    assert gcs.acks(M.MAV_CMD_DO_SET_MODE)[-1] == DENIED and v.mode is FlightMode.HOLD
    gcs.run(0.7, send)
    gcs.tx.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, MainMode.OFFBOARD, 0, 0, 0, 0, 0)
    gcs.run(0.05, send)
    assert gcs.acks(M.MAV_CMD_DO_SET_MODE)[-1] == ACCEPTED and v.mode is FlightMode.OFFBOARD


def test_offboard_stream_below_2hz_is_not_enough():
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    airborne(gcs)
    for _ in range(4):  # 1 Hz for 4 s
        gcs.body_velocity(1.0, 0.0, 0.0)
        gcs.run(1.0)
    gcs.body_velocity(1.0, 0.0, 0.0)
    assert gcs.set_mode(MainMode.OFFBOARD) == DENIED


@pytest.mark.parametrize("yaw_enu, fwd, right, expect_dir", [
    (0.0, 2.0, 0.0, (1.0, 0.0)),  # facing east, forward -> +x (east)
    (math.pi / 2, 2.0, 0.0, (0.0, 1.0)),  # facing north, forward -> +y (north)
    (math.pi / 2, 0.0, 2.0, (1.0, 0.0)),  # facing north, right -> east
    (math.pi, 0.0, 2.0, (0.0, 1.0)),  # facing west, right -> north
])
def test_body_ned_velocity_moves_in_heading_frame(yaw_enu, fwd, right, expect_dir):
    v = make_vehicle(yaw=yaw_enu)
    gcs = ScriptedGcs(v)
    airborne(gcs)
    p0 = np.array(v.state.position_enu_m)
    send = lambda: gcs.body_velocity(fwd, right, 0.0)  # noqa: E731
    start_offboard(gcs, send)
    gcs.run(3.0, send)
    d = np.array(v.state.position_enu_m) - p0
    assert np.dot(d[:2], expect_dir) > 4.0  # ~2 m/s for ~3 s
    assert abs(d[0] * expect_dir[1] - d[1] * expect_dir[0]) < 0.5
    assert abs(d[2]) < 0.3


def test_body_ned_down_and_yaw_rate_signs():
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    airborne(gcs)
    z0, yaw0 = v.state.position_enu_m[2], v.state.yaw_rad
    send = lambda: gcs.body_velocity(0.0, 0.0, -1.0, 0.5)  # up 1 m/s, yaw clockwise  # noqa: E731
    start_offboard(gcs, send)
    gcs.run(2.0, send)
    assert v.state.position_enu_m[2] - z0 > 1.2
    # clockwise seen from above = ENU yaw decreasing
    dyaw = (v.state.yaw_rad - yaw0 + math.pi) % (2 * math.pi) - math.pi
    assert dyaw < -0.5


def test_local_ned_velocity_setpoint():
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    airborne(gcs)
    p0 = np.array(v.state.position_enu_m)
    send = lambda: gcs.ned_velocity(2.0, 0.0, 0.0)  # north  # noqa: E731
    start_offboard(gcs, send)
    gcs.run(2.0, send)
    d = np.array(v.state.position_enu_m) - p0
    assert d[1] > 2.5 and abs(d[0]) < 0.3


@pytest.mark.parametrize("obl_act, expect", [(0, FlightMode.HOLD), (5, FlightMode.HOLD),
                                              (4, FlightMode.LAND), (3, FlightMode.RTL)])
def test_offboard_loss_failsafe_after_com_of_loss_t(obl_act, expect):
    v = make_vehicle(config=Px4Config(params=(("COM_OBL_RC_ACT", obl_act),
                                              ("COM_OF_LOSS_T", 1.0))))
    gcs = ScriptedGcs(v)
    airborne(gcs)
    send = lambda: gcs.body_velocity(1.0, 0.0, 0.0)  # noqa: E731
    start_offboard(gcs, send)
    gcs.run(1.0, send)
    gcs.run(0.9)  # stream stopped: still offboard before COM_OF_LOSS_T
    assert v.mode is FlightMode.OFFBOARD
    gcs.run(0.2)
    assert v.mode is expect
    assert any("offboard" in t for _, t in v.events)
    if expect is FlightMode.HOLD:
        p = np.array(v.state.position_enu_m)
        gcs.run(3.0)
        assert np.linalg.norm(np.array(v.state.position_enu_m) - p) < 0.6  # brakes, holds


@pytest.mark.parametrize("bad", [
    dict(vx=math.nan), dict(vx=1e9), dict(yaw_rate=math.inf),
])
def test_bad_setpoints_dropped_and_counted(bad):
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    airborne(gcs)
    kw = dict(vx=1.0, vy=0.0, vz=0.0, yaw_rate=0.0)
    kw.update(bad)
    gcs.tx.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_BODY_NED, 1479, 0, 0, 0,
                                              kw["vx"], kw["vy"], kw["vz"], 0, 0, 0, 0,
                                              kw["yaw_rate"])
    gcs.run(0.05)
    assert v.drops["non_finite"] + v.drops["out_of_range"] == 1
    assert v.stats["offboard_setpoints"] == 0


def test_setpoint_frames_and_masks_refused():
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    gcs.tx.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_ENU, 1479, 0, 0, 0, 1,
                                              0, 0, 0, 0, 0, 0, 0)
    gcs.tx.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0xFFF, 0, 0, 0,
                                              1, 0, 0, 0, 0, 0, 0, 0)
    gcs.tx.set_position_target_local_ned_send(0, 7, 1, M.MAV_FRAME_LOCAL_NED, 1479, 0, 0, 0,
                                              1, 0, 0, 0, 0, 0, 0, 0)
    gcs.run(0.05)
    assert v.drops["unsupported_frame"] == 1
    assert v.drops["invalid_setpoint"] == 1
    assert v.drops["wrong_target"] == 1


# ---------------------------------------------------------------------------- fence
def test_fence_upload_stored_downloadable_and_breach_triggers_gf_action():
    o = GeoOrigin()
    v = make_vehicle(config=Px4Config(params=(("GF_ACTION", 2),)))
    gcs = ScriptedGcs(v)
    items = square_fence(o, 10.0)
    assert gcs.upload_fence(items) == M.MAV_MISSION_ACCEPTED
    assert len(v.fence) == 1 and v.fence[0].inclusion
    poly = np.array(v.fence[0].polygon_en_m)
    assert np.allclose(np.abs(poly), 10.0, atol=0.02)  # degE7 quantisation ~1 cm
    # download round-trip
    gcs.tx.mission_request_list_send(1, 1, M.MAV_MISSION_TYPE_FENCE)
    gcs.run(0.05)
    assert gcs.last("MISSION_COUNT").count == 4
    gcs.tx.mission_request_int_send(1, 1, 2, M.MAV_MISSION_TYPE_FENCE)
    gcs.run(0.05)
    it = gcs.last("MISSION_ITEM_INT")
    assert it.seq == 2 and it.command == M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
    assert abs(it.x - items[2][2] * 1e7) <= 1
    # fly east through the fence edge at x = 10
    airborne(gcs)
    send = lambda: gcs.ned_velocity(0.0, 3.0, 0.0)  # noqa: E731
    start_offboard(gcs, send)
    assert gcs.run_until(lambda: v.mode is not FlightMode.OFFBOARD, 10.0, send)
    assert v.mode is FlightMode.HOLD and v.fence_breached
    assert 9.9 < v.state.position_enu_m[0] < 12.0
    assert v.stats["geofence_breaches"] == 1
    assert any(m.text.startswith("Geofence") for m in gcs.of_type("STATUSTEXT"))


@pytest.mark.parametrize("action, expect", [(5, FlightMode.LAND), (3, FlightMode.RTL),
                                            (4, FlightMode.TERMINATED), (1, FlightMode.OFFBOARD)])
def test_geofence_actions(action, expect):
    v = make_vehicle(config=Px4Config(params=(("GF_ACTION", action), ("RTL_RETURN_ALT", 3.0))))
    gcs = ScriptedGcs(v)
    assert gcs.upload_fence(square_fence(GeoOrigin(), 6.0)) == M.MAV_MISSION_ACCEPTED
    airborne(gcs)
    send = lambda: gcs.ned_velocity(3.0, 0.0, 0.0)  # noqa: E731
    start_offboard(gcs, send)
    gcs.run_until(lambda: v.fence_breached, 6.0, send)
    assert v.fence_breached
    gcs.run(0.1, send)
    assert v.mode is expect
    if expect is FlightMode.TERMINATED:
        assert not v.armed and gcs.arm() == DENIED


def test_cylinder_fence_about_home():
    v = make_vehicle(config=Px4Config(params=(("GF_MAX_VER_DIST", 4.0), ("GF_ACTION", 2))))
    gcs = ScriptedGcs(v)
    airborne(gcs)
    send = lambda: gcs.ned_velocity(0.0, 0.0, -1.0)  # climb  # noqa: E731
    start_offboard(gcs, send)
    assert gcs.run_until(lambda: v.mode is FlightMode.HOLD, 8.0, send)
    assert 4.0 < v.state.position_enu_m[2] < 4.6


@pytest.mark.parametrize("items, result", [
    ([(5001, 4, 47.39, 8.54)] * 3, M.MAV_MISSION_INVALID_SEQUENCE),  # count says 4, 3 sent
    ([(5001, 2, 47.39, 8.54)] * 2, M.MAV_MISSION_INVALID_PARAM1),  # polygon of 2
    ([(5004, -1.0, 47.39, 8.54)], M.MAV_MISSION_INVALID_PARAM1),  # negative radius
    ([(16, 0, 47.39, 8.54)], M.MAV_MISSION_UNSUPPORTED),  # a waypoint in a fence
])
def test_invalid_fence_rejected(items, result):
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    assert gcs.upload_fence(items) == result
    assert v.fence == [] and v.drops["mission_invalid_fence"] == 1


def test_fence_upload_retries_then_times_out():
    v = make_vehicle(config=Px4Config(mission_item_timeout_s=0.2, mission_retries=3))
    gcs = ScriptedGcs(v)
    gcs.tx.mission_count_send(1, 1, 4, M.MAV_MISSION_TYPE_FENCE)
    gcs.run(2.0)  # never answer
    reqs = [m for m in gcs.of_type("MISSION_REQUEST_INT") if m.seq == 0]
    assert len(reqs) == 4  # first + 3 retries
    assert gcs.last("MISSION_ACK").type == M.MAV_MISSION_OPERATION_CANCELLED
    assert v.drops["mission_timeout"] == 1


def test_circle_exclusion_fence():
    v = make_vehicle(config=Px4Config(params=(("GF_ACTION", 2),)))
    gcs = ScriptedGcs(v)
    o = GeoOrigin()
    lat, lon, _ = pymap3d.enu2geodetic(10.0, 0.0, 0.0, o.lat_deg, o.lon_deg, o.alt_m)
    assert gcs.upload_fence([(M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, 3.0, lat, lon)]) == 0
    airborne(gcs)
    send = lambda: gcs.ned_velocity(0.0, 2.0, 0.0)  # noqa: E731
    start_offboard(gcs, send)
    assert gcs.run_until(lambda: v.mode is FlightMode.HOLD, 8.0, send)
    assert 6.9 < v.state.position_enu_m[0] < 8.5
    # clear-all removes it
    gcs.tx.mission_clear_all_send(1, 1, M.MAV_MISSION_TYPE_FENCE)
    gcs.run(0.05)
    assert v.fence == []


# ---------------------------------------------------------------------------- params
def _param_value_float(m) -> float:
    import struct

    if m.param_type == M.MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", m.param_value))[0])
    return m.param_value


def test_param_list_read_and_set():
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    gcs.tx.param_request_list_send(1, 1)
    gcs.run(0.05)
    values = {m.param_id: _param_value_float(m) for m in gcs.of_type("PARAM_VALUE")}
    for name in ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "GF_ACTION", "GF_MAX_HOR_DIST",
                 "GF_MAX_VER_DIST", "MIS_TAKEOFF_ALT"):
        assert name in values
    assert values["COM_OF_LOSS_T"] == 1.0 and values["GF_ACTION"] == 2
    import struct

    as_float = struct.unpack("<f", struct.pack("<i", 5))[0]  # PX4 bytewise INT32 encoding
    gcs.tx.param_set_send(1, 1, b"GF_ACTION", as_float, M.MAV_PARAM_TYPE_INT32)
    gcs.tx.param_set_send(1, 1, b"COM_OF_LOSS_T", 2.5, M.MAV_PARAM_TYPE_REAL32)
    gcs.run(0.05)
    assert v.params["GF_ACTION"] == 5 and v.params["COM_OF_LOSS_T"] == 2.5
    gcs.tx.param_set_send(1, 1, b"COM_OF_LOSS_T", float("nan"), M.MAV_PARAM_TYPE_REAL32)
    gcs.tx.param_set_send(1, 1, b"COM_OF_LOSS_T", 1e6, M.MAV_PARAM_TYPE_REAL32)
    gcs.tx.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32)
    gcs.tx.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
    gcs.run(0.05)
    assert v.params["COM_OF_LOSS_T"] == 2.5
    assert v.drops["bad_param"] == 2 and v.drops["unknown_param"] == 1
    assert gcs.last("PARAM_VALUE").param_id == "MIS_TAKEOFF_ALT"


def test_config_validation():
    with pytest.raises(ValueError, match="unknown parameter"):
        Px4Config(params=(("NOPE", 1),))
    with pytest.raises(ValueError, match="outside"):
        Px4Config(params=(("GF_ACTION", 9),))
    with pytest.raises(ValueError):
        Px4Config(physics_dt_s=0.0)
    with pytest.raises(ValueError):
        Px4Config(stream_rates_hz=(("ATTITUDE", -1),))
    with pytest.raises(ValueError):
        GeoOrigin(lat_deg=95.0)
    with pytest.raises(ValueError):
        mav_signing.SigningConfig(secret_key=b"short")


# ---------------------------------------------------------------------------- commands
def test_command_retry_repeats_ack_without_reexecuting():
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    assert gcs.arm() == ACCEPTED
    n_events = sum("Armed" in t for _, t in v.events)
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=1) == ACCEPTED
    assert v.stats["command_retry"] == 1
    assert sum("Armed" in t for _, t in v.events) == n_events


def test_wrong_target_commands_dropped_not_acked():
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    gcs.target = 9
    assert gcs.arm() is None and not v.armed
    gcs.target = 0  # broadcast arm: PX4 only accepts broadcast for capability requests
    assert gcs.arm() is None
    assert v.drops["wrong_target"] == 2
    assert gcs.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == ACCEPTED


def test_rc_modes_and_mission_refused_without_rc():
    gcs = ScriptedGcs(make_vehicle())
    assert gcs.set_mode(MainMode.POSCTL) == DENIED
    assert gcs.set_mode(MainMode.AUTO, 4) == DENIED
    assert gcs.set_mode(77) == DENIED
    assert gcs.set_mode(MainMode.AUTO, 3) == ACCEPTED


# ---------------------------------------------------------------------------- signing
KEY = bytes(range(32))


def test_signing_drops_unsigned_and_bad_signatures():
    cfg = mav_signing.SigningConfig(secret_key=KEY, timestamp0=10_000_000)
    v = make_vehicle(config=Px4Config(signing=cfg))
    plain = ScriptedGcs(v)
    assert plain.arm() is None and not v.armed
    assert v.drops["unsigned"] >= 1
    wrong = ScriptedGcs(v, signing=mav_signing.SigningConfig(secret_key=bytes(32),
                                                             timestamp0=10_000_000))
    assert wrong.arm() is None and v.drops["bad_signature"] >= 1
    good = ScriptedGcs(v, signing=mav_signing.SigningConfig(secret_key=KEY,
                                                            timestamp0=10_000_000))
    assert good.arm() == ACCEPTED and v.armed
    # the vehicle's own frames are signed (incompat flag bit 0)
    assert good.raw and all(d[0] == 0xFD and d[2] & 1 for d in good.raw[-3:])
    # a replayed (old-timestamp) frame is refused
    n_bad = v.drops["bad_signature"]
    frame = good.sink.frames  # nothing pending
    assert frame == []
    good.tx.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
    replay = bytes(good.sink.frames[0])
    good.flush()
    v.receive(replay, good.t)
    assert v.drops["bad_signature"] == n_bad + 1


def test_signing_allow_unsigned_ids():
    cfg = mav_signing.SigningConfig(secret_key=KEY, allow_unsigned_msg_ids=frozenset({0}))
    v = make_vehicle(config=Px4Config(signing=cfg))
    gcs = ScriptedGcs(v)
    gcs.tx.heartbeat_send(6, 8, 0, 0, 0)
    gcs.run(0.02)
    assert v.stats["rx.HEARTBEAT"] == 1 and v.drops["unsigned"] == 0


# ---------------------------------------------------------------------------- determinism
def _scripted_flight(seed: int) -> list[bytes]:
    rng = np.random.default_rng(seed)
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    airborne(gcs)
    vel = rng.uniform(-2, 2, size=3)
    send = lambda: gcs.body_velocity(float(vel[0]), float(vel[1]), 0.0)  # noqa: E731
    start_offboard(gcs, send)
    gcs.run(2.0, send)
    gcs.command(M.MAV_CMD_NAV_LAND)
    gcs.run(3.0)
    return gcs.raw


def test_same_script_same_bytes():
    a, b = _scripted_flight(7), _scripted_flight(7)
    assert a == b
    assert _scripted_flight(8) != a


# ---------------------------------------------------------------------------- fast paths
def test_scalar_attitude_matches_core_frames():
    from aircap.core import frames
    from aircap.sim_sitl.px4 import _attitude_ned_frd

    rng = np.random.default_rng(3)
    for q in rng.normal(size=(500, 4)):
        q = q / np.linalg.norm(q)
        R = frames.rotation_enu_flu_to_ned_frd(frames.rotation_from_quaternion(q))
        roll, pitch, yaw = frames.euler_from_rotation(R)
        qn = frames.quaternion_from_rotation(R)
        r2, p2, y2, q2 = _attitude_ned_frd(tuple(q))
        assert abs(math.remainder(r2 - roll, 2 * math.pi)) < 1e-9
        assert abs(p2 - pitch) < 1e-9
        assert abs(math.remainder(y2 - yaw, 2 * math.pi)) < 1e-9
        assert np.allclose(q2, qn, atol=1e-9) or np.allclose(q2, -qn, atol=1e-9)


_INT_RANGES = {"uint8_t": (0, 2**8), "int8_t": (-2**7, 2**7), "uint16_t": (0, 2**16),
               "int16_t": (-2**15, 2**15), "uint32_t": (0, 2**32), "int32_t": (-2**31, 2**31),
               "uint64_t": (0, 2**63), "int64_t": (-2**62, 2**62)}


def test_fast_packer_is_byte_identical_to_pymavlink():
    from aircap.sim_sitl.px4 import _FAST

    rng = np.random.default_rng(4)
    a = M.MAVLink(None, srcSystem=7, srcComponent=1)
    b = M.MAVLink(None, srcSystem=7, srcComponent=1)
    for name, packer in _FAST.items():
        cls = getattr(M, f"MAVLink_{name.lower()}_message")
        for _ in range(20):
            args = []
            for ftype, n in zip(cls.fieldtypes, cls.array_lengths):
                def one(ftype=ftype):
                    if rng.random() < 0.2:
                        return 0.0 if ftype == "float" else 0  # exercises zero truncation
                    if ftype == "float":
                        return float(np.float32(rng.normal() * 100))
                    lo, hi = _INT_RANGES[ftype]
                    return int(rng.integers(lo, hi))
                args.append([one() for _ in range(n)] if n else one())
            fast = packer.pack(a, tuple(args))
            ref = cls(*args).pack(b)
            b.seq = (b.seq + 1) % 256
            assert fast == ref, name


def test_land_refused_on_ground_and_takeoff_in_air_never_descends():
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    assert gcs.command(M.MAV_CMD_NAV_LAND) == DENIED and v.mode is FlightMode.HOLD
    airborne(gcs)
    send = lambda: gcs.ned_velocity(0.0, 0.0, -1.5)  # noqa: E731
    start_offboard(gcs, send)
    gcs.run(2.0, send)
    z = v.state.position_enu_m[2]
    assert z > 4.5
    assert gcs.takeoff() == ACCEPTED
    gcs.run(3.0)
    assert v.state.position_enu_m[2] > z - 0.3


def test_same_command_new_params_is_not_a_retry():
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 1e5,
                       confirmation=1) == ACCEPTED
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 5e5,
                       confirmation=1) == ACCEPTED
    assert v._rates["ATTITUDE"] == pytest.approx(2.0) and v.stats["command_retry"] == 0


# ---------------------------------------------------------------------------- world inputs
class _Faulted:
    """A kinematic vehicle whose battery and GPS fix a test sets (the world's job in SITL)."""

    def __init__(self):
        from aircap.sim_sitl.kinematic import KinematicVehicle

        self.inner = KinematicVehicle()
        self.remaining = 0.9
        self.gps_fix = True

    def reset(self, p, yaw):
        self.inner.reset(p, yaw)

    def step(self, dt, sp, armed):
        self.inner.step(dt, sp, armed)

    @property
    def state(self):
        import dataclasses

        s = self.inner.state
        return dataclasses.replace(s, battery_v=14.0 + 2.8 * self.remaining,
                                   battery_remaining=self.remaining,
                                   extra={"gps_fix": self.gps_fix})


def _faulted_vehicle(**params):
    from aircap.sim_sitl.px4 import Px4Vehicle

    m = _Faulted()
    return Px4Vehicle(0, m, Px4Config(params=tuple(params.items()))), m


@pytest.mark.parametrize("act, crit_mode, emerg_mode", [
    (0, FlightMode.HOLD, FlightMode.HOLD),  # PX4 default: warn only
    (2, FlightMode.LAND, FlightMode.LAND),
    (3, FlightMode.RTL, FlightMode.LAND),
])
def test_low_battery_failsafe(act, crit_mode, emerg_mode):
    v, m = _faulted_vehicle(COM_LOW_BAT_ACT=act, RTL_RETURN_ALT=3.0)
    gcs = ScriptedGcs(v)
    airborne(gcs)
    m.remaining = 0.12  # below BAT_LOW_THR 0.15
    gcs.run(0.1)
    assert v.mode is FlightMode.HOLD and any("Battery low" in t for _, t in v.events)
    m.remaining = 0.06  # below BAT_CRIT_THR 0.07
    gcs.run(0.1)
    assert v.mode is crit_mode
    m.remaining = 0.04  # below BAT_EMERGEN_THR 0.05
    gcs.run(0.1)
    assert v.mode is emerg_mode
    gcs.run(0.3)
    assert gcs.last("SYS_STATUS").battery_remaining == 4
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_BATTERY_STATUS) == ACCEPTED
    batt = gcs.last("BATTERY_STATUS")
    assert batt.battery_remaining == 4
    assert batt.charge_state == M.MAV_BATTERY_CHARGE_STATE_EMERGENCY


def test_battery_too_low_to_arm():
    v, m = _faulted_vehicle()
    m.remaining = 0.05
    gcs = ScriptedGcs(v)
    assert gcs.arm() == DENIED


def test_gps_loss_in_air_lands_after_com_pos_fs_delay():
    v, m = _faulted_vehicle()
    gcs = ScriptedGcs(v)
    airborne(gcs)
    m.gps_fix = False
    gcs.run(0.5)
    assert v.mode is FlightMode.HOLD
    assert gcs.last("GPS_RAW_INT").fix_type == M.GPS_FIX_TYPE_NO_FIX
    gcs.run(0.6)
    assert v.mode is FlightMode.LAND
    assert not gcs.last("SYS_STATUS").onboard_control_sensors_health & \
        M.MAV_SYS_STATUS_SENSOR_GPS


def test_jsbsim_f450_behind_the_px4_core():
    jsb = pytest.importorskip("aircap.sim_sitl.jsbsim_model")
    from aircap.sim_sitl.px4 import Px4Vehicle

    model = jsb.JsbsimVehicle(jsb.F450Config())
    model.reset((0.0, 0.0, 0.0), math.pi / 2)  # facing north
    v = Px4Vehicle(0, model, Px4Config())
    gcs = ScriptedGcs(v, tick_s=0.02)
    assert gcs.arm() == ACCEPTED and gcs.takeoff() == ACCEPTED
    assert gcs.run_until(lambda: v.mode is FlightMode.HOLD, 20.0)
    gcs.run(1.0)
    p0 = np.array(v.state.position_enu_m)
    send = lambda: gcs.body_velocity(2.0, 0.0, 0.0)  # noqa: E731
    start_offboard(gcs, send)
    gcs.run(3.0, send)
    d = np.array(v.state.position_enu_m) - p0
    assert d[1] > 3.5 and abs(d[0]) < 0.5 and abs(d[2]) < 0.5  # forward = north
    assert gcs.command(M.MAV_CMD_NAV_LAND) == ACCEPTED
    assert gcs.run_until(lambda: not v.armed, 30.0)
    assert v.state.position_enu_m[2] < 0.1


def test_do_reposition_goes_to_lat_lon_alt_and_holds():
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    o = GeoOrigin()
    lat, lon, _ = pymap3d.enu2geodetic(6.0, -4.0, 0.0, o.lat_deg, o.lon_deg, o.alt_m)
    args = (M.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, lat, lon, o.alt_m + 5.0)
    assert gcs.command(*args) == DENIED  # on the ground
    airborne(gcs)
    assert gcs.command(*args) == ACCEPTED and v.mode is FlightMode.HOLD
    gcs.run(10.0)
    assert np.allclose(v.state.position_enu_m, (6.0, -4.0, 5.0), atol=0.2)
    assert gcs.command(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, 95.0, 0.0, 500.0) == DENIED


def test_reply_flood_is_bounded_and_telemetry_still_flows():
    v = make_vehicle(config=Px4Config(max_queued_messages=100))
    gcs = ScriptedGcs(v)
    gcs.run(1.1)
    n_params = len(v.PARAM_SPECS)
    for _ in range(50):  # 50 x every parameter value between two polls
        gcs.tx.param_request_list_send(1, 1)
    gcs.flush()
    out = v.poll(gcs.t + 1.0)
    msgs = M.MAVLink(None).parse_buffer(b"".join(out)) or []
    kinds = [m.get_type() for m in msgs]
    assert kinds.count("PARAM_VALUE") == 100 and "HEARTBEAT" in kinds
    assert v.drops["tx_queue_overflow"] == 50 * n_params - 100
    v.receive(b"\xfd", math.nan)
    assert v.drops["bad_time"] == 1


def test_update_only_path_for_worlds_that_step_models_themselves():
    v = make_vehicle()
    gcs = ScriptedGcs(v)
    assert gcs.arm() == ACCEPTED and gcs.takeoff() == ACCEPTED
    sp = v.update(v.time_s)
    assert sp.mode.value == "position" and sp.position_enu_m[2] == pytest.approx(2.5)
    t0 = v.time_s
    for k in range(1, 201):  # the world integrates the model; the core only decides
        sp = v.update(t0 + k * 0.02)
        v.model.step(0.02, sp, v.armed)
    assert v.state.position_enu_m[2] > 2.0 and v.mode is FlightMode.HOLD
    assert v.time_s == t0  # update() does not advance the core's own physics clock


def test_nan_model_state_keeps_heartbeat_and_fails_safe():
    v, m = _faulted_vehicle()
    gcs = ScriptedGcs(v)
    airborne(gcs)
    real = m.inner._pos
    m.inner._pos = (math.nan, real[1], real[2])
    m.inner._state = None
    gcs.run(1.5)
    assert gcs.of_type("HEARTBEAT")[-1].get_srcSystem() == 1
    hb_t = [mm for mm in gcs.msgs if mm.get_type() == "HEARTBEAT"]
    assert len(hb_t) >= 3
    assert v.mode is FlightMode.LAND and v.drops["non_finite_state"] > 0
    assert v.drops["bad_state_telemetry"] > 0 and v.drops["internal_error"] == 0
