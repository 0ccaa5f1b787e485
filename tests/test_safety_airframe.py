"""The airframe model of the safety layer (aircap.safety.airframe): identification of a
vehicle's velocity response, the filter settings derived from it, their use per drone in
the flight app, and `aircap identify`."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from aircap.safety.airframe import (
    MEASURED,
    VelocityResponse,
    derive,
    fence_overshoot_m,
    fit_fopdt,
    for_vehicle,
    identify,
)
from aircap.safety.config import SafetyConfig


def _fly_fopdt(tau, delay, accel=50.0, n=600, dt=0.1, seed=0, yaw_rate=0.3):
    """A synthetic flight log (columns as read_log gives them): random heading-frame
    commands held for 0.5-2 s, a first-order-plus-dead-time vehicle integrated at 1 kHz,
    turning at ``yaw_rate``."""
    rng = np.random.default_rng(seed)
    sub = 100
    h = dt / sub
    cmds, k = [], 0
    while k < n:
        hold = int(rng.integers(5, 20))
        cmds += [rng.uniform(-3, 3, 2)] * hold
        k += hold
    cmds = np.array(cmds[:n])
    v, yaw = np.zeros(2), 0.0
    lag = round(delay / h)
    pending = [np.zeros(2)] * (lag + 1)
    cols = {c: [] for c in ("t_s", "phase", "yaw_rad", "cmd_vx_m_s", "cmd_vy_m_s",
                            "vel_e_m_s", "vel_n_m_s", "cmd_yaw_rate_rad_s")}
    for i in range(n):
        c, s = math.cos(yaw), math.sin(yaw)
        hx, hy = cmds[i]
        cols["t_s"].append(i * dt)
        cols["phase"].append("track")
        cols["yaw_rad"].append(yaw)
        cols["cmd_vx_m_s"].append(hx)
        cols["cmd_vy_m_s"].append(hy)
        cols["vel_e_m_s"].append(v[0])
        cols["vel_n_m_s"].append(v[1])
        cols["cmd_yaw_rate_rad_s"].append(yaw_rate)
        u = np.array([c * hx - s * hy, s * hx + c * hy])  # world frame at this tick
        for _ in range(sub):
            pending.append(u)
            a = (pending.pop(0) - v) / tau
            an = float(np.hypot(*a))
            if an > accel:
                a *= accel / an
            v = v + a * h
            yaw += yaw_rate * h
    return cols


@pytest.mark.parametrize("tau,delay", [(0.25, 0.0), (0.82, 0.1), (0.5, 0.34), (1.2, 0.6)])
def test_fit_recovers_a_known_response(tau, delay):
    cols = _fly_fopdt(tau, delay, seed=int(tau * 100))
    found = identify(cols)
    v = found.velocity
    assert v is not None
    assert v.tau_s == pytest.approx(tau, rel=0.06), v
    assert v.delay_s == pytest.approx(delay, abs=0.02), v
    assert v.rms < 0.02


def test_the_acceleration_flown_is_reported_and_bounds_the_filter():
    cols = _fly_fopdt(0.6, 0.1, accel=2.0, seed=3)
    found = identify(cols)
    assert found.accel_xy_m_s2 == pytest.approx(2.0, abs=0.1)
    resp = found.response()
    c = derive(resp, SafetyConfig())
    assert c.max_accel_xy_m_s2 == pytest.approx(resp.accel_xy_m_s2)
    # braking keeps the defaults' share of the vehicle's acceleration
    assert c.brake_accel_xy_m_s2 == pytest.approx(0.5 * resp.accel_xy_m_s2, abs=1e-3)


def test_nothing_to_fit_gives_none():
    cols = _fly_fopdt(0.5, 0.1, n=600)
    still = dict(cols, cmd_vx_m_s=[0.0] * 600, cmd_vy_m_s=[0.0] * 600,
                 vel_e_m_s=[0.0] * 600, vel_n_m_s=[0.0] * 600)
    assert identify(still).velocity is None
    assert identify(still).response() is None
    assert fit_fopdt(np.arange(10) * 0.1, np.ones(10), np.ones(10)) is None  # too short
    # NaN rows and a gap split the data; what is left still fits
    gappy = {k: list(v) for k, v in cols.items()}
    for i in range(200, 230):
        gappy["vel_e_m_s"][i] = math.nan
    gappy["t_s"] = [t + (5.0 if i >= 400 else 0.0) for i, t in enumerate(gappy["t_s"])]
    v = identify(gappy).velocity
    assert v is not None and v.tau_s == pytest.approx(0.5, rel=0.1)


def test_yaw_rate_response_is_fitted():
    cols = _fly_fopdt(0.5, 0.0, seed=5, yaw_rate=0.0)
    rng = np.random.default_rng(9)
    # a yaw that follows a random rate command through tau 0.3 s, delay 0.2 s
    n, dt, sub = len(cols["t_s"]), 0.1, 100
    cmd = np.repeat(rng.uniform(-1, 1, n // 10 + 1), 10)[:n]
    yaw, rate, pend = 0.0, 0.0, [0.0] * (round(0.2 / (dt / sub)) + 1)
    yaws = []
    for i in range(n):
        yaws.append(yaw)
        for _ in range(sub):
            pend.append(cmd[i])
            rate += (pend.pop(0) - rate) / 0.3 * (dt / sub)
            yaw += rate * (dt / sub)
    cols = dict(cols, yaw_rad=[(y + math.pi) % (2 * math.pi) - math.pi for y in yaws],
                cmd_yaw_rate_rad_s=list(cmd))
    y = identify(cols).yaw
    assert y is not None
    assert y.tau_s == pytest.approx(0.3, rel=0.15) and y.delay_s == pytest.approx(0.2, abs=0.06)


def test_the_default_filter_overshoots_a_real_autopilot_and_the_derived_one_does_not():
    """What the issue saw on real ArduCopter (a fence entered with the task model's 0.25 s):
    at full speed into the fence, the defaults let the measured PX4 and ArduCopter responses
    through by metres; the derived settings hold the fence even for a vehicle 20 % slower
    than measured, with the margin they add."""
    base = SafetyConfig()
    for kind in ("px4", "ardupilot"):
        resp = MEASURED[kind]
        assert fence_overshoot_m(resp, base) > 1.5, kind
        c = derive(resp, base)
        assert c.vehicle_tau_s == pytest.approx(resp.stop_lag_s, abs=1e-3)
        over = fence_overshoot_m(resp, c)
        assert over <= c.fence_margin_m - base.fence_margin_m + 1e-9, (kind, over, c)
    # a much slower, later vehicle: the overshoot is measured and becomes margin
    slow = VelocityResponse(0.46, 0.64, 2.5)
    c = derive(slow, base)
    assert c.fence_margin_m > base.fence_margin_m + 0.3
    assert fence_overshoot_m(slow, c) <= c.fence_margin_m - base.fence_margin_m + 1e-9


def test_the_task_model_vehicle_keeps_the_defaults_and_explicit_keys_win():
    base = SafetyConfig()
    assert derive(MEASURED["kinematic"], base) == base
    c = derive(MEASURED["ardupilot"], base, frozenset({"fence_margin_m", "vehicle_tau_s"}))
    assert c.fence_margin_m == base.fence_margin_m and c.vehicle_tau_s == base.vehicle_tau_s
    assert c.max_accel_xy_m_s2 == MEASURED["ardupilot"].accel_xy_m_s2
    c2, r = for_vehicle("no-such-vehicle", base)
    assert r is MEASURED["kinematic"] and c2 == base


def test_bad_responses_are_refused():
    for bad in ((math.nan, 0.0), (0.0, 0.1), (0.5, -0.1), (0.5, 0.1, 0.0), (True, 0.1)):
        with pytest.raises(ValueError):
            VelocityResponse(*bad)


def test_each_drone_gets_its_airframes_filter_settings():
    from aircap.flight.config import config_from_dict

    cfg = config_from_dict({"drones": [
        {"id": 1, "vehicle": "px4"},
        {"id": 2, "vehicle": "ardupilot", "url": "udpin://127.0.0.1:14551"},
        {"id": 3, "vehicle": "px4", "url": "udpin://127.0.0.1:14542",
         "response": [1.0, 0.3, 2.0]},
    ], "safety": {"max_speed_xy_m_s": 4.0}})
    d1, d2, d3 = cfg.drones
    c1, c2, c3 = (cfg.safety_config(d) for d in (d1, d2, d3))
    px4, apm = MEASURED["px4"], MEASURED["ardupilot"]
    assert c1.vehicle_tau_s == pytest.approx(px4.stop_lag_s, abs=1e-3) == 1.9
    assert c2.vehicle_tau_s == pytest.approx(apm.stop_lag_s, abs=1e-3)
    assert c3.vehicle_tau_s == pytest.approx(1.3) and c3.max_accel_xy_m_s2 == 2.0
    assert c1.max_speed_xy_m_s == c3.max_speed_xy_m_s == 4.0  # [safety] applies to all
    assert cfg.safety_config().vehicle_tau_s == SafetyConfig().vehicle_tau_s
    pinned = config_from_dict({"drone": {"vehicle": "px4"},
                               "safety": {"vehicle_tau_s": 0.4, "fence_margin_m": 1.5}})
    c = pinned.safety_config(pinned.drones[0])
    assert (c.vehicle_tau_s, c.fence_margin_m) == (0.4, 1.5)
    for bad in ([1.0, 0.3], [1.0, -0.3, 2.0], "fast", [1.0, 0.3, math.inf]):
        with pytest.raises(ValueError, match="drone.response"):
            config_from_dict({"drone": {"vehicle": "px4", "response": bad}})


def test_aircap_identify_prints_the_fit_of_a_flight_log(tmp_path, capsys):
    from aircap.cli import main
    from aircap.flight.flightlog import FlightLogWriter

    def write(path, cols):
        w = FlightLogWriter(path)
        for i in range(len(cols["t_s"])):
            w.append({"pos_e_m": 0.0, "pos_n_m": 0.0, **{k: cols[k][i] for k in cols}})
            if w.due:
                w.flush()
        w.close()

    cols = _fly_fopdt(0.7, 0.2, seed=11)
    log = tmp_path / "d1.parquet"
    write(log, cols)
    assert main(["identify", str(log)]) == 0
    out = capsys.readouterr().out
    assert "tau 0.70 s, delay 0.20 s" in out and "response = [0.7, 0.2, " in out
    assert main(["identify", "--json", str(log)]) == 0
    import json

    r = json.loads(capsys.readouterr().out)
    assert r["response"][:2] == [0.7, 0.2]
    assert r["safety"]["vehicle_tau_s"] == pytest.approx(0.9, abs=0.01)
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"not parquet")
    assert main(["identify", str(bad)]) == 2
    assert "not a flight log" in capsys.readouterr().err
    still = {k: (list(v) if not k.startswith(("cmd_v", "vel_")) else [0.0] * len(v))
             for k, v in cols.items()}
    log2 = tmp_path / "still.parquet"
    write(log2, still)
    assert main(["identify", str(log2)]) == 1
    assert "nothing to fit" in capsys.readouterr().err


def test_replace_keeps_configs_hashable_for_the_cache():
    base = dataclasses.replace(SafetyConfig(), max_speed_xy_m_s=4.0)
    assert derive(MEASURED["px4"], base) is derive(MEASURED["px4"], base)


def test_demo_on_missing_real_autopilots_says_where_it_looked(tmp_path, monkeypatch, capsys):
    import argparse

    from aircap.flight import cmd_demo

    monkeypatch.setenv("AIRCAP_AUTOPILOTS", str(tmp_path / "none"))
    p = argparse.ArgumentParser()
    cmd_demo.add_arguments(p)
    args = p.parse_args(["--autopilot-sitl", "ardupilot", "--out", str(tmp_path / "o")])
    cmd_demo._defaults(args)
    assert args.speed == 1.0  # two real autopilots share the cores: real time by default
    s = cmd_demo.run_demo_sitl(args)
    assert s["exit_code"] == 1 and "no real SITL at" in s["error"]
    assert "AIRCAP_AUTOPILOTS" in capsys.readouterr().err
