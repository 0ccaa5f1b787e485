"""The paper's experiments side by side: `aircap eval --methods LIST --out DIR`.

Each method (a policy file, ``orbit``, ``frontal``, ``mpc``, optionally ``METHOD@VARIANT``
to pick the team/camera) is flown by :func:`aircap.task.evaluate.evaluate` on the same
held-out person trajectories (run r = held-out trajectory r, for every method), and the
campaign writes into DIR:

- ``report.md``: one table per drone count (CPE and MPE median and IQR, share of time in
  view fully / partly / by at least one drone, minimum separation, collisions, safety
  interventions) and, for each result the paper claims (aircaprl.md, "Results to
  reproduce"), whether it holds here, with the numbers;
- ``fig5_single.png`` / ``fig6_multi.png``: the paper's figures 5 and 6 as box plots (CPE
  left, MPE right; methods that lost the person shaded);
- ``steps.parquet``: the per-step data (method, run, step, per-drone CPE and visibility,
  MPE, distances); ``summary.json``: every summary.

Jobs run in a local process pool by default, or on a Ray cluster with ``ray_address``
(``ray.init(address=...)``; ``"local"`` starts a local Ray), which is how a user with
several machines scales the campaign.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

COLLISION_M = 1.0  # the paper's 2.3 bar: two drones closer than this count as a collision


@dataclass(frozen=True)
class Job:
    method: str  # policy path, or orbit / frontal / mpc
    variant: str | None  # None: the policy's own
    label: str
    broken: str = ""  # why the policy file cannot be read (tolerate_broken expansion only)


@dataclass
class JobResult:
    label: str
    method: str
    variant: str
    num_drones: int
    summary: dict
    arrays: dict
    wall_s: float
    extra: dict = field(default_factory=dict)


def expand_methods(methods: list[str], tolerate_broken: bool = False) -> list[Job]:
    """Jobs for a method list; ``mpc`` runs once per drone count the others use (1 and 2
    by default); ``orbit``/``frontal`` run with the single-drone variant unless given one.

    ``tolerate_broken``: a policy file that exists but cannot be read becomes a job with
    variant None (the SITL campaign flies it, and the flight app's pre-flight refuses it:
    the run is reported as failed instead of the campaign refusing to start)."""
    from aircap.task.evaluate import OnnxPolicy

    jobs: list[Job] = []
    counts: set[int] = set()
    pending_mpc = False
    for m in methods:
        m = m.strip()
        if not m:
            continue
        name, _, var = m.partition("@")
        var = var or None
        if name == "mpc" and var is None:
            pending_mpc = True
            continue
        if name in ("orbit", "frontal", "mpc"):
            v = var or "1.4"
            jobs.append(Job(name, v, f"{name}@{v}" if var else name))
            counts.add(_num_drones(v))
        else:
            if not os.path.isfile(name):
                raise ValueError(f"method {m!r}: no such policy file (or use orbit, frontal, mpc)")
            try:
                meta = OnnxPolicy(name).metadata
            except ValueError as e:
                if not tolerate_broken:
                    raise
                jobs.append(Job(name, var, Path(name).stem, broken=str(e)))
                continue
            v = var or meta.variant
            label = Path(name).stem if var is None else f"{Path(name).stem}@{v}"
            jobs.append(Job(name, var, label))
            counts.add(_num_drones(v))
    if pending_mpc:
        for k in sorted(counts or {1, 2}):
            v = "1.4" if k == 1 else "2.3"
            jobs.append(Job("mpc", v if k <= 2 else None, f"mpc ({k} drone{'s' if k > 1 else ''})"))
    return jobs


def _num_drones(variant: str) -> int:
    from aircap.task.variants import make_config

    return make_config(variant).num_drones


def run_job(job: Job, runs: int, seed: int, duration_s: float) -> JobResult:
    """One method's evaluation (picklable; runs in a worker process or a Ray task)."""
    from aircap.evaluation.mpc import MpcPolicy
    from aircap.task.evaluate import evaluate, resolve_method
    from aircap.task.variants import make_config

    t0 = time.perf_counter()
    extra: dict = {}
    if job.method == "mpc":
        cfg = make_config(job.variant or "2.3")
        policy = MpcPolicy(cfg.observation)
    else:
        policy, cfg = resolve_method(job.method, job.variant)
    steps = int(round(duration_s * cfg.policy_rate_hz))
    res = evaluate(policy, cfg, runs=runs, seed=seed, trajectory="heldout", method=job.label,
                   max_steps=steps)
    if job.method == "mpc":
        extra["mpc_solve"] = policy.solve_time_summary()
    sep = res.arrays["min_separation_m"]
    extra["collisions"] = int(np.sum(np.isfinite(sep) & (sep < COLLISION_M)))
    extra["bad_actions"] = res.summary.get("bad_actions", 0)
    return JobResult(label=job.label, method=job.method, variant=cfg.variant,
                     num_drones=cfg.num_drones, summary=res.summary, arrays=res.arrays,
                     wall_s=time.perf_counter() - t0, extra=extra)


