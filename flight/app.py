"""`aircap fly` orchestration: the asyncio shell around the per-tick core.

One :class:`FlightApp` flies every drone of its config (one, or a swarm config) through the
same code path::

    pre-flight (policy valid for this vehicle, fence loaded, link healthy, fence uploaded,
    person seen, drone inside the fence) -> arm -> take off -> track -> end (land | return |
    hold) -> disarm

Tracking runs one fixed-rate, time-stamped loop for all drones: per tick and drone, the
latest telemetry, teammates and person go into :class:`aircap.flight.loop.FlightLoop`; its
filtered command goes to the link (latest-wins, never blocking) and its failsafe action is
carried out on the vehicle. Every awaited vehicle call has a timeout. A watchdog thread
holds every vehicle if this loop stalls (MAVSDK re-sends the last setpoint on its own).

Exit codes: :mod:`aircap.flight.exitcodes`.
"""

from __future__ import annotations

import asyncio
import gc
import math
import os
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aircap.core.messages import VelocityCommand
from aircap.flight import exitcodes as X
from aircap.flight.clock import MonotonicClock, SimClock
from aircap.flight.config import AppConfig, DroneConfig, parse_hostport
from aircap.flight.flightlog import FlightLogWriter
from aircap.flight.links import KinematicLink, LinkError, VehicleLink
from aircap.flight.loop import (
    ACTION_NAMES,
    HOLD,
    LAND,
    NONE,
    RETURN,
    TERMINATE,
    FlightLoop,
    TickInputs,
    begin_batch,
)
from aircap.flight.watchdog import Watchdog


class PreflightRefused(Exception):
    """A pre-flight check refused: ``check`` names it, the message says why."""

    def __init__(self, check: str, why: str):
        super().__init__(f"pre-flight check '{check}' refused: {why}")
        self.check = check


@dataclass
class Drone:
    cfg: DroneConfig
    link: VehicleLink
    core: FlightLoop | None = None
    log: FlightLogWriter | None = None
    swarm: object | None = None
    phase: str = "init"
    failsafe: int = NONE
    exit_code: int = X.OK
    ticks: int = 0
    events: list = field(default_factory=list)


def _default_safety(cfg: AppConfig, fence, drone: DroneConfig | None = None):
    """(filter, failsafe machine, FailsafeInputs) from aircap.safety; the filter's vehicle
    model and fence margin are ``drone``'s airframe's (AppConfig.safety_config)."""
    from aircap.safety.failsafe import FailsafeInputs, FailsafeMachine
    from aircap.safety.filter import SafetyFilter

    filt = SafetyFilter(cfg.safety_config(drone), fence)
    return filt, FailsafeMachine(cfg.failsafe_config()), FailsafeInputs


