"""An ArduCopter-like MAVLink vehicle: the PX4-like core (:mod:`.px4`) speaking ArduCopter 4.x.

This is an emulation of ArduCopter's MAVLink *interface*, written for testing a client (MAVSDK
4 with ``autopilot = ArduPilot``, the flight app's ``vehicle = "ardupilot"``); it is not
ArduPilot's code and models none of its estimators or controllers. It reuses the PX4-like
core's machinery (framing, signing, telemetry packing, mission protocol, physics stepping,
takeoff / land / return state machine) through :class:`~aircap.sim_sitl.px4.Px4Vehicle`'s
hooks and changes what ArduCopter does differently. Each fact is cited where it is used;
``ArduPilot/ardupilot`` paths are of the 4.x tree, ``mavlink/MAVSDK`` paths of MAVSDK's core.

What a client sees
- HEARTBEAT: autopilot MAV_AUTOPILOT_ARDUPILOTMEGA (3), type quadrotor, custom_mode the
  ArduCopter mode number (:class:`CopterMode`), base_mode as ``GCS_MAVLINK_Copter::base_mode``
  fills it (stabilize + manual-input + custom-mode flags always, guided flag in the navigating
  modes, armed flag). The vehicle boots in STABILIZE (ArduCopter's FLTMODE1 default).
- Modes by MAV_CMD_DO_SET_MODE (param1 custom-mode flag, param2 the mode number), as MAVSDK
  sends them for ArduPilot (``SystemImpl::make_command_ardupilot_mode``: Offboard -> GUIDED,
  ReturnToLaunch -> RTL, Mission -> AUTO; Hold -> LOITER in the MAVSDK sources read, but
  MAVSDK 4.1 sends BRAKE (17) for Hold, seen on the wire by tests/test_sitl_ardupilot.py;
  ``land()`` is MAV_CMD_NAV_LAND). MAV_CMD_NAV_LAND / NAV_RETURN_TO_LAUNCH switch to LAND /
  RTL. Refusals are MAV_RESULT_FAILED, as ArduPilot
  answers a failed ``set_mode``, ``arm`` or takeoff.
- Telemetry only on request: HEARTBEAT at 1 Hz is the only stream until the client asks with
  SET_MESSAGE_INTERVAL (MAVSDK's ``set_rate_*``) or the deprecated REQUEST_DATA_STREAM
  (groups as ArduCopter's ``GCS_Mavlink.cpp`` STREAM_* lists, restricted to the messages this
  core emits). Health bits in SYS_STATUS include MAV_SYS_STATUS_PREARM_CHECK (healthy once
  the pre-arm checks pass), which MAVSDK reads as ``is_armable``; EKF_STATUS_REPORT
  (ardupilotmega dialect), which MAVSDK 4.1's ``set_rate_health`` also asks for, reports
  absolute position only once the EKF uses GPS. HOME_POSITION only once there is a home
  (half the GPS delay after boot; real ArduCopter 4.7: 18-20 s), or at arming.
- Arming (MAV_CMD_COMPONENT_ARM_DISARM), as real ArduCopter 4.7: refused in every mode until
  the EKF's attitude has settled (``ekf_attitude_delay_s``, 0.6 of the GPS delay by default:
  real ArduCopter armed STABILIZE ~21 s after boot); in a mode that needs a position, or with
  the fence enabled, until the EKF uses GPS, ``ekf_gps_delay_s`` after boot (35 s by default:
  what ArduCopter 4.7 SITL took against MAVSDK 4.1, see shared/reference/flight-protocols.md;
  short in tests), "PreArm: Need Position Estimate"; and in modes that do not allow arming
  (RTL, LAND, AUTO, BRAKE...). A disarmed vehicle may switch to any mode
  (``Copter::set_mode``: ``ignore_checks = !motors->armed()``); armed, a mode that needs a
  position is refused without one ("requires position"). Disarm in the air is refused unless forced
  (21196). Landing disarms after the land detector's 1 s in LAND / RTL, after DISARM_DELAY
  (10 s) in other modes, and an armed vehicle that never takes off disarms after DISARM_DELAY.
- MAV_CMD_NAV_TAKEOFF: param7 = altitude above home (m); only armed, landed and in GUIDED
  (``Mode::do_user_takeoff``; MAVSDK's ``takeoff_async_apm`` switches to GUIDED first); the
  vehicle then holds the takeoff point in GUIDED.
- SET_POSITION_TARGET_LOCAL_NED is obeyed only in GUIDED (ArduCopter ignores it in other
  modes), in frames LOCAL_NED (1), LOCAL_OFFSET_NED (7), BODY_NED (8) and BODY_OFFSET_NED (9)
  (``GCS_MAVLINK_Copter::handle_message_set_position_target_local_ned``): body-frame
  velocities and positions are rotated by yaw only (``rotate_body_frame_to_NE``), offset and
  body positions are relative to the current position, a yaw in a body frame is relative to
  the current heading; yaw_rate is rad/s clockwise in every frame. Any other frame, or a NaN,
  makes GUIDED stop and hold (``mode_guided.init(true)``). Masks without acceleration only:
  position, velocity, or both (flown as the position target). LOCAL_NED z is above home.
  Velocities are capped at WPNAV_SPEED / _UP / _DN.
- GUIDED velocity timeout: no new velocity command for GUID_TIMEOUT (3 s,
  ``ArduCopter/Parameters.cpp``; ``GUIDED_POSVEL_TIMEOUT_MS``) and the velocity target becomes
  zero: the vehicle stops and stays in GUIDED. Position targets never time out.
- Fence: uploaded with the mission protocol (MAV_MISSION_TYPE_FENCE, items 5001-5004, as
  ArduPilot 4.x accepts), enforced only while FENCE_ENABLE = 1 (default 0) with FENCE_TYPE's
  bits (1 max altitude FENCE_ALT_MAX 100 m, 2 circle FENCE_RADIUS 300 m about home,
  4 polygons; default 7) and, on a new breach in the air, FENCE_ACTION (default 1
  "RTL or Land"; 2 Land, 4 Brake; 3 and 5 fall back to RTL and Land: no SmartRTL here;
  0 report only); LAND is never changed into RTL. ``libraries/AC_Fence/AC_Fence.cpp``.
  MAV_CMD_DO_FENCE_ENABLE (207) sets FENCE_ENABLE too.
- EKF failsafe: without GPS for 1 s in the air, in a mode that needs a position, LAND
  (FS_EKF_ACTION 1, the default; 2 and 3 need the pilot's sticks and also land here).
- Parameters: the ones in :data:`COPTER_PARAMS` with ArduPilot's types (INT8 / INT16 / INT32 /
  REAL32), every value encoded as a C cast in the float field, which is how MAVSDK reads
  ArduPilot's parameters (``MavlinkParameterClient::process_param_value``: ``set_from_
  mavlink_param_value_cast`` for Autopilot::ArduPilot).
- AUTOPILOT_VERSION names ArduCopter 4.5.7 with MAVLink 2, MISSION_INT, COMMAND_INT,
  MISSION_FENCE, SET_POSITION_TARGET_LOCAL_NED and PARAM_ENCODE_C_CAST capabilities.

Not modelled (on purpose; the docs say so too): RC input and every stick mode in the air
(STABILIZE, ALT_HOLD, ACRO, POSHOLD... are refused once airborne), AUTO missions, SmartRTL,
RTL_LOIT_TIME / RTL cone / terrain, battery failsafe (BATT_FS_*_ACT default 0 = none), the
fence margin and AC_Avoid's slowing before the fence, acceleration / attitude targets,
SET_POSITION_TARGET_GLOBAL_INT, ArduPilot's exact STATUSTEXT wording and EKF behaviour
beyond "uses GPS after a delay".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as apm

from aircap.core import frames

from . import px4
from .px4 import M, ParamSpec, Px4Config, Px4Vehicle
from .px4_modes import FlightMode


class CopterMode(IntEnum):
    """ArduCopter's mode numbers (HEARTBEAT.custom_mode), ``ArduCopter/mode.h``."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    AVOID_ADSB = 19
    GUIDED_NOGPS = 20
    SMART_RTL = 21
    FLOWHOLD = 22
    FOLLOW = 23
    ZIGZAG = 24
    SYSTEMID = 25
    AUTOROTATE = 26
    AUTO_RTL = 27


