"""A PX4-like MAVLink autopilot as a pure protocol core: bytes and time in, bytes out.

Usage (the world runner or a test owns the clock; ``now`` is simulated seconds)::

    v = Px4Vehicle(instance=0, model=model, config=Px4Config(), origin=GeoOrigin())
    v.receive(datagram, now)        # any bytes from the link; bad input is dropped + counted
    v.step(now)                     # state machine + physics: advances ``model`` to ``now``
    for d in v.poll(now): send(d)   # datagrams due (replies + telemetry streams)

Contract
- ``Px4Vehicle.step(now)`` advances its own model to ``now`` in fixed physics steps of
  ``config.physics_dt_s`` (default 1/120 s), running the mode state machine before each
  physics step and handing the model a :class:`~aircap.sim_sitl.vehicle_model.Setpoint`.
  A world that steps models itself can instead call ``update(now)`` (state machine only)
  and read ``setpoint`` and ``armed``.
- ``poll(now)`` returns the datagrams to send now: queued replies (acks, parameters,
  mission items, status texts) then every telemetry stream whose interval has elapsed, at
  PX4's "onboard" link rates (``DEFAULT_STREAM_RATES_HZ``; ``SET_MESSAGE_INTERVAL`` changes
  them). Messages are packed into datagrams of at most ``config.max_datagram_bytes``, as
  PX4's UDP link does. Faults (loss, latency, link drop) belong to whoever carries the
  datagrams; the core never sleeps or reads a clock.
- System id ``instance + 1``, component 1 (autopilot), MAV_AUTOPILOT_PX4, quadrotor.
- ``drops`` counts every dropped input by reason (``bad_prefix``, ``truncated``,
  ``bad_crc``, ``bad_length``, ``unsigned``, ``bad_signature``, ``unknown_message``,
  ``wrong_target``, ``non_finite``, ``out_of_range``, ``unsupported_frame``,
  ``unsupported_setpoint``, ``invalid_setpoint``, ``bad_param``, ``unknown_param``,
  ``mission_*`` ...); ``stats`` counts what was handled. Nothing raises out of
  ``receive``/``step``/``poll`` for any input bytes.

Frames: everything inside is world ENU / body FLU about the declared geodetic ``origin``
(default PX4 SITL's, lat 47.397742, lon 8.545594, alt 488 m). NED/FRD exist only in the
encoders and decoders below, through :mod:`aircap.core.frames`.
- LOCAL_POSITION_NED, HOME_POSITION x/y/z and SET_POSITION_TARGET_LOCAL_NED frame
  LOCAL_NED (1) are relative to the vehicle's local origin: its spawn point (as PX4's EKF
  origin is where it booted), or the world origin with ``local_origin_at_spawn=False``.
- SET_POSITION_TARGET_LOCAL_NED frame BODY_NED (8) follows PX4's mavlink_receiver: the
  velocity is given in the vehicle's *heading* frame with NED-style axes (x forward, y
  right, z down, levelled: rotated by yaw only, not by roll/pitch); position is ignored in
  that frame; yaw (absolute, NED) and yaw_rate (rad/s, clockwise positive seen from above)
  pass through. Other frames are dropped (``unsupported_frame``).
- GLOBAL_POSITION_INT and GPS_RAW_INT use pymap3d about the origin (the origin's altitude is
  taken as AMSL; no geoid model). To keep 50 Hz streams cheap the ENU->geodetic map is
  linearised with pymap3d about an anchor that is re-anchored whenever the vehicle is
  more than 50 m from it (error < 1 mm).

Simulated time: every time_boot_ms / time_usec is ``now``; SYSTEM_TIME carries it
(time_unix_usec = ``config.unix_time0_s + now``) and TIMESYNC requests are answered with
tc1 = simulated nanoseconds, so a client can follow the sim clock.

Optional inputs from the world through ``model.state.extra``: ``gps_fix`` (bool, default
True; False = GPS dropout: no fix, position failsafe after COM_POS_FS_DELAY in the air),
``gps_position_enu_m`` (the GPS/estimator position, e.g. with noise and drift; default the
true position). Battery from ``state.battery_v`` / ``battery_remaining`` (NaN: not
reported). A world may also set ``fence`` (a list of :class:`FenceZone`) directly.

Services (what MAVSDK 4.1 needs to fly it, see shared/reference/flight-protocols.md)
- Commands (COMMAND_LONG and COMMAND_INT, acked with COMMAND_ACK): ARM_DISARM 400 (pre-arm
  checks: GPS fix, battery above BAT_CRIT_THR, armable mode, offboard signal in OFFBOARD,
  inside the fence; 21196 forces), NAV_TAKEOFF 22 (param7 AMSL, else MIS_TAKEOFF_ALT;
  then Hold), NAV_LAND 21, NAV_RETURN_TO_LAUNCH 20 (climb to RTL_RETURN_ALT, return,
  land), DO_SET_MODE 176, DO_REPOSITION 192, DO_FLIGHTTERMINATION 185, REQUEST_MESSAGE
  512 (AUTOPILOT_VERSION with MISSION_INT and PARAM_ENCODE_BYTEWISE, HOME_POSITION, any
  stream), REQUEST_AUTOPILOT_CAPABILITIES 520, SET/GET_MESSAGE_INTERVAL 511/510. A
  retransmission (confirmation > 0, same command and params within 2 s) gets the same ack
  without executing twice. Unknown commands: MAV_RESULT_UNSUPPORTED.
- Offboard: SET_POSITION_TARGET_LOCAL_NED counts as the offboard signal in any mode; the
  switch needs the stream above 2 Hz for more than 1 s; loss for COM_OF_LOSS_T gives
  COM_OBL_RC_ACT. Velocities are clamped to MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP/_DN and the
  yaw rate to MC_YAWRATE_MAX; NaN in a used field or absurd values (> 100 m/s, > 100 km)
  are dropped.
- Mission protocol (MISSION_COUNT / REQUEST_INT / ITEM_INT / ACK, download, CLEAR_ALL) for
  mission types 0, 1, 2; fence items 5001-5004 and 5000 are validated and enforced
  (inclusion polygons/circles: inside any; exclusions: inside none; plus the GF_MAX_HOR_DIST
  / GF_MAX_VER_DIST cylinder about home), GF_ACTION on entering a breach. Uploads re-request
  a missing item every ``mission_item_timeout_s`` and give up after ``mission_retries``.
- Parameters: PARAM_REQUEST_LIST / READ / SET with PARAM_VALUE, INT32 values encoded
  bytewise in the float field as PX4 does; out-of-range or NaN values are refused (the
  unchanged value is echoed). Failsafes: offboard loss, geofence, GPS loss, battery
  (COM_LOW_BAT_ACT at BAT_CRIT_THR / BAT_EMERGEN_THR); landing detection and auto-disarm
  (COM_DISARM_LAND, COM_DISARM_PRFLT).
- MAVLink 2 signing when ``config.signing`` is set (:mod:`aircap.sim_sitl.mav_signing`):
  unsigned and badly signed frames are dropped and counted; outgoing frames are signed.

Deviations from PX4, on purpose: there is no RC, so the stick modes (Manual, Altitude,
Position, Stabilized, Acro) are refused and COM_OBL_RC_ACT 0-2 fall back to Hold as PX4
does without RC; Mission mode is refused (missions are stored, never flown); commands for
another system are dropped and counted (PX4 acks them FAILED); Land / Return are refused
while disarmed; after a disarm the mode returns to Hold; HEARTBEAT cannot be disabled.
"""

from __future__ import annotations

import math
import operator
import struct
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from aircap.core import frames
from aircap.core.geometry import point_in_polygon
from aircap.sim_sitl import mav_signing
from aircap.sim_sitl.px4_modes import (
    RC_MODES,
    FlightMode,
    LowBatteryAction,
    base_mode,
    encode_custom_mode,
    mode_for_geofence_action,
    mode_for_offboard_loss,
    mode_from_command,
)
from aircap.sim_sitl.vehicle_model import (
    ResponseShaping,
    Setpoint,
    SetpointMode,
    Shaper,
    VehicleModel,
    VehicleState,
)

M = mavlink2  # short alias for constants

# PX4 "onboard" link (what SITL runs on UDP 14540+i), src/modules/mavlink/mavlink_main.cpp.
# GPS_RAW_INT is sent on every GPS update there (10 Hz for the SITL GPS).
DEFAULT_STREAM_RATES_HZ: tuple[tuple[str, float], ...] = (
    ("HEARTBEAT", 1.0),
    ("SYS_STATUS", 5.0),
    ("EXTENDED_SYS_STATE", 5.0),
    ("GLOBAL_POSITION_INT", 50.0),
    ("LOCAL_POSITION_NED", 30.0),
    ("ATTITUDE", 100.0),
    ("ATTITUDE_QUATERNION", 50.0),
    ("HOME_POSITION", 0.5),
    ("BATTERY_STATUS", 0.5),
    ("GPS_RAW_INT", 10.0),
    ("SYSTEM_TIME", 1.0),
    ("VFR_HUD", 10.0),
    ("TIMESYNC", 1.0),
)

# What a flight client needs for long kinematic campaigns (WorldConfig.telemetry "campaign"):
# aircap fly reads MAVSDK position + velocity_ned (GLOBAL_POSITION_INT), attitude_quaternion
# (ATTITUDE_QUATERNION), in_air (EXTENDED_SYS_STATE), armed / flight mode (HEARTBEAT),
# battery, health (SYS_STATUS, GPS_RAW_INT, HOME_POSITION) and the sim clock (SYSTEM_TIME,
# TIMESYNC). Pose at 10 Hz (the policy's rate), everything else at 0.5-2 Hz; a client that
# asks for more with SET_MESSAGE_INTERVAL (aircap fly asks 20 Hz for its pose) gets it.
CAMPAIGN_STREAM_RATES_HZ: tuple[tuple[str, float], ...] = (
    ("HEARTBEAT", 1.0),
    ("SYS_STATUS", 1.0),
    ("EXTENDED_SYS_STATE", 2.0),
    ("GLOBAL_POSITION_INT", 10.0),
    ("LOCAL_POSITION_NED", 1.0),
    ("ATTITUDE", 1.0),
    ("ATTITUDE_QUATERNION", 10.0),
    ("HOME_POSITION", 0.5),
    ("BATTERY_STATUS", 0.5),
    ("GPS_RAW_INT", 1.0),
    ("SYSTEM_TIME", 1.0),
    ("VFR_HUD", 1.0),
    ("TIMESYNC", 1.0),
)

_STREAM_IDS = {
    "HEARTBEAT": M.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": M.MAVLINK_MSG_ID_SYS_STATUS,
    "EXTENDED_SYS_STATE": M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "GLOBAL_POSITION_INT": M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "LOCAL_POSITION_NED": M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "ATTITUDE": M.MAVLINK_MSG_ID_ATTITUDE,
    "ATTITUDE_QUATERNION": M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "HOME_POSITION": M.MAVLINK_MSG_ID_HOME_POSITION,
    "BATTERY_STATUS": M.MAVLINK_MSG_ID_BATTERY_STATUS,
    "GPS_RAW_INT": M.MAVLINK_MSG_ID_GPS_RAW_INT,
    "SYSTEM_TIME": M.MAVLINK_MSG_ID_SYSTEM_TIME,
    "VFR_HUD": M.MAVLINK_MSG_ID_VFR_HUD,
    "TIMESYNC": M.MAVLINK_MSG_ID_TIMESYNC,
    "AUTOPILOT_VERSION": M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
}
_ID_TO_STREAM = {v: k for k, v in _STREAM_IDS.items()}
_TX_KEY = {k: "tx." + k for k in _STREAM_IDS}


