"""`aircap demo [--json]`: two drones flying the shipped 2.3 policy around a walking person.

Flies ``--duration`` (120 s) of simulated time faster than real time, then prints a summary
(share of time the person was in view, CPE, MPE from the task's MoCap model, minimum
separation, minimum distance to the fence and to the person, safety events) and writes
the plots with `aircap plot`.

Default path (SITL): this process runs the SITL world (``aircap.sim_sitl``: two JSBSim
multirotors behind PX4-like MAVLink autopilots, the walking person, FOLLOW_TARGET and mocap
feeds) at ``--speed`` times real time, and starts one ``aircap fly`` process per drone
(MAVSDK link, the simulator's clock, swarm channel between the two, the default fence
``docs/examples/fence.toml`` also uploaded to each autopilot). Each fly process writes its
flight log; the summary is computed from the logs with the task model's metric
definitions (``aircap.task.mocap``), and the plots are `aircap plot`'s.

``--inprocess``: the same app flies in this process against kinematic vehicles (the task
model's dynamics) and the task model's person; quicker, no MAVLink.

Policy: ``policies/2.3.onnx``. If it is missing, ``policies/1.4.onnx`` (the single-drone
network, one copy per drone) flies instead with a loud warning; if that is missing too, a
random-weight test policy (louder): the figures then say nothing about the trained 2.3.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

DEFAULT_POLICY = "policies/2.3.onnx"
FENCE_HALF_M = 25.0  # the built-in default fence: a 50 m x 50 m square about the origin


def add_arguments(p) -> None:
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--duration", type=float, default=120.0, help="simulated seconds (120)")
    p.add_argument("--speed", type=float, default=None,
                   help="simulated seconds per wall second (default 2; MAVSDK re-sends "
                        "offboard setpoints at 20 Hz of wall time, so PX4's 2 Hz minimum "
                        "caps the SITL path near 8x). SITL with --target detector: default "
                        "0.5, because rendering two 2040 x 1086 cameras plus the world and "
                        "two fly processes needs more than this machine's 2 cores at 1x "
                        "(frames arrive late and the trackers lose the person)")
    p.add_argument("--inprocess", action="store_true",
                   help="fly kinematic vehicles in this process instead of the SITL")
    p.add_argument("--timeout", type=float, default=None,
                   help="wall-clock limit (s; default max(170, 1.5 x duration / speed + 60))")
    p.add_argument("--policy", default="", help=f"ONNX policy (default {DEFAULT_POLICY})")
    p.add_argument("--fence", default="", help="fence file (default: built-in 50 m square)")
    p.add_argument("--out", default="demo_out", help="folder for logs and plots (demo_out)")
    p.add_argument("--seed", type=int, default=0, help="person trajectory seed (0)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    p.add_argument("--target", choices=("follow_target", "detector"), default="follow_target",
                   help="person source of the drones: FOLLOW_TARGET (the SITL's true person) or "
                        "detector (each drone's rendered camera, ArUco, cooperative fusion; "
                        "figures then scored against the true person)")
    p.add_argument("--camera-rate", type=float, default=5.0,
                   help="--target detector: camera frames per simulated second (5)")
    p.add_argument("--side-markers", action="store_true",
                   help="--target detector: the person also wears shoulder markers (3, 4)")
    p.add_argument("--camera-port", type=int, default=8554,
                   help="--target detector: the SITL camera server's HTTP port (8554)")
    p.add_argument("--autopilot-sitl", choices=("px4", "ardupilot"), default=None,
                   help="fly the two drones on the real PX4 1.14 SIH or ArduCopter 4.7 SITL "
                        "of $AIRCAP_AUTOPILOTS (default ../shared/autopilots) instead of "
                        "aircap's emulation; the SITL world serves the person alone "
                        "(default --speed 1: two real autopilots, the world and two fly "
                        "processes share this machine's cores)")
    p.add_argument("--search-orbit", type=float, default=0.0, metavar="S",
                   help="--target detector: detector.search_orbit_s (0 = off): fly the "
                        "formation around the lost person's last point for up to S s")


class SimPerson:
    """The task model's walking actor, stepped to the clock's time (seeded)."""

    def __init__(self, clock, seed: int, dt_s: float = 0.02):
        import numpy as np

        from aircap.task.person import PersonBatch, PersonConfig

        self.clock = clock
        self.batch = PersonBatch(PersonConfig(), 1, np.random.default_rng(seed))
        self.dt = dt_s
        self.t = clock.now()

    def person(self):
        from aircap.core.messages import PersonEstimate

        now = self.clock.now()
        n = 0
        while self.t + self.dt <= now and n < 10_000:
            self.batch.step(self.dt)
            self.t += self.dt
            n += 1
        b = self.batch
        p, v = b.position[0], b.velocity[0]
        return PersonEstimate(now, (float(p[0]), float(p[1]), float(p[2])),
                              (float(v[0]), float(v[1]), float(v[2])), float(b.yaw[0]),
                              source="sim-truth")


def default_fence():
    from aircap.safety.fence import Geofence

    h = FENCE_HALF_M
    return Geofence(inclusion_polygons=(((-h, -h), (h, -h), (h, h), (-h, h)),), min_alt_m=0.0,
                    max_alt_m=15.0, name="demo default")


def metrics_from_logs(tables: list[dict], camera=None, seed: int = 0) -> dict:
    """Summary figures from aligned per-drone log dicts (task-model metric definitions)."""
    import numpy as np

    from aircap.core.camera import FIREFLY
    from aircap.task.mocap import MocapModelConfig, joint_error, multiview_estimate
    from aircap.task.person import skeleton_joints

    cam = camera or FIREFLY
    track = [{k: np.asarray(v) for k, v in d.items() if k != "obs"} for d in tables]
    # rows where every drone tracked, aligned on the tick index
    ticks = set(track[0]["tick"][track[0]["phase"] == "track"].tolist())
    for d in track[1:]:
        ticks &= set(d["tick"][d["phase"] == "track"].tolist())
    ticks = np.array(sorted(ticks))
    out = {"ticks": int(len(ticks))}
    if not len(ticks):
        return out
    idx = [np.searchsorted(d["tick"], ticks) for d in track]
    pos = np.stack([np.stack([d["pos_e_m"][i], d["pos_n_m"][i], d["pos_u_m"][i]], -1)
                    for d, i in zip(track, idx)], 1)  # (T, K, 3)
    yaw = np.stack([d["yaw_rad"][i] for d, i in zip(track, idx)], 1)
    d0, i0 = track[0], idx[0]
    pp = np.stack([d0["person_e_m"][i0], d0["person_n_m"][i0], d0["person_u_m"][i0]], -1)
    pv = np.stack([d0["person_vel_e_m_s"][i0], d0["person_vel_n_m_s"][i0]], -1)
    pyaw = d0["person_yaw_rad"][i0]
    speed = np.hypot(pv[:, 0], pv[:, 1])
    t = d0["t_s"][i0]
    joints = skeleton_joints(pp, pyaw, 2.0 * np.pi * 0.9 * t, speed, 1.75)  # (T, 14, 3)
    cam_pos, r_wc = cam.pose_world(pos, yaw)
    uv, depth = cam.project(joints[:, None], cam_pos, r_wc)  # (T, K, 14, 2)
    inimg = (depth > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < cam.width_px)
    inimg &= (uv[..., 1] >= 0) & (uv[..., 1] < cam.height_px)
    partly = inimg.any(-1)  # (T, K)
    cpe = np.full(partly.shape, np.nan)
    if partly.any():  # box centre of the visible joints, where any is visible
        uvv = np.where(inimg[..., None], uv, 0.0)
        n = np.maximum(inimg.sum(-1), 1)[..., None]
        c = uvv.sum(2) / n
        cpe = np.where(partly, np.hypot(c[..., 0] - cam.cx_px, c[..., 1] - cam.cy_px), np.nan)
    est, valid = multiview_estimate(MocapModelConfig(), cam, joints, cam_pos, r_wc, pyaw,
                                    np.random.default_rng(seed))
    mpe = joint_error(est, valid, joints)
    k = pos.shape[1]
    if k > 1:
        dd = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
        dd[:, np.arange(k), np.arange(k)] = np.inf
        min_sep = float(dd.min())
    else:
        min_sep = math.nan
    pdist = np.linalg.norm(pos[:, :, None, :] - joints[:, None], axis=-1).min()
    fence_d = np.concatenate([d["fence_distance_m"][i] for d, i in zip(track, idx)])
    fence_d = fence_d[np.isfinite(fence_d)]
    inter = sum(int(np.count_nonzero(d["interventions"] != "")) for d in track)
    missed = sum(int(np.clip(np.diff(d["tick"][d["phase"] == "track"]) - 1, 0, None).sum())
                 for d in track)  # ticks the loop could not make (a late, loaded machine)
    fs = sum(int(np.count_nonzero(d["failsafe"] != "none")) for d in track)
    out.update({
        "visible_any": float(partly.any(1).mean()),
        "visible_all": float(partly.all(1).mean()),
        "cpe_median_px": float(np.nanmedian(cpe)) if np.isfinite(cpe).any() else math.nan,
        "mpe_median_m": float(np.median(mpe)),
        "mpe_p90_m": float(np.percentile(mpe, 90)),
        "min_separation_m": min_sep,
        "min_person_distance_m": float(pdist),
        "min_fence_distance_m": float(fence_d.min()) if len(fence_d) else math.nan,
        "fence_breaches": int(np.count_nonzero(fence_d < 0)),
        "safety_interventions": inter,
        "failsafe_ticks": fs,
        "missed_ticks_logged": missed,
    })
    return out


def pick_policy(args, out: Path, warnings: list) -> tuple[str, int]:
    """(policy path, policy_team_size): 2.3, else 1.4 per drone, else a random test policy."""
    import aircap

    repo = Path(aircap.__file__).resolve().parent.parent

    def find(rel: str) -> Path | None:
        for p in (Path(rel), repo / rel):
            if p.exists():
                return p
        return None

    if args.policy:
        return args.policy, 0
    p = find(DEFAULT_POLICY)
    if p is not None:
        return str(p), 0
    bar = "!" * 78
    p = find("policies/1.4.onnx")
    if p is not None:
        msg = (f"WARNING: {DEFAULT_POLICY} not found: each drone flies the SINGLE-DRONE policy "
               f"{p.name} instead (no learned teamwork; the safety layer keeps them apart).")
        print(f"\n{bar}\n{msg}\n{bar}\n", file=sys.stderr)
        warnings.append(msg)
        return str(p), 1
    from aircap.core.contracts import ActionSpec, ObservationSpec
    from aircap.runtime.testing import make_test_policy

    msg = (f"WARNING: {DEFAULT_POLICY} not found: flying a RANDOM-WEIGHT TEST POLICY instead. "
           f"The figures below say nothing about the trained 2.3 policy.")
    print(f"\n{bar}\n{msg}\n{bar}\n", file=sys.stderr)
    warnings.append(msg)
    return str(make_test_policy(out / "fallback-test-policy.onnx", ObservationSpec(2),
                                ActionSpec(), hidden=(64, 64), variant="test-fallback")), 0


def _finish(summary: dict, args, logs: list[str], out: Path) -> dict:
    from aircap.flight.flightlog import read_log

    tables = [read_log(p).to_pydict() for p in logs if Path(p).exists()]
    if len(tables) == len(logs) and tables:
        summary.update(metrics_from_logs(tables, seed=args.seed))
    summary["logs"] = logs
    if not args.no_plots and tables:
        from aircap.flight.cmd_plot import plot_logs

        summary["plots"] = [str(p) for p in plot_logs(logs, out, args.fence or _default_fence_file())]
    return summary


def score_against_truth(tables: list[dict], truth) -> tuple[list[dict], dict]:
    """Flight-log tables with the person columns replaced by the true person (``truth``:
    (T, 7) rows of t, x, y, z, vx, vy, yaw), and the logged estimate's error against it."""
    import numpy as np

    h = np.asarray(truth, float)
    out, errs, lost = [], [], []
    for d in tables:
        t = np.asarray(d["t_s"], float)
        tr = np.stack([np.interp(t, h[:, 0], h[:, k]) for k in range(1, 6)], -1)
        yaw = h[np.clip(np.searchsorted(h[:, 0], t), 0, len(h) - 1), 6]
        trk = np.asarray(d["phase"]) == "track"
        est = np.stack([np.asarray(d["person_e_m"], float), np.asarray(d["person_n_m"], float)],
                       -1)
        e = np.hypot(*(est - tr[:, :2]).T)
        errs.append(e[trk & np.isfinite(e)])
        lost.append(round(float(np.mean(~np.isfinite(e[trk]))), 4) if trk.any() else math.nan)
        dd = dict(d)
        for k, col in (("person_e_m", 0), ("person_n_m", 1), ("person_u_m", 2),
                       ("person_vel_e_m_s", 3), ("person_vel_n_m_s", 4)):
            dd[k] = tr[:, col].tolist()
        dd["person_yaw_rad"] = yaw.tolist()
        out.append(dd)
    allerr = np.concatenate(errs) if errs else np.zeros(0)
    fig = {"lost_share": lost,
           "estimate_error_median_m": float(np.median(allerr)) if len(allerr) else math.nan,
           "estimate_error_p90_m": float(np.percentile(allerr, 90)) if len(allerr) else math.nan}
    return out, fig