C = CopterMode
# GCS_MAVLINK_Copter::base_mode sets MAV_MODE_FLAG_GUIDED_ENABLED in these.
_GUIDED_FLAG = frozenset(
    {
        C.AUTO,
        C.AUTO_RTL,
        C.RTL,
        C.LOITER,
        C.AVOID_ADSB,
        C.FOLLOW,
        C.GUIDED,
        C.CIRCLE,
        C.POSHOLD,
        C.BRAKE,
        C.SMART_RTL,
    }
)
# How each mode this emulation flies maps onto the shared state machine's setpoints.
_INTERNAL = {
    C.GUIDED: FlightMode.OFFBOARD,
    C.LOITER: FlightMode.HOLD,
    C.BRAKE: FlightMode.HOLD,
    C.RTL: FlightMode.RTL,
    C.LAND: FlightMode.LAND,
}
# Pilot (RC) modes: selectable on the ground (there is nothing to fly), refused in the air.
_PILOT = frozenset({C.STABILIZE, C.ACRO, C.ALT_HOLD, C.SPORT, C.DRIFT, C.POSHOLD, C.FLOWHOLD})
# Modes whose ``allows_arming`` is true in ArduCopter (RTL, LAND, AUTO, BRAKE... are not).
_ARMABLE = frozenset(
    {C.STABILIZE, C.ACRO, C.ALT_HOLD, C.GUIDED, C.LOITER, C.POSHOLD, C.SPORT, C.DRIFT, C.FLOWHOLD}
)
# Modes that need a position estimate (``Mode::requires_GPS``).
_NEEDS_POSITION = frozenset(
    {C.GUIDED, C.LOITER, C.RTL, C.AUTO, C.POSHOLD, C.BRAKE, C.CIRCLE, C.SMART_RTL, C.FOLLOW}
)

