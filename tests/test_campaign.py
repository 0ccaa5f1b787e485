import json

import pytest

from aircap.evaluation.campaign import check_claims, expand_methods, run_campaign


def test_expand_methods():
    jobs = expand_methods(["orbit", "frontal@1.4", "mpc"])
    labels = [j.label for j in jobs]
    assert labels[:2] == ["orbit", "frontal@1.4"]
    assert any(j.method == "mpc" and j.variant == "1.4" for j in jobs)
    with pytest.raises(ValueError, match="no such policy file"):
        expand_methods(["nothere.onnx"])


def test_campaign_writes_report_figures_and_data(tmp_path):
    out = tmp_path / "camp"
    s = run_campaign(["orbit", "frontal", "mpc@2.3"], out, runs=2, duration_s=8.0, workers=1)
    for name in ("report.md", "fig5_single.png", "fig6_multi.png", "steps.parquet",
                 "summary.json"):
        assert (out / name).is_file(), name
    rep = (out / "report.md").read_text()
    assert "## 1 drone" in rep and "## 2 drones" in rep and "MPC solve time" in rep
    data = json.loads((out / "summary.json").read_text())
    assert {r["method"] for r in data["results"]} == {"orbit", "frontal", "mpc@2.3"}
    import pyarrow.parquet as pq

    t = pq.read_table(out / "steps.parquet")
    assert t.num_rows == 3 * 2 * 80
    assert {"cpe_px_d0", "cpe_px_d1", "mpe_m", "visible_any"} <= set(t.column_names)
    assert s["meta"]["runs"] == 2


def test_campaign_same_seed_same_numbers(tmp_path):
    a = run_campaign(["orbit"], tmp_path / "a", runs=2, duration_s=5.0, workers=1)
    b = run_campaign(["orbit"], tmp_path / "b", runs=2, duration_s=5.0, workers=1)
    ra, rb = a["results"][0], b["results"][0]
    assert ra["mpe_median_m"] == rb["mpe_median_m"] and ra["visible_any"] == rb["visible_any"]


def test_campaign_on_local_ray(tmp_path):
    pytest.importorskip("ray")
    s = run_campaign(["orbit", "frontal"], tmp_path / "r", runs=1, duration_s=3.0, workers=1,
                     ray_address="local")
    assert s["meta"]["executor"].startswith("ray")
    assert len(s["results"]) == 2


def test_claims_logic_on_synthetic_results():
    from aircap.evaluation.campaign import JobResult

    def res(label, method, variant, k, vis, mpe, iqr, sep=None):
        summ = {"visible_any": vis, "mpe_median_m": mpe, "mpe_iqr_m": iqr,
                "min_separation_m": sep}
        return JobResult(label, method, variant, k, summ, {}, 0.0, {"collisions": 0})

    rs = [res("1.4", "p/1.4.onnx", "1.4", 1, 1.0, 0.7, 0.2),
          res("1.1", "p/1.1.onnx", "1.1", 1, 0.76, 0.9, 0.3),
          res("2.3", "p/2.3.onnx", "2.3", 2, 1.0, 0.22, 0.05, 2.5),
          res("mpc", "mpc", "2.3", 2, 1.0, 0.24, 0.1, 3.0)]
    c = {x["claim"]: x["holds"] for x in check_claims(rs)}
    assert c["network 1.1 (centering only) is worse on MPE than 1.4"] is True
    assert c["median MPE falls from one drone (0.7 m) to two (0.22 m)"] is True
    assert c["two drones: network 2.3 matches the MPC's median MPE with lower variance"] is True
    assert c["network 2.3 avoids its teammate with no separate avoidance"] is True


def test_eval_command_runs_a_campaign(tmp_path, capsys):
    from aircap.cli import main

    rc = main(["eval", "--methods", "orbit", "--runs", "1", "--duration", "3", "--workers", "1",
               "--out", str(tmp_path / "c")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "fast-model campaign wall time" in out
    assert (tmp_path / "c" / "report.md").is_file()
    # SITL-only flags without --sitl, or --sitl without a folder: a clear refusal, not a
    # silent fast-model run (the SITL campaign itself: tests/test_campaign_sitl.py).
    assert main(["eval", "--methods", "orbit", "--observe", "detector", "--out",
                 str(tmp_path / "d")]) == 2
    assert "add --sitl" in capsys.readouterr().err
    assert main(["eval", "--methods", "orbit", "--sitl"]) == 2
    assert "--sitl needs --out" in capsys.readouterr().err