class FlightApp:
    """Fly the drones of ``cfg``. Injectable parts (for tests and the demo):

    clock, links (drone id -> VehicleLink), runtime (a PolicyRuntime or anything with
    ``act``), fence (a Geofence or None), safety_factory(cfg, fence) -> (filter,
    failsafe, FailsafeInputs), person_source (anything with ``person()``).
    """

    def __init__(self, cfg: AppConfig, *, clock=None, links=None, runtime=None, fence=None,
                 safety_factory=None, person_source=None, mocap=None, say=print):
        self.cfg = cfg
        self.clock = clock
        self._links = links
        self.runtime = runtime
        self.fence = fence
        self._fence_given = fence is not None
        self.safety_factory = safety_factory or _default_safety
        self._safety_parts = None
        self.person_source = person_source
        self.mocap = mocap
        self.say = say
        self.drones: list[Drone] = []
        self.stop_event = asyncio.Event()
        self.feeds: list = []
        self.feed_cores: dict = {}  # "follow_target" / "mocap" -> the feed's core (counters)
        self._person_gates: dict = {}  # drone id -> PlausibilityGate (detector source)
        self.tasks: list[asyncio.Task] = []  # background: swarm pump, folder watch
        self.action_tasks: list[asyncio.Task] = []  # failsafe / end actions on vehicles
        self.tick_late: list[float] = []  # lateness of every tick (s, clock time), bounded
        self.tick_wall: list[float] = []  # wall-clock processing time per tick (s)
        self.tick_cpu: list[float] = []  # the loop thread's CPU time per tick (s)
        self.watchdog: Watchdog | None = None
        self.obs_spec = None
        self.altitude_band = None
        self.action_spec = None
        self.missed_ticks = 0
        self.gc_pauses: list[float] = []  # collector pauses while tracking (s), bounded
        self.interrupted = False

    # ------------------------------------------------------------------ setup
    def _build_clock(self):
        if self.clock is None:
            self.clock = SimClock() if self.cfg.flight.clock == "sim" else MonotonicClock()
        return self.clock

    def _load_policy(self):
        fl = self.cfg.flight
        if self.runtime is None:
            from aircap.runtime.holder import PolicyRuntime
            from aircap.runtime.policy import PolicyError
            from aircap.runtime.validate import PolicyExpectations

            team = fl.policy_team_size or (
                len(self.cfg.drones) + (len(self.cfg.swarm.peers) if self.cfg.swarm.enabled
                                        else 0))
            camera = None
            if any(d.vehicle == "tello" for d in self.cfg.drones):
                from aircap.core.camera import TELLO

                camera = TELLO
            from aircap.flight.limits import action_limits, explain_refusal

            # The policy's declared action limits must fit the vehicle link's (a Tello's rc
            # scale) and the safety layer's speed limits; the runtime checks them at load and
            # before every swap.
            limits = action_limits(self.cfg)
            expect = PolicyExpectations(num_drones=team, camera=camera,
                                        batch=len(self.cfg.drones),
                                        **{f: lim.value for f, lim in limits.items()})
            from aircap.runtime.holder import RuntimeConfig

            try:
                self.runtime = PolicyRuntime.from_file(
                    fl.policy, expect, integrity=self.cfg.integrity_config(),
                    cfg=RuntimeConfig(face_person_gain=fl.face_person_gain),
                    now=self.clock.now() if not self.clock.is_sim else 0.0)
            except PolicyError as e:
                raise PreflightRefused("policy", f"{e.path}: " + "; ".join(
                    explain_refusal(e.problems, limits))) from None
        pol = getattr(self.runtime, "active", None)
        meta = getattr(pol, "metadata", None)
        if meta is None:
            raise PreflightRefused("policy", "runtime has no active policy metadata")
        self.obs_spec, self.action_spec = meta.observation, meta.action
        self.altitude_band = tuple(meta.altitude_band_m)
        if abs(meta.policy_rate_hz - fl.rate_hz) > 1e-6:
            self.say(f"warning: policy trained at {meta.policy_rate_hz:g} Hz, flying at "
                     f"{fl.rate_hz:g} Hz")
        lo, hi = meta.altitude_band_m
        if not lo <= fl.altitude_m <= hi:
            raise PreflightRefused("policy", f"take-off altitude {fl.altitude_m:g} m is outside "
                                   f"the policy's altitude band [{lo:g}, {hi:g}] m; set "
                                   f"flight.altitude_m inside it")

    def _load_fence(self):
        fl = self.cfg.flight
        if self._fence_given:
            return
        if not fl.fence:
            if not fl.allow_no_fence:
                raise PreflightRefused("fence", "no fence given (flight.fence); set one, or "
                                       "flight.allow_no_fence = true for a bench test")
            self.fence = None
            return
        try:
            from aircap.safety.fence_io import load_fence

            self.fence = load_fence(fl.fence, origin=fl.origin_lla)
        except Exception as e:  # noqa: BLE001 - FenceError, OSError: all refuse with the reason
            raise PreflightRefused("fence", str(e)) from None

    def _fence_distance(self, p) -> float:
        f = self.fence
        if f is None:
            return math.nan
        d = f.distance_to_boundary_xy(p[0], p[1])
        return d if f.contains(p) else -d

    def _make_link(self, d: DroneConfig) -> VehicleLink:
        if self._links is not None and d.id in self._links:
            return self._links[d.id]
        fl = self.cfg.flight
        if d.vehicle == "kinematic":
            return KinematicLink(d.id, self.clock, d.start_enu_m, d.start_yaw_rad)
        if d.vehicle in ("px4", "ardupilot"):
            from aircap.flight.mavsdk_link import MavsdkLink

            return MavsdkLink(d, fl, self.clock)
        from aircap.flight.tello_link import TelloLink

        return TelloLink(d, fl, self.clock, self.mocap)

    def _unix_offset(self) -> float | None:
        """Unix time minus the clock's (signing timestamps are Unix-based, as the MAVLink
        spec asks); None under a simulated clock, whose time is the SITL's."""
        if self.clock.is_sim:
            return None
        from datetime import UTC, datetime

        return datetime.now(UTC).timestamp() - self.clock.now()

    async def _start_feeds(self):
        from aircap.flight.udpfeed import UdpFeed

        fl = self.cfg.flight
        pc = self.cfg.plausibility_config()

        def person_gate():
            if not pc.enabled:
                return None
            from aircap.safety.plausibility import PlausibilityGate

            return PlausibilityGate(pc.person_limits())

        def body_gate():  # a drone's pose in the mocap feed: a teammate's limits
            from aircap.safety.plausibility import PlausibilityGate

            return PlausibilityGate(pc.teammate_limits())

        if not pc.enabled:
            body_gate = None
        need_mocap = fl.pose_source == "mocap" or fl.person_source == "mocap"
        if need_mocap and self.mocap is None:
            from aircap.flight.mocap import MocapCore

            mc = self.cfg.mocap
            self.mocap = MocapCore(mc.person_id, signing_key=mc.signing_key,
                                   allow=mc.allow_list(), gate=person_gate(),
                                   unix_offset_s=self._unix_offset(), body_gate=body_gate)
            if self.clock.is_sim and hasattr(self.clock, "update"):
                self.mocap.time_sink = self.clock.update
            feed = UdpFeed(parse_hostport(mc.bind), self.mocap.receive, self.clock, name="mocap")
            await feed.start()
            self.feeds.append(feed)
            self.feed_cores["mocap"] = self.mocap
        if self.person_source is None:
            if fl.person_source == "mocap":
                self.person_source = self.mocap
            elif fl.person_source == "follow_target":
                from aircap.flight.follow_target import FollowTargetCore

                ft = self.cfg.follow_target
                core = FollowTargetCore(fl.origin_lla, ft.sysid, signing_key=ft.signing_key,
                                        allow=ft.allow_list(), gate=person_gate(),
                                        unix_offset_s=self._unix_offset())
                if self.clock.is_sim and hasattr(self.clock, "update"):
                    core.time_sink = self.clock.update
                feed = UdpFeed(parse_hostport(ft.bind), core.receive, self.clock,
                               name="follow_target")
                await feed.start()
                self.feeds.append(feed)
                self.person_source = core
                self.feed_cores["follow_target"] = core
        if fl.person_source == "detector" and pc.enabled:
            # The camera tracker's estimate (one per drone) is gated here, per drone.
            from aircap.safety.plausibility import PlausibilityGate

            self._person_gates = {d.id: PlausibilityGate(pc.person_limits())
                                  for d in self.cfg.drones}

    def _check_feed_signing(self) -> None:
        """Pre-flight: every feed that steers the team signed, or a warning (a refusal with
        flight.require_signed_feeds)."""
        unsigned = [k for k, signed in self.cfg.feed_signing().items() if not signed]
        if not unsigned:
            return
        why = (f"unsigned feed(s): {', '.join(unsigned)}: any sender on the network can "
               f"move the person or a teammate (set signing_key_hex in their tables)")
        if self.cfg.flight.require_signed_feeds:
            raise PreflightRefused("feeds", why + "; flight.require_signed_feeds is set")
        self.say(f"warning: {why}")

    async def _start_swarm(self):
        sw = self.cfg.swarm
        if not sw.enabled and len(self.drones) < 2:
            return
        from aircap.flight.mavwire import SourceAllowList
        from aircap.flight.swarm import SwarmChannel, SwarmCore

        host, port = parse_hostport(sw.bind)
        peers = [parse_hostport(p) for p in sw.peers]
        binds = [(host, port + i) for i in range(len(self.drones))]
        pc = self.cfg.plausibility_config()
        allow = SourceAllowList(sw.allow_sources)
        for i, dr in enumerate(self.drones):
            core = SwarmCore(dr.cfg.id, sw.signing_key, allow=allow,
                             gate_limits=pc.teammate_limits() if pc.enabled else None,
                             unix_offset_s=self._unix_offset())
            ch = SwarmChannel(core, binds[i], list(peers), self.clock)
            await ch.start()
            dr.swarm = ch
        for dr in self.drones:  # siblings in this process: handed over directly
            dr.swarm.local_peers = [o.swarm for o in self.drones if o is not dr]
        self.tasks.append(asyncio.create_task(self._swarm_pump(sw.rate_hz)))

    async def _swarm_pump(self, rate_hz: float):
        """Share every drone's latest pose at the swarm rate, from connection to the end."""
        while True:
            now = self.clock.now()
            for dr in self.drones:
                s = dr.link.state() if dr.swarm is not None else None
                if s is not None and s.is_finite():
                    dr.swarm.send(s, now)
            await self.clock.sleep_until(now + 1.0 / rate_hz)
            await asyncio.sleep(0)  # never a busy loop, whatever the clock does

    def _person(self):
        return self.person_source.person() if self.person_source is not None else None

    def _person_for(self, dr: Drone):
        """The person as this drone knows it: its own camera tracker with
        ``person_source = "detector"``, the shared source otherwise."""
        src = self.person_source
        if src is not None and hasattr(src, "person_for"):
            est = src.person_for(dr.cfg.id)
            gate = self._person_gates.get(dr.cfg.id)
            if gate is None or est is None:
                return est
            if gate.trusted is None or est.t_s > gate.trusted.t_s:
                gate.offer(est)  # implausible: the last trusted estimate ages instead
            return gate.trusted
        return self._person()

    async def _start_detector(self):
        """The camera person source (flight.person_source = "detector"), after the swarm
        channel so that measurements can be shared over it."""
        if self.cfg.flight.person_source != "detector":
            return
        if self.person_source is None:
            from aircap.flight.detector_source import DetectorPersonSource

            self.person_source = DetectorPersonSource(
                self.cfg.detector, [d.cfg.id for d in self.drones], self.clock, say=self.say)
        src = self.person_source
        by_id = {d.cfg.id: d for d in self.drones}
        if hasattr(src, "swarm_of"):
            src.swarm_of = lambda i: getattr(by_id.get(i), "swarm", None)
        if hasattr(src, "pose_of"):
            src.pose_of = lambda i: by_id[i].link.state() if i in by_id else None
        start = getattr(src, "start", None)
        if start is not None:
            try:
                await start()
            except Exception as e:  # noqa: BLE001 - DetectorError, ValueError, OSError
                raise PreflightRefused("detector", str(e)) from None

    # ------------------------------------------------------------------ vehicle calls
    async def _call(self, dr: Drone, what: str, coro, timeout_s: float):
        try:
            return await asyncio.wait_for(coro, timeout_s)
        except TimeoutError:
            why = getattr(dr.link, "last_refusal", "")
            raise LinkError(f"drone {dr.cfg.id}: {what} timed out after {timeout_s:g} s"
                            + (f" (last: {why})" if why else "")) from None
        except LinkError:
            raise
        except Exception as e:  # noqa: BLE001 - vendor libraries raise their own types
            raise LinkError(f"drone {dr.cfg.id}: {what} failed: {e}") from None

    def _event(self, dr: Drone, kind: str, detail: str = "") -> None:
        now = self.clock.now()
        if dr.log is not None:
            dr.log.event(now, kind, detail)
        self.say(f"[drone {dr.cfg.id}] {kind}{': ' + detail if detail else ''}")

    async def _wait(self, pred, timeout_s: float, poll_s: float = 0.05) -> bool:
        """Poll pred() until true or timeout (monotonic seconds); bounded."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pred():
                return True
            if self.stop_event.is_set():
                return False
            await asyncio.sleep(poll_s)
        return pred()

    async def _preflight_link(self, dr: Drone):
        fl = self.cfg.flight
        try:
            await self._call(dr, "connect", dr.link.connect(), fl.connect_timeout_s)
            await self._call(dr, "wait for health", dr.link.wait_healthy(), fl.health_timeout_s)
        except LinkError as e:
            raise PreflightRefused("link", str(e)) from None
        if self.fence is not None and fl.upload_fence:
            try:
                up = await self._call(dr, "fence upload",
                                      dr.link.upload_fence(self.fence, fl.origin_lla),
                                      fl.command_timeout_s * 3)
            except LinkError as e:
                raise PreflightRefused("fence upload", str(e)) from None
            if up:
                self._event(dr, "fence_uploaded")

    async def _takeoff(self, dr: Drone):
        fl = self.cfg.flight
        dr.phase = "arming"
        self._event(dr, "arm")
        await self._call(dr, "arm", dr.link.arm(), fl.arm_timeout_s)
        dr.phase = "takeoff"
        self._event(dr, "takeoff", f"to {fl.altitude_m:g} m")
        # The climb is measured from where it stood: the autopilot takes off to altitude_m
        # above its home, set at arming from its own altitude estimate, which need not be the
        # origin's (real PX4's drifts by tenths of a metre in the first seconds after boot;
        # a field is rarely at the declared origin's altitude).
        s0 = dr.link.state()
        z0 = s0.position_enu_m[2] if s0 is not None and math.isfinite(s0.position_enu_m[2]) \
            else 0.0
        z0 = min(max(z0, -5.0), 5.0)  # a ground estimate beyond +-5 m is not trusted for this
        await self._call(dr, "takeoff", dr.link.takeoff(fl.altitude_m), fl.command_timeout_s)

        def high_enough():
            s = dr.link.state()
            return s is not None and s.position_enu_m[2] - z0 >= 0.9 * fl.altitude_m

        if not await self._wait(high_enough, fl.takeoff_timeout_s):
            s = dr.link.state()
            last = "no pose" if s is None else \
                f"last z {s.position_enu_m[2]:.2f} m at t {s.t_s:.1f} s, now {self.clock.now():.1f} s"
            raise LinkError(f"drone {dr.cfg.id}: did not reach {0.9 * fl.altitude_m:.1f} m "
                            f"above its take-off point (z {z0:.2f} m) within "
                            f"{fl.takeoff_timeout_s:g} s ({last})")
        dr.link.set_command(VelocityCommand(self.clock.now(), (0.0, 0.0, 0.0), 0.0))
        await self._call(dr, "start offboard", dr.link.start_offboard(), fl.command_timeout_s)
        dr.phase = "track"
        if self.cfg.flight.person_source == "detector" and dr.core is not None:
            # The camera finds the person only once airborne: count the person's age from
            # the start of tracking (not "never seen" = infinitely old, which would make the
            # failsafe return at once), so hold-and-search has person_return_s to find them.
            dr.core.note_person_seen(self.clock.now())
        self._event(dr, "tracking")

    async def _end(self, dr: Drone, action: str):
        """Land / return / hold, then disarm; never raises."""
        fl = self.cfg.flight
        dr.link.set_command(VelocityCommand(self.clock.now(), (0.0, 0.0, 0.0), 0.0))
        try:
            if action == "hold":
                dr.phase = "hold"
                self._event(dr, "hold")
                await self._call(dr, "hold", dr.link.hold(), fl.command_timeout_s)
                return
            dr.phase = "return" if action == "return" else "land"
            self._event(dr, dr.phase)
            # (a Tello answers "land" only once it is down: allow the landing time)
            if action == "return":
                await self._call(dr, "return", dr.link.return_home(), fl.land_timeout_s)
            elif action == "terminate":
                await self._call(dr, "terminate", dr.link.terminate(), fl.command_timeout_s)
            else:
                await self._call(dr, "land", dr.link.land(), fl.land_timeout_s)
            if await self._wait_landed(dr, fl.land_timeout_s):
                await self._call(dr, "disarm", dr.link.disarm(), fl.command_timeout_s)
                dr.phase = "landed"
                self._event(dr, "landed", "disarmed")
            else:
                self._event(dr, "end", f"not landed within {fl.land_timeout_s:g} s")
        except LinkError as e:
            self._event(dr, "end_failed", str(e))

    async def _wait_landed(self, dr: Drone, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not dr.link.in_air:
                return True
            await asyncio.sleep(0.05)
        return not dr.link.in_air

    async def _failsafe_action(self, dr: Drone, act: int, why: str):
        """Carry out a failsafe on the vehicle; RETURN and above end this drone's flight."""
        name = ACTION_NAMES.get(act, str(act))
        self._event(dr, "failsafe", f"{name}: {why}")
        if act == HOLD:
            return  # hold in offboard: zero velocity (the core already sends it); reversible
        dr.exit_code = X.FAILSAFE_LANDING
        end = {RETURN: "return", LAND: "land", TERMINATE: "terminate"}.get(act, "land")
        dr.phase = "failsafe-" + end
        await self._end(dr, end)

    # ------------------------------------------------------------------ tracking
    def _build_safety(self):
        """The safety filters and failsafe machines, one per drone: built before any link
        connects, because the compiled filter's first construction in a fresh install
        compiles it (~25 s; later ones load numba's cache in ~1 s), which must not stall
        the loop while a vehicle is connected or taking off."""
        self._safety_parts = [self._safety_for(dr) for dr in self.drones]

    def _safety_for(self, dr: Drone):
        if self.safety_factory is _default_safety:
            parts = _default_safety(self.cfg, self.fence, dr.cfg)
            c = parts[0].cfg
            _, resp = self.cfg.airframe(dr.cfg)
            self._event(dr, "airframe",
                        f"{resp.source}: velocity tau {resp.tau_s:g} s, delay "
                        f"{resp.delay_s:g} s (slowest lag {resp.stop_lag_s:g} s), accel "
                        f"{resp.accel_xy_m_s2:g} m/s^2 -> filter "
                        f"vehicle_tau_s {c.vehicle_tau_s:g} s, max_accel_xy "
                        f"{c.max_accel_xy_m_s2:g} m/s^2, fence_margin_m {c.fence_margin_m:g} m")
            return parts
        return self.safety_factory(self.cfg, self.fence)

    def _build_cores(self):
        filt_fs = self._safety_parts or [self._safety_for(dr) for dr in self.drones]
        rt = self.runtime
        for dr, (filt, fsm, fsi) in zip(self.drones, filt_fs):
            dr.core = FlightLoop(
                drone_id=dr.cfg.id, obs_spec=self.obs_spec, action_spec=self.action_spec,
                policy=rt, safety=filt, failsafe=fsm, failsafe_inputs=fsi,
                dt_s=self.cfg.flight.period_s,
                policy_hash=lambda: getattr(getattr(rt, "active", None), "sha256", ""),
                fence_distance=self._fence_distance if self.fence is not None else None,
                face_person_gain=self.cfg.flight.face_person_gain,
                altitude_band_m=self.altitude_band)
            hint = getattr(self.person_source, "search_hint", None)
            if callable(hint):  # camera source: the hold-and-search turns to its prediction
                dr.core.search_hint = lambda now, i=dr.cfg.id, h=hint: h(i, now)

    def _drain_runtime_events(self):
        drain = getattr(self.runtime, "drain_events", None)
        if drain is None:
            return
        for ev in drain():
            for dr in self.drones:
                if dr.log is not None:
                    dr.log.event(ev.t_s, "policy_" + ev.kind,
                                 f"{ev.sha256[:12]} {ev.path} {ev.detail}".strip())
            if ev.kind in ("swap", "swap_rejected", "rollback", "promote"):
                self.say(f"policy {ev.kind}: {ev.path} {ev.detail}".strip())

    async def _track(self):
        fl = self.cfg.flight
        period = fl.period_s
        # Everything allocated so far (modules, policy, plugins) is long-lived: freeze it, so
        # that a full collection during the flight only walks what the flight allocates
        # (a full collection of the start-up heap, ~50k objects, takes 25-30 ms here).
        # No gc.collect() first: freezing is O(1), a collection is itself such a stall (on
        # the big heap of a long test run, seconds of simulated time with the SITL in this
        # loop); the little garbage frozen with the rest is released by unfreeze() below.
        gc.freeze()
        gc.callbacks.append(self._gc_timer)
        t0 = self.clock.now()
        end_t = t0 + fl.duration_s if fl.duration_s > 0 else math.inf
        k = 0
        self.watchdog = Watchdog([d.link for d in self.drones], fl.watchdog_s,
                                 on_trip=lambda why: self.say(f"WATCHDOG: {why}"))
        self.watchdog.start()
        wd_seen = 0
        try:
            while not self.stop_event.is_set():
                k += 1
                t_k = t0 + k * period
                await self.clock.sleep_until(t_k)
                now = self.clock.now()
                late = now - t_k
                if late > period:  # skip ticks we can no longer make; count them
                    skip = int(late // period)
                    self.missed_ticks += skip
                    k += skip
                if len(self.tick_late) < 200_000:
                    self.tick_late.append(late)
                w0, c0 = time.perf_counter(), time.thread_time()
                flying = [d for d in self.drones if d.phase == "track"]
                if not flying:
                    break
                self._tick_all(flying, now, k, late)
                self._drain_runtime_events()
                self.watchdog.beat()
                if self.watchdog.trips > wd_seen:
                    # The loop is back after a stall: the watchdog put every vehicle in
                    # Hold; hand control back (the failsafe machine still has its say).
                    wd_seen = self.watchdog.trips
                    for dr in flying:
                        self._event(dr, "watchdog_resume", "loop back: restarting offboard")
                        self.action_tasks.append(asyncio.create_task(self._resume(dr)))
                if len(self.tick_wall) < 200_000:
                    self.tick_wall.append(time.perf_counter() - w0)
                    self.tick_cpu.append(time.thread_time() - c0)
                for dr in flying:  # full log row groups go to their writer threads now,
                    if dr.log is not None and dr.log.due:  # while the loop has time
                        dr.log.flush()
                if now >= end_t:
                    self.say(f"tracking time {fl.duration_s:g} s done")
                    break
        finally:
            self.watchdog.stop()
            if self._gc_timer in gc.callbacks:
                gc.callbacks.remove(self._gc_timer)
            gc.unfreeze()

    _gc_t0 = math.nan

    def _gc_timer(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._gc_t0 = time.perf_counter()
        elif len(self.gc_pauses) < 100_000 and self._gc_t0 == self._gc_t0:
            self.gc_pauses.append(time.perf_counter() - self._gc_t0)

    async def _resume(self, dr: Drone):
        try:
            await self._call(dr, "restart offboard", dr.link.start_offboard(),
                             self.cfg.flight.command_timeout_s)
        except LinkError as e:
            self._event(dr, "watchdog_resume_failed", str(e))
            dr.exit_code = X.FAILSAFE_LANDING
            await self._end(dr, "land")

    def _inputs(self, dr: Drone, now: float) -> TickInputs:
        link = dr.link
        mates = dr.swarm.teammates(now) if dr.swarm is not None else ()
        own = link.state()
        src = self.person_source
        if src is not None and hasattr(src, "add_pose"):  # the camera pipeline's pose history
            src.add_pose(dr.cfg.id, own)
            core = getattr(dr.swarm, "core", None)
            if core is not None and hasattr(core, "drain_measurements"):
                pms = core.drain_measurements()
                if pms:
                    src.take_remote(dr.cfg.id, pms)
        return TickInputs(now, own, link.link_age(now), mates, self._person_for(dr),
                          link.battery_remaining)

    def _tick_all(self, flying: list[Drone], now: float, k: int, late: float) -> None:
        """One tick of every tracking drone, with one batched policy call for all of them
        (one onnxruntime run instead of one per drone)."""
        inps = [self._inputs(dr, now) for dr in flying]
        begun = begin_batch([dr.core for dr in flying], inps)
        rows = [i for i, (obs, _) in enumerate(begun) if obs is not None]
        results: list = [None] * len(flying)
        if rows:
            try:
                batch = np.concatenate([begun[i][0] for i in rows], axis=0)
                acts, oks = self.runtime.act(now, batch)
                acts, oks = np.asarray(acts), np.asarray(oks).reshape(-1)
                for j, i in enumerate(rows):
                    results[i] = (acts[j:j + 1], oks[j:j + 1])
            except Exception as e:  # noqa: BLE001 - every drone of the batch fails safe
                for i in rows:
                    results[i] = e
        for dr, inp, (obs, reasons), res in zip(flying, inps, begun, results):
            out = dr.core.complete(inp, obs, reasons, res)
            self._after_tick(dr, inp, out, k, late)

    def _trust_counts(self, dr: Drone) -> dict:
        """Cumulative drops of the feeds this drone listens to, and the gate's counts (the
        flight log's columns ``feed_dropped``, ``person_gated``, ``teammates_gated`` and
        ``person_suspect``)."""
        dropped = gated = 0
        suspect = False
        for core in self.feed_cores.values():
            dropped += core.bad_packets
            gated += core.gated
            suspect = suspect or core.suspect
        for feed in self.feeds:  # lost in the kernel (a full receive buffer: a flood)
            dropped += feed.kernel_dropped + feed.handler_errors
        g = self._person_gates.get(dr.cfg.id)
        if g is not None:
            gated += g.gated
            suspect = suspect or g.suspect
        mates = 0
        sw = dr.swarm.core if dr.swarm is not None else None
        if sw is not None:
            dropped += sw.bad_packets + dr.swarm.socket.kernel_dropped
            mates = sw.counters.gated
        if self.mocap is not None:  # drone poses in the mocap feed (own included)
            mates += self.mocap.bodies_gated
        return {"feed_dropped": dropped, "person_gated": gated, "teammates_gated": mates,
                "person_suspect": suspect}

    def trust_report(self) -> list[str]:
        """One line per feed: what was dropped, by kind, and what the gate refused."""
        lines = []

        def kinds(c) -> str:
            return (f"unsigned {c.unsigned}, forged {c.forged}, replayed {c.replayed}, "
                    f"wrong source {c.wrong_source}, unparsable {c.bad}")

        socks = {f.name: f for f in self.feeds}
        for name, core in self.feed_cores.items():
            c = core.counters
            f = socks.get(name)
            lost = "" if f is None else (f"; lost in the kernel {f.kernel_dropped}"
                                         f"{'' if f.counts_kernel_drops else ' (not counted here)'}"
                                         f"; core errors {f.handler_errors}")
            bodies = getattr(core, "bodies_gated", None)
            lines.append(f"feed {name} ({'signed' if core.signed else 'UNSIGNED'}): "
                         f"{core.updates} accepted; dropped {kinds(c)}; gated {core.gated}"
                         + ("" if bodies is None else f" (+{bodies} drone poses)") + lost)
        for did, g in self._person_gates.items():
            lines.append(f"[drone {did}] detector estimate: gated {g.gated}")
        for dr in self.drones:
            sig = dr.link.signing
            if sig is not None:
                lines.append(f"[drone {dr.cfg.id}] vehicle link (signed): " + ", ".join(
                    f"{k} {v}" for k, v in sig.items() if v))
            if dr.swarm is None:
                continue
            sc = dr.swarm.core
            c = sc.codec.counters
            lines.append(f"[drone {dr.cfg.id}] swarm ({'signed' if sc.codec.signed else 'UNSIGNED'})"
                         f": {sc.counters.received} received; dropped {kinds(c)} "
                         f"(+{sc.counters.wrong_source} wrong source, {sc.counters.dropped} "
                         f"unusable, {dr.swarm.socket.kernel_dropped} lost in the kernel); "
                         f"gated {sc.counters.gated}")
        return lines

    def _after_tick(self, dr: Drone, inp: TickInputs, out, k: int, late: float) -> None:
        fl = self.cfg.flight
        link = dr.link
        now, link_age = inp.now, inp.link_age_s
        link.set_command(out.command)
        row = out.row
        row["tick"] = k
        row["tick_late_s"] = late
        row["phase"] = dr.phase
        row.update(self._trust_counts(dr))
        if dr.log is not None:
            dr.log.append(row)
        dr.ticks += 1
        if link_age > fl.link_lost_s:
            self._event(dr, "link_lost", f"no telemetry for {link_age:.1f} s")
            dr.exit_code = X.LINK_LOST
            dr.phase = "link-lost"
            link.set_command(VelocityCommand(now, (0.0, 0.0, 0.0), 0.0))
            t = asyncio.create_task(self._end(dr, "hold"))
            self.action_tasks.append(t)
            return
        if out.failsafe > dr.failsafe:
            if out.failsafe >= RETURN:
                dr.phase = "failsafe"
            t = asyncio.create_task(self._failsafe_action(dr, out.failsafe, out.row["reasons"]))
            self.action_tasks.append(t)
        elif out.failsafe < dr.failsafe and dr.failsafe == HOLD:
            self._event(dr, "failsafe_cleared", "resume tracking")
        dr.failsafe = out.failsafe

    # ------------------------------------------------------------------ main
    async def run(self, stop_event: asyncio.Event | None = None) -> int:
        self.stop_event = stop_event or asyncio.Event()
        loop = asyncio.get_running_loop()
        # MAVSDK's blocking calls go to the default executor; a dead vehicle can hold a
        # thread ~2 s, so give every drone its own few threads.
        loop.set_default_executor(ThreadPoolExecutor(max_workers=8 + 4 * len(self.cfg.drones),
                                                     thread_name_prefix="aircap-io"))
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self._on_signal)
            except (NotImplementedError, RuntimeError, ValueError) as e:  # not the main thread
                self.say(f"warning: {sig.name} not handled by the app ({e})")
        self._build_clock()
        try:
            return await self._run()
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    loop.remove_signal_handler(sig)
                except (NotImplementedError, RuntimeError, ValueError) as e:
                    self.say(f"warning: {sig.name} handler not removed ({e})")

    def _on_signal(self):
        self.interrupted = True
        self.stop_event.set()

    async def _run(self) -> int:
        fl = self.cfg.flight
        try:
            try:
                self._load_fence()
                self._load_policy()
                self._check_feed_signing()
                try:
                    await self._start_feeds()
                except OSError as e:
                    raise PreflightRefused("feeds", f"cannot listen for the person / mocap "
                                           f"feed: {e.strerror} (another aircap fly on the "
                                           f"same port?)") from None
                self.drones = [Drone(d, self._make_link(d)) for d in self.cfg.drones]
                self._open_logs()
                self._build_safety()
                try:
                    await self._start_swarm()
                except OSError as e:
                    raise PreflightRefused("swarm", f"cannot bind the swarm channel "
                                           f"{self.cfg.swarm.bind}: {e.strerror}") from None
                await self._start_detector()
                await asyncio.gather(*(self._preflight_link(dr) for dr in self.drones))
                if self.clock.is_sim and hasattr(self.clock, "wait_started"):
                    if not await self.clock.wait_started(fl.connect_timeout_s):
                        raise PreflightRefused("clock", "no simulated time from the SITL")
                if fl.person_source == "detector":
                    # A camera on the ground rarely sees the person: check that every
                    # camera delivers frames; the person is found after take-off (lost ->
                    # the failsafe's hold-and-search turns the drone on the spot).
                    src = self.person_source
                    ready = getattr(src, "cameras_ready", None)
                    if ready is not None and not await self._wait(ready, fl.person_timeout_s):
                        raise PreflightRefused("camera", f"no frames within "
                                               f"{fl.person_timeout_s:g} s: "
                                               f"{src.camera_problems()}")
                elif fl.person_source != "none" and fl.require_person:
                    if not await self._wait(lambda: self._person() is not None,
                                            fl.person_timeout_s):
                        raise PreflightRefused("person", f"no person estimate within "
                                               f"{fl.person_timeout_s:g} s from "
                                               f"{fl.person_source}")
                need = self.obs_spec.num_neighbours
                if need:
                    def heard():
                        return all(dr.swarm is not None and len(dr.swarm.teammates(
                            self.clock.now())) >= need for dr in self.drones)

                    if not await self._wait(heard, fl.person_timeout_s):
                        raise PreflightRefused("teammates", f"the policy needs {need} "
                                               f"teammate(s); not all heard on the swarm "
                                               f"channel within {fl.person_timeout_s:g} s")
                for dr in self.drones:
                    s = dr.link.state()
                    if s is None or not s.is_finite():
                        raise PreflightRefused("link", f"drone {dr.cfg.id}: no valid pose")
                    if self.fence is not None:
                        p = s.position_enu_m
                        if not self.fence.contains_xy(p[0], p[1]):
                            raise PreflightRefused("fence", f"drone {dr.cfg.id} at "
                                                   f"({p[0]:.1f}, {p[1]:.1f}) m is outside the "
                                                   f"fence")
            except PreflightRefused as e:
                self.say(f"REFUSED: {e}")
                for dr in self.drones:
                    self._event(dr, "preflight_refused", str(e))
                return X.INTERRUPTED if self.interrupted else X.PREFLIGHT_REFUSED
            if self.stop_event.is_set():
                return X.INTERRUPTED
            self._build_cores()
            await self._start_policy_control()
            try:
                await asyncio.gather(*(self._takeoff(dr) for dr in self.drones))
            except LinkError as e:
                # the vehicle refused (or did not answer) arm / take-off / offboard
                self.say(f"REFUSED: take-off: {e}")
                for dr in self.drones:
                    self._event(dr, "takeoff_refused", str(e))
                await asyncio.gather(*(self._end(dr, "land") for dr in self.drones))
                return X.PREFLIGHT_REFUSED
            await self._track()
            # the end: every drone still tracking does the configured end action
            await asyncio.gather(*(self._end(dr, fl.end) for dr in self.drones
                                   if dr.phase == "track"))
            if self.action_tasks:
                await asyncio.wait(self.action_tasks, timeout=fl.land_timeout_s + 5)
            codes = [dr.exit_code for dr in self.drones]
            worst = max(codes, key=lambda c: {X.OK: 0, X.FAILSAFE_LANDING: 1, X.LINK_LOST: 2}.get(c, 3))
            if worst == X.OK and self.interrupted:
                return X.INTERRUPTED
            return worst
        except asyncio.CancelledError:
            raise
        finally:
            await self._shutdown()

    def _open_logs(self):
        n = len(self.drones)
        for i, dr in enumerate(self.drones):
            meta = {"drone_id": dr.cfg.id, "vehicle": dr.cfg.vehicle, "config": self.cfg.source,
                    "policy_path": self.cfg.flight.policy,
                    "policy_sha256": getattr(getattr(self.runtime, "active", None), "sha256", ""),
                    "rate_hz": self.cfg.flight.rate_hz, "clock": self.cfg.flight.clock,
                    "origin_lla": list(self.cfg.flight.origin_lla)}
            try:
                # first row groups of different sizes: the drones' logs never all flush
                # in the same tick
                dr.log = FlightLogWriter(self.cfg.log_path(dr.cfg), meta, rows_per_group=600,
                                         first_group_rows=max(1, 600 * (i + 1) // n))
            except OSError as e:
                raise PreflightRefused("flight log", f"cannot write {self.cfg.log_path(dr.cfg)}: "
                                       f"{e.strerror}") from None

    async def _start_policy_control(self):
        fl = self.cfg.flight
        rt = self.runtime
        if not hasattr(rt, "request_swap"):
            return
        try:
            from aircap.runtime.control import serve_control

            sock = fl.control_socket or None
            srv = await serve_control(rt, sock)
            self._control = srv
            self.say(f"policy control socket: {sock or 'default'}")
        except Exception as e:  # noqa: BLE001 - the flight does not depend on the socket
            self.say(f"warning: no policy control socket ({e})")
        if fl.watch_dir:
            from aircap.runtime.watch import WatchConfig, watch_folder

            t = asyncio.create_task(watch_folder(rt, WatchConfig(fl.watch_dir, poll_s=0.2),
                                                 clock=self.clock.now))
            self.tasks.append(t)
            self._watch_task = t

    async def _shutdown(self):
        for t in self.tasks + self.action_tasks:
            if not t.done():
                t.cancel()
        srv = getattr(self, "_control", None)
        if srv is not None:
            try:
                srv.close()
            except Exception as e:  # noqa: BLE001 - closing must not mask the exit code
                self.say(f"warning: policy control socket close failed ({e!r})")
        for dr in self.drones:
            if dr.swarm is not None:
                dr.swarm.close()
            try:
                await asyncio.wait_for(dr.link.close(), 5.0)
            except Exception as e:  # noqa: BLE001 - closing must not mask the exit code
                self.say(f"[drone {dr.cfg.id}] warning: link close failed ({e!r})")
            if dr.log is not None:
                dr.log.close()
        for f in self.feeds:
            f.close()
        for line in self.trust_report():
            self.say(line)
        counters = getattr(self.person_source, "counters", None)
        if callable(counters):  # the detector source: what the cameras gave, per drone
            try:
                for did, c in counters().items():
                    sw = next((d.swarm for d in self.drones if d.cfg.id == did), None)
                    rx = getattr(getattr(getattr(sw, "core", None), "counters", None),
                                 "measurements_received", 0)
                    self.say(f"[drone {did}] detector: " + ", ".join(
                        f"{k} {v}" for k, v in c.items() if v) + f", swarm measurements in {rx}")
            except Exception as e:  # noqa: BLE001 - a report must not mask the exit code
                self.say(f"warning: detector report failed ({e!r})")
        close_src = getattr(self.person_source, "close", None)
        if close_src is not None:
            try:
                close_src()
            except Exception as e:  # noqa: BLE001 - closing must not mask the exit code
                self.say(f"warning: person source close failed ({e!r})")
        close = getattr(self.runtime, "close", None)
        if close is not None and self.cfg.flight.policy:
            try:
                close()
            except Exception as e:  # noqa: BLE001 - closing must not mask the exit code
                self.say(f"warning: policy runtime close failed ({e!r})")


def run_app(cfg: AppConfig, **kw) -> int:
    """Run a FlightApp to completion in a fresh event loop; returns the exit code."""
    return asyncio.run(FlightApp(cfg, **kw).run())


def pid_file(path) -> None:  # pragma: no cover - operator convenience
    Path(path).write_text(str(os.getpid()))
