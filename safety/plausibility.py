"""Plausibility gate for the person and teammate estimates (pure: estimates and times in).

A feed that glitches or is spoofed must not steer the team, nor move the keep-out zone
that protects the real person. Every new estimate is checked against the last *trusted*
one: from there, a body limited to ``max_speed`` and ``max_accel`` can only have reached

    |p_new - p_trusted| <= max_speed * dt + pos_tolerance (+ k sigma of both estimates)
    |v_new|             <= max_speed + vel_tolerance
    |v_new - v_trusted| <= max_accel * dt + vel_tolerance

with ``dt`` the time between the two (the estimates' own stamps, our clock). An estimate
outside that set is *gated*: it is dropped and counted, the source is marked suspect,
and the last trusted estimate stays in place with its old time stamp, so it ages rather
than jumps. Everything downstream already treats age conservatively: the safety filter
grows the person keep-out by ``SafetyConfig.person_max_speed_m_s`` x age (and a
teammate's by its maximum speed x age), and the failsafe machine holds and searches once
the person's age passes ``FailsafeConfig.person_hold_s`` and returns at
``person_return_s``. A bad feed can therefore never shrink the protection of the real
person: the zone stays around the last trusted estimate and only grows.

The reachable set grows with the trusted estimate's age, so a source that only ever
delivers the spoofed person is accepted again once the spoofed position is within
``max_speed x age`` of the last trusted one; by then the failsafe has held the drone for
that whole time. A spoofer who moves its fake person like a person is not detectable by
plausibility: that is what the feeds' MAVLink 2 signing is for (docs/fly-px4.md).

Why not a library: this is a few comparisons per estimate in the control loop; a generic
outlier filter (e.g. a Kalman innovation gate) needs a motion model and covariances that
FOLLOW_TARGET and most mocap bridges do not send.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields


@dataclass(frozen=True)
class PlausibilityConfig:
    """Limits of the gate ([plausibility] in a flight config).

    The person's limits are a jogging person's, above a walking subject's ~1.5 m/s;
    ``person_max_speed_m_s`` may not exceed the safety filter's assumed closing speed
    (``[safety] person_max_speed_m_s``; AppConfig checks it), or the keep-out's growth
    with age would assume a slower person than the gate lets through. Teammates' limits
    are the airframe's (above the policy's and safety layer's speed limits, since a
    teammate can be pushed by wind or flown by another stack).
    """

    enabled: bool = True
    person_max_speed_m_s: float = 3.0
    person_max_accel_m_s2: float = 6.0
    person_pos_tolerance_m: float = 0.5  # measurement noise and latency jitter
    person_vel_tolerance_m_s: float = 1.0
    teammate_max_speed_m_s: float = 15.0
    teammate_max_accel_m_s2: float = 15.0
    teammate_pos_tolerance_m: float = 1.0
    teammate_vel_tolerance_m_s: float = 2.0
    std_k: float = 3.0  # the estimates' 1-sigma (where given) widens the position bound

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "enabled":
                if not isinstance(v, bool):
                    raise ValueError(f"plausibility.enabled must be true or false, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or v <= 0:
                raise ValueError(f"plausibility.{f.name} must be a finite number > 0, "
                                 f"got {v!r}")

    @classmethod
    def from_dict(cls, d: dict, where: str = "[plausibility]") -> PlausibilityConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {unknown}; known keys: {sorted(known)}")
        d = {k: float(v) if isinstance(v, int) and not isinstance(v, bool) else v
             for k, v in d.items()}
        try:
            return cls(**d)
        except TypeError as e:
            raise ValueError(f"{where}: {e}") from None

    def person_limits(self) -> Limits:
        return Limits(self.person_max_speed_m_s, self.person_max_accel_m_s2,
                      self.person_pos_tolerance_m, self.person_vel_tolerance_m_s, self.std_k)

    def teammate_limits(self) -> Limits:
        return Limits(self.teammate_max_speed_m_s, self.teammate_max_accel_m_s2,
                      self.teammate_pos_tolerance_m, self.teammate_vel_tolerance_m_s,
                      self.std_k)


@dataclass(frozen=True)
class Limits:
    max_speed_m_s: float
    max_accel_m_s2: float
    pos_tolerance_m: float
    vel_tolerance_m_s: float
    std_k: float = 3.0


def _sigma(v) -> float:
    return float(v) if isinstance(v, int | float) and math.isfinite(v) and v > 0 else 0.0


class PlausibilityGate:
    """One estimate stream (the person of one source, or one teammate).

    :meth:`offer` takes each new estimate (anything with ``t_s``, ``position_enu_m``,
    ``velocity_enu_m_s`` and optionally ``position_std_m``) and says whether it is
    plausible; :attr:`trusted` is the last accepted one. The first estimate is accepted
    as it is (there is nothing to compare it with), if it is finite: one stamped before a
    simulated clock has started (NaN) is refused without becoming trusted.
    """

    __slots__ = ("limits", "trusted", "accepted", "gated", "suspect_since", "last_reason")

    def __init__(self, limits: Limits):
        self.limits = limits
        self.trusted = None
        self.accepted = 0
        self.gated = 0
        self.suspect_since = math.nan  # the trusted estimate's time when gating began
        self.last_reason = ""

    @property
    def suspect(self) -> bool:
        return self.suspect_since == self.suspect_since

    def check(self, est) -> str:
        """Why ``est`` is implausible against the trusted estimate ("" when it is not)."""
        if not (math.isfinite(est.t_s) and all(math.isfinite(x) for x in est.position_enu_m)
                and all(math.isfinite(x) for x in est.velocity_enu_m_s)):
            return "not finite"
        t0 = self.trusted
        if t0 is None:
            return ""
        lim = self.limits
        dt = est.t_s - t0.t_s
        if dt < 0.0:
            return "older than the trusted estimate"
        p, q = est.position_enu_m, t0.position_enu_m
        v, w = est.velocity_enu_m_s, t0.velocity_enu_m_s
        jump = math.dist(p, q)
        reach = (lim.max_speed_m_s * dt + lim.pos_tolerance_m
                 + lim.std_k * (_sigma(getattr(est, "position_std_m", 0.0))
                                + _sigma(getattr(t0, "position_std_m", 0.0))))
        if not jump <= reach:
            return f"jump {jump:.1f} m in {dt:.2f} s (reachable {reach:.1f} m)"
        speed = math.hypot(*v)
        if not speed <= lim.max_speed_m_s + lim.vel_tolerance_m_s:
            return f"speed {speed:.1f} m/s over {lim.max_speed_m_s:g} m/s"
        dv = math.dist(v, w)
        if not dv <= lim.max_accel_m_s2 * dt + lim.vel_tolerance_m_s:
            return f"velocity change {dv:.1f} m/s in {dt:.2f} s"
        return ""

    def offer(self, est) -> bool:
        """True (and ``est`` becomes the trusted estimate) when it is plausible."""
        why = self.check(est)
        if why:
            self.gated += 1
            self.last_reason = why
            if not self.suspect and self.trusted is not None:
                self.suspect_since = self.trusted.t_s
            return False
        self.trusted = est
        self.accepted += 1
        self.suspect_since = math.nan
        return True