def run_tasks(fn, tasks: list[tuple], workers: int = 0, ray_address: str | None = None) -> list:
    """``[fn(*t) for t in tasks]`` in a local process pool (default), or as Ray tasks with
    ``ray_address`` (``"local"`` starts a local Ray). ``fn`` must be a picklable module-level
    function; results come back in the order of ``tasks``. Shared by the fast-model and the
    SITL campaigns."""
    if ray_address:
        import ray

        if ray_address == "local":
            ray.init(num_cpus=max(1, workers or os.cpu_count() or 1), include_dashboard=False,
                     ignore_reinit_error=True, log_to_driver=False)
        else:
            ray.init(address=ray_address, ignore_reinit_error=True, log_to_driver=False)
        remote = ray.remote(fn)
        try:
            return ray.get([remote.remote(*t) for t in tasks])
        finally:
            ray.shutdown()
    workers = workers or os.cpu_count() or 1
    if workers <= 1 or len(tasks) <= 1:
        return [fn(*t) for t in tasks]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    # spawn: no onnxruntime session, OSQP workspace or event loop is shared across a fork.
    with ProcessPoolExecutor(max_workers=min(workers, len(tasks)),
                             mp_context=mp.get_context("spawn")) as ex:
        futs = [ex.submit(fn, *t) for t in tasks]
        return [f.result() for f in futs]


def _run_all(jobs, runs, seed, duration_s, workers, ray_address):
    return run_tasks(run_job, [(j, runs, seed, duration_s) for j in jobs], workers, ray_address)


# ---------------------------------------------------------------------------- claims
def _find(results, pred):
    return [r for r in results if pred(r)]


def _fmt(x, nd=2):
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{nd}f}"


