"""The SITL evaluation campaign (aircap.evaluation.sitl_campaign): the baseline runtime's
contract, the scoring against the env's own metric definitions, and a tiny campaign flown
through the SITL and the flight app (orbit on one drone, the MPC on two, a broken policy
file) that writes every output. Ports 46xxx are private to this file; every run is bounded
by the campaign's own per-run wall limit."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest

from aircap.evaluation.sitl_campaign import BaselineRuntime, SitlSettings, score_run

# -- the baseline runtime ---------------------------------------------------------------------


def _obs(cfg, b, seed=0):
    """Plausible observations: the person 8 m ahead, 7 m below, some teammates."""
    rng = np.random.default_rng(seed)
    o = rng.normal(0.0, 1.0, size=(b, cfg.observation.dim)).astype(np.float32)
    o[:, 0:3] = (8.0, 0.0, -7.0)
    return o


def test_baseline_runtime_contract():
    from aircap.task.baselines import make_baseline
    from aircap.task.variants import make_config

    cfg = make_config("2.3")
    rt = BaselineRuntime("orbit", "2.3")
    meta = rt.active.metadata
    assert (meta.variant, meta.num_drones, meta.observation, meta.action) == (
        "2.3", 2, cfg.observation, cfg.action)
    assert tuple(meta.altitude_band_m) == tuple(cfg.altitude_band_m) and len(rt.active.sha256) == 64
    obs = _obs(cfg, 2)
    cmd, ok = rt.act(0.0, obs)  # batched: one call for both drones
    assert cmd.shape == (2, 4) and ok.tolist() == [True, True]
    want = make_baseline("orbit", cfg)(obs)
    assert np.allclose(cmd, want) and (np.abs(cmd) <= cfg.action.high + 1e-9).all()
    one, ok1 = rt.act(0.1, obs[0])  # (D,) is one row
    assert one.shape == (1, 4) and ok1.tolist() == [True]
    bad = obs.copy()
    bad[1, 0] = np.nan  # a non-finite row holds; the other still flies
    cmd, ok = rt.act(0.2, bad)
    assert ok.tolist() == [True, False] and (cmd[1] == 0).all() and np.allclose(cmd[0], want[0])
    cmd, ok = rt.act(0.3, np.zeros((3, 5)))  # wrong width: every row holds, no exception
    assert cmd.shape == (3, 4) and not ok.any() and (cmd == 0).all()
    rt.policy = lambda o: np.full((o.shape[0], 4), 9.0)  # outside the action limits
    cmd, ok = rt.act(0.4, obs)
    assert not ok.any() and (cmd == 0).all()

    def boom(o):
        raise RuntimeError("solver died")

    rt.policy = boom  # a baseline that raises: hold, counted, never raised into the loop
    cmd, ok = rt.act(0.5, obs)
    assert not ok.any() and rt.counters["errors"] == 1


def test_baseline_runtime_passes_the_apps_policy_preflight():
    from aircap.flight.app import FlightApp
    from aircap.flight.clock import SimClock
    from aircap.flight.config import AppConfig, DroneConfig, FlightConfig

    cfg = AppConfig(drones=(DroneConfig(1, "kinematic"),),
                    flight=FlightConfig(policy="baseline:mpc", altitude_m=6.0))
    app = FlightApp(cfg, clock=SimClock(), runtime=BaselineRuntime("mpc", "1.4"),
                    say=lambda s: None)
    app._load_policy()  # the app's own checks: metadata, rate, altitude band
    assert app.obs_spec.num_drones == 1 and app.altitude_band == (5.0, 8.0)


def test_settings_validation():
    with pytest.raises(ValueError, match="observe"):
        SitlSettings(observe="radar")
    with pytest.raises(ValueError, match="speed"):
        SitlSettings(speed=0.0)
    with pytest.raises(ValueError, match="port_base"):
        SitlSettings(port_base=80)
    a, b = SitlSettings(port_base=40000).slot_ports(0), SitlSettings(port_base=40000).slot_ports(1)
    assert b - a == 100


# -- scoring: the env's metric definitions ----------------------------------------------------


@pytest.mark.parametrize("variant", ["1.4", "2.3"])
def test_score_run_matches_the_task_models_metrics(variant):
    """Poses flown in the task model, written as flight-log rows and scored: CPE,
    visibility and separation equal the env's own per-step metrics; MPE (same model,
    other noise draws) agrees in the median."""
    from aircap.task.baselines import make_baseline
    from aircap.task.env import BatchedMocapEnv
    from aircap.task.person import PersonConfig, heldout_seeds, record_trajectory
    from aircap.task.variants import make_config

    truth = record_trajectory(PersonConfig(), 20.0, 0.1, heldout_seeds(1)[0])
    cfg = dataclasses.replace(make_config(variant), episode_s=20.0, crash_terminates=False)
    env = BatchedMocapEnv(cfg, 1, 0, person_trajectory=[truth], metrics=True, use_kernels=False)
    pol = make_baseline("orbit", cfg)
    obs = env.reset()
    k = cfg.num_drones
    cols = ("tick", "t_s", "pos_e_m", "pos_n_m", "pos_u_m", "yaw_rad", "person_e_m",
            "person_n_m", "interventions", "failsafe", "phase")
    rows = [{c: [] for c in cols} for _ in range(k)]
    ms = []
    for i in range(60):
        obs, *_, info = env.step(pol(obs))
        ms.append(info["metrics"])
        if i == 30:
            continue  # a tick the app missed: not recorded, left out
        for j, r in enumerate(rows):
            p = env.pos[0, j]
            vals = (i + 1, (i + 1) * env.dt, p[0], p[1], p[2], env.yaw[0, j],
                    env.person.position[0, 0], env.person.position[0, 1], "", "none", "track")
            for c, v in zip(cols, vals):
                r[c].append(v)
    a = score_run(rows, truth, cfg, 6.0, seed=0)
    rec = a["recorded"]
    assert rec.sum() == 59 and not rec[30]
    cpe = np.array([m["cpe_px"][0] for m in ms])
    vis = np.array([m["partly_visible"][0] for m in ms])
    full = np.array([m["fully_visible"][0] for m in ms])
    np.testing.assert_allclose(a["cpe_px"][rec], cpe[rec], equal_nan=True)
    assert (a["partly_visible"][rec] == vis[rec]).all() and (a["fully_visible"][rec] == full[rec]).all()
    sep = np.array([m["min_separation_m"][0] for m in ms])
    np.testing.assert_allclose(a["min_separation_m"][rec], sep[rec])
    mpe = np.array([m["mpe_m"][0] for m in ms])
    assert np.median(a["mpe_m"][rec]) == pytest.approx(np.median(mpe), rel=0.25)
    assert np.nanmax(a["estimate_error_m"]) < 1e-9  # the logged person is the truth here
    assert np.isnan(a["mpe_m"][30]) and not a["partly_visible"][30].any()


# -- a tiny campaign through the SITL ---------------------------------------------------------


@pytest.mark.sitl
def test_tiny_sitl_campaign_writes_every_output(tmp_path):
    """orbit (1 drone), the MPC on 2.3 (2 drones in one FlightApp) and a broken policy file,
    one run of 10 s each through the SITL, with the fast campaign beside it."""
    import pyarrow.parquet as pq

    from aircap.evaluation.campaign import run_campaign
    from aircap.evaluation.sitl_campaign import run_sitl_campaign

    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"this is not an onnx model")
    methods = ["orbit", "mpc@2.3", str(broken)]
    out = tmp_path / "camp"
    fast = run_campaign(methods, out / "fast", runs=1, duration_s=10.0, workers=1,
                        skip_broken=True)
    s = run_sitl_campaign(methods, out, runs=1, duration_s=10.0, workers=2,
                          settings=SitlSettings(speed=8.0, port_base=46000), fast=fast)
    for name in ("report.md", "fig5_single.png", "fig6_multi.png", "steps.parquet",
                 "summary.json", "fast/report.md"):
        assert (out / name).is_file(), name
    by = {r["method"].removesuffix(" (FAILED)"): r for r in s["results"]}
    orbit, mpc, bad = by["orbit"], by["mpc@2.3"], by["broken"]
    # the broken file: refused at the app's pre-flight, reported, the campaign went on
    assert bad["runs_ok"] == 0 and bad["failed"] and bad["exit_codes"] == [3]
    assert "policy" in bad["failed_runs"][0]["why"]
    for r in (orbit, mpc):
        assert r["runs_ok"] == 1, r["failed_runs"]
        assert r["visible_any"] > 0.9  # the person in view (orbit: the paper's 73 %+ here)
        assert 0.02 < r["mpe_median_m"] < 5.0 and 0.0 <= r["cpe_median_px"] < 700.0
        assert math.isfinite(r["min_person_distance_m"]) and r["min_person_distance_m"] > 1.0
        # FOLLOW_TARGET against the recorded held-out trajectory: the SITL's person walks it
        assert r["estimate_error_median_m"] < 0.2
        assert r["steps_not_flown"] < 50  # of 100 policy ticks (a loaded machine misses some)
    assert mpc["num_drones"] == 2 and mpc["min_separation_m"] > 1.0
    assert mpc["mpc_solve"]["solves"] > 50
    rep = (out / "report.md").read_text()
    assert "## 1 drone" in rep and "## 2 drones" in rep and "broken (FAILED)" in rep
    assert "Fast model vs SITL, side by side" in rep and "SITL campaign wall time" in rep
    assert "claims, fast model vs SITL" in rep and "orbit 73 %" in rep
    t = pq.read_table(out / "steps.parquet")
    assert {"recorded", "t_s", "cpe_px_d1", "mpe_m"} <= set(t.column_names)
    assert t.num_rows == 3 * 100 and sum(t.column("recorded").to_pylist()) >= 100
    data = json.loads((out / "summary.json").read_text())
    assert data["meta"]["sitl"]["observe"] == "mocap" and data["meta"]["wall_s"] > 0
    assert data["meta"]["fast"]["wall_s"] > 0 and data["meta"]["fast"]["results"]


@pytest.mark.sitl
@pytest.mark.slow
def test_sitl_campaign_on_local_ray_with_the_detector(tmp_path):
    """The same runs as Ray tasks (``ray_address="local"``), flying on the cameras: the
    SITL camera server renders each drone's view, the app's detector finds the person; the
    figures are still scored against the true person, with the estimate's own error."""
    pytest.importorskip("ray")
    from aircap.evaluation.sitl_campaign import run_sitl_campaign

    out = tmp_path / "det"
    s = run_sitl_campaign(["orbit"], out, runs=1, duration_s=6.0, workers=1,
                          ray_address="local",
                          settings=SitlSettings(observe="detector", speed=1.0, port_base=46500))
    assert s["meta"]["executor"].startswith("ray") and s["meta"]["sitl"]["observe"] == "detector"
    (r,) = s["results"]
    assert r["runs_ok"] == 1, r["failed_runs"]
    assert (out / "report.md").is_file() and (out / "fig5_single.png").is_file()
    assert "estimate err median m" in (out / "report.md").read_text()
    assert math.isfinite(r["mpe_median_m"]) and r["visible_any"] > 0.3
    # the person came from the cameras: frames rendered, decoded and the person detected
    # in some (one drone with chest and back markers only: not in every frame); where the
    # loop had an estimate it is near the truth but not the truth itself
    (counters,) = r["detector"][0]
    got = {k: int(v) for k, v in re.findall(r"(\w+) (\d+)", counters)}
    assert got.get("frames", 0) >= 5 and got.get("detected", 0) >= 1, counters
    assert "frames" in r["camera_server"][0]
    e = r["estimate_error_median_m"]
    assert e is None or 0.0 < e < 3.0
