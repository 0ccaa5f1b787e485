"""`aircap bench env`: output shape (figures are printed, never asserted)."""

import json

from aircap.cli import main
from aircap.task.bench import bench_config


def test_bench_env_json(capsys):
    rc = main(["bench", "env", "--json", "--seconds", "0.05", "--scenes", "1,8",
               "--drones", "1,2"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    rows = out["results"]
    assert [(r["scenes"], r["drones"]) for r in rows] == [(1, 1), (8, 1), (1, 2), (8, 2)]
    for r in rows:
        assert r["agent_steps_per_s"] > 0 and r["steps"] >= 3
        assert 0.0 < r["reference_ms"] < 1e4
    print(json.dumps(out))


def test_bench_uses_full_reward():
    assert "triangulation" in bench_config(2).rewards.names
    assert "multiview" in bench_config(2).rewards.names
    assert "wspin" in bench_config(1).rewards.names
    assert main(["bench", "env", "--scenes", "0"]) == 2


def test_bench_geometry_breakdown(capsys):
    assert main(["bench", "env", "--reward", "geometry", "--seconds", "0.02", "--scenes", "2",
                 "--drones", "2"]) == 0
    out = capsys.readouterr().out
    assert "centering + continuous_collision" in out and "multiview" not in out


def test_bench_mocap_json(capsys):
    assert main(["bench", "mocap", "--json", "--scenes", "4", "--drones", "2", "--reps", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scenes"] == 4 and out["drones"] == 2
    assert {"detect_2d", "triangulate", "multiview_estimate", "scene_errors(tri+multi)"} <= set(
        out["ms"])
    assert all(v >= 0 for v in out["ms"].values())


def test_task_package_exports_lazily():
    import subprocess
    import sys

    code = ("import sys, aircap.task as t; heavy = [m for m in sys.modules if m == 'numba' or "
            "m.startswith('aircap.task.')]; assert not heavy, heavy; "
            "assert t.BatchedMocapEnv.__name__ == 'BatchedMocapEnv'; "
            "assert '2.3' in t.VARIANTS and t.make_config('2.3').num_drones == 2; "
            "assert callable(t.evaluate); assert 'evaluate' in dir(t); "
            "import aircap.task.env as e; assert t.BatchedMocapEnv is e.BatchedMocapEnv\n"
            "try:\n    t.nothing\nexcept AttributeError:\n    pass\nelse:\n    raise SystemExit(3)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_bench_reports_the_visible_share_and_flies_the_orbit(capsys):
    """The MoCap model draws only for views that see the person, so each row says how
    many did; the orbit baseline keeps the person in view (the workload of a trained
    policy), random actions lose it."""
    assert main(["bench", "env", "--json", "--seconds", "0.05", "--scenes", "16",
                 "--drones", "2", "--actions", "orbit"]) == 0
    orbit = json.loads(capsys.readouterr().out)
    assert orbit["actions"] == "orbit"
    row = orbit["results"][0]
    assert row["actions"] == "orbit" and row["partly_visible_share"] > 0.9
    assert main(["bench", "env", "--json", "--seconds", "0.05", "--scenes", "16",
                 "--drones", "2"]) == 0
    rnd = json.loads(capsys.readouterr().out)["results"][0]
    assert rnd["actions"] == "random" and 0.0 <= rnd["partly_visible_share"] <= 1.0
