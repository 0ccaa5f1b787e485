"""The airframe the safety filter protects: its measured velocity response, and the filter
settings derived from it.

The filter (aircap.safety.filter) reasons with a first-order vehicle: the velocity follows
the command with time constant ``SafetyConfig.vehicle_tau_s`` and no delay, and it stops at
``p + lag * v``. Real autopilots answer later and slower. Measured on the real SITLs in
``../shared/autopilots`` (flight logs of `aircap fly` with policy 1.4, fitted by
:func:`identify` below): PX4 1.14 SIH takes 0.1 s before its velocity moves, then follows
with a 0.8 s lag, and up to 1.9 s of lag in all when driven at 3+ m/s; ArduCopter 4.7 lags
0.9-1.2 s. A vehicle with dead time ``d`` and time constant ``tau`` that is told to stop
still flies ``(d + tau) v``: the filter's model gets ``vehicle_tau_s`` = the slowest
``d + tau`` measured. The fit is of a nonlinear vehicle (acceleration and jerk limits, an
integrator against drag) by a linear model, so it depends on how hard the flight drove it:
the table keeps the spread (typical for the emulation, slowest for the filter). What the first-order model still gets wrong in
transients (the vehicle turning into the fence while the filter believes it already
answered) is measured, not guessed: :func:`fence_overshoot_m` flies the filter against a
dead-time-plus-lag vehicle with those numbers at full speed into a fence, and the overshoot
it finds is added to the configured margin.

Identification is a least-squares fit of a first-order-plus-dead-time model to a flight
log's commanded and measured velocities (exact discretisation of a zero-order-held command;
grid search over delay and time constant, numpy only: scipy would be a heavy dependency of
the flight stack for a two-parameter grid). ``aircap identify LOG`` prints it for any
flight, real or simulated.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from aircap.safety.config import SafetyConfig


@dataclass(frozen=True)
class VelocityResponse:
    """First-order-plus-dead-time velocity response: after ``delay_s`` the velocity moves
    towards the command with time constant ``tau_s``; yaw rate likewise (NaN = unknown)."""

    tau_s: float
    delay_s: float
    accel_xy_m_s2: float = 5.0  # the horizontal acceleration it reaches (m/s^2)
    yaw_tau_s: float = math.nan
    yaw_delay_s: float = math.nan
    source: str = ""
    # the slowest delay + tau seen in other flights (NaN: tau + delay is all there is): the
    # safety filter takes it, the emulation the typical one
    slow_lag_s: float = math.nan

    def __post_init__(self):
        for name in ("tau_s", "delay_s", "accel_xy_m_s2"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"VelocityResponse.{name} must be a finite number, got {v!r}")
        if self.tau_s <= 0.0 or self.delay_s < 0.0 or self.accel_xy_m_s2 <= 0.0:
            raise ValueError("VelocityResponse needs tau_s > 0, delay_s >= 0 and "
                             "accel_xy_m_s2 > 0")

    @property
    def stop_lag_s(self) -> float:
        """How long the vehicle keeps its velocity's worth of travel after a stop command
        (the slowest one measured)."""
        typical = self.tau_s + self.delay_s
        return max(typical, self.slow_lag_s) if math.isfinite(self.slow_lag_s) else typical


# Measured on the real SITLs of ../shared/autopilots with :func:`identify` on the logs of
# tests/test_autopilots_real.py's 60 s flights right after boot (policy 1.4 tracking a
# walking person; PX4 at 2x, ArduCopter at 3x speed-up; `aircap identify d1.parquet`;
# docs/fly-px4.md section 6c). The acceleration is the 99th percentile of what was flown
# (at or below the autopilots' limits: MPC_ACC_HOR 3 m/s^2, WPNAV_ACCEL 2.5 m/s^2 + jerk
# shaping), so it errs on the safe side. PX4's lag grows with speed: 0.8-0.9 s in flights
# at 1-2 m/s, 1.9 s in one where the policy asked 3.7-4.3 m/s and it flew 2.9-3.4 m/s (its
# velocity loop's integrator against SIH's drag): slow_lag_s keeps the slow one for the
# safety filter. ArduCopter: 0.91-1.17 s over six flights at 3x (1.06 s at 5x, where the
# app's own latency counts five times): 1.2 s for the filter. "kinematic" is the task model
# (aircap.task.dynamics); the Tello was never measured here: the task model's numbers.
MEASURED: dict[str, VelocityResponse] = {
    "kinematic": VelocityResponse(0.25, 0.0, 5.0, 0.1, 0.0, "the task model"),
    "px4": VelocityResponse(0.82, 0.10, 2.4, 0.36, 0.08,
                            "PX4 v1.14.0 SITL, SIH quadrotor x (identified 2026-12-21)", 1.9),
    "ardupilot": VelocityResponse(0.91, 0.0, 2.55, 0.08, 0.32,
                                  "ArduCopter 4.7.0-dev SITL, quad + (identified 2026-12-21)",
                                  1.2),
    "tello": VelocityResponse(0.25, 0.0, 5.0, math.nan, math.nan,
                              "not measured: the task model's numbers"),
}


# ----------------------------------------------------------------------------- identify
@dataclass(frozen=True)
class Fit:
    tau_s: float
    delay_s: float
    rms: float  # one-step prediction residual (units of the signal)
    samples: int


def _segments(t: np.ndarray, ok: np.ndarray, dt: float) -> list[slice]:
    """Runs of consecutive good rows whose spacing is within 20 % of ``dt``."""
    good = ok.copy()
    step_ok = np.abs(np.diff(t) - dt) <= 0.2 * dt
    out, start = [], None
    for i in range(len(t)):
        cont = good[i] and (start is None or step_ok[i - 1])
        if cont and start is None:
            start = i
        elif not cont and start is not None:
            out.append(slice(start, i))
            start = i if good[i] else None
    if start is not None:
        out.append(slice(start, len(t)))
    return out


def fit_fopdt(t, u, y, max_delay_s: float = 1.5, min_samples: int = 50) -> Fit | None:
    """Fit y' = (u(t - delay) - y) / tau to samples ``t`` (s), ``u`` and ``y`` ((N,) or
    (N, k), the command held from each sample to the next). None when the data cannot tell
    (too few contiguous samples, or a command that never differs from the response)."""
    t = np.asarray(t, float)
    u = np.asarray(u, float).reshape(len(t), -1)
    y = np.asarray(y, float).reshape(len(t), -1)
    if len(t) < min_samples:
        return None
    ok = np.isfinite(t) & np.isfinite(u).all(1) & np.isfinite(y).all(1)
    dt = float(np.median(np.diff(t[ok]))) if ok.sum() > 2 else math.nan
    if not (math.isfinite(dt) and dt > 0):
        return None
    segs = _segments(t, ok, dt)
    taus = np.geomspace(0.03, 3.0, 90)
    delays = np.arange(0.0, max_delay_s + 1e-9, dt / 10.0)
    best = None
    for d in delays:
        m, f = int(d // dt), (d / dt) % 1.0
        a = np.exp(-dt / taus)[:, None, None]
        b = np.exp(-(1.0 - f) * dt / taus)[:, None, None]
        sse, n, excite = np.zeros(len(taus)), 0, 0.0
        for s in segs:
            yy, uu = y[s], u[s]
            k0 = m + 1  # first k with u[k - m - 1] in the segment
            if len(yy) - 1 - k0 < 2:
                continue
            yk, yk1 = yy[k0:-1], yy[k0 + 1:]
            ua, ub = uu[k0 - m - 1:len(uu) - 1 - m - 1], uu[k0 - m:len(uu) - 1 - m]
            pred = a * yk + (b - a) * ua + (1.0 - b) * ub
            sse += ((pred - yk1) ** 2).sum(axis=(1, 2))
            n += yk.size
            excite += float(((ub - yk) ** 2).sum())
        if n < min_samples or excite < 1e-6 * n:
            continue
        i = int(np.argmin(sse))
        if best is None or sse[i] < best[0]:
            best = (float(sse[i]), float(taus[i]), float(d), n)
    if best is None:
        return None
    sse, tau, d, n = best
    return Fit(tau, d, math.sqrt(sse / n), n)


@dataclass(frozen=True)
class Identified:
    """What :func:`identify` found in a flight log."""

    velocity: Fit | None
    yaw: Fit | None
    accel_xy_m_s2: float  # 99th percentile of the horizontal acceleration flown (0.2 s)
    samples: int
    yaw_lag_s: float = math.nan  # lag of the best cross-correlation, yaw rate vs command

    def response(self, source: str = "identified") -> VelocityResponse | None:
        if self.velocity is None or not math.isfinite(self.accel_xy_m_s2):
            return None
        y = self.yaw
        return VelocityResponse(self.velocity.tau_s, self.velocity.delay_s,
                                max(self.accel_xy_m_s2, 0.1),
                                y.tau_s if y else math.nan, y.delay_s if y else math.nan,
                                source)


def identify(columns: dict, phase: str = "track") -> Identified:
    """The velocity and yaw-rate response in a flight log's columns (``read_log(p)
    .to_pydict()``): the safety filter's output (``cmd_*``, heading frame) against the
    measured ENU velocity and yaw, on the rows in ``phase``."""
    t = np.asarray(columns["t_s"], float)
    keep = np.array([p == phase for p in columns["phase"]], bool) if "phase" in columns \
        else np.ones(len(t), bool)
    yaw = np.asarray(columns["yaw_rad"], float)
    hx, hy = np.asarray(columns["cmd_vx_m_s"], float), np.asarray(columns["cmd_vy_m_s"], float)
    c, s = np.cos(yaw), np.sin(yaw)
    u = np.stack([c * hx - s * hy, s * hx + c * hy], axis=1)
    v = np.stack([np.asarray(columns["vel_e_m_s"], float),
                  np.asarray(columns["vel_n_m_s"], float)], axis=1)
    t_k, u_k, v_k = t[keep], u[keep], v[keep]
    vel = fit_fopdt(t_k, u_k, v_k)
    accel, yaw_fit = math.nan, None
    if len(t_k) > 3:
        dt = np.diff(t_k)
        # central differences over two samples: half the telemetry noise of one-sample
        # differences (which made real ArduCopter "accelerate" at 3.1 m/s^2, 2.55 this way)
        span = t_k[2:] - t_k[:-2]
        good = (span > 1e-6) & np.isfinite(span)
        a = np.hypot(*(v_k[2:] - v_k[:-2]).T)[good] / span[good]
        a = a[np.isfinite(a)]
        if len(a) >= 10:
            accel = float(np.percentile(a, 99))
        # yaw rate from consecutive yaws (unwrapped): the mean over each interval, so the
        # rate is seen half a sample early against its command: the fit's delay is short
        # by that much
        rate = np.diff(np.unwrap(yaw[keep])) / np.maximum(dt, 1e-6)
        wr = np.asarray(columns["cmd_yaw_rate_rad_s"], float)[keep]
        yaw_fit = fit_fopdt(t_k[:-1], wr[:-1], rate)
        if yaw_fit is not None:
            yaw_fit = dataclasses.replace(
                yaw_fit, delay_s=yaw_fit.delay_s + 0.5 * float(np.median(dt)))
        yaw_lag = _xcorr_lag_s(wr[:-1], rate, float(np.median(dt)))
    else:
        yaw_lag = math.nan
    return Identified(vel, yaw_fit, accel, int(keep.sum()), yaw_lag)


def _xcorr_lag_s(u: np.ndarray, y: np.ndarray, dt: float, max_lag: int = 15) -> float:
    """The lag (s) at which ``y`` correlates best with ``u`` (NaN when either is flat)."""
    ok = np.isfinite(u) & np.isfinite(y)
    u, y = u[ok], y[ok]
    if len(u) < 4 * max_lag or np.std(u) < 1e-6 or np.std(y) < 1e-6:
        return math.nan
    r = [np.corrcoef(u[:len(u) - k], y[k:])[0, 1] for k in range(max_lag)]
    return float(np.nanargmax(r)) * dt


# ------------------------------------------------------------------------ derived margins
SLOWER = 1.2  # the fence margin also covers a vehicle this much slower than identified


def fence_overshoot_m(resp: VelocityResponse, cfg: SafetyConfig, run_s: float = 14.0,
                      slower: float = SLOWER) -> float:
    """How far past the fence a vehicle with response ``resp`` (time constant and delay
    times ``slower``) gets under the safety filter ``cfg`` (fence margin 0) when the policy
    asks for full speed into the fence: straight, at 45 degrees, and turning into it at
    60 and 90 degrees from a run along it. A vehicle that crosses the fence is then told to
    stop (what the breach failsafe does), and how far it still goes counts. Simulated at
    100 Hz with the acceleration ``resp`` measured."""
    from aircap.core.messages import DroneState, VelocityCommand
    from aircap.safety.fence import Geofence
    from aircap.safety.filter import SafetyFilter

    L = 60.0
    fence = Geofence(inclusion_polygons=(((-L, -L), (L, -L), (L, L), (-L, L)),),
                     max_alt_m=200.0)
    c = dataclasses.replace(cfg, fence_margin_m=1e-3, potential_enabled=False)
    vmax = cfg.max_speed_xy_m_s
    tau, acc_max = (resp.stop_lag_s - resp.delay_s) * slower, resp.accel_xy_m_s2
    sub = 0.01
    n_sub = max(1, round(cfg.tick_s / sub))
    lag_n = round(resp.delay_s * slower / sub)
    # (start east, start north, heading of the command after the turn, turn time)
    cases = ((L - 40.0, 0.0, 0.0, 0.0), (L - 40.0, 0.0, math.pi / 4, 0.0),
             (L - 6.0, -30.0, 0.0, 6.0), (L - 3.0, -30.0, math.pi / 6, 6.0))
    worst = 0.0
    for x0, y0, ang, turn_s in cases:
        filt = SafetyFilter(c, fence, backend="python")
        p, v = np.array([x0, y0, 10.0]), np.zeros(3)
        pending = [np.zeros(3)] * (lag_n + 1)
        breached = False
        for k in range(round(run_s / cfg.tick_s)):
            t = k * cfg.tick_s
            if breached:
                u = np.zeros(3)
            else:
                want = (0.0, vmax) if t < turn_s else (vmax * math.cos(ang), vmax * math.sin(ang))
                own = DroneState(t, 1, (float(p[0]), float(p[1]), float(p[2])),
                                 (float(v[0]), float(v[1]), float(v[2])), 0.0)
                safe, _ = filt.filter(t, own, VelocityCommand(t, (*want, 0.0), 0.0), [], None)
                u = np.array(safe.velocity_heading_m_s)  # heading = east: world frame
            for _ in range(n_sub):
                pending.append(u)
                a = (pending.pop(0) - v) / tau
                ah = math.hypot(a[0], a[1])
                if ah > acc_max:
                    a[:2] *= acc_max / ah
                a[2] = min(max(a[2], -cfg.max_accel_z_m_s2), cfg.max_accel_z_m_s2)
                v = v + a * sub
                p = p + v * sub
                out = max(p[0] - L, p[1] - L)
                worst = max(worst, out)
                breached = breached or out > 0.0
    return worst


@functools.lru_cache(maxsize=16)
def derive(resp: VelocityResponse, base: SafetyConfig, explicit: frozenset = frozenset()
           ) -> SafetyConfig:
    """``base`` with the vehicle model and the fence margin set for ``resp``:
    ``vehicle_tau_s = delay + tau``; the acceleration the filter assumes no more than the
    vehicle reached (braking lowered in proportion, the defaults' share of it);
    ``fence_margin_m = base margin + the overshoot fence_overshoot_m measures with these``
    (rounded up to 0.1 m). Keys in ``explicit`` (set by the user) are kept as they are."""
    over: dict = {}

    def put(key, value):
        if key not in explicit:
            over[key] = value

    put("vehicle_tau_s", round(max(resp.stop_lag_s, base.vehicle_substep_s + 1e-3), 3))
    if resp.accel_xy_m_s2 < base.max_accel_xy_m_s2:
        share = base.brake_accel_xy_m_s2 / base.max_accel_xy_m_s2
        put("max_accel_xy_m_s2", resp.accel_xy_m_s2)
        put("brake_accel_xy_m_s2", round(share * resp.accel_xy_m_s2, 3))
    cfg = dataclasses.replace(base, **over)
    if "fence_margin_m" not in explicit:
        extra = fence_overshoot_m(resp, cfg)
        over["fence_margin_m"] = round(base.fence_margin_m + math.ceil(extra * 10.0) / 10.0, 2)
    return dataclasses.replace(base, **over)


def for_vehicle(vehicle: str, base: SafetyConfig, explicit=(), response=None
                ) -> tuple[SafetyConfig, VelocityResponse]:
    """The safety config for a drone of kind ``vehicle`` (aircap.flight.config.VEHICLES):
    :func:`derive` from ``response`` (a VelocityResponse, e.g. from `aircap identify`) or
    the :data:`MEASURED` one for the vehicle; ``explicit`` keys keep the user's values."""
    resp = response if response is not None else MEASURED.get(vehicle, MEASURED["kinematic"])
    return derive(resp, base, frozenset(explicit)), resp
