"""``aircap eval``: evaluate a method on the task model over held-out person trajectories.

    aircap eval --method orbit --runs 20 --seed 0 [--variant 2.3] [--json]
    aircap eval --method policies/net23.onnx --runs 20 --json

M is a policy file (ONNX with aircap metadata, which names its variant) or a baseline
(``orbit``, ``frontal``). Each run replays the 120 s evaluation trajectory
(``--trajectory eval-120s``, the paper's protocol: one test trajectory x R runs) or, with
``--trajectory heldout``, run r replays the r-th held-out trajectory. ``--json`` prints one
object (keys: method, variant, runs, seed, visible_any, visible_all, mpe_median_m,
mpe_iqr_m, cpe_median_px, min_separation_m, min_person_distance_m, and more).

``--methods a,b,c`` evaluates several methods in turn (one JSON object per line).

The campaign (the paper's experiments side by side, :mod:`aircap.evaluation.campaign`):

    aircap eval --methods policies/1.4.onnx,policies/2.3.onnx,orbit,frontal,mpc \
        --runs 20 --duration 120 --out campaign/ [--ray ADDRESS] [--workers N]

runs every method on the same held-out trajectories (``mpc`` once per team size), in a
local process pool or on a Ray cluster, and writes report.md, the figure 5/6 box plots,
steps.parquet and summary.json into the folder; it prints its wall time.

The SITL campaign (:mod:`aircap.evaluation.sitl_campaign`):

    aircap eval --methods policies/1.4.onnx,orbit,frontal,mpc --runs 3 --duration 120 \
        --sitl [--observe mocap|detector] [--speed 8] [--dynamics kinematic|jsbsim] \
        [--ray ADDRESS|local] [--workers N] --out campaign_sitl/

flies the same methods on the same held-out trajectories through the SITL (MAVLink
autopilots, the flight app with its safety layer, FOLLOW_TARGET or the cameras), writes the
same outputs into the folder, runs the fast-model campaign too (into ``OUT/fast``, unless
``--no-fast``) and puts both side by side in report.md; it prints both wall times.
``--runs`` defaults to 3 with ``--sitl`` (see docs/evaluation.md for the full campaign's
time on this machine).
"""

from __future__ import annotations

import json
import sys


def add_arguments(parser) -> None:
    g = parser.add_mutually_exclusive_group(required=True)
    g.add_argument("--method", help="policy file (.onnx) or a baseline: orbit, frontal")
    g.add_argument("--methods", help="comma-separated list of methods")
    parser.add_argument("--runs", type=int, default=None,
                        help="runs per method (default 20; 3 with --sitl)")
    parser.add_argument("--seed", type=int, default=0, help="seed of starts and MoCap noise")
    parser.add_argument("--variant", default=None,
                        help="task variant (team size, camera); default: the policy file's, "
                             "or 1.4 for a baseline")
    parser.add_argument("--trajectory", default="eval-120s",
                        help="eval-120s (default) or heldout (one held-out trajectory per run)")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="stop each run after this many policy steps (quick checks)")
    parser.add_argument("--json", action="store_true", help="print one JSON object per method")
    c = parser.add_argument_group("campaign (with --out)")
    c.add_argument("--out", default=None,
                   help="campaign: write report.md, figures, steps.parquet, summary.json here")
    c.add_argument("--duration", type=float, default=120.0, help="campaign: seconds per run")
    c.add_argument("--workers", type=int, default=0, help="campaign: local processes (0 = cores)")
    c.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="campaign: run on a Ray cluster (ray.init(address=...); 'local' starts one)")
    c.add_argument("--sitl", action="store_true",
                   help="campaign through the SITL and the flight app (see docs/evaluation.md)")
    c.add_argument("--observe", default="mocap", choices=["mocap", "detector"],
                   help="SITL: the person from FOLLOW_TARGET (mocap, default) or the cameras "
                        "(detector: SITL camera server + ArUco + cooperative tracker)")
    c.add_argument("--speed", type=float, default=None,
                   help="SITL: simulated seconds per wall second of each run (default 8; 0.5 "
                        "with --observe detector: rendering the cameras needs more than 2 "
                        "cores at 1x, see docs/detectors.md)")
    c.add_argument("--dynamics", default="kinematic", choices=["kinematic", "jsbsim"],
                   help="SITL: vehicle physics (kinematic campaign world, or JSBSim)")
    c.add_argument("--port-base", type=int, default=30000,
                   help="SITL: run s uses loopback ports PORT_BASE + 100 s + 0..99")
    c.add_argument("--camera-rate", type=float, default=5.0,
                   help="SITL --observe detector: frames per simulated second and drone")
    c.add_argument("--no-fast", action="store_true",
                   help="SITL: do not also run the fast-model campaign for the side-by-side")


def evaluate_methods(methods, runs, seed, variant=None, trajectory="eval-120s", max_steps=None):
    """Yield an EvalResult per method (see aircap.task.evaluate)."""
    from aircap.task.evaluate import evaluate, resolve_method

    for m in methods:
        policy, cfg = resolve_method(m, variant)
        yield evaluate(policy, cfg, runs=runs, seed=seed, trajectory=trajectory,
                       method=m, max_steps=max_steps)