@dataclass(frozen=True)
class ParamSpec:
    """One PX4 parameter: MAVLink type (INT32 or REAL32), default and valid range."""

    name: str
    is_int: bool
    default: float
    lo: float
    hi: float
    mav_type: int = 0  # MAV_PARAM_TYPE on the wire; 0: INT32 when is_int, else REAL32


# PX4 defaults (parameter reference, v1.14).
PX4_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("COM_OF_LOSS_T", False, 1.0, 0.0, 60.0),
    ParamSpec("COM_OBL_RC_ACT", True, 0, 0, 7),
    ParamSpec("COM_DISARM_LAND", False, 2.0, -1.0, 20.0),
    ParamSpec("COM_DISARM_PRFLT", False, 10.0, -1.0, 20.0),
    ParamSpec("COM_LOW_BAT_ACT", True, 0, 0, 3),
    ParamSpec("COM_POS_FS_DELAY", True, 1, 1, 100),
    ParamSpec("BAT_LOW_THR", False, 0.15, 0.12, 0.5),
    ParamSpec("BAT_CRIT_THR", False, 0.07, 0.05, 0.5),
    ParamSpec("BAT_EMERGEN_THR", False, 0.05, 0.03, 0.5),
    ParamSpec("GF_ACTION", True, 2, 0, 5),
    ParamSpec("GF_MAX_HOR_DIST", False, 0.0, 0.0, 10000.0),
    ParamSpec("GF_MAX_VER_DIST", False, 0.0, 0.0, 10000.0),
    ParamSpec("MIS_TAKEOFF_ALT", False, 2.5, 0.0, 80.0),
    ParamSpec("RTL_RETURN_ALT", False, 60.0, 0.0, 150.0),
    ParamSpec("RTL_DESCEND_ALT", False, 30.0, 0.0, 100.0),  # stored (aircap caps it); RTL uses RETURN_ALT
    ParamSpec("MPC_XY_VEL_MAX", False, 12.0, 0.0, 20.0),
    ParamSpec("MPC_Z_VEL_MAX_UP", False, 3.0, 0.5, 8.0),
    ParamSpec("MPC_Z_VEL_MAX_DN", False, 1.5, 0.5, 4.0),
    ParamSpec("MPC_LAND_SPEED", False, 0.7, 0.6, 4.0),
    ParamSpec("MC_YAWRATE_MAX", False, 200.0, 0.0, 1800.0),
    ParamSpec("NAV_ACC_RAD", False, 10.0, 0.05, 200.0),
    ParamSpec("SYS_AUTOSTART", True, 4001, 0, 9999999),
    ParamSpec("MAV_SYS_ID", True, 1, 1, 250),
)
_PARAM_BY_NAME = {p.name: p for p in PX4_PARAMS}


@dataclass(frozen=True)
class GeoOrigin:
    """Geodetic origin of the world ENU frame (PX4 SITL's default location)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0

    def __post_init__(self):
        if not (math.isfinite(self.lat_deg) and -90.0 < self.lat_deg < 90.0):
            raise ValueError("GeoOrigin.lat_deg must be finite in (-90, 90)")
        if not (math.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError("GeoOrigin.lon_deg must be finite in [-180, 180]")
        if not math.isfinite(self.alt_m):
            raise ValueError("GeoOrigin.alt_m must be finite")


@dataclass(frozen=True)
class Px4Config:
    """Configuration of one simulated PX4 vehicle.

    params: overrides of PX4 defaults, e.g. (("GF_ACTION", 5), ("RTL_RETURN_ALT", 10)).
    stream_rates_hz: (name, Hz) overrides of DEFAULT_STREAM_RATES_HZ; 0 disables a stream.
    """

    physics_dt_s: float = 1.0 / 120.0
    params: tuple[tuple[str, float], ...] = ()
    stream_rates_hz: tuple[tuple[str, float], ...] = ()
    signing: mav_signing.SigningConfig | None = None
    local_origin_at_spawn: bool = True
    unix_time0_s: float = 0.0  # SYSTEM_TIME.time_unix_usec at simulated t = 0 (0: unknown)
    max_datagram_bytes: int = 1400
    max_queued_messages: int = 1024
    mission_item_timeout_s: float = 0.25
    mission_retries: int = 5
    max_mission_items: int = 500
    takeoff_tolerance_m: float = 0.25
    max_steps_per_call: int = 120_000  # bounds one step() call (1000 s at 120 Hz)
    # velocity setpoint shaping before the model (what the real autopilot's response has)
    response: ResponseShaping = ResponseShaping()

    def _param_table(self) -> dict:
        """Known parameters by name (a subclass for another autopilot names its own)."""
        return _PARAM_BY_NAME

    def __post_init__(self):
        if not (math.isfinite(self.physics_dt_s) and 1e-4 <= self.physics_dt_s <= 0.1):
            raise ValueError("Px4Config.physics_dt_s must be in [1e-4, 0.1] s")
        table = self._param_table()
        for name, value in self.params:
            spec = table.get(name)
            if spec is None:
                raise ValueError(f"{type(self).__name__}.params: unknown parameter {name!r}; "
                                 f"known: {', '.join(sorted(table))}")
            if not (math.isfinite(float(value)) and spec.lo <= float(value) <= spec.hi):
                raise ValueError(f"{type(self).__name__}.params: {name}={value!r} outside "
                                 f"[{spec.lo}, {spec.hi}]")
        for name, hz in self.stream_rates_hz:
            if name not in _STREAM_IDS:
                raise ValueError(f"Px4Config.stream_rates_hz: unknown stream {name!r}")
            if not (math.isfinite(float(hz)) and 0.0 <= float(hz) <= 1000.0):
                raise ValueError(f"Px4Config.stream_rates_hz: {name} rate must be in [0, 1000]")
        if not (isinstance(self.max_datagram_bytes, int) and self.max_datagram_bytes >= 300):
            raise ValueError("Px4Config.max_datagram_bytes must be an int >= 300")
        if not (isinstance(self.max_queued_messages, int) and self.max_queued_messages >= 16):
            raise ValueError("Px4Config.max_queued_messages must be an int >= 16")
        if not (self.mission_item_timeout_s > 0 and self.mission_retries >= 0):
            raise ValueError("Px4Config mission timeout must be > 0 and retries >= 0")
        if not (isinstance(self.max_mission_items, int) and self.max_mission_items >= 1):
            raise ValueError("Px4Config.max_mission_items must be an int >= 1")
        if not (math.isfinite(self.unix_time0_s) and self.unix_time0_s >= 0):
            raise ValueError("Px4Config.unix_time0_s must be finite and >= 0")
        if not (self.takeoff_tolerance_m > 0 and self.max_steps_per_call >= 1):
            raise ValueError("Px4Config.takeoff_tolerance_m must be > 0, max_steps >= 1")


# ---------------------------------------------------------------------------------------
# Geofence geometry (ENU, horizontal)
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FenceZone:
    """One fence zone in world ENU: a polygon (vertices (V, 2)) or a circle."""

    inclusion: bool
    polygon_en_m: tuple[tuple[float, float], ...] = ()
    center_en_m: tuple[float, float] = (math.nan, math.nan)
    radius_m: float = math.nan

    def contains(self, e: float, n: float) -> bool:
        if self.polygon_en_m:
            return _point_in_polygon(e, n, self.polygon_en_m)
        return math.hypot(e - self.center_en_m[0], n - self.center_en_m[1]) <= self.radius_m


_point_in_polygon = point_in_polygon  # shared with the safety layer (aircap.core)


@dataclass
class _MissionTransfer:
    """An upload in progress (vehicle side of the MAVLink mission protocol)."""

    mission_type: int
    count: int
    partner: tuple[int, int]
    items: list = field(default_factory=list)
    last_request_t: float = 0.0
    retries: int = 0


class _Collector:
    """File-like sink for pymavlink's MAVLink.send: collects the packed frames (bounded)."""

    def __init__(self, cap: int):
        self.frames: list[bytes] = []
        self.cap = cap
        self.overflow = 0

    def write(self, buf) -> None:
        if len(self.frames) >= self.cap:  # e.g. a flood of PARAM_REQUEST_LIST between polls
            self.overflow += 1
            return
        self.frames.append(bytes(buf))


class _Geodesy:
    """ENU (about the origin) -> geodetic, linearised with pymap3d about a moving anchor."""

    REANCHOR_M = 50.0

    def __init__(self, origin: GeoOrigin):
        import pymap3d

        self._pm = pymap3d
        self.origin = origin
        self._anchor = None
        self._geo0 = None
        self._jac = None

    def _reanchor(self, e: float, n: float, u: float) -> None:
        o = self.origin
        f = self._pm.enu2geodetic
        g0 = np.array(f(e, n, u, o.lat_deg, o.lon_deg, o.alt_m), dtype=float)
        jac = np.empty((3, 3))
        for k, d in enumerate(((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0))):
            g = np.array(f(e + d[0], n + d[1], u + d[2], o.lat_deg, o.lon_deg, o.alt_m))
            jac[:, k] = g - g0
        self._anchor = (e, n, u)
        self._geo0 = tuple(float(x) for x in g0)
        self._jac = tuple(tuple(float(x) for x in row) for row in jac)

    def to_geodetic(self, enu) -> tuple[float, float, float]:
        e, n, u = float(enu[0]), float(enu[1]), float(enu[2])
        a = self._anchor
        if a is None or abs(e - a[0]) > self.REANCHOR_M or abs(n - a[1]) > self.REANCHOR_M or \
                abs(u - a[2]) > self.REANCHOR_M:
            self._reanchor(e, n, u)
            a = self._anchor
        de, dn, du = e - a[0], n - a[1], u - a[2]
        g, j = self._geo0, self._jac
        return (g[0] + j[0][0] * de + j[0][1] * dn + j[0][2] * du,
                g[1] + j[1][0] * de + j[1][1] * dn + j[1][2] * du,
                g[2] + j[2][0] * de + j[2][1] * dn + j[2][2] * du)

    def to_enu(self, lat_deg, lon_deg, alt_m) -> np.ndarray:
        o = self.origin
        e, n, u = self._pm.geodetic2enu(np.asarray(lat_deg, float), np.asarray(lon_deg, float),
                                        np.asarray(alt_m, float), o.lat_deg, o.lon_deg, o.alt_m)
        return np.stack([np.asarray(e), np.asarray(n), np.asarray(u)], axis=-1)


