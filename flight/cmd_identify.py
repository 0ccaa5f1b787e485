"""`aircap identify LOG...`: the vehicle's velocity response from flight logs.

Fits a first-order-plus-dead-time model (aircap.safety.airframe.identify) to the commands
the safety filter sent and the velocities the vehicle reported while tracking, and prints
it with the safety settings it derives and the line to put in the drone's table
(``response = [tau_s, delay_s, accel_xy_m_s2]``). Any flight of a few tens of seconds in
which the drone moved will do; the shipped numbers for PX4 and ArduCopter came from it.
"""

from __future__ import annotations

import json
import sys


def add_arguments(p) -> None:
    p.add_argument("logs", nargs="+", help="flight logs (.parquet) written by aircap fly")
    p.add_argument("--phase", default="track", help="rows to fit (default: track)")
    p.add_argument("--json", action="store_true", help="one JSON object per log")


def identify_log(path, phase: str = "track") -> dict:
    """The fit of one log as a dict (ValueError for a log that cannot be read)."""
    from aircap.flight.flightlog import read_log
    from aircap.safety.airframe import derive, identify
    from aircap.safety.config import SafetyConfig

    try:
        cols = read_log(path).to_pydict()
    except Exception as e:  # noqa: BLE001 - pyarrow raises several types
        raise ValueError(f"{path}: not a flight log ({e})") from None
    missing = [c for c in ("t_s", "yaw_rad", "cmd_vx_m_s", "cmd_vy_m_s", "vel_e_m_s",
                           "vel_n_m_s", "cmd_yaw_rate_rad_s") if c not in cols]
    if missing:
        raise ValueError(f"{path}: not an aircap flight log (no {', '.join(missing)})")
    found = identify(cols, phase)
    out: dict = {"log": str(path), "rows": found.samples}
    resp = found.response(f"identified from {path}")
    if resp is None:
        out["error"] = (f"nothing to fit: fewer than 50 contiguous '{phase}' rows, or the "
                        "commands never asked the vehicle to change its velocity")
        return out
    v, y = found.velocity, found.yaw
    out["velocity"] = {"tau_s": round(v.tau_s, 3), "delay_s": round(v.delay_s, 3),
                       "rms_m_s": round(v.rms, 4), "accel_xy_m_s2": round(resp.accel_xy_m_s2, 2)}
    if y is not None:
        out["yaw_rate"] = {"tau_s": round(y.tau_s, 3), "delay_s": round(y.delay_s, 3),
                           "rms_rad_s": round(y.rms, 4),
                           "xcorr_lag_s": round(found.yaw_lag_s, 3)}
    c = derive(resp, SafetyConfig())
    out["safety"] = {"vehicle_tau_s": round(c.vehicle_tau_s, 3),
                     "max_accel_xy_m_s2": round(c.max_accel_xy_m_s2, 3),
                     "brake_accel_xy_m_s2": round(c.brake_accel_xy_m_s2, 3),
                     "fence_margin_m": c.fence_margin_m}
    out["response"] = [round(v.tau_s, 2), round(v.delay_s, 2), round(resp.accel_xy_m_s2, 2)]
    return out


def run(args) -> int:
    code = 0
    for p in args.logs:
        try:
            r = identify_log(p, args.phase)
        except (ValueError, OSError) as e:
            print(f"aircap identify: {e}", file=sys.stderr)
            code = 2
            continue
        if args.json:
            print(json.dumps(r))
            continue
        if "error" in r:
            print(f"{p}: {r['error']}", file=sys.stderr)
            code = 1
            continue
        v, s = r["velocity"], r["safety"]
        print(f"{p} ({r['rows']} {args.phase} rows)")
        print(f"  velocity: tau {v['tau_s']:.2f} s, delay {v['delay_s']:.2f} s "
              f"(fit rms {v['rms_m_s']:.3f} m/s); acceleration flown {v['accel_xy_m_s2']:.2f} "
              "m/s^2 (99th percentile)")
        if "yaw_rate" in r:
            y = r["yaw_rate"]
            print(f"  yaw rate: tau {y['tau_s']:.2f} s, delay {y['delay_s']:.2f} s "
                  f"(fit rms {y['rms_rad_s']:.3f} rad/s); follows the command "
                  f"{y['xcorr_lag_s']:.1f} s late (best cross-correlation)")
        print(f"  safety filter (default [safety]): vehicle_tau_s {s['vehicle_tau_s']:g} s, "
              f"max_accel_xy_m_s2 {s['max_accel_xy_m_s2']:g}, brake_accel_xy_m_s2 "
              f"{s['brake_accel_xy_m_s2']:g}, fence_margin_m {s['fence_margin_m']:g}")
        print(f"  in the drone's table: response = {r['response']}  "
              "# tau_s, delay_s, accel_xy_m_s2")
    return code