MAV_MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MAV_CMD_DO_FENCE_ENABLE = 207
_T8, _T16, _T32, _F = (
    M.MAV_PARAM_TYPE_INT8,
    M.MAV_PARAM_TYPE_INT16,
    M.MAV_PARAM_TYPE_INT32,
    M.MAV_PARAM_TYPE_REAL32,
)

# ArduCopter 4.x defaults and ranges (parameter reference; units as ArduPilot's, cm and cm/s
# where it uses them).
COPTER_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("FENCE_ENABLE", True, 0, 0, 1, _T8),
    ParamSpec("FENCE_TYPE", True, 7, 0, 15, _T8),
    ParamSpec("FENCE_ACTION", True, 1, 0, 5, _T8),
    ParamSpec("FENCE_ALT_MAX", False, 100.0, 10.0, 1000.0, _F),
    ParamSpec("FENCE_RADIUS", False, 300.0, 30.0, 10000.0, _F),
    ParamSpec("FENCE_MARGIN", False, 2.0, 1.0, 10.0, _F),
    ParamSpec("GUID_TIMEOUT", False, 3.0, 0.1, 5.0, _F),
    ParamSpec("RTL_ALT", True, 1500, 200, 300000, _T32),
    ParamSpec("DISARM_DELAY", True, 10, 0, 127, _T8),
    ParamSpec("WPNAV_SPEED", False, 1000.0, 20.0, 2000.0, _F),
    ParamSpec("WPNAV_SPEED_UP", False, 250.0, 10.0, 1000.0, _F),
    ParamSpec("WPNAV_SPEED_DN", False, 150.0, 10.0, 500.0, _F),
    ParamSpec("ATC_RATE_Y_MAX", False, 0.0, 0.0, 1080.0, _F),  # deg/s, 0 = no limit
    ParamSpec("FS_EKF_ACTION", True, 1, 1, 3, _T8),
    ParamSpec("FRAME_CLASS", True, 1, 0, 15, _T8),
    ParamSpec("SYSID_THISMAV", True, 1, 1, 255, _T16),
)
_COPTER_PARAM_BY_NAME = {p.name: p for p in COPTER_PARAMS}
# REQUEST_DATA_STREAM groups (MAV_DATA_STREAM ids) -> the messages of ArduCopter's STREAM_*
# lists that this core emits.
DATA_STREAMS: dict[int, tuple[str, ...]] = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT"),
    M.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    M.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    M.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    M.MAV_DATA_STREAM_EXTRA3: ("SYSTEM_TIME", "BATTERY_STATUS", "EKF_STATUS_REPORT"),
}
# EKF_STATUS_REPORT (ardupilotmega dialect, id 193): MAVSDK 4.1's set_rate_health asks for it
# next to SYS_STATUS (seen on the wire). EKF_STATUS_FLAGS: attitude 1, velocity horiz 2 /
# vert 4, position horiz rel 8 / abs 16, vert abs 32, const pos mode 128, predicted horiz
# rel 256 / abs 512.
_EKF_USES_GPS_FLAGS = 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512
_EKF_NO_GPS_FLAGS = 1 | 4 | 32 | 128
_EKF_PACKER = px4._FastPacker(apm.MAVLink_ekf_status_report_message)
_LAND_DETECT_S = 1.0  # ArduCopter LAND_DETECTOR_TRIGGER_SEC
_EKF_FS_S = 1.0  # bad position this long before the EKF failsafe
_YAW_RATE_CAP_RAD_S = math.radians(360.0)  # with ATC_RATE_Y_MAX = 0 (no limit)
_FRAMES = (
    M.MAV_FRAME_LOCAL_NED,
    M.MAV_FRAME_LOCAL_OFFSET_NED,
    M.MAV_FRAME_BODY_NED,
    M.MAV_FRAME_BODY_OFFSET_NED,
)
_BODY_FRAMES = (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED)
_FAILED, _ACCEPTED = M.MAV_RESULT_FAILED, M.MAV_RESULT_ACCEPTED


