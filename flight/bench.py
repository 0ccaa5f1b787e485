"""`aircap bench fly [--json]`: flight-loop period jitter and CPU per drone.

One process flies 1 and then 10 drones at 10 Hz on the monotonic clock (real time) through
the full app: policy runtime, safety filter, failsafe machine, swarm channel over loopback
UDP, flight logs. Jitter is each tick's lateness against its schedule (t0 + k T); CPU is
the process's CPU time over the tracking phase divided by wall time and by drones (it
includes the in-process vehicles, so it is an upper bound of the app's own cost).

Vehicles: ``--vehicles sitl`` (default) flies PX4-like SITL vehicles (kinematic physics, so
the simulator stays cheap) run by an ``aircap sitl`` subprocess at real time, through one
MAVSDK instance per drone; the CPU figure is then this process's only (MAVSDK's C++ threads
included). ``--vehicles kinematic`` flies in-process vehicles. The figure to compare with
the 5 ms target is p99 jitter with 10 drones; an empty asyncio loop at the same rate is
measured too, as the machine's own baseline, and the load average is reported: on a
shared machine compare the cases with that baseline and with the tick's own work time
(``tick_work_*`` wall time, ``tick_cpu_*`` the loop thread's CPU time in the tick: what the
app costs, whatever the machine's load), not only with the 5 ms.

Per case: ``jitter_*`` is the tick's wake-up lateness; ``tick_out_*`` the lateness of the
moment the commands are handed to the links (wake-up lateness + tick work);
``setpoint_latency_*`` (MAVSDK only) from each drone's ``set_command`` in the tick to the
setpoint call's return on its link's sender thread (the senders are woken once the tick is
done, so this includes the rest of the tick); ``gc_max_pause_ms`` the longest collector pause while tracking.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from pathlib import Path


def add_arguments(p) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--duration", type=float, default=10.0, help="tracking seconds per case")
    p.add_argument("--drones", default="1,10", help="comma-separated drone counts (1,10)")
    p.add_argument("--rate", type=float, default=10.0, help="policy rate (Hz)")
    p.add_argument("--vehicles", choices=("sitl", "kinematic"), default="sitl",
                   help="sitl: PX4-like SITL vehicles (kinematic physics) in an `aircap sitl` "
                        "subprocess, flown through MAVSDK; kinematic: in-process vehicles")


def bench_case(n: int, duration_s: float, rate_hz: float, workdir: Path,
               vehicles: str = "kinematic") -> dict:
    import asyncio

    import numpy as np

    from aircap.core.contracts import ObservationSpec
    from aircap.core.messages import PersonEstimate
    from aircap.flight.app import FlightApp
    from aircap.flight.clock import MonotonicClock
    from aircap.flight.config import AppConfig, DroneConfig, FlightConfig, SwarmConfig
    from aircap.runtime.testing import make_test_policy
    from aircap.safety.fence import Geofence

    pol = make_test_policy(workdir / f"bench{n}.onnx", ObservationSpec(n), hidden=(256, 256))
    clock = MonotonicClock()

    class Person:
        def person(self):
            return PersonEstimate(clock.now(), (0.0, 0.0, 1.0))

    ring = [(12.0 * math.cos(2 * math.pi * i / n), 12.0 * math.sin(2 * math.pi * i / n), 0.0)
            for i in range(n)]
    if vehicles == "sitl":
        drones = tuple(DroneConfig(i + 1, "px4", url=f"udpin://127.0.0.1:{14540 + i}",
                                   log=str(workdir / f"n{n}_d{i + 1}.parquet"))
                       for i in range(n))
    else:
        drones = tuple(DroneConfig(i + 1, "kinematic", start_enu_m=ring[i],
                                   log=str(workdir / f"n{n}_d{i + 1}.parquet"))
                       for i in range(n))
    cfg = AppConfig(drones=drones, flight=FlightConfig(
        policy=str(pol), duration_s=duration_s, rate_hz=rate_hz, person_source="none",
        require_person=False, log_dir=str(workdir), takeoff_timeout_s=60.0,
        connect_timeout_s=60.0, health_timeout_s=60.0,
        control_socket=str(workdir / "s" / f"n{n}.sock"), upload_fence=False),
        swarm=SwarmConfig(enabled=n > 1, bind=f"127.0.0.1:{17000 + 20 * n}"))
    fence = Geofence(inclusion_polygons=(((-40, -40), (40, -40), (40, 40), (-40, 40)),),
                     max_alt_m=20.0)
    # (the SITL's default vehicles stand on an 8 m circle; the fence is not uploaded here)
    said: list[str] = []  # kept for the result: why a case did not fly, if it did not

    def say(msg: str) -> None:
        if len(said) < 1000:
            said.append(msg)

    app = FlightApp(cfg, clock=clock, fence=fence, person_source=Person(), say=say)
    marks = {}
    sitl = None
    if vehicles == "sitl":
        import subprocess
        import sys

        sitl = subprocess.Popen([sys.executable, "-m", "aircap", "sitl", "--vehicles", str(n),
                                 "--speed", "1", "--dynamics", "kinematic"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    async def main():
        task = asyncio.create_task(app.run())
        while not (app.drones and all(d.phase == "track" for d in app.drones)):
            if task.done():
                break
            await asyncio.sleep(0.01)
        marks["cpu0"], marks["wall0"] = time.process_time(), time.monotonic()
        code = await task
        marks["cpu1"], marks["wall1"] = time.process_time(), time.monotonic()
        return code

    try:
        code = asyncio.run(main())
    finally:
        if sitl is not None:
            sitl.terminate()
            try:
                sitl.wait(10)
            except Exception:  # noqa: BLE001 - subprocess.TimeoutExpired
                sitl.kill()
    warm = max(1, int(rate_hz))  # the first second warms caches and lazy imports: left out
    cpu_tick = np.asarray(app.tick_cpu[warm:]) * 1e3
    late = np.asarray(app.tick_late[warm:]) * 1e3
    work = np.asarray(app.tick_wall[warm:]) * 1e3
    out_late = np.asarray([a + b for a, b in zip(late, work)])
    sends = np.asarray([x for d in app.drones for x in getattr(d.link, "send_latency_s", ())
                        ]) * 1e3

    def pct(a, q):
        return float(np.percentile(a, q)) if len(a) else math.nan
    wall = marks["wall1"] - marks["wall0"]
    cpu = marks["cpu1"] - marks["cpu0"]
    return {
        "drones": n, "rate_hz": rate_hz, "exit_code": code, "ticks": int(len(late)),
        "missed_ticks": app.missed_ticks,
        "jitter_p50_ms": float(np.percentile(late, 50)) if len(late) else math.nan,
        "jitter_p99_ms": float(np.percentile(late, 99)) if len(late) else math.nan,
        "jitter_max_ms": float(late.max()) if len(late) else math.nan,
        "tick_work_p50_ms": pct(work, 50), "tick_work_p99_ms": pct(work, 99),
        "tick_cpu_p50_ms": pct(cpu_tick, 50), "tick_cpu_p99_ms": pct(cpu_tick, 99),
        "tick_out_p50_ms": pct(out_late, 50), "tick_out_p99_ms": pct(out_late, 99),
        "setpoint_latency_p50_ms": pct(sends, 50), "setpoint_latency_p99_ms": pct(sends, 99),
        "setpoint_timeouts": int(sum(getattr(d.link, "setpoint_timeouts", 0) for d in app.drones)),
        "gc_max_pause_ms": 1e3 * max(app.gc_pauses, default=0.0),
        "cpu_per_drone_pct": 100.0 * cpu / max(wall, 1e-9) / n,
        "problems": [m for m in said if any(w in m for w in (
            "REFUSED", "WATCHDOG", "failsafe", "link_lost", "failed"))][:5],
        "vehicles": ("PX4-like SITL (kinematic physics, separate process) via MAVSDK 4"
                     if vehicles == "sitl" else "kinematic (in-process)"),
    }


def baseline_jitter(duration_s: float, rate_hz: float) -> dict:
    """An empty asyncio loop at the same rate: what this machine's scheduler alone gives."""
    import asyncio

    import numpy as np

    async def main():
        period, late = 1.0 / rate_hz, []
        t0 = time.monotonic()
        for k in range(1, int(duration_s * rate_hz) + 1):
            dt = t0 + k * period - time.monotonic()
            if dt > 0:
                await asyncio.sleep(dt)
            late.append(time.monotonic() - (t0 + k * period))
        return np.asarray(late) * 1e3

    late = asyncio.run(main())
    return {"drones": 0, "case": "empty asyncio loop", "jitter_p50_ms": float(np.percentile(late, 50)),
            "jitter_p99_ms": float(np.percentile(late, 99)), "jitter_max_ms": float(late.max())}


