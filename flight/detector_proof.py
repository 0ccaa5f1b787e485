"""Detector vs mocap: the same 2.3 flight flown on camera detections and on the true person.

    python -m aircap.flight.detector_proof --duration 120 --speed 1
    aircap demo --inprocess --target detector          (the detector half only)

Two drones (kinematic vehicles: the task model's dynamics, in this process) fly the shipped
2.3 policy around the task model's walking person (same seed) twice:

- ``mocap``: the loop gets the true person (what FOLLOW_TARGET / mocap give);
- ``detector``: each drone's camera view is rendered (:class:`~aircap.sim_sitl.
  camera_render.CameraRenderer`: shaded body, ArUco markers id 1 chest / id 2 back, the
  vehicle's camera model, full-size frames), read at ``--camera-rate`` by
  :class:`~aircap.flight.detector_source.DetectorPersonSource` (ArUco, pose history,
  PersonTracker per drone, measurements shared between the two drones), and the loop
  gets each drone's own estimate; lost -> the failsafe holds and searches.

Figures (task-model definitions of :func:`aircap.flight.cmd_demo.metrics_from_logs`,
always against the TRUE person): ``visible_any`` (share of ticks the person is in at least
one camera), MPE model (median / p90), and for the detector run the estimate's position
error (horizontal, m, median / p90) and the share of ticks with no estimate (lost).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np


class TruthPerson:
    """The task model's walker (seeded), stepped to the clock; keeps its history."""

    def __init__(self, clock, seed: int, dt_s: float = 0.02):
        from aircap.task.person import PersonBatch, PersonConfig

        self.clock = clock
        self.batch = PersonBatch(PersonConfig(), 1, np.random.default_rng(seed))
        self.dt = dt_s
        self.t = clock.now()
        self.history: list[tuple] = []  # (t, x, y, z, vx, vy, yaw)

    def advance(self, now: float) -> None:
        n = 0
        while self.t + self.dt <= now and n < 10_000:
            self.batch.step(self.dt)
            self.t += self.dt
            n += 1
            b = self.batch
            if len(self.history) < 1_000_000:
                self.history.append((self.t, *b.position[0], *b.velocity[0, :2], float(b.yaw[0])))

    def person(self):
        from aircap.core.messages import PersonEstimate

        now = self.clock.now()
        self.advance(now)
        b = self.batch
        p, v = b.position[0], b.velocity[0]
        return PersonEstimate(now, tuple(float(x) for x in p), tuple(float(x) for x in v),
                              float(b.yaw[0]), source="sim-truth")

    def joints(self) -> tuple[np.ndarray, float]:
        self.advance(self.clock.now())
        return self.batch.joints()[0].copy(), float(self.batch.yaw[0])

    def truth_at(self, t) -> np.ndarray:
        """(T, 6): x, y, z, vx, vy, yaw at times t (interpolated; yaw nearest)."""
        h = np.asarray(self.history)
        t = np.asarray(t, float)
        out = np.stack([np.interp(t, h[:, 0], h[:, k]) for k in range(1, 6)], -1)
        idx = np.clip(np.searchsorted(h[:, 0], t), 0, len(h) - 1)
        return np.concatenate([out, h[idx, 6:7]], -1)


def render_grabber(renderer, truth: TruthPerson, link):
    """A grabber for DetectorPersonSource: snapshot of the truth and the drone pose on the
    loop thread, rendering deferred to the worker thread (a callable frame)."""

    def grab(_now):
        s = link.state()
        if s is None:
            return None
        joints, yaw = truth.joints()
        pos, dyaw = np.asarray(s.position_enu_m), s.yaw_rad
        return lambda: renderer.render(pos, dyaw, joints, yaw, s.roll_rad, s.pitch_rad)

    return grab