@dataclass(frozen=True)
class ArduCopterConfig(Px4Config):
    """:class:`Px4Config` with ArduCopter's parameter names and the EKF's GPS delay.

    params: overrides of :data:`COPTER_PARAMS` defaults, e.g. (("FENCE_ENABLE", 1),).
    stream_rates_hz: streams on from boot, as if a ground station had requested them.
    ekf_gps_delay_s: seconds after boot before the EKF uses GPS (arming in a position mode
    or with the fence enabled, and position modes when armed, are refused until then).
    ekf_attitude_delay_s: seconds after boot before any mode can arm (None: 0.6 x
    ekf_gps_delay_s, as real ArduCopter 4.7 SITL: ~21 s of ~35 s).
    """

    ekf_gps_delay_s: float = 35.0
    ekf_attitude_delay_s: float | None = None

    @property
    def attitude_delay_s(self) -> float:
        if self.ekf_attitude_delay_s is None:
            return 0.6 * self.ekf_gps_delay_s
        return self.ekf_attitude_delay_s

    def _param_table(self) -> dict:
        return _COPTER_PARAM_BY_NAME

    def __post_init__(self):
        super().__post_init__()
        if not (math.isfinite(self.ekf_gps_delay_s) and 0.0 <= self.ekf_gps_delay_s <= 600.0):
            raise ValueError("ArduCopterConfig.ekf_gps_delay_s must be in [0, 600] s")
        a = self.ekf_attitude_delay_s
        if a is not None and not (isinstance(a, int | float) and math.isfinite(a)
                                  and 0.0 <= a <= self.ekf_gps_delay_s):
            raise ValueError("ArduCopterConfig.ekf_attitude_delay_s must be in "
                             "[0, ekf_gps_delay_s] s")


def copter_base_mode(mode: int, armed: bool) -> int:
    """HEARTBEAT.base_mode as ``GCS_MAVLINK_Copter::base_mode`` fills it."""
    flags = (
        M.MAV_MODE_FLAG_STABILIZE_ENABLED
        | MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        | M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    )
    if mode in _GUIDED_FLAG:
        flags |= M.MAV_MODE_FLAG_GUIDED_ENABLED
    if armed:
        flags |= M.MAV_MODE_FLAG_SAFETY_ARMED
    return flags


