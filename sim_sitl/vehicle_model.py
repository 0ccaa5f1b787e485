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
    shaping), so that the vehicle's velocity follows the setpoint as the real one's does: a
    reference ``x`` follows the setpoint ``delay_s`` late through a first-order lag
    ``tau_s``, its acceleration limited to ``accel_m_s2`` (0 = unlimited) and, with
    ``jerk_m_s3``, changing no faster than that (ArduCopter's jerk-limited shaping); the physics is
    given ``x + lead_s * dx/dt``, which cancels a first-order lag ``lead_s`` of its own (the
    kinematic model's 0.25 s exactly, JSBSim's closed loop roughly), so the vehicle flies
    ``x``. The yaw rate arrives ``yaw_delay_s`` late. Chosen per autopilot and physics so
    that the emulation, sent the commands a real autopilot got, responds as it did
    (tests/test_sitl_response.py); all zero = the setpoint as sent."""

    tau_s: float = 0.0
    accel_m_s2: float = 0.0
    yaw_delay_s: float = 0.0
    lead_s: float = 0.0
    delay_s: float = 0.0
    jerk_m_s3: float = 0.0  # the reference's jerk limit (0 = none)

    def __post_init__(self):
        for name in ("tau_s", "accel_m_s2", "yaw_delay_s", "lead_s", "delay_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and 0.0 <= v <= 5.0):
                raise ValueError(f"ResponseShaping.{name} must be in [0, 5], got {v!r}")
        j = self.jerk_m_s3
        if not (isinstance(j, int | float) and math.isfinite(j) and 0.0 <= j <= 1000.0):
            raise ValueError(f"ResponseShaping.jerk_m_s3 must be in [0, 1000], got {j!r}")
        if self.lead_s > 0.0 and self.tau_s <= 0.0:
            raise ValueError("ResponseShaping.lead_s needs a tau_s")

    @property
    def active(self) -> bool:
        return (self.tau_s > 0.0 or self.accel_m_s2 > 0.0 or self.yaw_delay_s > 0.0
                or self.delay_s > 0.0)


def _late(q: list, value, n: int, first):
    """``value`` in, the one ``n`` calls ago out (``first`` until there is one)."""
    q.append(value)
    return q.pop(0) if len(q) > n else first


class Shaper:
    """The state of :class:`ResponseShaping` for one vehicle (pure: dt comes in)."""

    def __init__(self, cfg: ResponseShaping):
        self.cfg = cfg
        self._x: list[float] | None = None
        self._a = [0.0, 0.0, 0.0]
        self._vq: list = []
        self._yq: list = []

    def apply(self, sp: Setpoint, dt: float, model) -> Setpoint:
        """The setpoint ``model`` (a VehicleModel: its velocity seeds the lag) gets."""
        c = self.cfg
        if sp.mode is not SetpointMode.VELOCITY or not c.active:
            self._x, self._vq, self._yq = None, [], []  # again from the vehicle's velocity
            self._a = [0.0, 0.0, 0.0]
            return sp
        if self._x is None:
            self._x = [float(x) if math.isfinite(x) else 0.0
                       for x in model.state.velocity_enu_m_s]
        x = self._x
        u = sp.velocity_enu_m_s
        if c.delay_s > 0.0:
            u = _late(self._vq, u, max(1, round(c.delay_s / dt)), tuple(x))
        if c.tau_s > 0.0:
            rate = [(a - b) / c.tau_s for a, b in zip(u, x, strict=True)]
        else:
            rate = [(a - b) / dt for a, b in zip(u, x, strict=True)]
        if c.accel_m_s2 > 0.0:
            n = math.hypot(rate[0], rate[1])
            if n > c.accel_m_s2:
                rate[0], rate[1] = rate[0] * c.accel_m_s2 / n, rate[1] * c.accel_m_s2 / n
        if c.jerk_m_s3 > 0.0:  # the acceleration moves towards the rate at most this fast
            a, step = self._a, c.jerk_m_s3 * dt
            for i in range(3):
                a[i] += min(max(rate[i] - a[i], -step), step)
            rate = list(a)
        k = min(dt, c.tau_s) if c.tau_s > 0.0 else dt
        out = []
        for i in range(3):
            x[i] += rate[i] * k
            out.append(x[i] + c.lead_s * rate[i])
        wr = sp.yaw_rate_rad_s
        if c.yaw_delay_s > 0.0:
            wr = _late(self._yq, wr, max(1, round(c.yaw_delay_s / dt)), 0.0)
        return Setpoint(SetpointMode.VELOCITY, velocity_enu_m_s=(out[0], out[1], out[2]),
                        yaw_rate_rad_s=wr)