def fly(target: str, *, duration_s: float, speed: float, seed: int, out: Path,
        camera_rate_hz: float = 5.0, policy: str = "", say=None,
        swarm_port: int = 15520, side_markers: bool = False) -> dict:
    """One in-process flight; returns the summary (figures against the true person)."""
    import asyncio

    from aircap.flight.app import FlightApp
    from aircap.flight.clock import ScaledClock
    from aircap.flight.cmd_demo import _default_fence_file, metrics_from_logs, pick_policy
    from aircap.flight.config import AppConfig, DroneConfig, FlightConfig, SwarmConfig
    from aircap.flight.detector_source import DetectorConfig, DetectorPersonSource
    from aircap.flight.flightlog import read_log
    from aircap.flight.links import KinematicLink
    from aircap.safety.fence_io import load_fence

    out.mkdir(parents=True, exist_ok=True)
    warnings: list[str] = []

    class _A:
        pass

    a = _A()
    a.policy = policy
    pol, team = pick_policy(a, out, warnings)
    fence = load_fence(_default_fence_file())
    starts = ((8.0, 0.0, 0.0), (-8.0, 0.0, 0.0))
    drones = tuple(DroneConfig(i + 1, "kinematic", start_enu_m=s,
                               start_yaw_rad=math.pi if i == 0 else 0.0,
                               log=str(out / f"{target}-drone{i + 1}.parquet"))
                   for i, s in enumerate(starts))
    det_cfg = DetectorConfig(camera="render://{index}", rate_hz=camera_rate_hz,
                             frame_latency_s=0.0, pointing_std_rad=0.0)  # exact poses
    cfg = AppConfig(
        drones=drones,
        flight=FlightConfig(policy=pol, duration_s=duration_s, clock="sim", log_dir=str(out),
                            person_source="detector" if target == "detector" else "none",
                            require_person=False, altitude_m=6.0,
                            control_socket=str(out / f"{target}.sock"),
                            takeoff_timeout_s=60.0, policy_team_size=team),
        swarm=SwarmConfig(enabled=True, bind=f"127.0.0.1:{swarm_port}"),
        detector=det_cfg, source=f"detector_proof {target}")
    clock = ScaledClock(speed, max_gap_s=0.05)
    truth = TruthPerson(clock, seed)
    links = {d.id: KinematicLink(d.id, clock, d.start_enu_m, d.start_yaw_rad) for d in drones}
    src = truth
    if target == "detector":
        from aircap.sim_sitl.camera_render import CameraRenderer, RenderConfig

        rc = RenderConfig(left_marker_id=3, right_marker_id=4) if side_markers else RenderConfig()
        grabbers = {d.id: render_grabber(CameraRenderer(det_cfg.camera_config, rc), truth,
                                         links[d.id]) for d in drones}
        src = DetectorPersonSource(det_cfg, [d.id for d in drones], clock, grabbers=grabbers)
    lines: list[str] = []
    app = FlightApp(cfg, clock=clock, fence=fence, links=links, person_source=src,
                    say=say or lines.append)
    t0 = time.monotonic()
    code = asyncio.run(app.run())
    wall = time.monotonic() - t0
    if not all(Path(d.log).exists() for d in drones):
        return {"target": target, "exit_code": code, "warnings": warnings,
                "events": [s for s in lines if "REFUSED" in s or "failsafe" in s][:10]}
    tables = [read_log(d.log).to_pydict() for d in drones]
    np.save(out / f"{target}-truth.npy", np.asarray(truth.history))  # t, x, y, z, vx, vy, yaw
    summary = {"target": target, "exit_code": code, "simulated_s": duration_s,
               "wall_s": round(wall, 1), "speed": speed, "policy": pol, "warnings": warnings,
               "missed_ticks": app.missed_ticks}
    # Estimate error and lost share, per drone, over the tracking ticks.
    errs, lost = [], []
    true_tables = []
    for d in tables:
        trk = np.asarray(d["phase"]) == "track"
        t = np.asarray(d["t_s"], float)
        tr = truth.truth_at(t)
        est = np.stack([np.asarray(d["person_e_m"], float), np.asarray(d["person_n_m"], float)],
                       -1)
        e = np.hypot(*(est - tr[:, :2]).T)
        errs.append(e[trk & np.isfinite(e)])
        lost.append(float(np.mean(~np.isfinite(e[trk]))) if trk.any() else math.nan)
        dd = dict(d)  # the metrics against the true person
        for k, col in (("person_e_m", 0), ("person_n_m", 1), ("person_u_m", 2),
                       ("person_vel_e_m_s", 3), ("person_vel_n_m_s", 4), ("person_yaw_rad", 5)):
            dd[k] = tr[:, col].tolist()
        true_tables.append(dd)
    summary.update(metrics_from_logs(true_tables, seed=seed))
    allerr = np.concatenate(errs) if errs else np.zeros(0)
    if target == "detector":
        summary["estimate_error_median_m"] = float(np.median(allerr)) if len(allerr) else math.nan
        summary["estimate_error_p90_m"] = (float(np.percentile(allerr, 90)) if len(allerr)
                                           else math.nan)
        summary["lost_share"] = [round(x, 4) for x in lost]
        summary["detector_counters"] = src.counters()
        summary["shared_local"] = src.shared_local
    summary["events"] = [s for s in lines if "failsafe" in s or "REFUSED" in s][:10]
    return summary


KEYS = ("visible_any", "visible_all", "mpe_median_m", "mpe_p90_m", "estimate_error_median_m",
        "estimate_error_p90_m", "lost_share", "min_separation_m", "min_person_distance_m",
        "fence_breaches", "failsafe_ticks", "missed_ticks", "wall_s", "exit_code")


def print_table(results: list[dict]) -> None:
    print(f"{'figure':28s}" + "".join(f"{r['target']:>18s}" for r in results))
    for k in KEYS:
        row = f"{k:28s}"
        for r in results:
            v = r.get(k, "-")
            row += f"{v:>18.3f}" if isinstance(v, float) else f"{v!s:>18s}"
        print(row)


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m aircap.flight.detector_proof",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=120.0, help="simulated s per flight")
    p.add_argument("--speed", type=float, default=1.0, help="simulated s per wall s")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--camera-rate", type=float, default=5.0, help="frames/s per drone")
    p.add_argument("--targets", default="mocap,detector")
    p.add_argument("--out", default="demo_out/detector_proof")
    p.add_argument("--json", action="store_true")
    p.add_argument("--side-markers", action="store_true",
                   help="the person also wears shoulder markers (ids 3 left, 4 right)")
    a = p.parse_args(argv)
    import cv2

    cv2.setNumThreads(1)  # a shared 2-core box: OpenCV's own pool only adds contention
    res = [fly(t, duration_s=a.duration, speed=a.speed, seed=a.seed, out=Path(a.out),
               camera_rate_hz=a.camera_rate, side_markers=a.side_markers)
           for t in a.targets.split(",")]
    if a.json:
        print(json.dumps(res, default=float))
    else:
        print_table(res)
        for r in res:
            for w in r["warnings"] + r["events"]:
                print(f"  [{r['target']}] {w}")
    return 0 if all(r["exit_code"] == 0 for r in res) else 1


if __name__ == "__main__":
    sys.exit(main())