def _finish_detector(summary: dict, args, logs: list[str], out: Path) -> dict:
    """Figures of a detector flight, scored against the camera server's true track."""
    import numpy as np

    from aircap.flight.flightlog import read_log

    summary["logs"] = logs
    tables = [read_log(p).to_pydict() for p in logs if Path(p).exists()]
    tp = out / "truth.npy"
    if len(tables) != len(logs) or not tables or not tp.exists():
        summary["warnings"].append("no flight logs or no truth file: no figures")
        return summary
    true_tables, fig = score_against_truth(tables, np.load(tp))
    summary.update(metrics_from_logs(true_tables, seed=args.seed))
    summary.update(fig)
    cs = out / "camera_server.out"
    if cs.exists():
        summary["camera_server"] = cs.read_text().strip().splitlines()[-1:]
    return summary


def _default_fence_file() -> str:
    import aircap

    p = Path(aircap.__file__).resolve().parent.parent / "docs" / "examples" / "fence.toml"
    return str(p) if p.exists() else ""


def _warm_compiled_kernels(warnings: list[str]) -> None:
    """Compile the safety filter's numba kernel once, here, before the fly processes start.

    In a fresh install numba has no cache yet: each ``aircap fly`` would compile it at
    start-up (~25 s on this 2-core VM), both at once and next to the SITL, and a drone
    that is already taking off meanwhile can miss its offboard timeout. Compiled here, the
    cache is on disk and each process loads it in about a second."""
    from aircap.safety.config import SafetyConfig
    from aircap.safety.filter import SafetyFilter

    try:
        filt = SafetyFilter(SafetyConfig(), None)
    except Exception as e:  # the fly processes report their own errors
        warnings.append(f"could not warm the safety filter: {e!r}")
        return
    if getattr(filt, "backend", "compiled") != "compiled":
        warnings.append("the safety filter runs its Python backend (numba unavailable)")


