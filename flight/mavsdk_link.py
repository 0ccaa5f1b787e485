"""PX4 and ArduPilot through MAVSDK 4 (asyncio API, ``mavsdk`` on PyPI), one instance per link.

The MAVLink edge of the app: the only module that sees NED/FRD for vehicle telemetry and
setpoints.

* Pose: GLOBAL_POSITION_INT (MAVSDK ``position``) converted to ENU about the declared origin
  (exactly, :class:`GeodeticToEnu`); velocity from ``velocity_ned``; attitude from
  ``attitude_quaternion`` (NED/FRD -> ENU/FLU). The quaternion's timestamp (the vehicle's time since boot: simulated time
  under the SITL) feeds a :class:`~aircap.flight.clock.SimClock` when the app uses one.
* Setpoints: ``set_velocity_body`` (BODY_NED = heading frame with FRD axes on PX4; yaw rate in
  deg/s in the API): our heading-frame FLU (vx, vy, vz, yaw rate CCW) becomes
  (vx, -vy, -vz, -deg(yaw rate)). :meth:`set_command` only stores the latest command; the
  link's sender thread delivers it (synchronous plugin, at most once per new command), so
  neither a dead vehicle nor the call itself ever runs on the event loop; a call in flight
  longer than ``setpoint_timeout_s`` is counted (``setpoint_timeouts``).
* Telemetry is polled, not streamed: MAVSDK's C++ core keeps the newest sample of every
  message, and :meth:`state` (each tick) reads position, velocity and attitude with the
  synchronous getters (a few microseconds each; the GIL is released in the C call), a
  5 Hz task reads the slow items (armed, in air, battery, health, flight mode). The asyncio
  subscriptions cost one MAVSDK-thread callback, one loop wake-up and one task step per
  message (~40 per second per drone), each competing with the tick for the GIL and the
  loop; with ten drones that was what made the loop late. The link is "heard" when a
  polled sample changed (the attitude's vehicle time stamp moves with every message).
  Only with a simulated clock is one stream kept (attitude), because the clock needs each
  vehicle time stamp together with its arrival time.
* Hazards handled (see /work/shared/reference/flight-protocols.md): every awaited call has
  a timeout; the watchdog's :meth:`emergency_hold_blocking` uses the synchronous plugins
  directly, from its own thread, because the event loop may be the thing that hung.
* ArduPilot: offboard is GUIDED (MAVSDK maps it); health flags stay False until requested,
  so we set the telemetry rates and do not wait on ``is_armable``; arming is retried while
  the EKF settles.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time

import numpy as np
import pymap3d

from aircap.core.frames import ned_to_enu
from aircap.core.messages import DroneState, VelocityCommand
from aircap.flight.config import DroneConfig, FlightConfig
from aircap.flight.links import LinkError, VehicleLink
from aircap.flight.mavwire import attitude_enu_from_q_ned

_log = logging.getLogger(__name__)  # what the link ignores and goes on without


def command_to_body_frd(cmd: VelocityCommand) -> tuple[float, float, float, float]:
    """Heading-frame FLU m/s + CCW rad/s -> (forward, right, down m/s, yawspeed deg/s CW)."""
    vx, vy, vz = cmd.velocity_heading_m_s
    return float(vx), float(-vy), float(-vz), float(-math.degrees(cmd.yaw_rate_rad_s))


class GeodeticToEnu:
    """WGS-84 geodetic (deg, deg, m) -> ENU (m) about a fixed origin, exact (via ECEF).

    Written out rather than calling ``pymap3d.geodetic2enu`` per sample because that generic
    (array-capable) path costs ~300 us a call, 3 ms of every tick with ten drones; this one
    precomputes the origin and costs a few microseconds. tests/test_flight_core.py checks
    it against pymap3d to a micrometre.
    """

    A_M = 6378137.0  # WGS-84 semi-major axis
    F = 1.0 / 298.257223563  # WGS-84 flattening
    E2 = F * (2.0 - F)

    def __init__(self, lat0_deg: float, lon0_deg: float, alt0_m: float):
        self.origin = (float(lat0_deg), float(lon0_deg), float(alt0_m))
        p, lam = math.radians(lat0_deg), math.radians(lon0_deg)
        self._sp, self._cp, self._sl, self._cl = math.sin(p), math.cos(p), math.sin(lam), math.cos(lam)
        self._x0 = self._ecef(lat0_deg, lon0_deg, alt0_m)

    def _ecef(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        p, lam = math.radians(lat_deg), math.radians(lon_deg)
        sp, cp = math.sin(p), math.cos(p)
        n = self.A_M / math.sqrt(1.0 - self.E2 * sp * sp)
        return ((n + alt_m) * cp * math.cos(lam), (n + alt_m) * cp * math.sin(lam),
                (n * (1.0 - self.E2) + alt_m) * sp)

    def __call__(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        x, y, z = self._ecef(lat_deg, lon_deg, alt_m)
        x0, y0, z0 = self._x0
        dx, dy, dz = x - x0, y - y0, z - z0
        sp, cp, sl, cl = self._sp, self._cp, self._sl, self._cl
        t = cl * dx + sl * dy
        return (-sl * dx + cl * dy, -sp * t + cp * dz, cp * t + sp * dz)


# ArduPilot modes (as MAVSDK names them) in which MAVSDK's arm() switches to its Hold first:
# see MavsdkLink._ardupilot_arm_in_guided (which reaches GUIDED from any of them).
_APM_ARM_VIA_GUIDED = ("LAND", "RETURN_TO_LAUNCH", "MISSION", "HOLD")


def geofence_data(fence, origin_lla):
    """aircap's fence (ENU metres about ``origin_lla``) as MAVSDK's GeofenceData: every
    inclusion and exclusion polygon and circle (MAVLink fence items 5001-5004, which PX4 and
    ArduPilot both take), or None when the fence has no zone. The altitude band is not a
    MAVLink fence item: PX4 takes it as GF_MAX_HGT, ArduPilot as FENCE_ALT_MAX (left to the
    operator's parameters; aircap's own filter holds it)."""
    from mavsdk.plugins.geofence import Circle, FenceType, GeofenceData, Point, Polygon

    def point(x, y):
        lat, lon, _ = pymap3d.enu2geodetic(x, y, 0.0, *origin_lla)
        return Point(float(lat), float(lon))

    polys = [Polygon([point(x, y) for x, y in poly], kind)
             for poly, kind in ([(p, FenceType.INCLUSION) for p in fence.inclusion_polygons]
                                + [(p, FenceType.EXCLUSION) for p in fence.exclusion_polygons])]
    circles = [Circle(point(cx, cy), float(r), kind)
               for (cx, cy, r), kind in ([(c, FenceType.INCLUSION) for c in fence.inclusion_circles]
                                         + [(c, FenceType.EXCLUSION)
                                            for c in fence.exclusion_circles])]
    if not polys and not circles:
        return None
    return GeofenceData(polygons=polys, circles=circles)


class MavsdkLink(VehicleLink):
    OFFBOARD_PRESTREAM_S = 2.0  # PX4: the stream must be seen > 1 s before the switch
    POLL_MIN_S = 0.002  # reads of the pose closer together than this reuse the last one
    STATUS_POLL_S = 0.2  # armed / in air / battery / health / flight mode

    def __init__(self, d: DroneConfig, fl: FlightConfig, clock):
        super().__init__(d.id)
        self.kind = d.vehicle
        self.url = d.url
        self.last_refusal = ""  # the autopilot's last refusal of a command (arm), for the report
        self.arm_refusals = 0
        self.arm_retry_s = 1.0
        self.fl = fl
        self.clock = clock
        self.origin = fl.origin_lla
        self._to_enu = GeodeticToEnu(*fl.origin_lla)
        self._mv = None
        self._system = None
        self._tasks: list[asyncio.Task] = []
        self._pos = None  # (e, n, u)
        self.position_unknown = 0  # position samples of 0, 0 (no fix yet), skipped
        self._vel = (0.0, 0.0, 0.0)
        self._att = (0.0, 0.0, 0.0)  # roll, pitch, yaw ENU/FLU
        self._heard = -math.inf
        self._pos_t = -math.inf
        self._cmd: VelocityCommand | None = None
        self._cmd_wake = threading.Event()
        self._cmd_mono = math.nan  # monotonic time of the latest set_command
        self._send_t0 = math.nan  # monotonic start of the set_velocity_body call in flight
        self._sender_thread: threading.Thread | None = None
        self._closing = False
        self._loop = None
        self._tel = None  # the synchronous Telemetry plugin (MAVSDK's latest values)
        self._off = None  # the synchronous Offboard plugin (sender thread)
        self._sample_key = None
        self._polled_mono = -math.inf
        self.health = None
        self.vehicle_mode = "unknown"
        self.setpoint_errors = 0
        self.setpoints_sent = 0
        self.setpoint_timeouts = 0
        self.send_latency_s: list[float] = []  # set_command -> call returned (bounded)
        self.telemetry_drops = 0
        self.polls = 0
        key = d.signing_key
        self._signing_cfg = None
        if key is not None:
            from aircap.flight.signing_relay import SigningRelayConfig

            self._signing_cfg = SigningRelayConfig(key, link_id=d.signing_link_id)
        self._relay = None  # the SigningRelay (kept after close() for its counters)

    @property
    def signing(self) -> dict[str, int] | None:
        """The signing relay's counters (flight/signing_relay.py), None on an unsigned link."""
        r = self._relay
        return None if r is None else r.counters

    # ------------------------------------------------------------------ connection
    async def connect(self) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        url = self.url
        if self._signing_cfg is not None and (self._relay is None or self._relay.closed):
            # MAVSDK cannot sign (MAVSDK issue #1060): it talks to the relay on loopback and
            # the relay, bound where MAVSDK would have been, signs and checks for it (on
            # its own thread, so the watchdog's emergency hold gets through a hung loop).
            from aircap.flight.signing_relay_udp import SigningRelay

            try:
                self._relay = SigningRelay(self._signing_cfg, self.url).start()
            except OSError as e:
                raise LinkError(f"signing relay cannot bind {self.url}: {e}") from None
        if self._relay is not None:
            url = self._relay.mavsdk_url
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mv = Mavsdk(cfg)
        await self._mv.add_any_connection(url)
        self._system = await self._mv.first_autopilot(self.fl.connect_timeout_s)
        if self._system is None:
            extra = ""
            if self._relay is not None:
                c = self._relay.counters
                extra = (f" (signed link: {c['rx_accepted']} frames accepted, "
                         f"{c['rx_bad_signature']} with a wrong signature, "
                         f"{c['rx_unsigned']} unsigned, {c['rx_replayed']} replayed, "
                         f"{c['rx_stale']} stale: is the vehicle's key drone.signing_key_hex?)")
            raise LinkError(f"no autopilot on {self.url} within "
                            f"{self.fl.connect_timeout_s:g} s{extra}")
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.geofence import GeofenceAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self.action = ActionAsync(self._system)
        self.offboard = OffboardAsync(self._system)
        self.telemetry = TelemetryAsync(self._system)
        self.geofence = GeofenceAsync(self._system)
        # The pose at twice the policy rate (a polled sample is then at most half a period
        # old; polling costs the same whatever the rate), never below 10 Hz; the slow items
        # at 2 Hz, the battery at 1 Hz.
        rate = max(10.0, 2.0 * self.fl.rate_hz)
        for setter, hz in (("set_rate_position", rate), ("set_rate_velocity_ned", rate),
                           ("set_rate_attitude_quaternion", rate), ("set_rate_battery", 1.0),
                           ("set_rate_in_air", 2.0), ("set_rate_health", 2.0)):
            fn = getattr(self.telemetry, setter, None)
            if fn is None:
                continue
            try:  # ArduPilot streams only what is asked for; PX4 may refuse some: fine
                await asyncio.wait_for(fn(hz), 2.0)
            except Exception as e:  # noqa: BLE001
                _log.warning("drone %d: telemetry %s(%g Hz) failed (%r): the autopilot's own "
                             "rate applies", self.drone_id, setter, hz, e)
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry

        raw = self._system._system  # the ctypes System under the asyncio wrapper
        self._tel = getattr(self.telemetry, "_plugin", None) or Telemetry(raw)
        self._off = getattr(self.offboard, "_plugin", None) or Offboard(raw)
        self._loop = asyncio.get_running_loop()
        self._refresh(force=True)
        self._poll_status()
        if getattr(self.clock, "is_sim", False) and hasattr(self.clock, "update"):
            self._tasks.append(asyncio.create_task(
                self._drain("subscribe_attitude_quaternion", self._on_attitude)))
        self._tasks.append(asyncio.create_task(self._status_poller()))
        self._sender_thread = threading.Thread(target=self._send_loop, daemon=True,
                                               name=f"aircap-setpoint-{self.drone_id}")
        self._sender_thread.start()

    async def _drain(self, name: str, cb) -> None:
        """Consume one subscription forever, keeping only the latest value."""
        while True:
            try:
                async for v in getattr(self.telemetry, name)():
                    try:
                        cb(v)
                    except Exception:  # noqa: BLE001 - a bad sample is dropped, counted
                        self.telemetry_drops += 1
            except asyncio.CancelledError:
                raise
            except Exception:  # noqa: BLE001
                self.telemetry_drops += 1
                await asyncio.sleep(0.5)

    # ------------------------------------------------------------------ telemetry
    def _refresh(self, force: bool = False) -> None:
        """Read the latest pose from MAVSDK's core; a changed sample means the link is alive."""
        tel = self._tel
        if tel is None:
            return
        m = time.monotonic()
        if not force and m - self._polled_mono < self.POLL_MIN_S:
            return
        self._polled_mono = m
        try:
            p, v, q = tel.position(), tel.velocity_ned(), tel.attitude_quaternion()
        except Exception:  # noqa: BLE001 - a destroyed plugin, a bad struct: counted
            self.telemetry_drops += 1
            return
        self.polls += 1
        key = (q.timestamp_us, q.w, q.x, p.latitude_deg, p.longitude_deg, p.absolute_altitude_m,
               v.north_m_s, v.east_m_s, v.down_m_s)
        if not math.isfinite(p.latitude_deg) or key == self._sample_key:
            return  # no fix yet (MAVSDK's defaults are NaN), or nothing new since the last read
        self._sample_key = key
        self._on_position(p)
        self._on_velocity(v)
        self._set_attitude(q)

    def _poll_status(self) -> None:
        tel = self._tel
        if tel is None:
            return
        for get, cb in (("armed", self._on_armed), ("in_air", self._on_in_air),
                        ("battery", self._on_battery), ("health", self._on_health),
                        ("flight_mode", self._on_mode)):
            try:
                cb(getattr(tel, get)())
            except Exception:  # noqa: BLE001 - a bad sample is dropped, counted
                self.telemetry_drops += 1

    async def _status_poller(self) -> None:
        """The slow items, and the pose while nobody asks for it (pre-flight, landing)."""
        while True:
            self._refresh()
            self._poll_status()
            await asyncio.sleep(self.STATUS_POLL_S)

    def _on_position(self, p) -> None:
        lat, lon, alt = p.latitude_deg, p.longitude_deg, p.absolute_altitude_m
        if not all(math.isfinite(v) for v in (lat, lon, alt)) or abs(lat) > 90 \
                or abs(lon) > 180:
            self.telemetry_drops += 1
            return
        if lat == 0.0 and lon == 0.0:
            # GLOBAL_POSITION_INT before a fix: real ArduCopter sends 0, 0 until its EKF uses
            # GPS (taken as a pose, the drone would be thousands of km off: the pre-flight
            # fence check refused it). No position yet, not a bad message.
            self.position_unknown += 1
            return
        self._pos = self._to_enu(lat, lon, alt)
        self._heard = self._pos_t = self.clock.now()

    def _on_velocity(self, v) -> None:
        ve = ned_to_enu([v.north_m_s, v.east_m_s, v.down_m_s])
        if np.all(np.isfinite(ve)):
            self._vel = (float(ve[0]), float(ve[1]), float(ve[2]))

    def _set_attitude(self, q) -> bool:
        qq = np.array([q.w, q.x, q.y, q.z], dtype=float)
        if not np.all(np.isfinite(qq)) or np.linalg.norm(qq) < 0.5:
            self.telemetry_drops += 1
            return False
        att = attitude_enu_from_q_ned(qq)
        if att is None:
            return False
        self._att = att
        return True

    def _on_attitude(self, q) -> None:
        """One streamed sample (simulated clock only): it carries the vehicle's time."""
        if not self._set_attitude(q):
            return
        ts = getattr(q, "timestamp_us", 0) or 0
        if getattr(self.clock, "is_sim", False) and hasattr(self.clock, "update") and ts > 0:
            self.clock.update(ts * 1e-6)  # the vehicle's (simulated) time since boot
        if self._pos is not None:  # the link is alive: any telemetry counts
            self._heard = self.clock.now()

    def _on_battery(self, b) -> None:
        r = getattr(b, "remaining_percent", math.nan)
        if math.isfinite(r):
            self.battery_remaining = r / 100.0 if r > 1.0 else r

    def _on_armed(self, a) -> None:
        self.armed = bool(a)

    def _on_in_air(self, a) -> None:
        self.in_air = bool(a)

    def _on_health(self, h) -> None:
        self.health = h

    def _on_mode(self, m) -> None:
        # The autopilot's own mode, for the log; ``self.mode`` is what *we* asked for (the
        # sender streams setpoints only while it is "offboard").
        self.vehicle_mode = str(getattr(m, "name", m))

    def state(self) -> DroneState | None:
        self._refresh()
        if self._pos is None:
            return None
        r, p, y = self._att
        return DroneState(self._pos_t, self.drone_id, self._pos, self._vel, y, r, p)

    def link_age(self, now: float) -> float:
        self._refresh()  # (a sample read now is stamped a little after the caller's ``now``)
        return max(0.0, now - self._heard)

    async def wait_healthy(self) -> None:
        while True:  # the app bounds this with health_timeout_s
            h = self.health
            have_pose = self._pos is not None and math.isfinite(self._heard)
            if self.kind == "ardupilot":
                if have_pose:
                    return
            elif have_pose and h is not None and h.is_local_position_ok and h.is_home_position_ok:
                return
            await asyncio.sleep(0.1)

    # ------------------------------------------------------------------ commands
    async def upload_fence(self, fence, origin_lla) -> bool:
        data = geofence_data(fence, origin_lla)
        if data is None:
            return False
        await self.geofence.upload_geofence(data)
        if self.kind == "ardupilot":
            # ArduPilot stores an uploaded fence but enforces it only with FENCE_ENABLE = 1
            # (default 0, libraries/AC_Fence/AC_Fence.cpp); its breach action is FENCE_ACTION
            # (default 1, RTL or Land), which the operator sets. MAVSDK reads the parameter's
            # type (INT8) first and writes it as a C cast, as ArduPilot expects.
            from mavsdk.asyncio.plugins.param import ParamAsync

            await ParamAsync(self._system).set_param_int("FENCE_ENABLE", 1)
        await self._cap_return_altitude(fence)
        return True

    async def _cap_return_altitude(self, fence) -> None:
        """Keep the autopilot's own return (RTL) under the fence's ceiling: real PX4 1.14's
        RTL climbed to RTL_DESCEND_ALT (30 m) above a 20 m fence ceiling, breached it
        ("Geofence violation") and never landed. Lowered to 2 m under the ceiling (the
        ceiling taken above the origin, where the home is in aircap's frame); a value
        already lower is kept; never below 3 m."""
        ceiling = float(getattr(fence, "max_alt_m", math.inf))
        if not math.isfinite(ceiling) or ceiling - 2.0 < 3.0:
            return
        top = ceiling - 2.0
        from mavsdk.asyncio.plugins.param import ParamAsync

        param = ParamAsync(self._system)
        if self.kind == "px4":  # metres above home, floats; descend alt <= return alt
            todo = [(n, top, param.get_param_float, param.set_param_float)
                    for n in ("RTL_RETURN_ALT", "RTL_DESCEND_ALT")]
        elif self.kind == "ardupilot":  # RTL_ALT: centimetres above home
            todo = [("RTL_ALT", int(top * 100.0), param.get_param_int, param.set_param_int)]
        else:
            return
        for name, value, get, put in todo:
            try:
                if await get(name) > value:
                    await put(name, value)
            except Exception as e:  # noqa: BLE001 - a parameter this autopilot lacks
                _log.warning("return altitude: %s not capped (%s)", name, e)

    async def arm(self) -> None:
        # Both autopilots refuse to arm for a while after boot: PX4 1.14 answers
        # TEMPORARILY_REJECTED for ~7.5 s (estimator and GPS settling), ArduPilot refuses until
        # its EKF uses GPS (35-40 s). Retried each second; the app bounds the whole call with
        # arm_timeout_s and reports the last refusal (``last_refusal``) when it runs out.
        while True:
            # ArduPilot arms in GUIDED, never in the mode it boots in: real ArduCopter lets
            # STABILIZE arm ~21 s after boot, before its EKF has a position, and then refuses
            # the GUIDED take-off. GUIDED cannot arm without a position, so the retries wait
            # for it.
            if self.kind == "ardupilot":
                self._poll_status()  # the vehicle's mode, fresh
                try:
                    await self._ardupilot_arm_in_guided()
                    return
                except Exception as e:  # noqa: BLE001 - EKF not ready yet, etc.: retried
                    self._arm_refused(f"arm in GUIDED refused: {e}")
            else:
                try:
                    await self.action.arm()
                    return
                except Exception as e:  # noqa: BLE001 - ActionError(COMMAND_DENIED, BUSY...)
                    self._arm_refused(f"arm refused: {e}")
            await asyncio.sleep(self.arm_retry_s)

    def _arm_refused(self, why: str) -> None:
        if why != self.last_refusal:  # each new reason once, not one line a second
            _log.info("drone %d: %s: retrying", self.drone_id, why)
        self.last_refusal = why
        self.arm_refusals += 1

    async def _ardupilot_arm_in_guided(self) -> None:
        """Arm an ArduCopter in GUIDED, whatever mode it is in (STABILIZE after boot, which
        would arm before the EKF has a position; LAND after a landing, RTL..., which cannot).

        MAVSDK 4.1's arm() would first switch it to MAVSDK's "Hold", which it sends to a
        copter as BRAKE (mode 17, seen on the wire); BRAKE cannot arm either
        (ModeBrake::allows_arming is false), and when that switch is refused (before the EKF
        uses GPS) MAVSDK completes its promise twice: std::future_error, and the whole
        process aborts (seen in tests/test_sitl_ardupilot.py). GUIDED can arm: MAVSDK reaches
        it through offboard start. The offboard stream is stopped again after arming,
        because its velocity target would end GUIDED's takeoff (MAVSDK's takeoff switches
        back to GUIDED itself).
        """
        from mavsdk.asyncio.plugins.offboard import VelocityBodyYawspeed

        await self.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        try:
            await self.offboard.start()
            for _ in range(30):  # MAVSDK's arm() reads the mode from the next HEARTBEAT
                self._poll_status()
                if self.vehicle_mode == "OFFBOARD":  # GUIDED, as MAVSDK names it
                    break
                await asyncio.sleep(0.1)
            await self.action.arm()
        finally:
            try:
                await self.offboard.stop()
                for _ in range(30):  # let MAVSDK see the Hold, so its takeoff re-enters GUIDED
                    self._poll_status()
                    if self.vehicle_mode != "OFFBOARD":
                        break
                    await asyncio.sleep(0.1)
            except Exception as e:  # noqa: BLE001 - takeoff changes the mode anyway
                _log.warning("drone %d: offboard stop after arming failed (%r): the take-off "
                             "changes the mode", self.drone_id, e)

    async def takeoff(self, altitude_m: float) -> None:
        """Set the take-off altitude, then command the take-off.

        PX4 climbs to its MIS_TAKEOFF_ALT parameter, which ``set_takeoff_altitude`` writes:
        if that fails the vehicle would climb to whatever the parameter holds (2.5 m by
        default), so the take-off is refused with a :class:`LinkError` (the app lands and
        logs ``takeoff_refused``). On ArduPilot MAVSDK sends the altitude in the take-off
        command itself (MAV_CMD_NAV_TAKEOFF param 7, ``takeoff_async_apm``), so a failure
        is logged, kept in :attr:`takeoff_altitude_error`, and the take-off goes on.
        """
        self.takeoff_altitude_error = ""
        try:
            await self.action.set_takeoff_altitude(float(altitude_m))
        except Exception as e:  # noqa: BLE001 - MAVSDK's ActionError(result=...), a timeout
            if self.kind != "ardupilot":
                raise LinkError(f"drone {self.drone_id}: set_takeoff_altitude({altitude_m:g} m) "
                                f"failed ({e!r}): not taking off, the vehicle would climb to "
                                f"its own MIS_TAKEOFF_ALT") from None
            self.takeoff_altitude_error = repr(e)
            _log.warning("drone %d: set_takeoff_altitude(%g m) failed (%r); ArduPilot takes "
                         "the altitude from the take-off command: taking off", self.drone_id,
                         altitude_m, e)
        await self.action.takeoff()

    async def start_offboard(self) -> None:
        from mavsdk.asyncio.plugins.offboard import VelocityBodyYawspeed

        # A setpoint must be set before start() (else NO_SETPOINT_SET), and PX4 only
        # switches after it has seen the stream (> 2 Hz) for more than 1 s. We stream the
        # zero setpoint ourselves at 10 Hz of the vehicle's time (MAVSDK's own 20 Hz
        # re-send is wall time: too slow in simulated time run faster than real time).
        prestream_s = self.OFFBOARD_PRESTREAM_S
        if self.kind == "ardupilot":
            await self._ardupilot_climb_done()
            prestream_s = 0.5  # GUIDED needs no stream before the switch; MAVSDK one setpoint
        for attempt in range(3):
            t_end = self.clock.now() + prestream_s
            for _ in range(200):
                await self.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
                if self.clock.now() >= t_end:
                    break
                await self.clock.sleep_until(self.clock.now() + 0.1)
            try:
                await self.offboard.start()
                break
            except Exception:  # noqa: BLE001 - COMMAND_DENIED while the stream settles
                if attempt == 2:
                    raise
        self.mode = "offboard"

    ARDUPILOT_CLIMB_WAIT_S = 2.0  # the last 10 % of a climb; start_offboard's timeout is 5 s

    async def _ardupilot_climb_done(self) -> None:
        """Wait (at most ARDUPILOT_CLIMB_WAIT_S of vehicle time) until the takeoff climb ends.

        ArduCopter's takeoff is a GUIDED sub-mode that the first velocity target ends
        (ModeGuided::set_velocity starts velocity control), so streaming the zero setpoint
        as soon as the app sees 90 % of the altitude would stop the climb there.
        """
        t_end = self.clock.now() + self.ARDUPILOT_CLIMB_WAIT_S
        for _ in range(int(self.ARDUPILOT_CLIMB_WAIT_S / 0.1) + 1):
            self._refresh()
            if abs(self._vel[2]) < 0.15 or self.clock.now() >= t_end:
                return
            await self.clock.sleep_until(self.clock.now() + 0.1)
            await asyncio.sleep(0)

    def set_command(self, cmd: VelocityCommand) -> None:
        m = time.monotonic()
        t0 = self._send_t0
        if t0 == t0 and m - t0 > self.fl.setpoint_timeout_s:  # (t0 is NaN when idle)
            self.setpoint_timeouts += 1  # the new command waits for the call to return
        self._cmd = cmd
        self._cmd_mono = m
        loop = self._loop
        if loop is not None and not loop.is_closed():
            # Woken once the current loop callback (the tick) is done, so the sender thread
            # does not take the GIL from the tick in the middle of it.
            loop.call_soon(self._cmd_wake.set)
        else:
            self._cmd_wake.set()

    def _send_loop(self) -> None:
        """Sender thread: the latest command, at most once per set_command (latest wins)."""
        from mavsdk.plugins.offboard import VelocityBodyYawspeed

        while not self._closing:
            if not self._cmd_wake.wait(0.25):
                continue
            self._cmd_wake.clear()
            cmd, c_mono = self._cmd, self._cmd_mono
            off = self._off
            if cmd is None or off is None or self.mode != "offboard" or self._closing:
                continue
            f, r, d, yd = command_to_body_frd(cmd)
            self._send_t0 = time.monotonic()
            try:
                off.set_velocity_body(VelocityBodyYawspeed(f, r, d, yd))
                self.setpoints_sent += 1
            except Exception:  # noqa: BLE001 - OffboardError: counted, next tick retries
                self.setpoint_errors += 1
            finally:
                self._send_t0 = math.nan
            if len(self.send_latency_s) < 200_000:
                self.send_latency_s.append(time.monotonic() - c_mono)

    async def _stop_offboard(self) -> None:
        if self.mode == "offboard":
            self.mode = "stopping"
            try:
                await asyncio.wait_for(self.offboard.stop(), self.fl.command_timeout_s)
            except Exception as e:  # noqa: BLE001 - the next command changes the mode anyway
                _log.warning("drone %d: offboard stop failed (%r): the next command changes "
                             "the mode", self.drone_id, e)

    async def hold(self) -> None:
        await self._stop_offboard()
        await self.action.hold()
        self.mode = "hold"

    async def land(self) -> None:
        self.mode = "land"
        await self.action.land()

    async def return_home(self) -> None:
        self.mode = "return"
        await self.action.return_to_launch()

    async def terminate(self) -> None:
        self.mode = "terminate"
        await self.action.terminate()

    async def disarm(self) -> None:
        await self.action.disarm()

    def emergency_hold_blocking(self) -> None:
        """From the watchdog thread: synchronous MAVSDK calls, no event loop needed."""
        if self._system is None:
            return
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard

        raw = self._system._system  # the ctypes System under the asyncio wrapper
        self.mode = "hold (watchdog)"
        try:
            Offboard(raw).stop()
        finally:
            Action(raw).hold()

    async def close(self) -> None:
        self._closing = True
        self._cmd_wake.set()
        th = self._sender_thread
        if th is not None:  # before destroy(): the thread uses the plugin's handle
            await asyncio.get_running_loop().run_in_executor(None, th.join, 2.0)
            self._sender_thread = None
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception) as e:  # noqa: BLE001 - closing: never raised
                if not isinstance(e, asyncio.CancelledError):  # cancelled just above: its normal end
                    _log.warning("drone %d: link task %s had failed: %r", self.drone_id,
                                 t.get_name(), e)
        self._tasks.clear()
        if self._mv is not None:
            self._mv.destroy()
            self._mv = None
        if self._relay is not None:  # after MAVSDK: it keeps the counters for the summary
            await asyncio.get_running_loop().run_in_executor(None, self._relay.close)