class _FastPacker:
    """MAVLink 2 framing of one message type without building a pymavlink message object.

    The telemetry streams send ~260 messages per simulated second per vehicle; pymavlink's
    object-per-message path costs ~25 us each, this ~5 us. Byte-identical to pymavlink's
    ``pack`` (tests/test_sitl_px4_core.py checks it); used only when not signing.
    Arguments are given in the message's ``fieldnames`` order (pymavlink's encode order).
    """

    __slots__ = ("msgid", "crc_extra", "st", "perm", "flat", "get", "arrays")

    def __init__(self, cls):
        self.msgid = cls.id
        self.crc_extra = bytes([cls.crc_extra])
        self.st = cls.unpacker
        self.perm = [cls.fieldnames.index(f) for f in cls.ordered_fieldnames]
        self.flat = any(n > 0 for n in cls.array_lengths)
        self.get = operator.itemgetter(*self.perm)
        # positions of the array fields in wire order (pymavlink's array_lengths is in wire
        # order), flattened in pack
        self.arrays = tuple(k for k, n in enumerate(cls.array_lengths) if n > 0)

    def pack(self, mav, args) -> bytes:
        vals = self.get(args)
        if self.flat:
            parts, prev = [], 0
            for k in self.arrays:
                parts.append(vals[prev:k])
                parts.append(tuple(vals[k]))
                prev = k + 1
            parts.append(vals[prev:])
            vals = sum(parts, ())
        payload = self.st.pack(*vals).rstrip(b"\x00")  # MAVLink 2 trailing-zero truncation
        if not payload:
            payload = b"\x00"  # (at least one byte stays)
        msgid = self.msgid
        seq = mav.seq
        body = _HDR2.pack(len(payload), 0, 0, seq, mav.srcSystem, mav.srcComponent,
                          msgid & 0xFFFF, msgid >> 16) + payload
        mav.seq = (seq + 1) & 0xFF
        return b"\xfd" + body + _CRC.pack(_mcrf4xx(body + self.crc_extra))


_HDR2 = struct.Struct("<BBBBBBHB")  # the MAVLink 2 header after the 0xFD marker


def _mcrf4xx(data: bytes) -> int:
    return mavlink2.x25crc(data).crc


try:  # the C CRC that pymavlink itself uses when installed (pymavlink depends on it)
    from fastcrc import crc16 as _fastcrc16

    def _mcrf4xx(data: bytes) -> int:  # noqa: F811
        return _fastcrc16.mcrf4xx(data, 0xFFFF)
except ImportError:  # pragma: no cover - pure-Python fallback above
    pass
_CRC = struct.Struct("<H")
_FAST = {name: _FastPacker(getattr(mavlink2, f"MAVLink_{name.lower()}_message"))
         for name in ("HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT",
                      "LOCAL_POSITION_NED", "ATTITUDE", "ATTITUDE_QUATERNION", "GPS_RAW_INT",
                      "SYSTEM_TIME", "VFR_HUD", "TIMESYNC", "HOME_POSITION")}
# BATTERY_STATUS's wire order differs from its argument order around its arrays: kept out of
# _FAST (whose test pairs argument types with wire-order array lengths), checked in
# tests/test_sitl_campaign.py
_FAST_MORE = {"BATTERY_STATUS": _FastPacker(mavlink2.MAVLink_battery_status_message)}


def _attitude_ned_frd(q_enu_flu) -> tuple[float, float, float, tuple[float, float, float, float]]:
    """(roll, pitch, yaw, q) of R_NED<-FRD from q = R_ENU<-FLU (w, x, y, z); scalar.

    Scalar twin of ``frames.rotation_enu_flu_to_ned_frd`` + ``euler_from_rotation`` +
    ``quaternion_from_rotation`` (numpy per message costs ~80 us; this ~1.5 us). The test
    suite checks it against aircap.core.frames on random attitudes.
    q_NED<-FRD = q_a (x) q (x) q_b with q_a = (0, 1/sqrt2, 1/sqrt2, 0) (ENU<->NED) and
    q_b = (0, 1, 0, 0) (FLU<->FRD), written out (as feeds._ned_quat_from_enu_quat), sign
    chosen with w >= 0; ZYX Euler angles from the quaternion.
    """
    w, x, y, z = q_enu_flu
    nq = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
    k = _SQRT_HALF / nq
    qw, qx, qy, qz = -k * (w + z), -k * (x + y), k * (y - x), k * (z - w)
    if qw < 0.0:
        qw, qx, qy, qz = -qw, -qx, -qy, -qz
    sp = 2.0 * (qw * qy - qz * qx)
    pitch = math.asin(sp if -1.0 <= sp <= 1.0 else math.copysign(1.0, sp))
    roll = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return roll, pitch, yaw, (qw, qx, qy, qz)


_SQRT_HALF = math.sqrt(0.5)


def _finite(*xs) -> bool:
    return all(math.isfinite(x) for x in xs)


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def _int_to_float_bytewise(v: int) -> float:
    return struct.unpack("<f", struct.pack("<i", int(v)))[0]


def _float_to_int_bytewise(f: float) -> int:
    return struct.unpack("<i", struct.pack("<f", float(f)))[0]


_OUT_OF_RANGE_VEL_M_S = 100.0  # setpoints faster than this are nonsense: dropped, not clamped
_OUT_OF_RANGE_POS_M = 100_000.0
_YAW_P_GAIN = 2.0  # 1/s: absolute yaw targets in velocity mode become a yaw rate
_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL |
            M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE |
            M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL |
            M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION |
            M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL |
            M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS |
            M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY | M.MAV_SYS_STATUS_PREARM_CHECK)
# Immutable set points reused every physics step (a frozen dataclass costs ~3 us to build).
_SP_IDLE = Setpoint(SetpointMode.IDLE)
_SP_TERMINATE = Setpoint(SetpointMode.TERMINATE)
_SP_LAND = Setpoint(SetpointMode.LAND)
_SEVERITY = {"emergency": 0, "critical": 2, "error": 3, "warning": 4, "notice": 5, "info": 6}