def _start_real_autopilots(kind: str, root: Path, out: Path, n: int, speed: float) -> list:
    """Start ``n`` real autopilot SITLs (aircap.sim_sitl.autopilots), drone i's home 4 i m
    east of the origin; PX4 instances 0..n-1 (API link 14540 + i), ArduCopter instances
    0..n-1 (SERIAL0 to 14550 + i, system id i + 1). Returns the handles (terminate())."""
    from aircap.sim_sitl import autopilots

    if kind == "px4":
        copy = out / "px4-sitl"
        if not (copy / "bin" / "px4").exists():
            autopilots.runnable_px4_copy(root, copy)
        root = copy
    lat, lon, alt = autopilots.HOME
    m_per_deg_lon = 111_320.0 * math.cos(math.radians(lat))
    handles = []
    for i in range(n):
        home = (lat, lon + 4.0 * i / m_per_deg_lon, alt)
        handles.append(autopilots.start(kind, root, out / f"{kind}-{i}", speed, i, home))
    return handles


def run_demo_sitl(args) -> dict:
    """The SITL path: world here, one `aircap fly` subprocess per drone."""
    import asyncio
    import contextlib
    import os
    import subprocess

    from aircap.sim_sitl.cmd_sitl import default_vehicles, serve
    from aircap.sim_sitl.world import SitlWorld, WorldConfig

    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    (out / "sock").mkdir(mode=0o700, exist_ok=True)
    warnings: list[str] = []
    policy, team = pick_policy(args, out, warnings)
    fence = args.fence or _default_fence_file()
    n = 2
    real = getattr(args, "autopilot_sitl", None)
    autopilot_root = None
    if real:
        from aircap.sim_sitl import autopilots

        autopilot_root = autopilots.autopilots_dir() / (
            autopilots.PX4_NAME if real == "px4" else autopilots.APM_NAME)
        if not autopilot_root.exists():
            msg = (f"--autopilot-sitl {real}: no real SITL at {autopilot_root} (set "
                   "AIRCAP_AUTOPILOTS to the folder holding px4-1.14.0-sih and "
                   "arducopter-4.7.0-dev)")
            print(f"aircap demo: {msg}", file=sys.stderr)
            return {"exit_code": 1, "error": msg, "warnings": warnings, "wall_s": 0.0,
                    "simulated_s": 0.0, "vehicles": f"real {real} SITL (not found)"}
    wc = WorldConfig(vehicles=() if real else default_vehicles(n, 0), dynamics="jsbsim",
                     person_seed=args.seed,
                     follow_target_addrs=tuple(("127.0.0.1", 14650 + i) for i in range(n)),
                     follow_target_on_vehicle_links=False)
    _warm_compiled_kernels(warnings)
    world = SitlWorld(wc)
    logs, cfgs = [], []
    for i in range(n):
        log = out / f"drone{i + 1}.parquet"
        for stale in (log, log.with_name(log.stem + ".events.parquet")):
            stale.unlink(missing_ok=True)
        logs.append(str(log))
        peers = ", ".join(f'"127.0.0.1:{15000 + j}"' for j in range(n) if j != i)
        args_target = getattr(args, "target", "follow_target")
        detector_table = ""
        if args_target == "detector":
            detector_table = (f'\n[detector]\nkind = "aruco"\ncamera = "http://127.0.0.1:'
                              f'{args.camera_port}/cam/{i}"\nrate_hz = {args.camera_rate}\n'
                              # only for frames without a capture stamp (X-Timestamp)
                              f'frame_latency_s = 0.08\n'
                              f'search_orbit_s = {getattr(args, "search_orbit", 0.0)}\n')
        vehicle = real or "px4"
        port = (14550 if vehicle == "ardupilot" else 14540) + i
        text = f"""# written by aircap demo
[drone]
id = {i + 1}
vehicle = "{vehicle}"
url = "udpin://127.0.0.1:{port}"
log = "{log}"

[flight]
policy = "{Path(policy).resolve()}"
fence = "{Path(fence).resolve() if fence else ''}"
allow_no_fence = {"false" if fence else "true"}
altitude_m = 6.0
duration_s = {args.duration}
clock = "sim"
end = "land"
person_source = "{args_target}"
policy_team_size = {team}
control_socket = "{out / 'sock' / f'drone{i + 1}.sock'}"
takeoff_timeout_s = 60.0
person_timeout_s = 60.0
connect_timeout_s = 60.0
arm_timeout_s = 120.0
health_timeout_s = 120.0

[follow_target]
bind = "127.0.0.1:{14650 + i}"
{detector_table}
[swarm]
enabled = true
bind = "127.0.0.1:{15000 + i}"
peers = [{peers}]

[safety]
# The vehicle model comes from the airframe (aircap.safety.airframe). The demo's person
# walks up to the fence's edge, and the person keep-out outranks the fence: a drone cornered
# there backs out of it (on real PX4, 0.02 m, with the derived 0.5 m margin); 1.5 m leaves
# it room.
fence_margin_m = 1.5
"""
        p = out / f"drone{i + 1}.toml"
        p.write_text(text)
        cfgs.append(p)

    async def main():
        stop = asyncio.Event()
        bound = asyncio.Event()
        sim = asyncio.create_task(serve(world, speed=args.speed, stop=stop,
                                        ready=lambda _eps: bound.set()))
        await asyncio.wait([sim, asyncio.create_task(bound.wait())], timeout=30,
                           return_when=asyncio.FIRST_COMPLETED)
        if sim.done() or not bound.is_set():  # the SITL could not start (ports taken?)
            stop.set()
            exc = sim.exception() if sim.done() else TimeoutError("SITL did not bind in 30 s")
            raise RuntimeError(f"the SITL did not start: {exc}")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if real:
            started.extend(_start_real_autopilots(real, autopilot_root, out, n, args.speed))
        cams = None
        if getattr(args, "target", "follow_target") == "detector":
            (out / "truth.npy").unlink(missing_ok=True)
            cams = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "aircap.sim_sitl.camera_server", "--drones", str(n),
                "--rate", str(args.camera_rate), "--port", str(args.camera_port),
                "--truth", str(out / "truth.npy"), "--stats",
                *(["--side-markers"] if getattr(args, "side_markers", False) else []),
                stdout=open(out / "camera_server.out", "wb"), stderr=subprocess.STDOUT, env=env)
        procs = [await asyncio.create_subprocess_exec(
            sys.executable, "-m", "aircap", "fly", "--config", str(c),
            stdout=open(out / f"drone{i + 1}.out", "wb"), stderr=subprocess.STDOUT, env=env)
            for i, c in enumerate(cfgs)]
        codes = []
        deadline = time.monotonic() + args.timeout
        try:
            for p in procs:
                while p.returncode is None and time.monotonic() < deadline and not sim.done():
                    # The 1 s timeout is the poll period, not an error: the loop re-checks the
                    # deadline and the simulator between waits.
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(p.wait(), 1.0)
                if p.returncode is None:
                    p.terminate()  # SIGTERM: the app lands and exits
                    try:
                        await asyncio.wait_for(p.wait(), 30)
                    except TimeoutError:
                        p.kill()
                        await p.wait()
                codes.append(p.returncode)
        finally:
            for p in procs:
                if p.returncode is None:
                    p.kill()
            if cams is not None and cams.returncode is None:
                cams.terminate()  # SIGTERM: writes the truth file, prints its figures
                try:
                    await asyncio.wait_for(cams.wait(), 20)
                except TimeoutError:
                    cams.kill()
                    await cams.wait()
            for a in started:
                a.terminate()
            stop.set()
            stats = await sim
        return codes, stats

    started: list = []

    t0 = time.monotonic()
    try:
        codes, stats = asyncio.run(main())
    except (RuntimeError, OSError) as e:
        for a in started:
            a.terminate()
        print(f"aircap demo: {e}", file=sys.stderr)
        return {"exit_code": 1, "error": str(e), "warnings": warnings, "wall_s": 0.0,
                "simulated_s": 0.0, "vehicles": "SITL (failed to start)"}
    wall = time.monotonic() - t0
    summary = {"exit_code": max(codes, key=abs) if codes else 1, "exit_codes": codes,
               "simulated_s": args.duration, "sim_world_s": round(stats["sim_s"], 2),
               "wall_s": round(wall, 2), "speed": args.speed,
               "vehicles": (f"real {real} SITL x2 ({autopilot_root.name}), aircap's person"
                            if real else
                            "SITL: 2 JSBSim multirotors behind PX4-like MAVLink (MAVSDK 4)"),
               "policy": policy, "fence": fence, "warnings": warnings,
               "fly_output": [str(out / f"drone{i + 1}.out") for i in range(n)]}
    if getattr(args, "target", "follow_target") == "detector":
        summary["target"] = "detector"
        summary = _finish_detector(summary, args, logs, out)
    else:
        summary = _finish(summary, args, logs, out)
    events = []
    from aircap.flight.flightlog import read_events

    for lg in logs:
        ev = read_events(lg) if Path(lg).exists() else None
        if ev is not None:
            d = ev.to_pydict()
            events += [f"{Path(lg).stem} t={t:.1f} {k} {x}" for t, k, x in
                       zip(d["t_s"], d["kind"], d["detail"])
                       if k.startswith(("failsafe", "link", "preflight", "takeoff_refused"))]
    summary["events"] = events[:20]
    return summary