def check_claims(results: list[JobResult]) -> list[dict]:
    """The paper's section IV results (aircaprl.md, "Results to reproduce"), checked here."""
    by = {r.label: r for r in results}

    def net(v):
        return next((r for r in results if r.method.endswith(".onnx") and r.variant == v), None)

    claims = []
    singles = [r for r in results if r.num_drones == 1]
    meds = [r.summary["mpe_median_m"] for r in singles if math.isfinite(r.summary["mpe_median_m"])]
    if len(meds) >= 2:
        spread = (max(meds) - min(meds)) / max(min(meds), 1e-9)
        claims.append({
            "claim": "single drone: every method's median MPE is about the same",
            "holds": bool(spread <= 0.5),
            "numbers": ", ".join(f"{r.label} {_fmt(r.summary['mpe_median_m'])} m" for r in singles),
            "note": f"spread {spread:.0%} of the smallest (holds if <= 50 %)",
        })
    vis = [(v, net(v)) for v in ("1.2", "1.3", "1.4")]
    got = [(v, r) for v, r in vis if r is not None]
    if got:
        claims.append({
            "claim": "networks 1.2-1.4 keep the person in view 100 % of the time",
            "holds": all(r.summary["visible_any"] >= 0.99 for _, r in got),
            "numbers": ", ".join(f"{v}: {r.summary['visible_any']:.1%}" for v, r in got),
            "note": "bar: >= 99 % of steps at least partly in view",
        })
    base = [(n, by.get(n)) for n in ("orbit", "frontal")]
    n11 = net("1.1")
    parts = [f"{n}: {r.summary['visible_any']:.1%} (paper {p})" for (n, r), p in
             zip(base, ("73 %", "20 %")) if r is not None]
    if n11 is not None:
        parts.append(f"1.1: {n11.summary['visible_any']:.1%} (paper 76 %)")
    if parts:
        claims.append({"claim": "orbit 73 %, frontal 20 %, network 1.1 76 % in view",
                       "holds": None, "numbers": ", ".join(parts),
                       "note": "reported beside the paper's figures (no bar)"})
    n14, n23 = net("1.4"), net("2.3")
    if n11 is not None and n14 is not None:
        a, b = n11.summary["mpe_median_m"], n14.summary["mpe_median_m"]
        claims.append({"claim": "network 1.1 (centering only) is worse on MPE than 1.4",
                       "holds": bool(a > 1.05 * b),
                       "numbers": f"1.1 {_fmt(a, 3)} m vs 1.4 {_fmt(b, 3)} m",
                       "note": "worse = median MPE more than 5 % above 1.4's"})
    mpc2 = next((r for r in results if r.method == "mpc" and r.num_drones == 2), None)
    if n23 is not None and mpc2 is not None:
        a, b = n23.summary, mpc2.summary
        close = abs(a["mpe_median_m"] - b["mpe_median_m"]) <= 0.2 * b["mpe_median_m"]
        claims.append({
            "claim": "two drones: network 2.3 matches the MPC's median MPE with lower variance",
            "holds": bool(close and a["mpe_iqr_m"] < b["mpe_iqr_m"]),
            "numbers": f"2.3 median {_fmt(a['mpe_median_m'])} m IQR {_fmt(a['mpe_iqr_m'])} m; "
                       f"MPC median {_fmt(b['mpe_median_m'])} m IQR {_fmt(b['mpe_iqr_m'])} m",
            "note": "match = within 20 % of the MPC's median",
        })
    if n23 is not None:
        s = n23.summary.get("min_separation_m")
        claims.append({"claim": "network 2.3 avoids its teammate with no separate avoidance",
                       "holds": bool(s is not None and s >= COLLISION_M),
                       "numbers": f"minimum separation {_fmt(s)} m, "
                                  f"{n23.extra.get('collisions', 0)} steps below {COLLISION_M} m",
                       "note": ""})
    if n23 is not None and n14 is not None:
        a, b = n23.summary["mpe_median_m"], n14.summary["mpe_median_m"]
        claims.append({"claim": "median MPE falls from one drone (0.7 m) to two (0.22 m)",
                       "holds": bool(a <= 0.5 * b),
                       "numbers": f"1.4 {_fmt(b)} m -> 2.3 {_fmt(a)} m",
                       "note": "bar: 2.3 at most half of 1.4"})
    return claims


# ---------------------------------------------------------------------------- outputs
def _pct(x) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.1%}"


