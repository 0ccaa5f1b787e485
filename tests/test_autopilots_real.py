"""Real autopilots in the loop (issue 16): `aircap fly` (FlightApp in process, MAVSDK) flies
the shipped policy 1.4 for 60 s of simulated time on real PX4 1.14 (SIH) and on real
ArduCopter 4.7 SITL from ``$AIRCAP_AUTOPILOTS`` (default ``../shared/autopilots``; skipped
with the reason where they are missing), started right after the autopilot boots: the arm is
retried until the autopilot accepts it, it takes off, tracks a walking person, lands, exit 0;
and the fence read back from the autopilot with the MAVLink mission protocol is aircap's,
exclusion circle included.

Each flight runs inside its own network namespace (``unshare -rn``: a private loopback, so
no port clashes with the rest of the suite), as this file run as a script; the two run side
by side. Speed-ups: PX4_SIM_SPEED_FACTOR=2 (lockstep), AP_SPEEDUP=3; the app's clock follows
the vehicle's time stamps (clock = "sim"), so 60 s is simulated time.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
AUTOPILOTS = Path(os.environ.get("AIRCAP_AUTOPILOTS", REPO.parent / "shared" / "autopilots"))
PX4_DIR = AUTOPILOTS / "px4-1.14.0-sih"
APM_DIR = AUTOPILOTS / "arducopter-4.7.0-dev"
HOME = (47.397742, 8.545594, 488.0)  # aircap's default origin; both autopilots start there
FLY_S = 60.0
WALL_LIMIT_S = 240


class WalkingPerson:
    """A person walking a circle of ``radius`` m about ``center`` at ``speed`` m/s, on the
    app's clock (simulated time); ``person()`` as the app's person sources."""

    def __init__(self, clock, center=(8.0, 0.0), radius=4.0, speed=0.8):
        self.clock, self.center, self.radius, self.speed = clock, center, radius, speed

    def position(self, t: float):
        a = self.speed / self.radius * t
        return (self.center[0] + self.radius * math.cos(a),
                self.center[1] + self.radius * math.sin(a), 1.0)

    def person(self):
        from aircap.core.messages import PersonEstimate

        t = self.clock.now()
        if not math.isfinite(t):
            return None
        a = self.speed / self.radius * t
        vel = (-self.speed * math.sin(a), self.speed * math.cos(a), 0.0)
        return PersonEstimate(t, self.position(t), vel, math.atan2(vel[1], vel[0]))


def _netns_ok() -> str:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip not found"
    r = subprocess.run(["unshare", "-rn", "sh", "-c", "ip link set lo up && echo ok"],
                       capture_output=True, text=True, timeout=10)
    return "" if r.stdout.strip() == "ok" else f"unshare -rn failed: {r.stderr.strip()[:200]}"


def _px4_copy(dst: Path) -> Path:
    """A runnable copy of the PX4 folder: its ``bin/px4-*`` module links may arrive as small
    text files holding the link target ("px4") where the folder was copied without links;
    they are made symlinks again (PX4's startup script runs the modules through them)."""
    shutil.copytree(PX4_DIR, dst, symlinks=True)
    for f in (dst / "bin").glob("px4-*"):
        if f.is_symlink() or f.suffix == ".sh":
            continue
        if f.stat().st_size < 64 and f.read_text(errors="replace").strip() == "px4":
            f.chmod(0o644)
            f.unlink()
            f.symlink_to("px4")
    for p in dst.rglob("*"):  # the copy of a read-only tree must be writable to clean up
        if not p.is_symlink():
            p.chmod(p.stat().st_mode | 0o200)
    return dst


def _start(kind: str, work: Path) -> int:
    env = dict(os.environ)
    if kind == "px4":
        root = _px4_copy(work / "px4")
        env["PX4_SIM_SPEED_FACTOR"] = "2"
        env["PX4_HOME_LAT"], env["PX4_HOME_LON"], env["PX4_HOME_ALT"] = map(str, HOME)
    else:
        # start.sh's command line plus SERIAL1 (a second link to read the fence back); this
        # process stays ArduPilot SITL's parent, as it needs
        run = work / "run"
        run.mkdir(parents=True, exist_ok=True)
        (run / "instance.parm").write_text("SYSID_THISMAV 1\n")
        log = open(run / "arducopter.log", "w")  # noqa: SIM115 - open for the child's life
        proc = subprocess.Popen(
            [str(APM_DIR / "arducopter"), "--model", "+", "--speedup", "3",
             "--home", f"{HOME[0]},{HOME[1]},{HOME[2]},0",
             "--defaults", f"{APM_DIR / 'copter.parm'},{run / 'instance.parm'}", "-I", "0",
             "-w", "--serial0", "udpclient:127.0.0.1:14550",
             "--serial1", "udpclient:127.0.0.1:14560"],
            cwd=run, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        return proc.pid
    r = subprocess.run(["bash", str(root / "start.sh"), str(work / "run")], env=env,
                       capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        raise RuntimeError(f"{kind} start.sh failed: {r.stdout}{r.stderr}")
    return int(r.stdout.split()[-1])


def _download_fence(url: str, timeout_s: float = 20.0) -> list[tuple]:
    """The fence items on the autopilot: (command, param1, lat, lon) by the mission protocol
    (MAV_MISSION_TYPE_FENCE), from a second MAVLink link (PX4's GCS port, ArduPilot's
    SERIAL1)."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    fence = mavutil.mavlink.MAV_MISSION_TYPE_FENCE
    c = mavutil.mavlink_connection(url, source_system=245, source_component=190)
    try:
        end = time.monotonic() + timeout_s
        hb = c.wait_heartbeat(timeout=timeout_s)
        assert hb is not None, "no heartbeat on the second link"
        items: list[tuple] = []
        count = None
        while time.monotonic() < end and (count is None or len(items) < count):
            if count is None:
                c.mav.mission_request_list_send(c.target_system, c.target_component, fence)
                m = c.recv_match(type="MISSION_COUNT", blocking=True, timeout=1.0)
                if m is not None and m.mission_type == fence:
                    count = m.count
                continue
            c.mav.mission_request_int_send(c.target_system, c.target_component, len(items),
                                           fence)
            m = c.recv_match(type=["MISSION_ITEM_INT", "MISSION_ITEM"], blocking=True,
                             timeout=1.0)
            if m is None or m.seq != len(items):
                continue
            scale = 1e-7 if m.get_type() == "MISSION_ITEM_INT" else 1.0
            items.append((m.command, m.param1, m.x * scale, m.y * scale))
        c.mav.mission_ack_send(c.target_system, c.target_component, 0, fence)
        assert count is not None and len(items) == count, (count, len(items))
        return items
    finally:
        c.close()


def _expected_fence_items() -> list[tuple]:
    from pymavlink.dialects.v20 import common as M

    from aircap.flight.mavsdk_link import geofence_data
    from aircap.safety.fence_io import load_fence

    data = geofence_data(load_fence(str(REPO / "docs/examples/fence.toml")), HOME)
    out = []
    for poly in data.polygons:
        inc = poly.fence_type.name == "INCLUSION"
        cmd = (M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION if inc
               else M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION)
        out += [(cmd, float(len(poly.points)), p.latitude_deg, p.longitude_deg)
                for p in poly.points]
    for c in data.circles:
        cmd = (M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION if c.fence_type.name == "INCLUSION"
               else M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION)
        out.append((cmd, c.radius, c.point.latitude_deg, c.point.longitude_deg))
    return out


def _fly(kind: str, work: Path) -> dict:
    """Inside the namespace: boot the autopilot, fly it at once, read its fence back.
    (PX4 disarms itself after landing and stays up; ArduPilot too: both are read after.)"""
    from aircap.flight.app import FlightApp
    from aircap.flight.clock import SimClock
    from aircap.flight.config import AppConfig, DroneConfig, FlightConfig
    from aircap.flight.flightlog import read_events, read_log

    work.mkdir(parents=True, exist_ok=True)
    t_boot = time.monotonic()
    pid = _start(kind, work)
    url = "udpin://127.0.0.1:14540" if kind == "px4" else "udpin://127.0.0.1:14550"
    out: dict = {"kind": kind}
    try:
        fl = FlightConfig(policy=str(REPO / "policies/1.4.onnx"),
                          fence=str(REPO / "docs/examples/fence.toml"), duration_s=FLY_S,
                          clock="sim", log_dir=str(work), altitude_m=6.0, origin_lla=HOME,
                          connect_timeout_s=30.0, health_timeout_s=60.0, arm_timeout_s=90.0,
                          takeoff_timeout_s=60.0, land_timeout_s=60.0)
        cfg = AppConfig(drones=(DroneConfig(1, kind, url=url, log=str(work / "d1.parquet")),),
                        flight=fl)
        clock = SimClock()
        person = WalkingPerson(clock)
        said: list[str] = []
        out["said"] = said
        app = FlightApp(cfg, clock=clock, person_source=person, say=said.append)
        code = asyncio.run(asyncio.wait_for(app.run(), WALL_LIMIT_S - 40))
        out.update(code=code, wall_s=time.monotonic() - t_boot)
        link = app.drones[0].link
        out["arm_refusals"] = getattr(link, "arm_refusals", None)
        ev = read_events(work / "d1.parquet").to_pydict()
        out["events"] = list(zip(ev["t_s"], ev["kind"], ev["detail"], strict=True))
        t = read_log(work / "d1.parquet").to_pydict()
        track = [i for i, ph in enumerate(t["phase"]) if ph == "track"] if "phase" in t else \
            list(range(len(t["t_s"])))
        d = sorted(math.hypot(t["pos_e_m"][i] - person.position(t["t_s"][i])[0],
                              t["pos_n_m"][i] - person.position(t["t_s"][i])[1]) for i in track)
        out["ticks"] = len(t["t_s"])
        out["track_ticks"] = len(track)
        out["track_s"] = (t["t_s"][track[-1]] - t["t_s"][track[0]]) if track else 0.0
        out["dist_median_m"] = d[len(d) // 2] if d else math.nan
        out["dist_min_m"] = d[0] if d else math.nan
        out["fence_distance_min_m"] = min(t["fence_distance_m"])
        gcs = "udpin:127.0.0.1:14550" if kind == "px4" else "udpin:127.0.0.1:14560"
        out["fence_items"] = _download_fence(gcs)
    except Exception as e:  # noqa: BLE001 - reported to the test with what was said
        import traceback

        out["error"] = repr(e)
        out["trace"] = traceback.format_exc()[-3000:]
    finally:
        os.kill(pid, 15)
        out["autopilot_log"] = "".join(
            (work / "run" / n).read_text(errors="replace")[-3000:]
            for n in ("px4.log", "arducopter.log") if (work / "run" / n).exists())
    return out


def _run_in_netns(kind: str, work: Path) -> subprocess.Popen:
    return subprocess.Popen(
        ["unshare", "-rn", "sh", "-c",
         f'ip link set lo up && exec "{sys.executable}" "{__file__}" fly {kind} "{work}"'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)


@pytest.mark.autopilot
@pytest.mark.sitl
def test_fly_real_px4_and_arducopter_right_after_boot(tmp_path):
    missing = [str(p) for p in (PX4_DIR / "bin" / "px4", APM_DIR / "arducopter")
               if not p.exists()]
    if missing:
        pytest.skip(f"real autopilot SITL not found: {missing} (set AIRCAP_AUTOPILOTS)")
    why = _netns_ok()
    if why:
        pytest.skip(f"no private network namespace for the real autopilots: {why}")
    procs = {k: _run_in_netns(k, tmp_path / k) for k in ("px4", "ardupilot")}
    results = {}
    for k, p in procs.items():
        try:
            text, _ = p.communicate(timeout=WALL_LIMIT_S)
        except subprocess.TimeoutExpired:
            p.kill()
            text, _ = p.communicate()
        lines = [ln for ln in text.splitlines() if ln.startswith("RESULT ")]
        assert lines, f"{k}: no result\n{text[-6000:]}"
        results[k] = json.loads(lines[-1][7:])
    expected = _expected_fence_items()
    for k, r in results.items():
        said = "\n".join(r.get("said", []))
        assert r.get("error") is None, (k, r.get("error"), said)
        assert r["code"] == 0, (k, said)
        kinds = [e[1] for e in r["events"]]
        for step in ("fence_uploaded", "arm", "takeoff", "tracking", "land", "landed"):
            assert step in kinds, (k, step, kinds)
        assert kinds.index("tracking") < kinds.index("land") < kinds.index("landed")
        assert r["arm_refusals"] >= 1, k  # started right after boot: refused, retried
        assert r["track_s"] >= 0.9 * FLY_S - 5.0, (k, r["track_s"])
        assert 2.0 < r["dist_median_m"] < 15.0, (k, r["dist_median_m"])  # it followed
        assert r["fence_distance_min_m"] > 0.0, k  # never left the fence
        got = r["fence_items"]
        assert len(got) == len(expected), (k, got)
        for (c1, p1, la1, lo1), (c2, p2, la2, lo2) in zip(got, expected, strict=True):
            assert c1 == c2 and p1 == pytest.approx(p2, abs=0.01), (k, got, expected)
            assert la1 == pytest.approx(la2, abs=2e-7) and lo1 == pytest.approx(lo2, abs=2e-7)
    print({k: {f: r[f] for f in ("wall_s", "arm_refusals", "track_s", "dist_median_m",
                                 "dist_min_m", "fence_distance_min_m")}
           for k, r in results.items()})


if __name__ == "__main__" and len(sys.argv) == 4 and sys.argv[1] == "fly":
    try:
        res = _fly(sys.argv[2], Path(sys.argv[3]))
    except Exception as e:  # noqa: BLE001 - reported to the test as the result
        import traceback

        res = {"error": repr(e), "trace": traceback.format_exc()[-3000:]}
    print("RESULT " + json.dumps(res, default=str), flush=True)