class Px4Vehicle:
    """One simulated PX4 multicopter (see the module docstring for the contract).

    Hooks for another autopilot's flavour (:mod:`aircap.sim_sitl.ardupilot` subclasses this):
    the class attributes ``PARAM_SPECS`` / ``DEFAULT_RATES`` / ``_HANDLERS`` / ``_EMITTERS``
    and the small ``_*_s`` / ``_*_mode`` / ``_param_*`` methods below.
    """

    PARAM_SPECS: tuple[ParamSpec, ...] = PX4_PARAMS
    DEFAULT_RATES: tuple[tuple[str, float], ...] = DEFAULT_STREAM_RATES_HZ
    _PARAM_INDEX: dict = {p.name: k for k, p in enumerate(PX4_PARAMS)}
    _HANDLERS: dict  # message id -> handler, set after the class (module bottom)
    _EMITTERS: dict  # stream name -> emitter
    _STREAM_BY_ID: dict = _ID_TO_STREAM  # message id -> stream name (SET_MESSAGE_INTERVAL)
    _TX_KEYS: dict = _TX_KEY  # stream name -> its stats key

    def __init__(self, instance: int, model: VehicleModel, config: Px4Config | None = None,
                 origin: GeoOrigin | None = None):
        if not (isinstance(instance, int) and 0 <= instance <= 248):
            raise ValueError("Px4Vehicle instance must be an int in 0..248 (system id i+1)")
        self.instance = instance
        self.system_id = instance + 1
        self.component_id = M.MAV_COMP_ID_AUTOPILOT1
        self.model = model
        self.config = cfg = config or Px4Config()
        self._shaper = Shaper(cfg.response) if cfg.response.active else None
        self.origin = origin or GeoOrigin()
        self._geo = _Geodesy(self.origin)
        self._out = _Collector(cfg.max_queued_messages)
        self.mav = M.MAVLink(self._out, srcSystem=self.system_id, srcComponent=self.component_id)
        self.mav.robust_parsing = False
        mav_signing.setup(self.mav, cfg.signing)
        self.drops: Counter = Counter()
        self.stats: Counter = Counter()
        self.events: deque = deque(maxlen=200)  # (t, text), also sent as STATUSTEXT
        self.last_internal_error = ""

        self.params: dict[str, float] = {p.name: float(p.default) for p in self.PARAM_SPECS}
        if "MAV_SYS_ID" in self.params:
            self.params["MAV_SYS_ID"] = float(self.system_id)
        for name, value in cfg.params:
            self.params[name] = float(value)

        self._rates = dict(self.DEFAULT_RATES)
        self._rates.update({k: float(v) for k, v in cfg.stream_rates_hz})
        self._next_due: dict[str, float] = {}
        self._queue: deque = deque()
        self._sched: list | None = None
        self._next_stream_t = -math.inf  # earliest due stream (poll's nothing-to-do test)
        self._pos_sp_key = None  # (x, y, z, yaw) of the cached POSITION set point
        self._home_key = None  # home the cached HOME_POSITION fields were computed for
        self._hold_sp_key = None  # (hold array, hold yaw, set point) of _hold_setpoint
        self._home_args: tuple = ()
        self._pos_sp = None
        self._derived_key = None
        self._derived: dict = {}

        st = model.state
        self._t = float(st.t_s) if math.isfinite(st.t_s) else 0.0
        spawn = np.array(st.position_enu_m, dtype=float)
        self.home_enu = spawn.copy()
        self.home_yaw = float(st.yaw_rad)
        self.local_origin_enu = spawn.copy() if cfg.local_origin_at_spawn else np.zeros(3)

        self.mode = FlightMode.HOLD
        self.armed = False
        self.terminated = False
        self.setpoint = Setpoint(SetpointMode.IDLE)
        self._hold_enu = spawn.copy()
        self._hold_yaw = self.home_yaw
        self._takeoff_z = math.nan
        self._takeoff_t0, self._takeoff_z0 = 0.0, 0.0
        self._takeoff_rel = float(self.params.get("MIS_TAKEOFF_ALT", 2.5))
        self._rtl_xy = (0.0, 0.0)
        self._rtl_phase = ""
        self._rtl_alt = math.nan
        self._arm_t = -math.inf
        self._has_flown = False
        self._landed_since = None
        self._offboard: dict | None = None  # latest valid offboard setpoint
        self._sp_stream_start = -math.inf
        self._sp_last = -math.inf
        self._gps_lost_since = None
        self._battery_level = 0  # 0 ok, 1 low, 2 critical, 3 emergency
        self.fence: list[FenceZone] = []
        self.fence_breached = False
        self._fence_next_check = -math.inf
        self.missions: dict[int, list] = {0: [], 1: [], 2: []}  # raw items per mission_type
        self._upload: _MissionTransfer | None = None
        self._last_ack: dict[tuple[int, int, int], tuple[float, int]] = {}

    # ------------------------------------------------------------------ public API
    @property
    def state(self) -> VehicleState:
        return self.model.state

    @property
    def last_setpoint_s(self) -> float:
        """Simulated time of the latest valid offboard setpoint (-inf: none yet)."""
        return self._sp_last

    @property
    def time_s(self) -> float:
        """Simulated time the model has been advanced to."""
        return self._t

    def receive(self, data: bytes, now: float) -> None:
        """Feed one datagram from the link. Never raises; bad input is counted in drops."""
        try:
            now = float(now)
            if not math.isfinite(now):
                self.drops["bad_time"] += 1
                return
            self._receive(bytes(data), now)
        except Exception as e:  # noqa: BLE001 - last line of defence: must not crash
            self._internal_error(e)

    def step(self, now: float) -> None:
        """Advance the state machine and the model to ``now`` in fixed physics steps."""
        now = float(now)
        if not math.isfinite(now):
            self.drops["bad_time"] += 1
            return
        dt = self.config.physics_dt_s
        n = 0
        while self._t + dt <= now + 1e-9 and n < self.config.max_steps_per_call:
            self.update(self._t)
            sp = self.setpoint if self._shaper is None else \
                self._shaper.apply(self.setpoint, dt, self.model)
            self.model.step(dt, sp, self.armed)
            self._t += dt
            n += 1
        if n == self.config.max_steps_per_call:
            self.drops["step_overrun"] += 1
            self._t = max(self._t, now - dt)

    def update(self, now: float) -> Setpoint:
        """Run the mode state machine at ``now`` (no physics); returns the new setpoint."""
        try:
            self._update(float(now))
        except Exception as e:  # noqa: BLE001
            self._internal_error(e)
            self.setpoint = self._hold_setpoint()
        return self.setpoint

    def poll(self, now: float) -> list[bytes]:
        """Datagrams to send at ``now``: queued replies, then due telemetry streams."""
        now = float(now)
        if not math.isfinite(now):
            return []
        if now + 1e-9 < self._next_stream_t and not self._out.frames and not self._queue \
                and self._upload is None and self._sched is not None and not self._out.overflow \
                and self.config.signing is None:
            return []  # nothing queued and no stream due (the usual tick between telemetry)
        out = self._out
        if self.config.signing is not None:
            mav_signing.advance(self.mav, self.config.signing, now)
        if out.overflow:
            self.drops["tx_queue_overflow"] += out.overflow
            out.overflow = 0
        out.cap = len(out.frames) + 64  # replies are capped; telemetry always fits
        try:
            if self._upload is not None:
                self._mission_timeouts(now)
            self._emit_streams(now)
        except Exception as e:  # noqa: BLE001
            self._internal_error(e)
        if self._queue:
            frames_out = list(self._queue) + out.frames
            self._queue.clear()
        else:
            frames_out = out.frames
        out.frames = []
        out.cap = self.config.max_queued_messages
        return self._pack(frames_out)

    def _internal_error(self, e: Exception) -> None:
        # A bug, not bad input: counted and kept for the log, never raised into the loop.
        self.drops["internal_error"] += 1
        tb = e.__traceback__
        while tb is not None and tb.tb_next is not None:
            tb = tb.tb_next
        where = f"{tb.tb_frame.f_code.co_name}:{tb.tb_lineno}" if tb is not None else "?"
        self.last_internal_error = f"{type(e).__name__}: {e} at {where}"

    def set_param(self, name: str, value: float) -> None:
        """Set a parameter from the world/test side (validated like PARAM_SET)."""
        idx = self._PARAM_INDEX.get(name)
        spec = self.PARAM_SPECS[idx] if idx is not None else None
        if spec is None or not (math.isfinite(value) and spec.lo <= value <= spec.hi):
            raise ValueError(f"bad parameter {name}={value!r}")
        self.params[name] = float(int(value)) if spec.is_int else float(value)

    # ------------------------------------------------------------------ receive
    def _receive(self, data: bytes, now: float) -> None:
        self.stats["rx_datagrams"] += 1
        i, n = 0, len(data)
        while i < n:
            b = data[i]
            if b == 0xFD:
                if n - i < 12:
                    self.drops["truncated"] += 1
                    return
                length = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
            elif b == 0xFE:
                if n - i < 8:
                    self.drops["truncated"] += 1
                    return
                length = 8 + data[i + 1]
            else:
                j = i + 1
                while j < n and data[j] not in (0xFD, 0xFE):
                    j += 1
                self.drops["bad_prefix"] += 1
                i = j
                continue
            if i + length > n:
                self.drops["truncated"] += 1
                # A frame that does not fit may be garbage that happens to hold a marker:
                # resynchronise on the next marker rather than give up on the datagram.
                i += 1
                continue
            frame = bytearray(data[i:i + length])
            msg = self._decode(frame)
            if msg is None:
                i += 1  # resync one byte on (a real parser does the same)
                continue
            i += length
            self._dispatch(msg, now)

    def _decode(self, frame: bytearray):
        signed = frame[0] == 0xFD and bool(frame[2] & 0x01)
        if frame[0] == 0xFD and (frame[2] & ~0x01):
            self.drops["bad_incompat_flags"] += 1
            return None
        cfg = self.config.signing
        if signed and cfg is not None and not mav_signing.signature_ok(cfg.secret_key, frame):
            self.drops["bad_signature"] += 1
            return None
        try:
            msg = self.mav.decode(frame)
        except mavlink2.MAVError as e:
            text = str(e.message if hasattr(e, "message") else e)
            if "CRC" in text:
                self.drops["bad_crc"] += 1
            elif "signature" in text:
                self.drops["bad_signature" if signed else "unsigned"] += 1
            elif "length" in text:
                self.drops["bad_length"] += 1
            else:
                self.drops["decode_error"] += 1
            return None
        except Exception:  # noqa: BLE001 - pymavlink can raise struct/type errors on junk
            self.drops["decode_error"] += 1
            return None
        if isinstance(msg, mavlink2.MAVLink_unknown):
            self.drops["unknown_message"] += 1
            return None
        return msg

    def _dispatch(self, msg, now: float) -> None:
        handler = self._HANDLERS.get(msg.get_msgId())
        if handler is None:
            self.stats["ignored." + msg.get_type()] += 1
            return
        self.stats["rx." + msg.get_type()] += 1
        handler(self, msg, now)

    def _targets_me(self, msg, broadcast_ok: bool = True) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        ok_sys = ts == self.system_id or (broadcast_ok and ts == 0)
        ok_comp = tc in (0, self.component_id)
        if not (ok_sys and ok_comp):
            self.drops["wrong_target"] += 1
            return False
        return True

    # ------------------------------------------------------------------ handlers
    def _on_heartbeat(self, msg, now):
        pass  # GCS heartbeats are seen (stats) but PX4's data-link-loss failsafe is off

    def _on_timesync(self, msg, now):
        if msg.tc1 == 0:  # a request: answer with our (simulated) clock
            self.mav.timesync_send(int(now * 1e9), msg.ts1)

    def _on_ping(self, msg, now):
        if msg.target_system == 0:  # a request (a reply names its target): answer it
            self.mav.ping_send(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_command_long(self, msg, now):
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7)
        self._on_command(msg, now, params, msg.confirmation)

    def _on_command_int(self, msg, now):
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7, msg.y / 1e7,
                  msg.z)
        self._on_command(msg, now, params, 0)

    def _on_command(self, msg, now, p, confirmation):
        cmd = msg.command
        broadcast_ok = cmd in (M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                               M.MAV_CMD_REQUEST_PROTOCOL_VERSION)
        if msg.target_system == 0 and not broadcast_ok:
            self.drops["wrong_target"] += 1
            return
        if not self._targets_me(msg, broadcast_ok=broadcast_ok):
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        key = (cmd, *src, *(x if math.isfinite(x) else repr(x) for x in p))
        prev = self._last_ack.get(key)
        if confirmation > 0 and prev is not None and now - prev[0] < 2.0:
            # A retransmission of a command already executed: repeat the ack (MAVLink
            # command protocol) without executing twice.
            self.stats["command_retry"] += 1
            self._ack(cmd, prev[1], src)
            return
        try:
            result = self._execute(cmd, p, now, src)
        except (ValueError, OverflowError, struct.error):
            self.drops["bad_command_param"] += 1
            result = M.MAV_RESULT_DENIED
        if result is None:
            return
        self._last_ack[key] = (now, result)
        if len(self._last_ack) > 64:
            self._last_ack.pop(next(iter(self._last_ack)))
        self._ack(cmd, result, src)

    def _ack(self, cmd, result, src):
        self.mav.command_ack_send(cmd, result, 0, 0, src[0], src[1])

    def _execute(self, cmd: int, p, now: float, src) -> int | None:
        R = M
        if cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            force = abs(p[1] - 21196.0) < 0.5
            if p[0] > 0.5:
                return self._arm(now, force)
            return self._disarm(now, force)
        if cmd == R.MAV_CMD_NAV_TAKEOFF:
            return self._cmd_takeoff(now, p[6])
        if cmd in (R.MAV_CMD_NAV_LAND, R.MAV_CMD_NAV_RETURN_TO_LAUNCH):
            if not self.armed:  # nothing to land: refuse rather than leave an unarmable mode
                self._event(now, "Land/Return denied: not armed", "warning")
                return R.MAV_RESULT_DENIED
            return self._set_mode(FlightMode.LAND if cmd == R.MAV_CMD_NAV_LAND
                                  else FlightMode.RTL, now)
        if cmd == R.MAV_CMD_DO_SET_MODE:
            if not (int(p[0]) & 1):
                return R.MAV_RESULT_UNSUPPORTED  # only custom (PX4) modes
            mode = mode_from_command(p[1], p[2])
            if mode is None:
                self.drops["unknown_mode"] += 1
                return R.MAV_RESULT_DENIED
            if mode is FlightMode.TAKEOFF:
                return self._cmd_takeoff(now, math.nan)
            if mode in (FlightMode.LAND, FlightMode.RTL) and not self.armed:
                return R.MAV_RESULT_DENIED
            return self._set_mode(mode, now)
        if cmd == R.MAV_CMD_DO_REPOSITION:
            return self._reposition(now, p)
        if cmd == R.MAV_CMD_DO_FLIGHTTERMINATION:
            if p[0] > 0.5:
                self._terminate(now, "flight termination commanded")
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(int(p[0]), now)
        if cmd == R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_autopilot_version()
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_GET_HOME_POSITION:
            return self._request_message(R.MAVLINK_MSG_ID_HOME_POSITION, now)
        if cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(int(p[0]), p[1], now)
        if cmd == R.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(p[0])
            if not 0 <= msg_id <= 0xFFFF:
                self.drops["bad_command_param"] += 1
                return R.MAV_RESULT_DENIED
            name = self._STREAM_BY_ID.get(msg_id)
            hz = self._rates.get(name, 0.0) if name else 0.0
            self.mav.message_interval_send(msg_id, int(1e6 / hz) if hz > 0 else -1)
            return R.MAV_RESULT_ACCEPTED
        self.drops["unsupported_command"] += 1
        return R.MAV_RESULT_UNSUPPORTED

    def _on_set_position_target_local_ned(self, msg, now):
        if not self._targets_me(msg):
            return
        mask = msg.type_mask
        use_pos = (mask & 0x7) == 0
        use_vel = (mask & 0x38) != 0x38
        use_acc = (mask & 0x1C0) != 0x1C0
        use_yaw = not (mask & 1024)
        use_yaw_rate = not (mask & 2048)
        if msg.coordinate_frame not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_NED):
            self.drops["unsupported_frame"] += 1
            return
        if msg.coordinate_frame == M.MAV_FRAME_BODY_NED:
            use_pos = False  # PX4 ignores position in BODY_NED
        if not (use_pos or use_vel):
            self.drops["unsupported_setpoint" if use_acc else "invalid_setpoint"] += 1
            return
        pos = (msg.x, msg.y, msg.z)
        vel = tuple(0.0 if (mask & b) else v for v, b in
                    zip((msg.vx, msg.vy, msg.vz), (8, 16, 32), strict=True))
        used = list(vel) if use_vel else []
        if use_pos:
            used += pos
        if use_yaw:
            used.append(msg.yaw)
        if use_yaw_rate:
            used.append(msg.yaw_rate)
        if not _finite(*used):
            self.drops["non_finite"] += 1
            return
        if (use_vel and max(abs(v) for v in vel) > _OUT_OF_RANGE_VEL_M_S) or \
                (use_pos and max(abs(x) for x in pos) > _OUT_OF_RANGE_POS_M) or \
                (use_yaw and abs(msg.yaw) > 100.0) or (use_yaw_rate and abs(msg.yaw_rate) > 100.0):
            self.drops["out_of_range"] += 1
            return
        sp: dict = {"frame": msg.coordinate_frame, "t": now}
        if use_pos:
            sp["position_enu"] = self.local_origin_enu + frames.ned_to_enu(np.array(pos))
        if use_vel:
            if msg.coordinate_frame == M.MAV_FRAME_BODY_NED:
                # heading frame, NED-style axes (x fwd, y right, z down) -> FLU -> world ENU
                v_flu = frames.frd_to_flu(np.array(vel))
                sp["velocity_enu"] = frames.heading_to_world(v_flu, self.state.yaw_rad)
            else:
                sp["velocity_enu"] = frames.ned_to_enu(np.array(vel))
        sp["yaw_enu"] = float(frames.yaw_ned_to_enu(msg.yaw)) if use_yaw else math.nan
        sp["yaw_rate_enu"] = -float(msg.yaw_rate) if use_yaw_rate else math.nan  # CW -> CCW
        self._offboard = sp
        if now - self._sp_last > 0.5:  # a gap longer than the 2 Hz minimum restarts the stream
            self._sp_stream_start = now
        self._sp_last = now
        self.stats["offboard_setpoints"] += 1

    def _on_param_request_list(self, msg, now):
        if not self._targets_me(msg):
            return
        for idx in range(len(self.PARAM_SPECS)):
            self._send_param(idx)

    def _on_param_request_read(self, msg, now):
        if not self._targets_me(msg):
            return
        idx = msg.param_index
        if idx < 0:
            name = _param_name(msg.param_id)
            idx = self._PARAM_INDEX.get(name, -1)
        if not (0 <= idx < len(self.PARAM_SPECS)):
            self.drops["unknown_param"] += 1  # PX4 does not answer unknown parameters
            return
        self._send_param(idx)

    def _on_param_set(self, msg, now):
        if not self._targets_me(msg):
            return
        name = _param_name(msg.param_id)
        idx = self._PARAM_INDEX.get(name)
        if idx is None:
            self.drops["unknown_param"] += 1
            return
        spec = self.PARAM_SPECS[idx]
        value = self._param_value_from_set(spec, msg)
        if not (math.isfinite(value) and spec.lo <= value <= spec.hi) or \
                (spec.is_int and value != int(value)) or name == "MAV_SYS_ID":
            self.drops["bad_param"] += 1
            self._send_param(idx)  # echo the unchanged value so the client sees the refusal
            return
        self.params[name] = float(value)
        self._send_param(idx)

    def _param_value_from_set(self, spec: ParamSpec, msg) -> float:
        """PARAM_SET's value as a number (PX4: INT32 bytewise in the float field)."""
        if not spec.is_int:
            return msg.param_value
        if msg.param_type not in (M.MAV_PARAM_TYPE_INT32, M.MAV_PARAM_TYPE_UINT32,
                                  M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_UINT8,
                                  M.MAV_PARAM_TYPE_INT16, M.MAV_PARAM_TYPE_UINT16):
            return msg.param_value  # c-cast sender: take the float as the value
        return float(_float_to_int_bytewise(msg.param_value))

    def _send_param(self, idx: int) -> None:
        spec = self.PARAM_SPECS[idx]
        v = self.params[spec.name]
        n = len(self.PARAM_SPECS)
        if spec.is_int:  # PX4 encodes integers bytewise in the float field
            self.mav.param_value_send(spec.name.encode(), _int_to_float_bytewise(int(v)),
                                      M.MAV_PARAM_TYPE_INT32, n, idx)
        else:
            self.mav.param_value_send(spec.name.encode(), v, M.MAV_PARAM_TYPE_REAL32, n, idx)

    # mission protocol ----------------------------------------------------------------
    def _on_mission_count(self, msg, now):
        if not self._targets_me(msg, broadcast_ok=False):
            return
        mt = msg.mission_type
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mt not in self.missions:
            self.drops["mission_unsupported_type"] += 1
            self.mav.mission_ack_send(src[0], src[1], M.MAV_MISSION_UNSUPPORTED, mt)
            return
        if msg.count > self.config.max_mission_items:
            self.drops["mission_no_space"] += 1
            self.mav.mission_ack_send(src[0], src[1], M.MAV_MISSION_NO_SPACE, mt)
            return
        if msg.count == 0:
            self._store_mission(mt, [], src)
            return
        self._upload = _MissionTransfer(mt, msg.count, src, last_request_t=now)
        self.mav.mission_request_int_send(src[0], src[1], 0, mt)

    def _mission_timeouts(self, now: float) -> None:
        up = self._upload
        if up is None or now - up.last_request_t < self.config.mission_item_timeout_s:
            return
        if up.retries >= self.config.mission_retries:
            self.drops["mission_timeout"] += 1
            self._upload = None
            self.mav.mission_ack_send(up.partner[0], up.partner[1],
                                      M.MAV_MISSION_OPERATION_CANCELLED, up.mission_type)
            return
        up.retries += 1
        up.last_request_t = now
        self.stats["mission_request_retries"] += 1
        self.mav.mission_request_int_send(up.partner[0], up.partner[1], len(up.items),
                                          up.mission_type)

    def _on_mission_item_int(self, msg, now):
        self._on_mission_item(msg, now, int(msg.x), int(msg.y))

    def _on_mission_item_float(self, msg, now):
        if not self._targets_me(msg, broadcast_ok=False):
            return
        if not _finite(msg.x, msg.y):
            self.drops["non_finite"] += 1
            return
        if abs(msg.x) > 90 or abs(msg.y) > 180:
            self.drops["out_of_range"] += 1
            return
        self._on_mission_item(msg, now, int(round(msg.x * 1e7)), int(round(msg.y * 1e7)))

    def _on_mission_item(self, msg, now, lat_e7: int, lon_e7: int):
        if not self._targets_me(msg, broadcast_ok=False):
            return
        up = self._upload
        if up is None or msg.mission_type != up.mission_type:
            self.drops["mission_unexpected_item"] += 1
            return
        expected = len(up.items)
        if msg.seq != expected:
            self.drops["mission_wrong_seq"] += 1
            self.mav.mission_request_int_send(up.partner[0], up.partner[1], expected,
                                              up.mission_type)
            return
        item = (msg.command, msg.frame, float(msg.param1), float(msg.param2),
                float(msg.param3), float(msg.param4), lat_e7, lon_e7, float(msg.z))
        up.items.append(item)
        up.retries = 0
        up.last_request_t = now
        if len(up.items) < up.count:
            self.mav.mission_request_int_send(up.partner[0], up.partner[1], len(up.items),
                                              up.mission_type)
            return
        self._upload = None
        self._store_mission(up.mission_type, up.items, up.partner)

    def _store_mission(self, mt: int, items: list, partner) -> None:
        if mt == M.MAV_MISSION_TYPE_FENCE:
            result, zones = self._parse_fence(items)
            if result != M.MAV_MISSION_ACCEPTED:
                self.drops["mission_invalid_fence"] += 1
                self.mav.mission_ack_send(partner[0], partner[1], result, mt)
                return
            self.fence = zones
            self.fence_breached = False
            self._event(0.0, f"geofence stored: {len(zones)} zone(s)", "info", send=False)
        self.missions[mt] = list(items)
        self.mav.mission_ack_send(partner[0], partner[1], M.MAV_MISSION_ACCEPTED, mt)

    def _parse_fence(self, items: list) -> tuple[int, list[FenceZone]]:
        zones: list[FenceZone] = []
        i = 0
        ok_frames = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_INT,
                     M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        while i < len(items):
            cmd, frame, p1 = items[i][0], items[i][1], items[i][2]
            if frame not in ok_frames:  # MAVSDK 4.1 sends frame 0 (GLOBAL) for fence items
                return M.MAV_MISSION_UNSUPPORTED_FRAME, []
            lat, lon = items[i][6], items[i][7]
            if not (-900_000_000 <= lat <= 900_000_000):
                return M.MAV_MISSION_INVALID_PARAM5_X, []
            if not (-1_800_000_000 <= lon <= 1_800_000_000):
                return M.MAV_MISSION_INVALID_PARAM6_Y, []
            if cmd in (M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                       M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
                if not (math.isfinite(p1) and p1 >= 3 and p1 == int(p1)):
                    return M.MAV_MISSION_INVALID_PARAM1, []
                nv = int(p1)
                group = items[i:i + nv]
                if len(group) < nv or any(g[0] != cmd or g[2] != p1 for g in group):
                    return M.MAV_MISSION_INVALID_SEQUENCE, []
                for g in group:
                    if not (-900_000_000 <= g[6] <= 900_000_000 and
                            -1_800_000_000 <= g[7] <= 1_800_000_000):
                        return M.MAV_MISSION_INVALID_PARAM5_X, []
                enu = self._geo.to_enu([g[6] / 1e7 for g in group], [g[7] / 1e7 for g in group],
                                       [self.origin.alt_m] * nv)
                poly = tuple((float(e), float(n)) for e, n, _ in enu)
                zones.append(FenceZone(cmd == M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                                       polygon_en_m=poly))
                i += nv
            elif cmd in (M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
                         M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION):
                if not (math.isfinite(p1) and 0 < p1 < 1e6):
                    return M.MAV_MISSION_INVALID_PARAM1, []
                e, n, _ = self._geo.to_enu(lat / 1e7, lon / 1e7, self.origin.alt_m)
                zones.append(FenceZone(cmd == M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
                                       center_en_m=(float(e), float(n)), radius_m=float(p1)))
                i += 1
            elif cmd == M.MAV_CMD_NAV_FENCE_RETURN_POINT:
                i += 1
            else:
                return M.MAV_MISSION_UNSUPPORTED, []
        return M.MAV_MISSION_ACCEPTED, zones

    def _on_mission_request_list(self, msg, now):
        if not self._targets_me(msg, broadcast_ok=False):
            return
        mt = msg.mission_type
        if mt not in self.missions:
            self.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(),
                                      M.MAV_MISSION_UNSUPPORTED, mt)
            return
        self.mav.mission_count_send(msg.get_srcSystem(), msg.get_srcComponent(),
                                    len(self.missions[mt]), mt)

    def _on_mission_request(self, msg, now):
        if not self._targets_me(msg, broadcast_ok=False):
            return
        items = self.missions.get(msg.mission_type)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if items is None or not (0 <= msg.seq < len(items)):
            self.drops["mission_bad_request"] += 1
            self.mav.mission_ack_send(src[0], src[1], M.MAV_MISSION_INVALID_SEQUENCE,
                                      msg.mission_type)
            return
        cmd, frame, p1, p2, p3, p4, x, y, z = items[msg.seq]
        self.mav.mission_item_int_send(src[0], src[1], msg.seq, frame, cmd, 0, 1, p1, p2, p3,
                                       p4, x, y, z, msg.mission_type)

    def _on_mission_clear_all(self, msg, now):
        if not self._targets_me(msg, broadcast_ok=False):
            return
        types = list(self.missions) if msg.mission_type == M.MAV_MISSION_TYPE_ALL \
            else [msg.mission_type]
        for mt in types:
            if mt in self.missions:
                self.missions[mt] = []
                if mt == M.MAV_MISSION_TYPE_FENCE:
                    self.fence = []
                    self.fence_breached = False
        self.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(),
                                  M.MAV_MISSION_ACCEPTED, msg.mission_type)

    def _on_mission_ack(self, msg, now):
        pass  # end of a download: nothing to do on our side

    # ------------------------------------------------------------------ commands
    def _prearm_failures(self) -> list[str]:
        st = self.state
        fails = []
        if self.terminated:
            fails.append("flight terminated, reboot required")
        if not st.extra.get("gps_fix", True):
            fails.append("no GPS fix")
        rem = st.battery_remaining
        if math.isfinite(rem) and rem < self.params["BAT_CRIT_THR"]:
            fails.append("battery critical")
        if self.mode in RC_MODES:
            fails.append("no RC for manual mode")
        if self.mode in (FlightMode.LAND, FlightMode.RTL, FlightMode.MISSION):
            fails.append("not in an armable mode")
        if self.mode is FlightMode.OFFBOARD and not self._offboard_available(self._t):
            fails.append("no offboard signal")
        if self.fence and self._fence_violation(np.array(st.position_enu_m)):
            fails.append("outside geofence")
        return fails

    def _arm(self, now, force) -> int:
        if self.armed:
            return M.MAV_RESULT_ACCEPTED
        fails = self._prearm_failures()
        if fails and not (force and not self.terminated):
            self._event(now, "Arming denied: " + fails[0], "critical")
            return M.MAV_RESULT_DENIED
        self.armed = True
        self._arm_t = now
        self._has_flown = False
        self._landed_since = None
        self.home_enu = np.array(self.state.position_enu_m, dtype=float)  # PX4 sets home at arming
        self.home_yaw = float(self.state.yaw_rad)
        self._enter_mode(self.mode, now)
        self._event(now, "Armed", "info")
        self._emit("HOME_POSITION", now)  # PX4 publishes the new home right away
        return M.MAV_RESULT_ACCEPTED

    def _disarm(self, now, force) -> int:
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not self.state.on_ground and not force:
            self._event(now, "Disarming denied: not landed", "critical")
            return M.MAV_RESULT_DENIED
        self._do_disarm(now, "commanded")
        return M.MAV_RESULT_ACCEPTED

    def _do_disarm(self, now, why: str) -> None:
        self.armed = False
        self.setpoint = Setpoint(SetpointMode.IDLE)
        if self.mode in (FlightMode.LAND, FlightMode.RTL, FlightMode.TAKEOFF):
            self.mode = FlightMode.HOLD
        self._event(now, f"Disarmed ({why})", "info")

    def _cmd_takeoff(self, now, alt_amsl) -> int:
        if self.terminated:
            return M.MAV_RESULT_DENIED
        home_amsl = self.origin.alt_m + float(self.home_enu[2])
        if math.isfinite(alt_amsl) and abs(alt_amsl) < 1e5:
            rel = alt_amsl - home_amsl
            if rel < 1.0:
                rel = self.params["MIS_TAKEOFF_ALT"]
        else:
            rel = self.params["MIS_TAKEOFF_ALT"]
        self._takeoff_rel = max(1.0, float(rel))
        self.mode = FlightMode.TAKEOFF
        self._enter_mode(FlightMode.TAKEOFF, now)
        return M.MAV_RESULT_ACCEPTED

    def _reposition(self, now, p) -> int:
        """MAV_CMD_DO_REPOSITION (MAVSDK goto_location): Hold at lat/lon/alt (AMSL).

        NaN lat/lon keep the current horizontal position, NaN alt the current altitude;
        param4 is the yaw (rad, NED), NaN keeps the current one (PX4 semantics).
        """
        if not self.armed or self.state.on_ground:
            return M.MAV_RESULT_DENIED
        lat, lon, alt, yaw = p[4], p[5], p[6], p[3]
        pos = np.array(self.state.position_enu_m, dtype=float)
        target = pos.copy()
        if math.isfinite(lat) and math.isfinite(lon):
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                self.drops["bad_command_param"] += 1
                return M.MAV_RESULT_DENIED
            target[:2] = self._geo.to_enu(lat, lon, self.origin.alt_m)[:2]
        if math.isfinite(alt):
            target[2] = alt - self.origin.alt_m
        if np.linalg.norm(target - pos) > 10_000.0 or target[2] < float(self.home_enu[2]):
            self.drops["bad_command_param"] += 1
            return M.MAV_RESULT_DENIED
        self.mode = FlightMode.HOLD
        self._hold_enu = target
        self._hold_yaw = float(frames.yaw_ned_to_enu(yaw)) if math.isfinite(yaw) \
            else float(self.state.yaw_rad)
        self._event(now, "Reposition", "info", send=False)
        return M.MAV_RESULT_ACCEPTED

    def _set_mode(self, mode: FlightMode, now) -> int:
        if self.terminated:
            return M.MAV_RESULT_DENIED
        if mode is FlightMode.TERMINATED:
            return M.MAV_RESULT_DENIED
        if mode in RC_MODES:
            self._event(now, "Mode switch denied: no RC", "critical")
            return M.MAV_RESULT_DENIED
        if mode is FlightMode.MISSION:
            self._event(now, "Mode switch denied: no mission", "critical")
            return M.MAV_RESULT_DENIED
        if mode is FlightMode.OFFBOARD and not self._offboard_available(now):
            self._event(now, "Switching to Offboard is currently not available", "critical")
            return M.MAV_RESULT_DENIED
        if mode is FlightMode.READY:
            mode = FlightMode.HOLD
        self.mode = mode
        self._enter_mode(mode, now)
        return M.MAV_RESULT_ACCEPTED

    def _offboard_available(self, now) -> bool:
        # PX4: a setpoint stream above 2 Hz, seen for more than 1 s before the switch.
        return self._offboard is not None and now - self._sp_last <= 0.5 and \
            now - self._sp_stream_start >= 1.0

    def _enter_mode(self, mode: FlightMode, now) -> None:
        st = self.state
        pos = np.array(st.position_enu_m, dtype=float)
        if mode is FlightMode.HOLD:
            self._hold_enu, self._hold_yaw = pos, float(st.yaw_rad)
        elif mode is FlightMode.TAKEOFF:
            self._hold_enu = np.array([pos[0], pos[1], 0.0])
            self._hold_yaw = float(st.yaw_rad)
            self._takeoff_z = float(self.home_enu[2]) + self._takeoff_rel
            if not st.on_ground:  # a takeoff in the air never descends
                self._takeoff_z = max(self._takeoff_z, float(pos[2]))
            self._takeoff_t0, self._takeoff_z0 = now, float(pos[2])
        elif mode is FlightMode.RTL:
            self._rtl_phase = "climb"
            self._rtl_xy = (float(pos[0]), float(pos[1]))
            self._rtl_alt = max(pos[2], float(self.home_enu[2]) + self._rtl_return_alt_m())
            self._hold_yaw = float(st.yaw_rad)
        self._event(now, f"mode {mode.name}", "info", send=False)

    def _request_message(self, msg_id: int, now) -> int:
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._send_autopilot_version()
            return M.MAV_RESULT_ACCEPTED
        name = self._STREAM_BY_ID.get(msg_id)
        if name is None:
            self.drops["unsupported_message_request"] += 1
            return M.MAV_RESULT_UNSUPPORTED
        self._emit(name, now)
        return M.MAV_RESULT_ACCEPTED

    def _set_interval(self, msg_id: int, interval_us: float, now) -> int:
        name = self._STREAM_BY_ID.get(msg_id)
        if name is None or name == "AUTOPILOT_VERSION" or not math.isfinite(interval_us):
            self.drops["unsupported_message_interval"] += 1
            return M.MAV_RESULT_DENIED
        if interval_us < -0.5:
            if name == "HEARTBEAT":  # PX4 never disables its heartbeat: link-loss detection
                return M.MAV_RESULT_DENIED
            self._rates[name] = 0.0
        elif interval_us < 0.5:
            self._rates[name] = dict(self.DEFAULT_RATES).get(name, 0.0)
        else:
            self._rates[name] = min(1000.0, 1e6 / interval_us)
        self._next_due.pop(name, None)
        self._sched = None
        self._next_stream_t = -math.inf
        return M.MAV_RESULT_ACCEPTED

    def _send_autopilot_version(self) -> None:
        caps = (M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT |
                M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE |
                M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED |
                M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 |
                M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE)
        sw = (1 << 24) | (14 << 16) | (0 << 8) | 255  # v1.14.0 release
        self.mav.autopilot_version_send(caps, sw, sw, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                        0, 0, 0x5A0000 + self.system_id)

    def _terminate(self, now, why: str) -> None:
        self.terminated = True
        self.mode = FlightMode.TERMINATED
        self.armed = False
        self.setpoint = Setpoint(SetpointMode.TERMINATE)
        self._event(now, f"Flight termination: {why}", "emergency")

    def _event(self, now, text: str, severity: str = "info", send: bool = True) -> None:
        self.events.append((now, text))
        if send:
            self.mav.statustext_send(_SEVERITY[severity], text.encode()[:50])

    # ------------------------------------------------------------------ state machine
    # (hooks: the parameters that drive the shared state machine, PX4's names here)
    def _landed_disarm_delay_s(self) -> float:
        """Seconds landed after a flight before auto-disarm (< 0: never)."""
        return self.params["COM_DISARM_LAND"]

    def _preflight_disarm_delay_s(self) -> float:
        """Seconds armed on the ground without a takeoff before auto-disarm (<= 0: never)."""
        return self.params["COM_DISARM_PRFLT"]

    def _velocity_limits(self) -> tuple[float, float, float, float]:
        """(horizontal m/s, up m/s, down m/s, yaw rate rad/s) caps of velocity setpoints."""
        p = self.params
        return (p["MPC_XY_VEL_MAX"], p["MPC_Z_VEL_MAX_UP"], p["MPC_Z_VEL_MAX_DN"],
                math.radians(p["MC_YAWRATE_MAX"]))

    def _rtl_return_alt_m(self) -> float:
        """Return altitude above home."""
        return self.params["RTL_RETURN_ALT"]

    def _after_takeoff_mode(self) -> FlightMode:
        """Mode once a takeoff reached its altitude."""
        return FlightMode.HOLD

    def _failsafe(self, mode_or_action, now, why: str) -> None:
        if mode_or_action == "disarm":
            self._do_disarm(now, why)
            return
        if mode_or_action is FlightMode.TERMINATED:
            self._terminate(now, why)
            return
        if self.mode is mode_or_action:
            return
        self.mode = mode_or_action
        self._enter_mode(mode_or_action, now)
        self._event(now, f"Failsafe: {why}, {mode_or_action.name}", "critical")

    def _update(self, now: float) -> None:
        st = self.state
        if self.terminated:
            self.setpoint = _SP_TERMINATE
            return
        if not self.armed:
            self.setpoint = _SP_IDLE
            return
        pos = st.position_enu_m
        if not _finite(*pos):
            self.drops["non_finite_state"] += 1
            self._failsafe(FlightMode.LAND, now, "bad state estimate")
        # landing detection and auto-disarm (COM_DISARM_LAND / COM_DISARM_PRFLT)
        if not st.on_ground:
            self._has_flown = True
            self._landed_since = None
        elif self._has_flown:
            if self._landed_since is None:
                self._landed_since = now
            t_land = self._landed_disarm_delay_s()
            if t_land >= 0 and now - self._landed_since >= t_land and \
                    self.mode is not FlightMode.TAKEOFF:
                self._do_disarm(now, "landed")
                return
        else:
            t_pre = self._preflight_disarm_delay_s()
            if t_pre > 0 and now - self._arm_t >= t_pre and self.mode is not FlightMode.TAKEOFF \
                    and not (self.mode is FlightMode.OFFBOARD and self._offboard_moving()):
                self._do_disarm(now, "no takeoff")
                return
        self._check_failsafes(now, pos, st)
        if self.terminated or not self.armed:
            self.setpoint = _SP_TERMINATE if self.terminated else _SP_IDLE
            return
        self.setpoint = self._mode_setpoint(now, pos, st)

    def _offboard_moving(self) -> bool:
        sp = self._offboard
        return sp is not None and ("position_enu" in sp or
                                   float(np.abs(sp.get("velocity_enu", np.zeros(3))).max()) > 0.05)

    def _check_failsafes(self, now, pos, st) -> None:
        in_air = not st.on_ground
        # offboard loss: COM_OF_LOSS_T then COM_OBL_RC_ACT
        if self.mode is FlightMode.OFFBOARD and now - self._sp_last > self.params["COM_OF_LOSS_T"]:
            self._failsafe(mode_for_offboard_loss(int(self.params["COM_OBL_RC_ACT"])), now,
                           "offboard signal lost")
        # geofence (PX4 checks at its position rate; 20 Hz is plenty here)
        if self.fence or self.params["GF_MAX_HOR_DIST"] > 0 or self.params["GF_MAX_VER_DIST"] > 0:
            if now >= self._fence_next_check:
                self._fence_next_check = now + 0.05
                breached = in_air and self._fence_violation(pos)
                if breached and not self.fence_breached:
                    self.stats["geofence_breaches"] += 1
                    action = int(self.params["GF_ACTION"])
                    target = mode_for_geofence_action(action)
                    self._event(now, "Geofence violated", "critical")
                    if target is not None:
                        self._failsafe(target, now, "geofence breach")
                self.fence_breached = breached
        # GPS loss in the air: PX4 lands (descends) after COM_POS_FS_DELAY
        if not st.extra.get("gps_fix", True):
            if self._gps_lost_since is None:
                self._gps_lost_since = now
            if in_air and now - self._gps_lost_since >= self.params["COM_POS_FS_DELAY"] and \
                    self.mode is not FlightMode.LAND:
                self._failsafe(FlightMode.LAND, now, "no position")
        else:
            self._gps_lost_since = None
        # battery: COM_LOW_BAT_ACT at BAT_CRIT_THR / BAT_EMERGEN_THR
        rem = st.battery_remaining
        if math.isfinite(rem):
            level = 3 if rem < self.params["BAT_EMERGEN_THR"] else \
                2 if rem < self.params["BAT_CRIT_THR"] else \
                1 if rem < self.params["BAT_LOW_THR"] else 0
            if level > self._battery_level:
                self._event(now, f"Battery {('', 'low', 'critical', 'emergency')[level]}",
                            "critical")
                act = int(self.params["COM_LOW_BAT_ACT"])
                if in_air and level >= 2 and act != LowBatteryAction.WARN:
                    if act == LowBatteryAction.LAND or level == 3:
                        self._failsafe(FlightMode.LAND, now, "battery")
                    elif self.mode is not FlightMode.LAND:
                        self._failsafe(FlightMode.RTL, now, "battery")
            self._battery_level = level

    def _fence_violation(self, pos) -> bool:
        e, n, u = float(pos[0]), float(pos[1]), float(pos[2])
        hor = self.params["GF_MAX_HOR_DIST"]
        ver = self.params["GF_MAX_VER_DIST"]
        if hor > 0 and math.hypot(e - self.home_enu[0], n - self.home_enu[1]) > hor:
            return True
        if ver > 0 and u - self.home_enu[2] > ver:
            return True
        return self._zone_violation(e, n)

    def _zone_violation(self, e: float, n: float) -> bool:
        """Outside every inclusion zone (when there is one) or inside an exclusion zone."""
        if not self.fence:
            return False
        inclusions = [z for z in self.fence if z.inclusion]
        if inclusions and not any(z.contains(e, n) for z in inclusions):
            return True
        return any(z.contains(e, n) for z in self.fence if not z.inclusion)

    def _hold_setpoint(self) -> Setpoint:
        p = self._hold_enu
        hk = self._hold_sp_key
        if hk is not None and hk[0] is p and hk[1] == self._hold_yaw and hk[2] is self._pos_sp:
            return hk[2]  # same hold target object (it is replaced, never modified in place)
        sp = self._position_setpoint(float(p[0]), float(p[1]), float(p[2]), self._hold_yaw)
        self._hold_sp_key = (p, self._hold_yaw, sp)
        return sp

    def _position_setpoint(self, x: float, y: float, z: float, yaw: float) -> Setpoint:
        """Setpoint(POSITION, (x, y, z), yaw), reused while the target is unchanged."""
        key = (x, y, z, yaw)
        if key != self._pos_sp_key:  # NaN never equals: a NaN target is simply rebuilt
            self._pos_sp_key = key
            self._pos_sp = Setpoint(SetpointMode.POSITION, (x, y, z), yaw)
        return self._pos_sp

    def _mode_setpoint(self, now, pos, st) -> Setpoint:
        mode = self.mode
        if mode is FlightMode.OFFBOARD:
            return self._offboard_setpoint(st)
        if mode is FlightMode.LAND:
            return _SP_LAND
        if mode is FlightMode.TAKEOFF:
            z = self._takeoff_z
            rate = self._takeoff_climb_m_s()
            if rate > 0.0:  # the target climbs at this rate (ArduCopter ramps its take-off)
                z = min(z, self._takeoff_z0 + rate * max(0.0, now - self._takeoff_t0))
            target = (float(self._hold_enu[0]), float(self._hold_enu[1]), z)
            if pos[2] >= self._takeoff_z - self.config.takeoff_tolerance_m:
                self.mode = self._after_takeoff_mode()  # PX4 loiters at the takeoff point
                self._hold_enu = np.array(target)
                self._event(now, "Takeoff complete, Hold", "info", send=False)
            return self._position_setpoint(*target, self._hold_yaw)
        if mode is FlightMode.RTL:
            home = self.home_enu
            if self._rtl_phase == "climb":
                if pos[2] >= self._rtl_alt - 0.5:
                    self._rtl_phase = "return"
                return self._position_setpoint(self._rtl_xy[0], self._rtl_xy[1],
                                               self._rtl_alt, self._hold_yaw)
            if self._rtl_phase == "return":
                if math.hypot(pos[0] - home[0], pos[1] - home[1]) < 1.0:
                    self._rtl_phase = "land"
                return self._position_setpoint(float(home[0]), float(home[1]),
                                               self._rtl_alt, self._hold_yaw)
            return _SP_LAND
        # HOLD (and READY): loiter in the air, idle on the ground before a takeoff
        if st.on_ground and not self._has_flown:
            return _SP_IDLE
        if st.on_ground:
            return _SP_LAND
        return self._hold_setpoint()

    def _takeoff_climb_m_s(self) -> float:
        """Rate at which the take-off target rises (0: the target is the altitude at once,
        PX4's take-off)."""
        return 0.0

    def _offboard_setpoint(self, st) -> Setpoint:
        sp = self._offboard
        if sp is None:
            return self._hold_setpoint()
        yaw_t = sp["yaw_enu"]
        yaw_rate = sp["yaw_rate_enu"]
        if "position_enu" in sp:
            p = sp["position_enu"]
            return self._position_setpoint(float(p[0]), float(p[1]), float(p[2]),
                                           yaw_t if math.isfinite(yaw_t) else st.yaw_rad)
        v = sp["velocity_enu"]
        vxy = math.hypot(v[0], v[1])
        vmax, vup, vdn, yaw_rate_max = self._velocity_limits()
        s = min(1.0, vmax / vxy) if vxy > 0 else 1.0
        vz = _clamp(float(v[2]), -vdn, vup)
        if not math.isfinite(yaw_rate):
            yaw_rate = _YAW_P_GAIN * float(frames.wrap_angle(yaw_t - st.yaw_rad)) \
                if math.isfinite(yaw_t) else 0.0
        yaw_rate = _clamp(yaw_rate, -yaw_rate_max, yaw_rate_max)
        return Setpoint(SetpointMode.VELOCITY, velocity_enu_m_s=(float(v[0]) * s,
                                                                 float(v[1]) * s, vz),
                        yaw_rate_rad_s=yaw_rate)

    # ------------------------------------------------------------------ telemetry
    def _emit_streams(self, now: float) -> None:
        sched = self._sched
        if sched is None:  # [name, interval, next due, emitter] of every enabled stream
            sched = self._sched = [[n, 1.0 / hz, self._next_due.get(n, -math.inf), self._EMITTERS[n]]
                                   for n, hz in self._rates.items() if hz > 0]
        d = None
        stats = self.stats
        tx_keys = self._TX_KEYS
        nxt = math.inf
        for e in sched:
            due = e[2]
            if now + 1e-9 < due:
                if due < nxt:
                    nxt = due
                continue
            if d is None:
                try:
                    d = self._derive()
                except (ValueError, OverflowError, TypeError):  # e.g. a NaN model state
                    self.drops["bad_state_telemetry"] += 1
                    d = {}
            try:
                e[3](self, now, d)
                stats[tx_keys[e[0]]] += 1
            except (KeyError, ValueError, OverflowError, TypeError, struct.error):
                # one bad stream never silences the others (HEARTBEAT needs no state)
                self.drops["bad_state_telemetry"] += 1
            due = now if due == -math.inf else due
            due += e[1]
            if due <= now:  # polled slower than the rate: do not burst to catch up
                due = now + e[1]
            e[2] = due
            self._next_due[e[0]] = due
            if due < nxt:
                nxt = due
        self._next_stream_t = nxt

    def _emit(self, name: str, now: float) -> None:
        self.stats["tx." + name] += 1
        self._EMITTERS[name](self, now, self._derive())

    def _send(self, name: str, *args) -> None:
        if self.config.signing is None:
            packer = _FAST.get(name) or _FAST_MORE[name]
            self._out.frames.append(packer.pack(self.mav, args))
        else:  # pymavlink signs
            getattr(self.mav, name.lower() + "_send")(*args)

    def _derive(self) -> dict:
        """Telemetry quantities of the current state, in MAVLink units (cached per state)."""
        st = self.state
        # States are immutable and models build a new one per step: the same object with the
        # same armed / mode needs nothing recomputed (the home and local origin only change
        # with the state machine, i.e. with a new state).
        key = (st, self.armed, self.mode)
        dk = self._derived_key
        if dk is not None and dk[0] is st and dk[1] == key[1] and dk[2] is key[2]:
            return self._derived
        extra = st.extra
        gps_ok = bool(extra.get("gps_fix", True))
        p = extra.get("gps_position_enu_m", st.position_enu_m)
        e, n, u = float(p[0]), float(p[1]), float(p[2])
        ve, vn, vu = st.velocity_enu_m_s
        lat, lon, alt = self._geo.to_geodetic((e, n, u))
        roll, pitch, yaw, q = _attitude_ned_frd(st.quaternion_enu_flu)
        wr = st.angular_rate_flu_rad_s
        o0, o1, o2 = self.local_origin_enu.tolist()
        d = {
            "st": st, "gps_ok": gps_ok, "enu": (e, n, u),
            # NED = (north, east, down) of ENU (east, north, up)
            "pos_ned": (n - o1, e - o0, -(u - o2)),
            "vel_ned": (float(vn), float(ve), -float(vu)),
            "lat_e7": int(round(lat * 1e7)), "lon_e7": int(round(lon * 1e7)),
            "alt_mm": int(round(alt * 1000.0)), "alt_m": alt,
            "rel_mm": int(round((u - float(self.home_enu[2])) * 1000.0)),
            "roll": roll, "pitch": pitch, "yaw": yaw, "q": q,
            "rates_frd": (float(wr[0]), -float(wr[1]), -float(wr[2])),
            "hdg_deg": math.degrees(yaw) % 360.0,
        }
        self._derived_key, self._derived = key, d
        return d

    def _landed_state(self, st) -> int:
        if st.on_ground:
            return M.MAV_LANDED_STATE_ON_GROUND
        if self.mode is FlightMode.TAKEOFF:
            return M.MAV_LANDED_STATE_TAKEOFF
        if self.mode is FlightMode.LAND or (self.mode is FlightMode.RTL and
                                            self._rtl_phase == "land"):
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    def _tx_heartbeat(self, now, d):
        status = M.MAV_STATE_FLIGHT_TERMINATION if self.terminated else \
            M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        self._send("HEARTBEAT", M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4,
                   base_mode(self.mode, self.armed), encode_custom_mode(self.mode), status, 3)

    def _tx_sys_status(self, now, d):
        st = d["st"]
        S = M
        sensors = _SENSORS
        health = sensors
        if not d["gps_ok"]:
            health &= ~S.MAV_SYS_STATUS_SENSOR_GPS
        if self._prearm_failures():
            health &= ~S.MAV_SYS_STATUS_PREARM_CHECK
        if self.fence:
            sensors |= S.MAV_SYS_STATUS_GEOFENCE
            if not self.fence_breached:
                health |= S.MAV_SYS_STATUS_GEOFENCE
        v, rem = st.battery_v, st.battery_remaining
        mv = int(_clamp(v * 1000.0, 0, 65534)) if math.isfinite(v) else 65535
        pct = int(_clamp(rem * 100.0, 0, 100)) if math.isfinite(rem) else -1
        self._send("SYS_STATUS", sensors, sensors, health, 200, mv, -1, pct, 0, 0, 0, 0, 0, 0,
                   0, 0, 0)

    def _tx_extended_sys_state(self, now, d):
        self._send("EXTENDED_SYS_STATE", M.MAV_VTOL_STATE_UNDEFINED, self._landed_state(d["st"]))

    def _tx_global_position_int(self, now, d):
        vn = d["vel_ned"]
        self._send("GLOBAL_POSITION_INT", _ms(now), d["lat_e7"], d["lon_e7"], d["alt_mm"],
                   d["rel_mm"], _i16(vn[0] * 100), _i16(vn[1] * 100), _i16(vn[2] * 100),
                   int(d["hdg_deg"] * 100) % 36000)

    def _tx_local_position_ned(self, now, d):
        pn, vn = d["pos_ned"], d["vel_ned"]
        self._send("LOCAL_POSITION_NED", _ms(now), pn[0], pn[1], pn[2], vn[0], vn[1], vn[2])

    def _tx_attitude(self, now, d):
        w = d["rates_frd"]
        self._send("ATTITUDE", _ms(now), d["roll"], d["pitch"], d["yaw"], w[0], w[1], w[2])

    def _tx_attitude_quaternion(self, now, d):
        q, w = d["q"], d["rates_frd"]
        self._send("ATTITUDE_QUATERNION", _ms(now), q[0], q[1], q[2], q[3], w[0], w[1], w[2],
                   (0.0, 0.0, 0.0, 0.0))

    def _tx_home_position(self, now, d):
        # home changes only at arming: its fields are computed once per home
        key = (tuple(self.home_enu.tolist()), self.home_yaw, tuple(self.local_origin_enu.tolist()))
        if self._home_key != key:
            lat, lon, alt = self._geo.to_geodetic(self.home_enu)
            hn = frames.enu_to_ned(self.home_enu - self.local_origin_enu)
            yaw_ned = float(frames.yaw_enu_to_ned(self.home_yaw))
            q = (math.cos(yaw_ned / 2), 0.0, 0.0, math.sin(yaw_ned / 2))
            self._home_key = key
            self._home_args = (int(round(lat * 1e7)), int(round(lon * 1e7)),
                               int(round(alt * 1000)), float(hn[0]), float(hn[1]),
                               float(hn[2]), q, 0.0, 0.0, 0.0)
        self._send("HOME_POSITION", *self._home_args, _us(now))

    def _tx_battery_status(self, now, d):
        st = d["st"]
        v, rem = st.battery_v, st.battery_remaining
        volts = [65535] * 10
        if math.isfinite(v):
            volts[0] = int(_clamp(v * 1000.0, 0, 65534))
        pct = int(_clamp(rem * 100.0, 0, 100)) if math.isfinite(rem) else -1
        charge = M.MAV_BATTERY_CHARGE_STATE_UNDEFINED
        if math.isfinite(rem):
            charge = (M.MAV_BATTERY_CHARGE_STATE_OK, M.MAV_BATTERY_CHARGE_STATE_LOW,
                      M.MAV_BATTERY_CHARGE_STATE_CRITICAL,
                      M.MAV_BATTERY_CHARGE_STATE_EMERGENCY)[self._battery_level]
        self._send("BATTERY_STATUS", 0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO,
                   32767, volts, -1, -1, -1, pct, 0, charge, (0, 0, 0, 0), 0, 0)

    def _tx_gps_raw_int(self, now, d):
        if d["gps_ok"]:
            vn = d["vel_ned"]
            gs = math.hypot(vn[0], vn[1])
            cog = (math.degrees(math.atan2(vn[1], vn[0])) % 360.0) if gs > 0.1 else 0.0
            self._send("GPS_RAW_INT", _us(now), M.GPS_FIX_TYPE_3D_FIX, d["lat_e7"], d["lon_e7"],
                       d["alt_mm"], 90, 120, int(gs * 100), int(cog * 100) % 36000, 10,
                       0, 0, 0, 0, 0, 0)
        else:
            self._send("GPS_RAW_INT", _us(now), M.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535,
                       65535, 65535, 0, 0, 0, 0, 0, 0, 0)

    def _tx_system_time(self, now, d):
        unix = int((self.config.unix_time0_s + now) * 1e6) if self.config.unix_time0_s > 0 else 0
        self._send("SYSTEM_TIME", unix, _ms(now))

    def _tx_vfr_hud(self, now, d):
        vn = d["vel_ned"]
        gs = math.hypot(vn[0], vn[1])
        thr = 0 if not self.armed else 50
        self._send("VFR_HUD", gs, gs, int(d["hdg_deg"]), thr, d["alt_m"], -vn[2])

    def _tx_timesync(self, now, d):
        self._send("TIMESYNC", 0, int(now * 1e9))  # PX4 also asks its peers for their clock

    def _tx_autopilot_version(self, now, d):
        self._send_autopilot_version()

    # ------------------------------------------------------------------ output
    def _pack(self, frames_out: list[bytes]) -> list[bytes]:
        limit = self.config.max_datagram_bytes
        if not frames_out:
            return []
        if len(frames_out) == 1 or sum(map(len, frames_out)) <= limit:  # the usual tick
            self.stats["tx_datagrams"] += 1
            return [b"".join(frames_out)]
        out: list[bytes] = []
        buf = bytearray()
        for f in frames_out:
            if buf and len(buf) + len(f) > limit:
                out.append(bytes(buf))
                buf = bytearray()
            buf += f
        if buf:
            out.append(bytes(buf))
        self.stats["tx_datagrams"] += len(out)
        return out

    def queue_frames(self, frames_in: Iterable[bytes]) -> None:
        """Queue pre-packed MAVLink frames (e.g. a world's FOLLOW_TARGET) for the next poll."""
        for f in frames_in:
            if len(self._queue) >= self.config.max_queued_messages:
                self.drops["tx_queue_overflow"] += 1
                return
            self._queue.append(bytes(f))