def run(args) -> int:
    counts = [int(x) for x in str(args.drones).split(",") if x.strip()]
    results = []
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="aircap-bench-fly-") as d:
        for n in counts:
            results.append(bench_case(n, args.duration, args.rate, Path(d), args.vehicles))
    base = baseline_jitter(min(args.duration, 5.0), args.rate)
    load1 = os.getloadavg()
    out = {"bench": "fly", "cases": results, "baseline": base,
           "loadavg_1min": [round(load0[0], 2), round(load1[0], 2)], "cpus": os.cpu_count(),
           "note": "machine shared with other jobs; figures vary with load"}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"load average (1 min) {load0[0]:.2f} at start, {load1[0]:.2f} at end, "
              f"{os.cpu_count()} CPUs")
        print(f"baseline (empty asyncio loop): jitter p50 {base['jitter_p50_ms']:.2f} ms, "
              f"p99 {base['jitter_p99_ms']:.2f} ms, max {base['jitter_max_ms']:.2f} ms")
        for r in results:
            print(f"{r['drones']:3d} drones @ {r['rate_hz']:g} Hz: jitter p50 "
                  f"{r['jitter_p50_ms']:.2f} ms, p99 {r['jitter_p99_ms']:.2f} ms, max "
                  f"{r['jitter_max_ms']:.2f} ms; tick work p50 {r['tick_work_p50_ms']:.2f} / "
                  f"p99 {r['tick_work_p99_ms']:.2f} ms; commands out p99 "
                  f"{r['tick_out_p99_ms']:.2f} ms; tick CPU p50 {r['tick_cpu_p50_ms']:.2f} / p99 "
                  f"{r['tick_cpu_p99_ms']:.2f} ms; setpoint latency p99 "
                  f"{r['setpoint_latency_p99_ms']:.2f} ms; GC max {r['gc_max_pause_ms']:.1f} ms; "
                  f"CPU/drone {r['cpu_per_drone_pct']:.1f} %; missed {r['missed_ticks']}; "
                  f"exit {r['exit_code']}" + (f" ({r['problems'][0]})" if r["problems"] else ""))
    return 0 if all(r["exit_code"] == 0 for r in results) else 1
