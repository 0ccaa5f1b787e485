"""The vehicle-link interface the app flies through, and an in-process kinematic vehicle.

Every link speaks our frames (ENU pose, heading-frame FLU velocity commands); the
conversion to NED/FRD (MAVSDK) or Tello axes happens inside its module only. The app wraps
every awaitable call in a timeout (``FlightConfig.*_timeout_s``); :meth:`set_command` never
blocks: the link keeps only the latest command and its own sender task delivers it.

:class:`KinematicLink` is a vehicle simulated in this process with the task model's
reference dynamics (:mod:`aircap.task.dynamics`); it lets the app, its tests and the
benchmark run without any SITL. It is not a flight link.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from abc import ABC, abstractmethod

import numpy as np

from aircap.core.frames import heading_to_world
from aircap.core.messages import DroneState, VelocityCommand


class LinkError(Exception):
    """A vehicle call failed; the message says which call and why."""


class VehicleLink(ABC):
    kind = "?"

    def __init__(self, drone_id: int):
        self.drone_id = drone_id
        self.armed = False
        self.in_air = False
        self.battery_remaining = math.nan
        self.mode = "unknown"

    @abstractmethod
    async def connect(self) -> None: ...

    @abstractmethod
    async def wait_healthy(self) -> None:
        """Return when the vehicle reports a usable pose; raise LinkError otherwise."""

    async def upload_fence(self, fence, origin_lla) -> bool:
        """Upload the fence to the autopilot; False if this vehicle has no fence support."""
        return False

    @property
    def signing(self) -> dict[str, int] | None:
        """The MAVLink 2 signing relay's counters of a signed vehicle link, else None."""
        return None

    @abstractmethod
    async def arm(self) -> None: ...

    @abstractmethod
    async def takeoff(self, altitude_m: float) -> None:
        """Command the take-off; the app waits for the altitude itself."""

    @abstractmethod
    async def start_offboard(self) -> None:
        """Start velocity control (the zero setpoint is already streaming)."""

    @abstractmethod
    def set_command(self, cmd: VelocityCommand) -> None:
        """Latest-wins velocity setpoint; never blocks."""

    @abstractmethod
    async def hold(self) -> None: ...

    @abstractmethod
    async def land(self) -> None: ...

    async def return_home(self) -> None:
        await self.land()

    async def terminate(self) -> None:
        await self.land()

    @abstractmethod
    async def disarm(self) -> None: ...

    @abstractmethod
    def state(self) -> DroneState | None:
        """The latest pose in ENU (its ``t_s`` in the app's clock), or None."""

    @abstractmethod
    def link_age(self, now: float) -> float:
        """Seconds since the vehicle was last heard (inf if never)."""

    def emergency_hold_blocking(self) -> None:
        """Called from the watchdog thread when the event loop stalls (must not need it)."""
        return None

    async def close(self) -> None:
        return None


class KinematicLink(VehicleLink):
    """A vehicle integrated in-process with the task-model dynamics, stepped by the clock."""

    kind = "kinematic"

    def __init__(self, drone_id: int, clock, start_enu_m=(0.0, 0.0, 0.0), start_yaw_rad=0.0,
                 step_s: float = 0.02, takeoff_speed_m_s: float = 2.0):
        super().__init__(drone_id)
        from aircap.task.dynamics import DynamicsConfig

        self.clock = clock
        self.cfg = DynamicsConfig(substeps=1)
        self.pos = np.array([start_enu_m], dtype=float)
        self.vel = np.zeros((1, 3))
        self.yaw = np.array([float(start_yaw_rad)])
        self.yaw_rate = np.zeros(1)
        self.step_s = step_s
        self.takeoff_speed = takeoff_speed_m_s
        self._cmd = VelocityCommand(0.0, (0.0, 0.0, 0.0), 0.0)
        self._target_alt = math.nan
        self._mode = "idle"
        self._t = math.nan
        self._task: asyncio.Task | None = None
        self.battery_remaining = 1.0
        self.commands = 0
        self.silent = False  # tests: stop "telemetry" to simulate a lost link
        self._heard = -math.inf

    async def connect(self) -> None:
        self._t = self.clock.now()
        self._heard = self._t
        self._task = asyncio.create_task(self._run())

    async def _run(self) -> None:
        from aircap.task.dynamics import step

        while True:
            await asyncio.sleep(self.step_s if not self.clock.is_sim else 0.002)
            now = self.clock.now()
            dt = now - self._t
            if not (dt > 0):
                continue
            dt = min(dt, 0.2)
            self._t = now
            if self._mode == "offboard":
                cw = heading_to_world(np.array([self._cmd.velocity_heading_m_s]), self.yaw)
                wr = np.array([self._cmd.yaw_rate_rad_s])
            elif self._mode == "takeoff":
                err = self._target_alt - self.pos[0, 2]
                cw = np.array([[0.0, 0.0, float(np.clip(err, -1, 1)) * self.takeoff_speed]])
                wr = np.zeros(1)
            elif self._mode == "land":
                cw, wr = np.array([[0.0, 0.0, -1.0]]), np.zeros(1)
            else:  # hold / idle
                cw, wr = np.zeros((1, 3)), np.zeros(1)
            if self._mode == "idle" and self.pos[0, 2] <= 0.0:
                self.vel[:] = 0.0
            else:
                self.pos, self.vel, self.yaw, self.yaw_rate = step(
                    self.pos, self.vel, self.yaw, self.yaw_rate, cw, wr, dt, self.cfg)
            if self.pos[0, 2] <= 0.0:
                self.pos[0, 2] = 0.0
                self.vel[0, 2] = max(self.vel[0, 2], 0.0)
                if self._mode == "land":
                    self._mode = "idle"
                    self.in_air = False
            elif self.pos[0, 2] > 0.3:
                self.in_air = True
            if not self.silent:
                self._heard = now

    async def wait_healthy(self) -> None:
        return None

    async def arm(self) -> None:
        self.armed = True

    async def takeoff(self, altitude_m: float) -> None:
        if not self.armed:
            raise LinkError("takeoff: not armed")
        self._target_alt = altitude_m
        self._mode = "takeoff"

    async def start_offboard(self) -> None:
        self._mode = "offboard"
        self.mode = "offboard"

    def set_command(self, cmd: VelocityCommand) -> None:
        self.commands += 1
        self._cmd = cmd

    async def hold(self) -> None:
        self._mode = "hold"
        self.mode = "hold"

    async def land(self) -> None:
        self._mode = "land"
        self.mode = "land"

    async def disarm(self) -> None:
        if self.in_air:
            raise LinkError("disarm: still in the air")
        self.armed = False

    def emergency_hold_blocking(self) -> None:
        self._mode = "hold"
        self.mode = "hold (watchdog)"
        self.watchdog_holds = getattr(self, "watchdog_holds", 0) + 1

    def state(self) -> DroneState | None:
        if not math.isfinite(self._heard):
            return None
        p, v = self.pos[0], self.vel[0]
        return DroneState(self._heard, self.drone_id, (float(p[0]), float(p[1]), float(p[2])),
                          (float(v[0]), float(v[1]), float(v[2])), float(self.yaw[0]))

    def link_age(self, now: float) -> float:
        return now - self._heard

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):  # we cancelled it: its normal end
                await self._task
            self._task = None