def _table(results: list[JobResult], extra_cols: tuple = ()) -> list[str]:
    """One markdown table; ``extra_cols``: (header, fn(JobResult) -> str) appended."""
    hdr = ("| method | CPE median px | CPE IQR px | MPE median m | MPE IQR m | fully (any) | "
           "partly (any) | partly (all) | min sep m | collisions | safety interventions | wall s |")
    hdr += "".join(f" {h} |" for h, _ in extra_cols)
    rows = [hdr, "|" + "---|" * (12 + len(extra_cols))]
    for r in results:
        s = r.summary
        interventions = r.extra.get("safety_interventions", r.extra.get("bad_actions", 0))
        rows.append(
            f"| {r.label} | {_fmt(s['cpe_median_px'], 0)} | {_fmt(s['cpe_iqr_px'], 0)} | "
            f"{_fmt(s['mpe_median_m'])} | {_fmt(s['mpe_iqr_m'])} | {_pct(s['fully_any'])} | "
            f"{_pct(s['visible_any'])} | {_pct(s['visible_all'])} | "
            f"{_fmt(s.get('min_separation_m'))} | {r.extra.get('collisions', 0)} | "
            f"{interventions} | {r.wall_s:.1f} |" + "".join(f" {fn(r)} |" for _, fn in extra_cols))
    return rows