class ArduCopterVehicle(Px4Vehicle):
    """One simulated ArduCopter-like multicopter (see the module docstring)."""

    PARAM_SPECS = COPTER_PARAMS
    DEFAULT_RATES = (("HEARTBEAT", 1.0),)  # everything else only when asked for
    _PARAM_INDEX = {p.name: k for k, p in enumerate(COPTER_PARAMS)}
    _STREAM_BY_ID = {**px4._ID_TO_STREAM, apm.MAVLINK_MSG_ID_EKF_STATUS_REPORT: "EKF_STATUS_REPORT"}
    _TX_KEYS = {**px4._TX_KEY, "EKF_STATUS_REPORT": "tx.EKF_STATUS_REPORT"}

    def __init__(self, instance, model, config: ArduCopterConfig | None = None, origin=None):
        config = config or ArduCopterConfig()
        if not isinstance(config, ArduCopterConfig):
            raise ValueError("ArduCopterVehicle needs an ArduCopterConfig")
        super().__init__(instance, model, config, origin)
        self.params["SYSID_THISMAV"] = float(self.system_id)
        self.copter_mode = CopterMode.STABILIZE
        self._boot_t = self._t
        self._ekf_bad_since: float | None = None

    # ------------------------------------------------------------------ state
    @property
    def ekf_uses_gps(self) -> bool:
        """True once the (emulated) EKF has a GPS position: ekf_gps_delay_s after boot."""
        return (
            bool(self.state.extra.get("gps_fix", True))
            and self._t - self._boot_t >= self.config.ekf_gps_delay_s
        )

    def _set_copter_mode(self, mode: CopterMode, now: float, reason: str = "") -> int:
        """ArduCopter's ``set_mode``: ACCEPTED or FAILED (with a STATUSTEXT saying why)."""
        if self.terminated:
            return _FAILED
        if mode is self.copter_mode:
            return _ACCEPTED
        in_air = not self.state.on_ground
        why = ""
        if mode in _PILOT:
            if in_air:
                why = "needs RC sticks (no RC in this SITL)"
        elif mode not in _INTERNAL:
            why = "not supported by this SITL"
        elif mode in _NEEDS_POSITION and not self.ekf_uses_gps and self.armed:
            why = "requires position"  # disarmed, any mode is allowed (the arm checks it)
        if why:
            self._event(now, f"Mode change to {mode.name} failed: {why}", "warning")
            return _FAILED
        self.copter_mode = mode
        internal = _INTERNAL.get(mode, FlightMode.HOLD)
        self.mode = internal
        self._enter_mode(internal, now)
        if reason:
            self._event(now, f"{reason}: {mode.name}", "critical")
        return _ACCEPTED

    def _enter_mode(self, mode: FlightMode, now) -> None:
        if mode is FlightMode.OFFBOARD:  # GUIDED starts by holding where it is
            self._offboard = None
            st = self.state
            self._hold_enu = np.array(st.position_enu_m, dtype=float)
            self._hold_yaw = float(st.yaw_rad)
            self._event(now, "mode GUIDED", "info", send=False)
            return
        super()._enter_mode(mode, now)

    def _after_takeoff_mode(self) -> FlightMode:
        self._offboard = None  # GUIDED holds the takeoff point until told otherwise
        return FlightMode.OFFBOARD

    def _takeoff_climb_m_s(self) -> float:
        # Real ArduCopter 4.7 SITL took 6.2 s from NAV_TAKEOFF to 95 % of 6 m (its take-off
        # ramps the target and shapes it by jerk, tests/test_autopilots_real.py's parity
        # session): a target rising at 1.1 m/s gives the same.
        return 1.1

    def _landed_disarm_delay_s(self) -> float:
        if self.copter_mode in (C.LAND, C.RTL):
            return _LAND_DETECT_S  # ModeLand / ModeRTL disarm once the land detector agrees
        d = self.params["DISARM_DELAY"]
        return d if d > 0 else -1.0

    def _preflight_disarm_delay_s(self) -> float:
        return self.params["DISARM_DELAY"]

    def _rtl_return_alt_m(self) -> float:
        return self.params["RTL_ALT"] / 100.0

    def _velocity_limits(self) -> tuple[float, float, float, float]:
        p = self.params
        yaw = math.radians(p["ATC_RATE_Y_MAX"]) if p["ATC_RATE_Y_MAX"] > 0 else _YAW_RATE_CAP_RAD_S
        return (
            p["WPNAV_SPEED"] / 100.0,
            p["WPNAV_SPEED_UP"] / 100.0,
            p["WPNAV_SPEED_DN"] / 100.0,
            yaw,
        )

    # ------------------------------------------------------------------ commands
    def _execute(self, cmd: int, p, now: float, src) -> int | None:
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            force = abs(p[1] - 21196.0) < 0.5
            if p[0] > 0.5:
                return self._copter_arm(now, force)
            return _ACCEPTED if self._disarm(now, force) == _ACCEPTED else _FAILED
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            return self._copter_takeoff(now, p[6])
        if cmd == M.MAV_CMD_NAV_LAND:
            return self._set_copter_mode(C.LAND, now)
        if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self._set_copter_mode(C.RTL, now)
        if cmd == M.MAV_CMD_DO_SET_MODE:
            if not (int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                return M.MAV_RESULT_UNSUPPORTED
            try:
                mode = CopterMode(int(round(p[1])))
            except (ValueError, OverflowError):
                self.drops["unknown_mode"] += 1
                return _FAILED
            self.stats["set_mode." + mode.name] += 1  # what the client asked for, for tests
            return self._set_copter_mode(mode, now)
        if cmd == MAV_CMD_DO_FENCE_ENABLE:
            if p[0] not in (0.0, 1.0):
                return _FAILED  # 2 (disable the floor only): no floor fence here
            self.params["FENCE_ENABLE"] = p[0]
            return _ACCEPTED
        if cmd == M.MAV_CMD_DO_REPOSITION:
            return self._copter_reposition(now, p)
        return super()._execute(cmd, p, now, src)

    def _prearm_failures(self) -> list[str]:
        fails = []
        if self.terminated:
            fails.append("PreArm: flight terminated, reboot required")
        if self._t - self._boot_t < self.config.attitude_delay_s:
            fails.append("PreArm: EKF attitude is bad")
        if not self.ekf_uses_gps and (self.copter_mode in _NEEDS_POSITION
                                      or self._fence_enabled()):
            fails.append("PreArm: Need Position Estimate")
        if self.copter_mode not in _ARMABLE:
            fails.append("Arm: Mode not armable")
        if self._fence_enabled() and self._fence_violation(np.array(self.state.position_enu_m)):
            fails.append("PreArm: vehicle outside fence")
        return fails

    def _copter_arm(self, now, force: bool) -> int:
        if self.armed:
            return _ACCEPTED
        fails = self._prearm_failures()
        if fails and (self.terminated or not force or self.copter_mode not in _ARMABLE):
            self._event(now, fails[0], "critical")
            return _FAILED
        self.armed = True
        self._arm_t = now
        self._has_flown = False
        self._landed_since = None
        st = self.state
        self.home_enu = np.array(st.position_enu_m, dtype=float)  # Copter resets home on arming
        self.home_yaw = float(st.yaw_rad)
        self._enter_mode(self.mode, now)
        self._event(now, "Arming motors", "info")
        self._emit("HOME_POSITION", now)
        return _ACCEPTED

    def _do_disarm(self, now, why: str) -> None:
        # ArduCopter keeps its mode across a disarm (a LAND stays LAND until changed).
        self.armed = False
        self.setpoint = px4._SP_IDLE
        if self.mode is FlightMode.TAKEOFF:
            self.mode = FlightMode.OFFBOARD
        self._event(now, f"Disarming motors ({why})", "info")

    def _copter_takeoff(self, now, rel_alt_m: float) -> int:
        st = self.state
        if not (self.armed and st.on_ground and self.copter_mode is C.GUIDED) or not (
            math.isfinite(rel_alt_m) and 0.0 < rel_alt_m < 10_000.0
        ):
            self._event(now, "Takeoff refused (armed, landed and GUIDED, alt > 0)", "warning")
            return _FAILED
        self._takeoff_rel = float(rel_alt_m)
        self.mode = FlightMode.TAKEOFF
        self._enter_mode(FlightMode.TAKEOFF, now)
        return _ACCEPTED

    def _copter_reposition(self, now, p) -> int:
        """MAV_CMD_DO_REPOSITION (MAVSDK goto_location): a GUIDED position target (with
        MAV_DO_REPOSITION_FLAGS_CHANGE_MODE in param2 it switches to GUIDED first)."""
        if not self.armed or self.state.on_ground:
            return _FAILED
        if self.copter_mode is not C.GUIDED and not (
            int(p[1]) & 1 and self._set_copter_mode(C.GUIDED, now) == _ACCEPTED
        ):
            return M.MAV_RESULT_DENIED
        lat, lon, alt = p[4], p[5], p[6]
        target = np.array(self.state.position_enu_m, dtype=float)
        if math.isfinite(lat) and math.isfinite(lon):
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                return _FAILED
            target[:2] = self._geo.to_enu(lat, lon, self.origin.alt_m)[:2]
        if math.isfinite(alt):
            target[2] = alt - self.origin.alt_m
        yaw = float(frames.yaw_ned_to_enu(p[3])) if math.isfinite(p[3]) else math.nan
        self._guided_target({"position_enu": target, "yaw_enu": yaw, "yaw_rate_enu": math.nan}, now)
        return _ACCEPTED

    # ------------------------------------------------------------------ guided setpoints
    def _guided_target(self, sp: dict, now: float) -> None:
        sp["t"] = now
        self._offboard = sp
        if self.mode is FlightMode.TAKEOFF:
            self.mode = FlightMode.OFFBOARD  # a new target ends GUIDED's takeoff sub-mode
        self._sp_last = now
        self.stats["offboard_setpoints"] += 1

    def _guided_stop(self, now: float, why: str) -> None:
        """``mode_guided.init(true)``: drop the target and hold here."""
        self.drops[why] += 1
        self._enter_mode(FlightMode.OFFBOARD, now)

    def _on_set_position_target_local_ned(self, msg, now):
        if not self._targets_me(msg):
            return
        if self.copter_mode is not C.GUIDED:
            self.drops["not_guided"] += 1  # ArduCopter ignores it outside GUIDED
            return
        frame, mask = msg.coordinate_frame, msg.type_mask
        if frame not in _FRAMES:
            self._guided_stop(now, "unsupported_frame")
            return
        pos_used, vel_used = (mask & 0x7) == 0, (mask & 0x38) == 0
        acc_used = (mask & 0x1C0) != 0x1C0
        if acc_used or not (pos_used or vel_used):
            self._guided_stop(now, "unsupported_setpoint")
            return
        yaw_used, rate_used = not (mask & 1024), not (mask & 2048)
        checks = [
            (pos_used, (msg.x, msg.y, msg.z), px4._OUT_OF_RANGE_POS_M),
            (vel_used, (msg.vx, msg.vy, msg.vz), px4._OUT_OF_RANGE_VEL_M_S),
            (yaw_used, (msg.yaw,), 100.0),
            (rate_used, (msg.yaw_rate,), 100.0),
        ]
        for used, vals, limit in checks:
            if used and not all(math.isfinite(v) for v in vals):
                self._guided_stop(now, "non_finite")
                return
            if used and max(abs(v) for v in vals) > limit:
                self.drops["out_of_range"] += 1
                return
        st = self.state
        body = frame in _BODY_FRAMES
        yaw_now = float(st.yaw_rad)
        sp: dict = {"frame": frame}
        if pos_used:
            off = frames.ned_to_enu(np.array([msg.x, msg.y, msg.z], dtype=float))
            if body:  # body x forward, y right -> heading frame -> world (yaw only)
                off[:2] = frames.heading_to_world(np.array([off[1], -off[0], 0.0]), yaw_now)[:2]
            if frame == M.MAV_FRAME_LOCAL_NED:  # x/y about the EKF origin, z above home
                target = self.local_origin_enu + off
                target[2] = float(self.home_enu[2]) + off[2]
            else:
                target = np.array(st.position_enu_m, dtype=float) + off
            sp["position_enu"] = target
        if vel_used:
            vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
            if body:
                sp["velocity_enu"] = frames.heading_to_world(frames.frd_to_flu(vel), yaw_now)
            else:
                sp["velocity_enu"] = frames.ned_to_enu(vel)
        yaw = math.nan
        if yaw_used:
            yaw = yaw_now - float(msg.yaw) if body else float(frames.yaw_ned_to_enu(msg.yaw))
        sp["yaw_enu"] = yaw
        sp["yaw_rate_enu"] = -float(msg.yaw_rate) if rate_used else math.nan  # CW -> CCW
        self._guided_target(sp, now)

    def _mode_setpoint(self, now, pos, st):
        if self.mode is FlightMode.OFFBOARD and st.on_ground:
            return px4._SP_IDLE  # GUIDED's is_disarmed_or_landed(): ground idle until takeoff
        return super()._mode_setpoint(now, pos, st)

    def _offboard_setpoint(self, st):
        sp = self._offboard
        if (
            sp is not None
            and "position_enu" not in sp
            and self._t - sp["t"] > self.params["GUID_TIMEOUT"]
        ):
            # GUID_TIMEOUT: the velocity target becomes zero; GUIDED keeps flying (stops).
            if np.any(sp["velocity_enu"]) or sp["yaw_rate_enu"]:
                self.stats["guided_timeouts"] += 1
                sp = {**sp, "velocity_enu": np.zeros(3), "yaw_rate_enu": 0.0, "yaw_enu": math.nan}
                self._offboard = sp
        return super()._offboard_setpoint(st)

    # ------------------------------------------------------------------ failsafes
    def _fence_enabled(self) -> bool:
        return self.params["FENCE_ENABLE"] >= 0.5

    def _fence_violation(self, pos) -> bool:
        e, n, u = float(pos[0]), float(pos[1]), float(pos[2])
        kinds = int(self.params["FENCE_TYPE"])
        home = self.home_enu
        if kinds & 1 and u - float(home[2]) > self.params["FENCE_ALT_MAX"]:
            return True
        if kinds & 2 and math.hypot(e - home[0], n - home[1]) > self.params["FENCE_RADIUS"]:
            return True
        return bool(kinds & 4) and self._zone_violation(e, n)

    def _check_failsafes(self, now, pos, st) -> None:
        in_air = not st.on_ground
        if self._fence_enabled() and now >= self._fence_next_check:
            self._fence_next_check = now + 0.05
            breached = in_air and self._fence_violation(pos)
            if breached and not self.fence_breached:
                self.stats["geofence_breaches"] += 1
                self._event(now, "Fence breach", "critical")
                action = int(self.params["FENCE_ACTION"])
                target = {1: C.RTL, 2: C.LAND, 3: C.RTL, 4: C.BRAKE, 5: C.LAND}.get(action)
                if target is not None and self.copter_mode is not C.LAND:
                    if self._set_copter_mode(target, now, "Fence breach") != _ACCEPTED:
                        self._set_copter_mode(C.LAND, now, "Fence breach")  # "... or Land"
            self.fence_breached = breached
        if not self.ekf_uses_gps and self._t - self._boot_t >= self.config.ekf_gps_delay_s:
            if self._ekf_bad_since is None:
                self._ekf_bad_since = now
            if (
                in_air
                and now - self._ekf_bad_since >= _EKF_FS_S
                and self.copter_mode in _NEEDS_POSITION
                and self.copter_mode is not C.LAND
            ):
                # FS_EKF_ACTION 1 = Land; 2 (AltHold) and 3 (Land even in Stabilize) need the
                # pilot or also land: Land here.
                self.copter_mode = C.LAND
                self.mode = FlightMode.LAND
                self._enter_mode(FlightMode.LAND, now)
                self._event(now, "EKF Failsafe: changed to LAND Mode", "critical")
        else:
            self._ekf_bad_since = None

    # ------------------------------------------------------------------ streams and params
    def _on_request_data_stream(self, msg, now):
        """Deprecated REQUEST_DATA_STREAM, which ArduPilot still honours (stream groups)."""
        if not self._targets_me(msg):
            return
        sid = msg.req_stream_id
        groups = list(DATA_STREAMS) if sid == M.MAV_DATA_STREAM_ALL else [sid]
        hz = float(msg.req_message_rate) if msg.start_stop else 0.0
        for g in groups:
            for name in DATA_STREAMS.get(g, ()):
                self._rates[name] = min(hz, 50.0)
                self._next_due.pop(name, None)
        self._sched = None
        self._next_stream_t = -math.inf

    def _param_value_from_set(self, spec: ParamSpec, msg) -> float:
        return float(msg.param_value)  # ArduPilot: C cast of the value, whatever the type

    def _send_param(self, idx: int) -> None:
        spec = self.PARAM_SPECS[idx]
        self.mav.param_value_send(
            spec.name.encode(),
            float(self.params[spec.name]),
            spec.mav_type,
            len(self.PARAM_SPECS),
            idx,
        )

    def _on_param_set(self, msg, now):
        if _param_id(msg.param_id) == "SYSID_THISMAV":  # read-only here (it is our address)
            if self._targets_me(msg):
                self.drops["bad_param"] += 1
                self._send_param(self._PARAM_INDEX["SYSID_THISMAV"])
            return
        super()._on_param_set(msg, now)

    def _send_autopilot_version(self) -> None:
        caps = (
            M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
            | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
            | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
        )
        sw = (4 << 24) | (5 << 16) | (7 << 8) | 255  # 4.5.7, FIRMWARE_VERSION_TYPE_OFFICIAL
        self.mav.autopilot_version_send(
            caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5740, 0xA90000 + self.system_id
        )

    def _tx_home_position(self, now, d):
        # Real ArduCopter 4.7 SITL sends HOME_POSITION only once it has a home: 18-20 s after
        # boot against ~35 s to GPS (here half the GPS delay), or at arming.
        if not self.armed and self._t - self._boot_t < 0.5 * self.config.ekf_gps_delay_s:
            return
        super()._tx_home_position(now, d)

    def _tx_global_position_int(self, now, d):
        # Real ArduCopter 4.7 SITL sends GLOBAL_POSITION_INT with lat = lon = 0 (and no
        # altitude or velocity) until its GPS has a fix: ~10 s after boot, of ~40 s before
        # it arms in GUIDED (here 0.3 of the EKF delay).
        if not self.armed and self._t - self._boot_t < 0.3 * self.config.ekf_gps_delay_s:
            self._send("GLOBAL_POSITION_INT", px4._ms(now), 0, 0, 0, 0, 0, 0, 0, 65535)
            return
        super()._tx_global_position_int(now, d)

    def _tx_ekf_status_report(self, now, d):
        good = self.ekf_uses_gps
        args = (
            _EKF_USES_GPS_FLAGS if good else _EKF_NO_GPS_FLAGS,
            0.02,
            0.02 if good else 1.0,
            0.02,
            0.02,
            0.0,
            0.0,
        )  # flags, variances (velocity, pos h/v, compass, terrain)
        if self.config.signing is None:
            self._out.frames.append(_EKF_PACKER.pack(self.mav, args))
        else:  # pymavlink signs (its MAVLink object packs any dialect's message)
            self.mav.send(apm.MAVLink_ekf_status_report_message(*args))

    def _tx_heartbeat(self, now, d):
        status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        if self.terminated:
            status = M.MAV_STATE_FLIGHT_TERMINATION
        self._send(
            "HEARTBEAT",
            M.MAV_TYPE_QUADROTOR,
            M.MAV_AUTOPILOT_ARDUPILOTMEGA,
            copter_base_mode(self.copter_mode, self.armed),
            int(self.copter_mode),
            status,
            3,
        )


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


# Dispatch tables resolved against this class, so every override above is the one called.
ArduCopterVehicle._HANDLERS = {
    k: getattr(ArduCopterVehicle, f.__name__) for k, f in px4._HANDLERS.items()
}
ArduCopterVehicle._HANDLERS[M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM] = (
    ArduCopterVehicle._on_request_data_stream
)
ArduCopterVehicle._EMITTERS = {
    k: getattr(ArduCopterVehicle, f.__name__) for k, f in px4._EMITTERS.items()
}
ArduCopterVehicle._EMITTERS["EKF_STATUS_REPORT"] = ArduCopterVehicle._tx_ekf_status_report