def _fmt(v, unit=""):
    if v is None:
        return "-"
    return f"{v:.3f}{unit}" if isinstance(v, float) else str(v)


def _print_table(d: dict) -> None:
    rows = [
        ("method", d["method"]), ("variant", d["variant"]), ("runs", d["runs"]),
        ("steps", d["steps"]),
        ("person in view, any drone (share)", _fmt(d["visible_any"])),
        ("person in view, every drone", _fmt(d["visible_all"])),
        ("person fully in view, any drone", _fmt(d["fully_any"])),
        ("MPE median (m)", _fmt(d["mpe_median_m"])),
        ("MPE IQR (m)", _fmt(d["mpe_iqr_m"])),
        ("CPE median (px)", _fmt(d["cpe_median_px"])),
        ("min separation (m)", _fmt(d["min_separation_m"])),
        ("min person distance (m)", _fmt(d["min_person_distance_m"])),
    ]
    w = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"{k.ljust(w)}  {v}")
    print()


def run(args) -> int:
    methods = [args.method] if args.method else [m for m in args.methods.split(",") if m]
    if args.runs is None:
        args.runs = 3 if args.sitl else 20
    if args.runs < 1:
        print("aircap eval: --runs must be >= 1", file=sys.stderr)
        return 2
    if (args.observe != "mocap" or args.no_fast) and not args.sitl:
        print("aircap eval: --observe and --no-fast belong to the SITL campaign: add --sitl",
              file=sys.stderr)
        return 2
    if args.sitl:
        if not args.out:
            print("aircap eval: --sitl needs --out DIR", file=sys.stderr)
            return 2
        return _sitl_campaign(methods, args)
    if args.out:
        return _campaign(methods, args)
    try:
        for res in evaluate_methods(methods, args.runs, args.seed, args.variant,
                                    args.trajectory, args.max_steps):
            d = res.to_json()
            if args.json:
                print(json.dumps(d))
            else:
                _print_table(d)
    except ValueError as e:
        print(f"aircap eval: {e}", file=sys.stderr)
        return 2
    return 0


def _campaign(methods, args) -> int:
    from aircap.evaluation.campaign import run_campaign

    try:
        summary = run_campaign(methods, args.out, runs=args.runs, duration_s=args.duration,
                               seed=args.seed, workers=args.workers, ray_address=args.ray)
    except ValueError as e:
        print(f"aircap eval: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary))
    else:
        for r in summary["results"]:
            print(f"{r['method']:<24} in view {r['visible_any']:.1%}  MPE median "
                  f"{_fmt(r['mpe_median_m'], ' m')}  CPE median {_fmt(r['cpe_median_px'], ' px')}")
        for c in summary["claims"]:
            v = {True: "holds", False: "does NOT hold", None: "reported"}[c["holds"]]
            print(f"claim: {c['claim']}: {v} ({c['numbers']})")
        print(f"fast-model campaign wall time: {summary['meta']['wall_s']:.1f} s "
              f"({summary['meta']['executor']}); report: {args.out}/report.md")
    return 0


def _sitl_campaign(methods, args) -> int:
    from pathlib import Path

    from aircap.evaluation.campaign import run_campaign
    from aircap.evaluation.sitl_campaign import SitlSettings, run_sitl_campaign

    try:
        speed = args.speed or (0.5 if args.observe == "detector" else 8.0)
        st = SitlSettings(observe=args.observe, dynamics=args.dynamics, speed=speed,
                          port_base=args.port_base, camera_rate_hz=args.camera_rate)
        fast = None
        if not args.no_fast:
            fast = run_campaign(methods, Path(args.out) / "fast", runs=args.runs,
                                duration_s=args.duration, seed=args.seed,
                                workers=args.workers, ray_address=args.ray, skip_broken=True)
        summary = run_sitl_campaign(methods, args.out, runs=args.runs,
                                    duration_s=args.duration, seed=args.seed,
                                    workers=args.workers, ray_address=args.ray,
                                    settings=st, fast=fast)
    except ValueError as e:
        print(f"aircap eval: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary, default=str))
        return 0
    for r in summary["results"]:
        fails = "".join(f"\n    run {f['run']} failed (exit {f['exit_code']}): {f['why']}"
                        for f in r["failed_runs"])
        print(f"{r['method']:<24} SITL runs ok {r['runs_ok']}/{r['runs']}  in view "
              f"{_pct(r['visible_any'])}  MPE median {_fmt(r['mpe_median_m'], ' m')}  CPE "
              f"median {_fmt(r['cpe_median_px'], ' px')}{fails}")
    for c in summary["claims"]:
        v = {True: "holds", False: "does NOT hold", None: "reported"}[c["holds"]]
        print(f"claim (SITL): {c['claim']}: {v} ({c['numbers']})")
    if fast is not None:
        print(f"fast-model campaign wall time: {fast['meta']['wall_s']:.1f} s "
              f"({fast['meta']['executor']}); report: {args.out}/fast/report.md")
    m = summary["meta"]
    print(f"SITL campaign wall time: {m['wall_s']:.1f} s ({m['executor']}; "
          f"{m['sitl']['tracked_sim_s']:.0f} s of tracking flown at {m['sitl']['speed']:g}x "
          f"requested); report: {args.out}/report.md")
    return 0


def _pct(v):
    return "-" if v is None else f"{v:.1%}"