def _figure(results: list[JobResult], path: Path, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(max(6, 1.3 * len(results) + 3), 4))
    labels = [r.label for r in results]
    cpe = [r.arrays["cpe_px"][np.isfinite(r.arrays["cpe_px"])] for r in results]
    vis = [r.arrays["partly_visible"].any(axis=-1) for r in results]
    mpe = [r.arrays["mpe_m"][v & np.isfinite(r.arrays["mpe_m"])] for r, v in zip(results, vis)]
    for ax, data, name in ((ax1, cpe, "CPE (px)"), (ax2, mpe, "MPE (m)")):
        data = [d if d.size else np.array([np.nan]) for d in data]
        ax.boxplot(data, showfliers=False)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=30, ha="right")
        ax.set_ylabel(name)
        for i, r in enumerate(results):
            if r.summary["visible_any"] < 0.99:  # lost the person at times: shaded
                ax.axvspan(i + 0.5, i + 1.5, color="0.85", zorder=0)
    ax2.set_yscale("log")
    fig.suptitle(title + "  (shaded: lost the person in >= 1 % of steps)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _parquet(results: list[JobResult], path: Path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    kmax = max(r.num_drones for r in results)
    tables = []
    for r in results:
        a = r.arrays
        R, T = a["mpe_m"].shape
        cols = {
            "method": pa.array([r.label] * (R * T), type=pa.string()),
            "run": np.repeat(np.arange(R), T).astype(np.int32),
            "step": np.tile(np.arange(T), R).astype(np.int32),
            "mpe_m": a["mpe_m"].ravel(),
            "min_separation_m": np.where(np.isfinite(a["min_separation_m"]), a["min_separation_m"],
                                         np.nan).ravel(),
            "min_person_distance_m": a["min_person_distance_m"].ravel(),
            "visible_any": a["partly_visible"].any(axis=-1).ravel(),
        }
        for opt in ("recorded", "t_s"):  # SITL runs: which steps were flown, simulated time
            if opt in a:
                cols[opt] = a[opt].ravel()
        for k in range(kmax):
            has = k < r.num_drones
            cols[f"cpe_px_d{k}"] = a["cpe_px"][..., k].ravel() if has else np.full(R * T, np.nan)
            cols[f"partly_visible_d{k}"] = (a["partly_visible"][..., k].ravel() if has
                                            else np.zeros(R * T, bool))
            cols[f"fully_visible_d{k}"] = (a["fully_visible"][..., k].ravel() if has
                                           else np.zeros(R * T, bool))
        tables.append(pa.table(cols))
    pq.write_table(pa.concat_tables(tables), path)


FAST_NOTES = ("Safety interventions: the fast model has no safety layer in the loop; the "
              "column counts actions the environment had to replace (non-finite).",)


def write_outputs(results: list[JobResult], out: Path, meta: dict, *,
                  title: str = "# aircap evaluation campaign", notes: tuple = FAST_NOTES,
                  extra_cols: tuple = (), sections: tuple = (), figure_prefix: str = "") -> dict:
    """report.md, the figure 5/6 PNGs, steps.parquet and summary.json of ``results`` in
    ``out``; ``notes`` (paragraphs), ``extra_cols`` (see :func:`_table`) and ``sections``
    (lists of report lines, e.g. a fast-model vs SITL comparison) let the SITL campaign
    write its report with the same code."""
    out.mkdir(parents=True, exist_ok=True)
    claims = check_claims([r for r in results if not r.extra.get("failed")])
    lines = [title, "",
             f"- runs per method: {meta['runs']} held-out person trajectories of "
             f"{meta['duration_s']:.0f} s (the same for every method), seed {meta['seed']}",
             f"- wall time: {meta['wall_s']:.1f} s on {meta['machine']}",
             f"- executor: {meta['executor']}"]
    lines += [f"- {x}" for x in meta.get("details", ())] + [""]
    for k in sorted({r.num_drones for r in results}):
        rs = [r for r in results if r.num_drones == k]
        lines += [f"## {k} drone{'s' if k > 1 else ''}", ""] + _table(rs, extra_cols) + [""]
        name = "fig5_single.png" if k == 1 else ("fig6_multi.png" if k == 2 else f"fig_k{k}.png")
        _figure(rs, out / name, f"{figure_prefix}{k} drone{'s' if k > 1 else ''}")
        lines += [f"![{name}]({name})", ""]
    mpcs = [r for r in results if "mpc_solve" in r.extra]
    if mpcs:
        lines += ["MPC solve time (OSQP): " + "; ".join(
            f"{r.label}: p50 {_fmt(r.extra['mpc_solve'].get('solve_us_p50'), 0)} us, p99 "
            f"{_fmt(r.extra['mpc_solve'].get('solve_us_p99'), 0)} us over "
            f"{r.extra['mpc_solve'].get('solves', 0)} solves" for r in mpcs), ""]
    for n in notes:
        lines += [n, ""]
    for sec in sections:
        lines += list(sec) + [""]
    lines += ["## The paper's claims, here", ""]
    for c in claims:
        verdict = {True: "holds", False: "does NOT hold", None: "reported"}[c["holds"]]
        lines.append(f"- **{c['claim']}**: {verdict}. {c['numbers']}. {c['note']}".rstrip(". ") + ".")
    if not claims:
        lines.append("- (no claim could be checked with these methods)")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    _parquet(results, out / "steps.parquet")
    summary = {"meta": meta, "claims": claims,
               "results": [{"method": r.label, "variant": r.variant, "num_drones": r.num_drones,
                            "wall_s": r.wall_s, **r.extra, **_jsonable(r.summary)}
                           for r in results]}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
    return summary


def _json_default(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


def _jsonable(d):
    out = {}
    for k, v in d.items():
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None
        else:
            out[k] = v
    return out


def run_campaign(methods: list[str], out: str | Path, runs: int = 20, duration_s: float = 120.0,
                 seed: int = 0, workers: int = 0, ray_address: str | None = None,
                 skip_broken: bool = False) -> dict:
    """The fast-model campaign (module docstring). ``skip_broken``: leave out policy files
    that cannot be read (listed in ``meta["skipped"]``) instead of refusing to start."""
    import platform

    jobs = expand_methods(methods, tolerate_broken=skip_broken)
    skipped = [{"method": j.method, "why": j.broken} for j in jobs if j.broken]
    jobs = [j for j in jobs if not j.broken]
    if not jobs:
        raise ValueError("no methods to evaluate")
    t0 = time.perf_counter()
    results = _run_all(jobs, runs, seed, duration_s, workers, ray_address)
    wall = time.perf_counter() - t0
    meta = {"runs": runs, "duration_s": duration_s, "seed": seed, "wall_s": wall,
            "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "executor": f"ray ({ray_address})" if ray_address else
            f"process pool ({workers or os.cpu_count()} workers)"}
    if skipped:
        meta["skipped"] = skipped
        meta["details"] = [f"left out (cannot be read): {s['method']}: {s['why']}"
                           for s in skipped]
    return write_outputs(results, Path(out), meta)