def run_demo(args) -> dict:
    import asyncio

    import numpy as np

    from aircap.flight.app import FlightApp
    from aircap.flight.clock import ScaledClock
    from aircap.flight.config import AppConfig, DroneConfig, FlightConfig, SwarmConfig

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    warnings: list[str] = []
    policy, team = pick_policy(args, out, warnings)
    fence_file = args.fence or _default_fence_file()
    if fence_file:
        from aircap.safety.fence_io import load_fence

        fence = load_fence(fence_file)
    else:
        fence = default_fence()
    starts = ((8.0, 0.0, 0.0), (-8.0, 0.0, 0.0))
    drones = tuple(DroneConfig(i + 1, "kinematic", start_enu_m=s,
                               start_yaw_rad=math.pi if i == 0 else 0.0,
                               log=str(out / f"drone{i + 1}.parquet"))
                   for i, s in enumerate(starts))
    cfg = AppConfig(
        drones=drones,
        flight=FlightConfig(policy=policy, duration_s=args.duration, clock="sim",
                            log_dir=str(out), person_source="none", require_person=False,
                            altitude_m=6.0, control_socket=str(out / "sock" / "policy.sock"),
                            takeoff_timeout_s=60.0, policy_team_size=team),
        swarm=SwarmConfig(enabled=True, bind="127.0.0.1:15500"),
        source="aircap demo")
    clock = ScaledClock(args.speed, max_gap_s=0.02)
    person = SimPerson(clock, args.seed)
    lines = []
    app = FlightApp(cfg, clock=clock, fence=fence, person_source=person,
                    say=lambda s: lines.append(s))
    t0 = time.monotonic()
    code = asyncio.run(app.run())
    wall = time.monotonic() - t0
    late = np.asarray(app.tick_late) if app.tick_late else np.zeros(1)
    summary = {
        "exit_code": code,
        "simulated_s": args.duration,
        "wall_s": round(wall, 2),
        "speed": args.speed,
        "vehicles": "kinematic (in-process task-model dynamics)",
        "policy": policy,
        "policy_sha256": getattr(app.runtime.active, "sha256", "") if app.runtime else "",
        "tick_late_p99_ms_sim": float(np.percentile(late, 99) * 1e3),
        "missed_ticks": app.missed_ticks,
        "clock_stalls": clock.stalls,
        "warnings": warnings,
    }
    summary = _finish(summary, args, [d.log for d in drones], out)
    summary["events"] = [s for s in lines if "failsafe" in s or "REFUSED" in s][:20]
    return summary


