"""Constant-velocity Kalman filter for the tracked person, robust to late measurements.

State x = (px, py, pz, vx, vy, vz) in world ENU, white-acceleration process noise
(spectral density ``accel_psd``). Measurements are 3-D positions with full covariance
(from :mod:`aircap.detectors.estimate`, from a teammate over the swarm channel, or a mocap
feed); they may arrive late and out of order. The filter keeps a short history of
(measurement, posterior) and, when a measurement older than the newest one arrives, rolls
back to the posterior before it and replays the later ones in time order: the exact answer
for in-window measurements at the cost of a few 6x6 updates. Older than the window: dropped
and counted.

Written here rather than taken from filterpy because filterpy is unmaintained and has no
out-of-order handling; the filter is 60 lines of textbook maths (Bar-Shalom, ch. 6).
Gating: a measurement whose Mahalanobis distance exceeds the chi-square bound is rejected
(a second person, a false alarm), so the estimate never jumps.

Heading: from markers (circular low-pass on the unit vector) when they come, else from the
direction of motion when the speed is above ``heading_min_speed``.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from aircap.detectors.types import PersonMeasurement


@dataclass(frozen=True)
class KalmanConfig:
    accel_psd: float = 2.0  # (m/s^2)^2 / Hz: a walking person's sudden turns and stops
    initial_vel_std: float = 1.5
    gate_chi2: float = 16.27  # 3 dof, p = 0.001
    history_s: float = 1.5  # how late a measurement may be
    history_len: int = 64
    lost_after_s: float = 2.0  # no accepted update for this long -> lost
    max_pos_std_m: float = 5.0  # or the position becomes this uncertain
    heading_min_speed: float = 0.3
    heading_alpha: float = 0.3
    reinit_after_rejects: int = 8  # so many gated rejects in a row -> re-initialise

    def __post_init__(self):
        for name in ("accel_psd", "initial_vel_std", "gate_chi2", "history_s", "lost_after_s",
                     "max_pos_std_m", "heading_min_speed"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"KalmanConfig.{name} must be finite and > 0, got {v!r}")
        if not (0 < self.heading_alpha <= 1):
            raise ValueError("KalmanConfig.heading_alpha must be in (0, 1]")
        if self.history_len < 2 or self.reinit_after_rejects < 1:
            raise ValueError("KalmanConfig.history_len >= 2 and reinit_after_rejects >= 1")


_H = np.hstack([np.eye(3), np.zeros((3, 3))])


def _predict(x, P, dt, q):
    F = np.eye(6)
    F[0, 3] = F[1, 4] = F[2, 5] = dt
    dt2, dt3 = dt * dt, dt * dt * dt
    Q = np.zeros((6, 6))
    for i in range(3):
        Q[i, i] = q * dt3 / 3.0
        Q[i, i + 3] = Q[i + 3, i] = q * dt2 / 2.0
        Q[i + 3, i + 3] = q * dt
    return F @ x, F @ P @ F.T + Q


@dataclass
class _Entry:
    t: float
    z: np.ndarray
    R: np.ndarray
    yaw: float
    x: np.ndarray = field(default=None)  # posterior after this measurement
    P: np.ndarray = field(default=None)


class PersonKalman:
    """Tracks one person from position measurements. Pure: time comes in as arguments."""

    def __init__(self, cfg: KalmanConfig | None = None):
        self.cfg = cfg or KalmanConfig()
        self._hist: list[_Entry] = []
        self._x: np.ndarray | None = None
        self._P: np.ndarray | None = None
        self._t = -math.inf  # time of the newest posterior
        self._last_accept = -math.inf
        self._heading: tuple[float, float] | None = None  # unit vector (cos, sin)
        self._rejects_in_row = 0
        self.counters = {"accepted": 0, "gated": 0, "too_old": 0, "invalid": 0,
                         "replayed": 0, "reinit": 0}

    # ------------------------------------------------------------------ updates
    def update(self, m: PersonMeasurement) -> bool:
        """Fuse one measurement; returns True if accepted."""
        if not m.is_valid():
            self.counters["invalid"] += 1
            return False
        z = np.asarray(m.position_enu_m, float)
        R = m.covariance
        R = 0.5 * (R + R.T)
        e = _Entry(m.t_s, z, R, m.yaw_rad)
        if self._x is None:
            self._init(e)
            return True
        if m.t_s < self._t - self.cfg.history_s:
            self.counters["too_old"] += 1
            return False
        if m.t_s >= self._t:
            ok = self._apply(e, self._x, self._P, self._t)
        else:
            ok = self._insert_and_replay(e)
        if ok:
            self._rejects_in_row = 0
            self._last_accept = max(self._last_accept, m.t_s)
            self.counters["accepted"] += 1
        else:
            self.counters["gated"] += 1
            self._rejects_in_row += 1
            if self._rejects_in_row >= self.cfg.reinit_after_rejects:
                # Persistent disagreement: the track is wrong (or the person was swapped),
                # start over from the newest evidence.
                self.counters["reinit"] += 1
                self._hist.clear()
                self._init(e)
                return True
        return ok

    def _init(self, e: _Entry):
        self._x = np.concatenate([e.z, np.zeros(3)])
        self._P = np.zeros((6, 6))
        self._P[:3, :3] = e.R
        self._P[3:, 3:] = np.eye(3) * self.cfg.initial_vel_std**2
        self._t = e.t
        self._last_accept = e.t
        self._rejects_in_row = 0
        e.x, e.P = self._x.copy(), self._P.copy()
        self._hist = [e]
        self._heading = None
        if math.isfinite(e.yaw):
            self._heading = (math.cos(e.yaw), math.sin(e.yaw))

    def _apply(self, e: _Entry, x, P, t_prev) -> bool:
        x, P = _predict(x, P, max(0.0, e.t - t_prev), self.cfg.accel_psd)
        S = _H @ P @ _H.T + e.R
        nu = e.z - _H @ x
        try:
            Sinv = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return False
        if float(nu @ Sinv @ nu) > self.cfg.gate_chi2:
            return False
        K = P @ _H.T @ Sinv
        x = x + K @ nu
        IKH = np.eye(6) - K @ _H
        P = IKH @ P @ IKH.T + K @ e.R @ K.T  # Joseph form: stays symmetric positive
        e.x, e.P = x, P
        self._x, self._P, self._t = x, P, e.t
        self._hist.append(e)
        if len(self._hist) > self.cfg.history_len:
            del self._hist[0]
        self._update_heading(e)
        return True

    def _insert_and_replay(self, e: _Entry) -> bool:
        times = [h.t for h in self._hist]
        i = bisect.bisect_right(times, e.t)
        if i == 0:
            self.counters["too_old"] += 1
            return False
        later = self._hist[i:]
        base = self._hist[i - 1]
        saved = (self._x, self._P, self._t, list(self._hist))
        self._hist = self._hist[:i]
        self._x, self._P, self._t = base.x, base.P, base.t
        if not self._apply(e, base.x, base.P, base.t):
            self._x, self._P, self._t, self._hist = saved
            return False
        self.counters["replayed"] += len(later)
        for h in later:
            if not self._apply(h, self._x, self._P, self._t):
                # A later measurement now gates out: keep the state without it.
                continue
        return True

    def _update_heading(self, e: _Entry):
        a = self.cfg.heading_alpha
        if math.isfinite(e.yaw):
            c, s = math.cos(e.yaw), math.sin(e.yaw)
        else:
            vx, vy = self._x[3], self._x[4]
            sp = math.hypot(vx, vy)
            if sp < self.cfg.heading_min_speed:
                return
            c, s = vx / sp, vy / sp
        if self._heading is None:
            self._heading = (c, s)
        else:
            hc = (1 - a) * self._heading[0] + a * c
            hs = (1 - a) * self._heading[1] + a * s
            n = math.hypot(hc, hs)
            if n > 1e-9:
                self._heading = (hc / n, hs / n)

    # ------------------------------------------------------------------ queries
    @property
    def initialised(self) -> bool:
        return self._x is not None

    @property
    def last_update_s(self) -> float:
        """Time of the newest accepted measurement (-inf before the first)."""
        return self._last_accept

    def is_lost(self, now: float) -> bool:
        if self._x is None:
            return True
        if now - self._last_accept > self.cfg.lost_after_s:
            return True
        _, P = self.predict(now)
        return math.sqrt(max(P[0, 0], P[1, 1])) > self.cfg.max_pos_std_m

    def predict(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """State and covariance extrapolated to ``now`` (does not change the filter)."""
        if self._x is None:
            raise RuntimeError("filter not initialised")
        return _predict(self._x, self._P, max(0.0, now - self._t), self.cfg.accel_psd)

    def heading(self) -> float:
        """Person heading (rad), NaN when unknown."""
        if self._heading is None:
            return math.nan
        return math.atan2(self._heading[1], self._heading[0])