def _ms(now: float) -> int:
    return int(now * 1000.0) & 0xFFFFFFFF


def _us(now: float) -> int:
    return max(0, int(now * 1e6))


def _i16(x: float) -> int:
    return int(_clamp(round(x), -32768, 32767))


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


_HANDLERS = {
    M.MAVLINK_MSG_ID_HEARTBEAT: Px4Vehicle._on_heartbeat,
    M.MAVLINK_MSG_ID_TIMESYNC: Px4Vehicle._on_timesync,
    M.MAVLINK_MSG_ID_PING: Px4Vehicle._on_ping,
    M.MAVLINK_MSG_ID_COMMAND_LONG: Px4Vehicle._on_command_long,
    M.MAVLINK_MSG_ID_COMMAND_INT: Px4Vehicle._on_command_int,
    M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: Px4Vehicle._on_set_position_target_local_ned,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: Px4Vehicle._on_param_request_list,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: Px4Vehicle._on_param_request_read,
    M.MAVLINK_MSG_ID_PARAM_SET: Px4Vehicle._on_param_set,
    M.MAVLINK_MSG_ID_MISSION_COUNT: Px4Vehicle._on_mission_count,
    M.MAVLINK_MSG_ID_MISSION_ITEM_INT: Px4Vehicle._on_mission_item_int,
    M.MAVLINK_MSG_ID_MISSION_ITEM: Px4Vehicle._on_mission_item_float,
    M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: Px4Vehicle._on_mission_request_list,
    M.MAVLINK_MSG_ID_MISSION_REQUEST_INT: Px4Vehicle._on_mission_request,
    M.MAVLINK_MSG_ID_MISSION_REQUEST: Px4Vehicle._on_mission_request,
    M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: Px4Vehicle._on_mission_clear_all,
    M.MAVLINK_MSG_ID_MISSION_ACK: Px4Vehicle._on_mission_ack,
}

_EMITTERS = {
    "HEARTBEAT": Px4Vehicle._tx_heartbeat,
    "SYS_STATUS": Px4Vehicle._tx_sys_status,
    "EXTENDED_SYS_STATE": Px4Vehicle._tx_extended_sys_state,
    "GLOBAL_POSITION_INT": Px4Vehicle._tx_global_position_int,
    "LOCAL_POSITION_NED": Px4Vehicle._tx_local_position_ned,
    "ATTITUDE": Px4Vehicle._tx_attitude,
    "ATTITUDE_QUATERNION": Px4Vehicle._tx_attitude_quaternion,
    "HOME_POSITION": Px4Vehicle._tx_home_position,
    "BATTERY_STATUS": Px4Vehicle._tx_battery_status,
    "GPS_RAW_INT": Px4Vehicle._tx_gps_raw_int,
    "SYSTEM_TIME": Px4Vehicle._tx_system_time,
    "VFR_HUD": Px4Vehicle._tx_vfr_hud,
    "TIMESYNC": Px4Vehicle._tx_timesync,
    "AUTOPILOT_VERSION": Px4Vehicle._tx_autopilot_version,
}
Px4Vehicle._HANDLERS = _HANDLERS
Px4Vehicle._EMITTERS = _EMITTERS