def _run_inprocess_detector(args) -> dict:
    from aircap.flight.detector_proof import fly

    s = fly("detector", duration_s=args.duration, speed=args.speed, seed=args.seed,
            out=Path(args.out), camera_rate_hz=args.camera_rate, policy=args.policy,
            side_markers=args.side_markers)
    s.setdefault("vehicles", "kinematic (in-process), rendered cameras + ArUco")
    return s


def _defaults(args) -> None:
    """Fill --speed and --timeout when not given (see add_arguments)."""
    if args.speed is None:
        sitl_detector = getattr(args, "target", "") == "detector" and not args.inprocess
        real = getattr(args, "autopilot_sitl", None) and not args.inprocess
        args.speed = 0.5 if sitl_detector else (1.0 if real else 2.0)
    if not (math.isfinite(args.speed) and args.speed > 0):
        raise SystemExit(f"aircap demo: --speed must be > 0, got {args.speed!r}")
    if args.timeout is None:
        args.timeout = max(170.0, 1.5 * args.duration / args.speed + 60.0)


def run(args) -> int:
    _defaults(args)
    if args.inprocess and getattr(args, "target", "") == "detector":
        s = _run_inprocess_detector(args)
    else:
        s = run_demo(args) if args.inprocess else run_demo_sitl(args)
    if args.json:
        print(json.dumps(s, default=float))
    else:
        print(f"aircap demo: {s['simulated_s']:g} s simulated in {s['wall_s']:g} s wall "
              f"({s['vehicles']}), exit code {s['exit_code']}")
        for w in s["warnings"]:
            print(w)
        keys = ("visible_any", "visible_all", "cpe_median_px", "mpe_median_m", "mpe_p90_m",
                "estimate_error_median_m", "estimate_error_p90_m", "lost_share",
                "min_separation_m", "min_person_distance_m", "min_fence_distance_m",
                "fence_breaches", "safety_interventions", "failsafe_ticks",
                "missed_ticks_logged")
        for k in keys:
            v = s.get(k, math.nan)
            print(f"  {k:24s} {v:.3f}" if isinstance(v, float) else f"  {k:24s} {v}")
        for p in s.get("plots", []):
            print(f"  plot: {p}")
    return 0 if s["exit_code"] == 0 else int(s["exit_code"])
