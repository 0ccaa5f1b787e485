"""The seam between a simulated autopilot (MAVLink or Tello protocol core) and the physics.

A protocol core decides *what* the vehicle is asked to do and hands a :class:`Setpoint` to a
:class:`VehicleModel` (JSBSim multirotor or the task model's kinematics), which integrates
the physics and exposes a :class:`VehicleState`. Both sides are pure: time comes in as
``dt`` (simulated seconds). World ENU, body FLU, SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol


class SetpointMode(StrEnum):
    IDLE = "idle"  # disarmed: motors off (or spinning down); on the ground stays there
    POSITION = "position"  # fly to / hold position_enu_m with yaw_rad
    VELOCITY = "velocity"  # track velocity_enu_m_s and yaw_rate_rad_s (offboard / rc)
    LAND = "land"  # descend at the model's landing speed at the current x/y, then idle
    TERMINATE = "terminate"  # cut motors immediately (flight termination)


@dataclass(frozen=True)
class Setpoint:
    mode: SetpointMode
    position_enu_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    yaw_rad: float = math.nan  # NaN: keep current yaw (POSITION)
    velocity_enu_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rate_rad_s: float = 0.0


@dataclass(frozen=True)
class VehicleState:
    t_s: float
    position_enu_m: tuple[float, float, float]
    velocity_enu_m_s: tuple[float, float, float]
    quaternion_enu_flu: tuple[float, float, float, float]  # (w, x, y, z), R_world<-body
    angular_rate_flu_rad_s: tuple[float, float, float]
    on_ground: bool
    armed: bool
    battery_v: float = math.nan
    battery_remaining: float = math.nan  # 0..1
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def yaw_rad(self) -> float:
        w, x, y, z = self.quaternion_enu_flu
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class VehicleModel(Protocol):
    """Physics behind one simulated vehicle."""

    def reset(self, position_enu_m: tuple[float, float, float], yaw_rad: float) -> None:
        """Place the vehicle at rest (on the ground if position z is ground level)."""

    def step(self, dt: float, setpoint: Setpoint, armed: bool) -> None:
        """Advance the physics by dt simulated seconds under the given setpoint."""

    @property
    def state(self) -> VehicleState:
        """The latest state (after the last step)."""


@dataclass(frozen=True)
class ResponseShaping:
    """How the emulated autopilot shapes a velocity setpoint before its controllers see it,
    as real autopilots do (PX4's trajectory generator, ArduCopter's AC_PosControl input
    shaping): the velocity follows the setpoint through a first-order lag ``tau_s`` with
    the acceleration limited to ``accel_m_s2`` (0 = unlimited) and the yaw rate arrives
    ``yaw_delay_s`` late. Chosen per autopilot and physics so that the emulation's response,
    identified from a flight (aircap.safety.airframe.identify), is the real SITL's
    (tests/test_sitl_response.py); all zero = the setpoint as sent."""

    tau_s: float = 0.0
    accel_m_s2: float = 0.0
    yaw_delay_s: float = 0.0

    def __post_init__(self):
        for name in ("tau_s", "accel_m_s2", "yaw_delay_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and 0.0 <= v <= 5.0):
                raise ValueError(f"ResponseShaping.{name} must be in [0, 5], got {v!r}")

    @property
    def active(self) -> bool:
        return self.tau_s > 0.0 or self.accel_m_s2 > 0.0 or self.yaw_delay_s > 0.0


class Shaper:
    """The state of :class:`ResponseShaping` for one vehicle (pure: dt comes in)."""

    def __init__(self, cfg: ResponseShaping):
        self.cfg = cfg
        self._v: list[float] | None = None
        self._yaw: list[float] = []

    def apply(self, sp: Setpoint, dt: float, model) -> Setpoint:
        """The setpoint ``model`` (a VehicleModel: its velocity seeds the lag) gets."""
        c = self.cfg
        if sp.mode is not SetpointMode.VELOCITY or not c.active:
            self._v, self._yaw = None, []  # start again from the vehicle's own velocity
            return sp
        if self._v is None:
            self._v = [float(x) if math.isfinite(x) else 0.0
                       for x in model.state.velocity_enu_m_s]
        v = self._v
        k = 1.0 if c.tau_s <= 0.0 else min(1.0, dt / c.tau_s)
        dv = [(s - x) * k for s, x in zip(sp.velocity_enu_m_s, v, strict=True)]
        if c.accel_m_s2 > 0.0:
            lim = c.accel_m_s2 * dt
            n = math.hypot(dv[0], dv[1])
            if n > lim:
                dv[0], dv[1] = dv[0] * lim / n, dv[1] * lim / n
        for i in range(3):
            v[i] += dv[i]
        wr = sp.yaw_rate_rad_s
        if c.yaw_delay_s > 0.0:
            q = self._yaw
            q.append(wr)
            n_late = max(1, round(c.yaw_delay_s / dt))
            wr = q.pop(0) if len(q) > n_late else 0.0
        return Setpoint(SetpointMode.VELOCITY, velocity_enu_m_s=(v[0], v[1], v[2]),
                        yaw_rate_rad_s=wr)
