"""Real autopilots in the loop (issue 16): `aircap fly` (FlightApp in process, MAVSDK) flies
the shipped policy 1.4 for 60 s of simulated time on real PX4 1.14 (SIH) and on real
ArduCopter 4.7 SITL from ``$AIRCAP_AUTOPILOTS`` (default ``../shared/autopilots``; skipped
with the reason where they are missing), started right after the autopilot boots: the arm is
retried until the autopilot accepts it, it takes off, tracks a walking person, lands, exit 0;
and the fence read back from the autopilot with the MAVLink mission protocol is aircap's,
exclusion circle included.

Each flight runs inside its own network namespace (``unshare -rn``: a private loopback, so
no port clashes with the rest of the suite), as this file run as a script; the autopilots
fly one after the other: run side by side with ArduCopter, PX4's SIH lost its simulated sensors
after take-off in about half the runs ("No valid data from Baro 0", blind land), at 2x and
at 1x alike; alone it flew every time. Speed-ups: PX4_SIM_SPEED_FACTOR=2, AP_SPEEDUP=5 (at 5x the
app's own latency shows in ArduCopter's identified response as ~0.2 s more delay); the
app's clock follows the vehicle's time stamps (clock = "sim"), so 60 s is simulated time.
The flight ends with ``end = "return"`` (RTL home, land, disarm). The second test kills the
app while its drone flies at the fence; the third runs one scripted MAVLink session against
real ArduCopter and aircap's emulation of it (parity).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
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
# PX4 keeps its instance lock and socket in /tmp (/tmp/px4_lock-N, /tmp/px4-sock-N), which a
# network namespace does not separate: a PX4 instance 0 of the user's (or a second test's)
# would take this one's commands. Instances of their own, then (API link 14540 + i).
PX4_INSTANCE = {"fly": 3, "kill": 4}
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


class LinePerson(WalkingPerson):
    """A person walking to and fro along y = ``y`` between x = ``x0`` and ``x1`` (ENU m) at
    ``speed`` m/s: out of the fence's east edge (x = 30) and back, so the drone that
    follows flies at the fence."""

    def __init__(self, clock, x0=0.0, x1=42.0, y=-10.0, speed=1.2):
        super().__init__(clock)
        self.x0, self.x1, self.y, self.speed = x0, x1, y, speed

    def _x_v(self, t: float):
        span = self.x1 - self.x0
        u = (self.speed * t) % (2.0 * span)
        return (self.x0 + u, self.speed) if u < span else (self.x1 - (u - span), -self.speed)

    def position(self, t: float):
        return (self._x_v(t)[0], self.y, 1.0)

    def person(self):
        from aircap.core.messages import PersonEstimate

        t = self.clock.now()
        if not math.isfinite(t):
            return None
        x, v = self._x_v(t)
        return PersonEstimate(t, (x, self.y, 1.0), (v, 0.0, 0.0), 0.0 if v > 0 else math.pi)


def _px4_copy(dst: Path) -> Path:
    """A runnable copy of the PX4 folder (its ``bin/px4-*`` module links may arrive as small
    text files holding "px4": aircap.sim_sitl.autopilots makes them links again)."""
    from aircap.sim_sitl.autopilots import runnable_px4_copy

    runnable_px4_copy(PX4_DIR, dst)
    return dst


def _start(kind: str, work: Path, run_dir: str = "run", instance: int = 0,
           apm_speedup: int = 3, apm_params: str = "") -> int:
    env = dict(os.environ)
    if kind == "px4":
        root = work / "px4" if (work / "px4").exists() else _px4_copy(work / "px4")
        env["PX4_SIM_SPEED_FACTOR"] = "2"
        env["PX4_HOME_LAT"], env["PX4_HOME_LON"], env["PX4_HOME_ALT"] = map(str, HOME)
    else:
        # start.sh's command line plus SERIAL1 (a second link to read the fence back); this
        # process stays ArduPilot SITL's parent, as it needs
        run = work / "run"
        run.mkdir(parents=True, exist_ok=True)
        (run / "instance.parm").write_text("SYSID_THISMAV 1\n" + apm_params)
        log = open(run / "arducopter.log", "w")  # noqa: SIM115 - open for the child's life
        proc = subprocess.Popen(
            [str(APM_DIR / "arducopter"), "--model", "+", "--speedup", str(apm_speedup),
             "--home", f"{HOME[0]},{HOME[1]},{HOME[2]},0",
             "--defaults", f"{APM_DIR / 'copter.parm'},{run / 'instance.parm'}", "-I", "0",
             "-w", "--serial0", "udpclient:127.0.0.1:14550",
             "--serial1", "udpclient:127.0.0.1:14560"],
            cwd=run, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        return proc.pid
    r = subprocess.run(["bash", str(root / "start.sh"), str(work / run_dir), str(instance)],
                       env=env,
                       capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        raise RuntimeError(f"{kind} start.sh failed: {r.stdout}{r.stderr}")
    return int(r.stdout.split()[-1])


def _download_fence(kind: str, timeout_s: float = 20.0) -> list[tuple]:
    """The fence items on the autopilot: (command, param1, lat, lon) by the mission protocol
    (MAV_MISSION_TYPE_FENCE), from a second MAVLink link (PX4's GCS port, ArduPilot's
    SERIAL1)."""
    from pymavlink import mavutil

    fence = mavutil.mavlink.MAV_MISSION_TYPE_FENCE
    c = _second_link(kind)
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


def _fly_app(kind: str, work: Path, end: str = "land", fly_s: float = FLY_S,
             say=None, instance: int = 0, person_cls=WalkingPerson) -> dict:
    """`aircap fly` (FlightApp in this process) on the autopilot already running here."""
    from aircap.flight.app import FlightApp
    from aircap.flight.clock import SimClock
    from aircap.flight.config import AppConfig, DroneConfig, FlightConfig
    from aircap.flight.flightlog import read_events, read_log

    work.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    url = f"udpin://127.0.0.1:{14540 + instance}" if kind == "px4" else \
        "udpin://127.0.0.1:14550"
    out: dict = {"kind": kind}
    fl = FlightConfig(policy=str(REPO / "policies/1.4.onnx"),
                      fence=str(REPO / "docs/examples/fence.toml"), duration_s=fly_s,
                      clock="sim", log_dir=str(work), altitude_m=6.0, origin_lla=HOME,
                      end=end, connect_timeout_s=30.0, health_timeout_s=60.0,
                      arm_timeout_s=90.0, takeoff_timeout_s=60.0, land_timeout_s=90.0)
    cfg = AppConfig(drones=(DroneConfig(1, kind, url=url, log=str(work / "d1.parquet")),),
                    flight=fl)
    clock = SimClock()
    person = person_cls(clock)
    said: list[str] = []
    out["said"] = said

    def heard(line: str) -> None:
        said.append(line)
        if say is not None:
            say(line)

    app = FlightApp(cfg, clock=clock, person_source=person, say=heard)
    code = asyncio.run(asyncio.wait_for(app.run(), WALL_LIMIT_S - 40))
    out.update(code=code, wall_s=time.monotonic() - t0)
    out["arm_refusals"] = getattr(app.drones[0].link, "arm_refusals", None)
    ev = read_events(work / "d1.parquet").to_pydict()
    out["events"] = list(zip(ev["t_s"], ev["kind"], ev["detail"], strict=True))
    t = read_log(work / "d1.parquet").to_pydict()
    track = [i for i, ph in enumerate(t["phase"]) if ph == "track"]
    d = sorted(math.hypot(t["pos_e_m"][i] - person.position(t["t_s"][i])[0],
                          t["pos_n_m"][i] - person.position(t["t_s"][i])[1]) for i in track)
    out["track_s"] = (t["t_s"][track[-1]] - t["t_s"][track[0]]) if track else 0.0
    out["dist_median_m"] = d[len(d) // 2] if d else math.nan
    out["dist_min_m"] = d[0] if d else math.nan
    out["fence_distance_min_m"] = min(t["fence_distance_m"])
    from aircap.safety.airframe import identify

    resp = identify(t).response()
    out["response"] = None if resp is None else [resp.tau_s, resp.delay_s, resp.accel_xy_m_s2]
    return out


def _second_link(kind: str):
    """A pymavlink link beside MAVSDK's (PX4's GCS port, ArduPilot's SERIAL1)."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    url = "udpin:127.0.0.1:14550" if kind == "px4" else "udpin:127.0.0.1:14560"
    return mavutil.mavlink_connection(url, source_system=245, source_component=190)


def _guarded(out: dict, fn) -> dict:
    try:
        fn()
    except Exception as e:  # noqa: BLE001 - reported to the test with what was said
        import traceback

        out["error"] = repr(e)
        out["trace"] = traceback.format_exc()[-3000:]
    return out


def _with_autopilot(pid: int, work: Path, out: dict, go) -> dict:
    """Run ``go`` (its error into ``out``), then stop the autopilot ``pid`` and keep the
    tail of its log in ``out``."""
    try:
        _guarded(out, go)
    finally:
        os.kill(pid, 15)
        out["autopilot_log"] = _autopilot_log(work)
    return out


def _autopilot_log(work: Path) -> str:
    return "".join((work / d / n).read_text(errors="replace")[-3000:]
                   for d in ("run", "run2") for n in ("px4.log", "arducopter.log")
                   if (work / d / n).exists())


def _fly(kind: str, work: Path) -> dict:
    """Inside the namespace: boot the autopilot, fly it at once, read its fence back."""
    work.mkdir(parents=True, exist_ok=True)
    t_boot = time.monotonic()
    inst = PX4_INSTANCE["fly"]
    pid = _start(kind, work, instance=inst, apm_speedup=5)
    os.nice(5)  # the app (and MAVSDK's server) below the autopilot: SIH must not starve
    out: dict = {"kind": kind}

    def go():
        out.update(_fly_app(kind, work, "return", FLY_S, instance=inst))
        out["wall_s"] = time.monotonic() - t_boot
        out["fence_items"] = _download_fence(kind)

    return _with_autopilot(pid, work, out, go)


def _observe(c, seconds: float, kind: str, until=None) -> list[dict]:
    """Samples of the vehicle from the second link for ``seconds`` (wall): ENU position,
    horizontal speed, armed, mode."""
    import pymap3d
    from pymavlink import mavutil

    if kind == "ardupilot":  # ArduPilot streams only what a link asks for
        for msg_id in (mavutil.mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,):
            c.mav.command_long_send(c.target_system, c.target_component,
                                    mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                    200_000, 0, 0, 0, 0, 0)
    out, mode, armed = [], None, None
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = c.recv_match(type=["GLOBAL_POSITION_INT", "HEARTBEAT"], blocking=True, timeout=0.5)
        if m is None:
            continue
        if m.get_type() == "HEARTBEAT":
            if m.get_srcSystem() == c.target_system and m.type != 6:  # not a GCS
                mode = m.custom_mode
                armed = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            continue
        if m.lat == 0 and m.lon == 0:
            continue
        e, n, _ = pymap3d.geodetic2enu(m.lat * 1e-7, m.lon * 1e-7, HOME[2], *HOME)
        out.append({"t": time.monotonic(), "e": e, "n": n, "u": m.relative_alt * 1e-3,
                     "speed": math.hypot(m.vx, m.vy) * 1e-2, "ve": m.vy * 1e-2,
                     "fence_m": _fence_distance((e, n, m.relative_alt * 1e-3)),
                     "mode": mode, "armed": armed})
        if until is not None and until(out):
            break
    return out


_FENCE = None


def _fence_distance(p) -> float:
    """Signed horizontal distance to docs/examples/fence.toml's boundary (> 0 inside)."""
    global _FENCE
    if _FENCE is None:
        from aircap.safety.fence_io import load_fence

        _FENCE = load_fence(str(REPO / "docs/examples/fence.toml"))
    d = _FENCE.distance_to_boundary_xy(p[0], p[1])
    return d if _FENCE.contains_xy(p[0], p[1]) else -d


def _at_the_fence(samples) -> bool:
    """A stop condition for _observe: flying east towards the field's east edge (x = 30),
    within 8 m of it, faster than 1.5 m/s."""
    a = samples[-1]
    return a["e"] > 22.0 and a["ve"] > 1.5


def _disarmed_for(s: float):
    """A stop condition for _observe: disarmed for ``s`` seconds of wall time."""
    def done(samples) -> bool:
        since = next((a["t"] for a in reversed(samples) if a["armed"] is not False), None)
        return samples[-1]["armed"] is False and (since is None
                                                  or samples[-1]["t"] - since >= s)
    return done


def _wait_gone(pid: int, timeout_s: float = 15.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    os.kill(pid, 9)


def _kill_at_the_fence(kind: str, work: Path) -> dict:
    """Inside the namespace: boot, fly a person walking out of the fence, SIGKILL the app
    as the drone flies at the fence: the autopilot's own offboard / GUIDED-timeout
    behaviour and its fence must stop the drone inside the fence."""
    import signal
    import threading

    work.mkdir(parents=True, exist_ok=True)
    inst = PX4_INSTANCE["kill"]
    # ArduCopter's fence avoidance (AC_Avoid) off: else it stops the drone 2 m inside the
    # fence and the fence's own breach action (FENCE_ACTION 1: RTL) never has to act
    pid = _start(kind, work, instance=inst, apm_speedup=5, apm_params="AVOID_ENABLE 0\n")
    os.nice(5)  # the app (and MAVSDK's server) below the autopilot: SIH must not starve
    out: dict = {"kind": kind}

    def go():
        t0 = time.monotonic()
        c = _second_link(kind)
        try:
            assert c.wait_heartbeat(timeout=20) is not None
            child = subprocess.Popen(
                [sys.executable, __file__, "fly-only", kind, str(work / "b"), str(inst)],
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)
            lines: list[str] = []
            reader = threading.Thread(target=lambda: lines.extend(child.stdout), daemon=True)
            reader.start()
            deadline = time.monotonic() + 90.0
            while time.monotonic() < deadline and not any("] tracking" in ln for ln in lines):
                if child.poll() is not None:
                    break
                c.recv_match(blocking=True, timeout=0.2)  # keep the link drained
            tracking = any("] tracking" in ln for ln in lines)
            # the person walks out of the fence's east edge: kill as the drone flies at it
            before = _observe(c, 60.0, kind, until=_at_the_fence)
            out["at_the_fence"] = bool(before) and _at_the_fence(before)
            out["speed_at_kill_m_s"] = before[-1]["speed"] if before else math.nan
            child.send_signal(signal.SIGKILL)
            child.wait(10)
            out["killed_while_tracking"] = tracking
            # PX4 lands and disarms by itself (bounded at 40 s); ArduCopter: 12 s (60 s of
            # its time at 5x)
            after = (_observe(c, 40.0, kind, until=_disarmed_for(1.0)) if kind == "px4"
                     else _observe(c, 12.0, kind))
            tracked_mode = 6 << 16 if kind == "px4" else 4
            out["mode_at_kill"] = before[-1]["mode"] if before else None
            out["child_said"] = [ln.rstrip() for ln in lines[-15:]]
            out["wall_s"] = time.monotonic() - t0
            t_kill = after[0]["t"] if after else math.nan
            # a summary: how far it went, how fast it was at the end, what it ended in
            out["after_kill"] = {
                "samples": len(after),
                "travel_m": math.dist((after[0]["e"], after[0]["n"]),
                                      (after[-1]["e"], after[-1]["n"])) if after else math.nan,
                "max_abs_en_m": max(max(abs(a["e"]), abs(a["n"])) for a in after)
                if after else math.nan,
                # the first sample in another mode than the one it tracked in (PX4's
                # OFFBOARD is custom main mode 6, ArduCopter's GUIDED mode 4)
                "first_mode_change_s": next((a["t"] - t_kill for a in after
                                             if a["mode"] is not None
                                             and a["mode"] != tracked_mode), None),
                "speed_end_m_s": max(a["speed"] for a in after[-10:]) if after else math.nan,
                "u_end_m": after[-1]["u"] if after else math.nan,
                "armed_end": after[-1]["armed"] if after else None,
                "mode_start": after[0]["mode"] if after else None,
                "mode_end": after[-1]["mode"] if after else None,
                "modes": sorted({a["mode"] for a in after if a["mode"] is not None}),
                "fence_m_at_kill": before[-1]["fence_m"] if before else math.nan,
                "ve_at_kill_m_s": before[-1]["ve"] if before else math.nan,
                "fence_m_min": min(a["fence_m"] for a in after) if after else math.nan,
                "first_outside_s": next((a["t"] - t_kill for a in after if a["fence_m"] < 0),
                                        None),
            }
        finally:
            c.close()

    return _with_autopilot(pid, work, out, go)


def _parity(kind: str, work: Path) -> dict:
    """Inside the namespace: the scripted session (aircap.sim_sitl.parity) against real
    ArduCopter at 5x, then against aircap's emulation of it (JSBSim physics) at 8x."""
    from aircap.sim_sitl.parity import scripted_session

    out: dict = {"kind": kind}
    work.mkdir(parents=True, exist_ok=True)
    pid = _start("ardupilot", work, apm_speedup=5)
    try:
        out["real"] = scripted_session(wall_limit_s=100.0)
    finally:
        os.kill(pid, 15)
        _wait_gone(pid)
    log = open(work / "sitl.log", "w")  # noqa: SIM115 - open for the child's life
    emu = subprocess.Popen([sys.executable, "-m", "aircap", "sitl", "--autopilot", "ardupilot",
                            "--vehicles", "1", "--speed", "8", "--duration", "400"],
                           cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    try:
        out["emulation"] = scripted_session(wall_limit_s=100.0)
    finally:
        emu.terminate()
        emu.wait(10)
    return out


def _run_in_netns(mode: str, kind: str, work: Path) -> subprocess.Popen:
    return subprocess.Popen(
        ["unshare", "-rn", "sh", "-c",
         f'ip link set lo up && exec "{sys.executable}" "{__file__}" {mode} {kind} "{work}"'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)


def _run_both(mode: str, tmp_path: Path, kinds=("px4", "ardupilot")) -> dict:
    """Run ``mode`` on PX4, then on ArduCopter, each in its namespace (skipped with the
    reason when the autopilots or namespaces are missing); their results by kind."""
    from aircap.sim_sitl.autopilots import netns_ok

    missing = [str(p) for p in (PX4_DIR / "bin" / "px4", APM_DIR / "arducopter")
               if not p.exists()]
    if missing:
        pytest.skip(f"real autopilot SITL not found: {missing} (set AIRCAP_AUTOPILOTS)")
    why = netns_ok()
    if why:
        pytest.skip(f"no private network namespace for the real autopilots: {why}")
    results = {}
    for k in kinds:  # one after the other (see the module's docstring)
        p = _run_in_netns(mode, k, tmp_path / k)
        try:
            text, _ = p.communicate(timeout=WALL_LIMIT_S)
        except subprocess.TimeoutExpired:
            p.kill()
            text, _ = p.communicate()
        lines = [ln for ln in text.splitlines() if ln.startswith("RESULT ")]
        assert lines, f"{k}: no result\n{text[-6000:]}"
        results[k] = json.loads(lines[-1][7:])
    return results


@pytest.mark.autopilot
@pytest.mark.sitl
def test_fly_real_px4_and_arducopter_right_after_boot(tmp_path):
    results = _run_both("fly", tmp_path)
    expected = _expected_fence_items()
    for k, r in results.items():
        said = "\n".join(r.get("said", []))
        assert r.get("error") is None, (k, r.get("error"), said)
        assert r["code"] == 0, (k, said)
        kinds = [e[1] for e in r["events"]]
        for step in ("fence_uploaded", "arm", "takeoff", "tracking", "return", "landed"):
            assert step in kinds, (k, step, kinds)
        # end = "return": the autopilot's RTL brings it home and lands it, disarmed
        assert kinds.index("tracking") < kinds.index("return") < kinds.index("landed")
        assert r["arm_refusals"] >= 1, k  # started right after boot: refused, retried
        assert r["track_s"] >= 0.9 * FLY_S - 5.0, (k, r["track_s"])
        # it followed (PX4's measured 1.9 s stop lag keeps it further from the person than
        # the 1.4 policy's 7 m: 14-15 m)
        assert 2.0 < r["dist_median_m"] < 20.0, (k, r["dist_median_m"])
        assert r["fence_distance_min_m"] > 0.0, k  # never left the fence
        # the velocity response the safety layer assumes for this autopilot is what it did
        from aircap.safety.airframe import MEASURED

        tau, delay, accel = r["response"]
        m = MEASURED[k]
        # (at least the typical lag, which the emulation has; the linear fit of these
        # nonlinear vehicles grows with how hard the flight drives them, and the safety
        # filter's own settings change that: ArduCopter 0.91-1.58 s, PX4 0.8-1.9 s here, so
        # only a gross mismatch with the slowest measured is refused. The filter-free check
        # of the slowest lag is the parity session's step.)
        assert 0.75 * (m.tau_s + m.delay_s) <= tau + delay <= 1.5 * m.stop_lag_s, (
            k, r["response"], m)
        assert accel >= 0.8 * m.accel_xy_m_s2, (k, r["response"], m)
        got = r["fence_items"]
        assert len(got) == len(expected), (k, got)
        for (c1, p1, la1, lo1), (c2, p2, la2, lo2) in zip(got, expected, strict=True):
            assert c1 == c2 and p1 == pytest.approx(p2, abs=0.01), (k, got, expected)
            assert la1 == pytest.approx(la2, abs=2e-7) and lo1 == pytest.approx(lo2, abs=2e-7)
    print({k: {f: r[f] for f in ("wall_s", "arm_refusals", "track_s", "dist_median_m",
                                 "dist_min_m", "fence_distance_min_m", "response")}
           for k, r in results.items()})


@pytest.mark.autopilot
@pytest.mark.sitl
def test_real_autopilots_stop_when_aircap_dies_at_the_fence(tmp_path):
    """On each real autopilot, a flight whose `aircap fly` process is SIGKILLed while it
    tracks a person walking out of the fence, as the drone flies at the fence (within 8 m
    of it, > 1.5 m/s towards it; MAVSDK dies with the app: no setpoint, no heartbeat).
    PX4 leaves offboard within its COM_OF_LOSS_T and lands. ArduCopter (its fence avoidance
    off, so that the fence's own action is what is tried) flies the last velocity for
    GUID_TIMEOUT (3 s): where that carries it over the fence, FENCE_ACTION (1: RTL) takes
    it and brings it back; else it holds in GUIDED (copter.parm's FS_GCS_ENABLE = 0)."""
    results = _run_both("kill", tmp_path)
    for k, r in results.items():
        assert r.get("error") is None, (k, r.get("error"), r.get("trace"),
                                        r.get("child_said"))
        assert r["killed_while_tracking"], (k, r["child_said"])
        assert r["mode_at_kill"] == (6 << 16 if k == "px4" else 4), r  # offboard / GUIDED
        assert r["at_the_fence"], (k, r)  # killed flying at the fence
        a = r["after_kill"]
        assert a["fence_m_at_kill"] < 8.5 and a["ve_at_kill_m_s"] > 1.5, (k, a)
        assert a["samples"] > 20, (k, a)
        assert a["fence_m_min"] > -5.0, (k, a)  # never far outside
        if k == "px4":
            assert a["fence_m_min"] > 0.0, (k, a)  # it stopped inside the fence
            assert a["first_mode_change_s"] is not None and a["first_mode_change_s"] < 3.0, a
            assert a["armed_end"] is False and a["u_end_m"] < 0.5, a  # landed, disarmed
            assert a["speed_end_m_s"] < 0.8, (k, a)
        elif a["first_outside_s"] is not None:  # over the fence: its action took it home
            assert 6 in a["modes"] or 9 in a["modes"], (k, a)  # RTL or LAND
            assert a["first_mode_change_s"] is not None, (k, a)
            assert a["first_mode_change_s"] < a["first_outside_s"] + 2.0, (k, a)
        else:  # GUID_TIMEOUT ran out inside the fence: GUIDED all along, hovering
            assert a["first_mode_change_s"] is None and a["mode_end"] == 4, (k, a)
            assert a["armed_end"] is True and a["u_end_m"] > 4.0, (k, a)
            assert a["speed_end_m_s"] < 0.8, (k, a)
    print({k: {"wall_s": r["wall_s"], "speed_at_kill_m_s": r["speed_at_kill_m_s"],
               **r["after_kill"]} for k, r in results.items()})


@pytest.mark.autopilot
@pytest.mark.sitl
def test_emulation_parity_with_real_arducopter(tmp_path):
    """One scripted MAVLink session (aircap.sim_sitl.parity: position, GUIDED, arm retried,
    take-off to 6 m, a 3 m/s velocity step, a 1 rad/s yaw step, LAND to disarm) against real
    ArduCopter 4.7 SITL and against aircap's emulation of it: what a client sees is the
    same (times on the vehicle's clock), within the tolerances below."""
    r = _run_both("parity", tmp_path, kinds=("ardupilot",))["ardupilot"]
    assert r.get("error") is None, r
    real, emu = r["real"], r["emulation"]
    for name, x in (("real", real), ("emulation", emu)):
        assert x["zero_before_fix"], (name, x)  # GLOBAL_POSITION_INT 0, 0 before a fix
        assert not x["follow_target_seen"], (name, x)  # nothing but the vehicle on its link
        assert x["arm_refusals"] >= 5, (name, x)  # GUIDED refused until the EKF has GPS
        assert x["fix_s"] < x["home_s"] < x["armed_s"], (name, x)

    keys = ("fix_s", "home_s", "armed_s", "arm_refusals", "takeoff_s", "step_t63_s",
            "step_t90_s", "step_lag_s", "yaw_t50_s", "land_s")
    print({"real": {k: real[k] for k in keys}, "emulation": {k: emu[k] for k in keys}})
    # (absolute s) or (relative): what the emulation must match
    tolerance = {"fix_s": (4.0, None), "home_s": (4.0, None), "armed_s": (None, 0.25),
                 "takeoff_s": (None, 0.25), "step_t63_s": (None, 0.25),
                 "step_t90_s": (None, 0.25), "step_lag_s": (None, 0.25),
                 "yaw_t50_s": (0.15, None), "land_s": (None, 0.25)}
    off = {k: (real[k], emu[k]) for k, (a, rel) in tolerance.items()
           if not abs(real[k] - emu[k]) <= (a if a is not None else rel * real[k])}
    assert not off, off
    # the stop lag the safety filter assumes for ArduCopter covers its measured 3 m/s step
    # (model-free: how much later than an instant response it covers the distance)
    from aircap.safety.airframe import MEASURED

    assert real["step_lag_s"] <= MEASURED["ardupilot"].stop_lag_s, real


if __name__ == "__main__" and len(sys.argv) in (4, 5):
    mode, kind_, work_ = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    if mode == "fly-only":  # a child of _return_then_kill: it prints what the app says
        _fly_app(kind_, work_, "land", 600.0, say=lambda s: print(s, flush=True),
                 instance=int(sys.argv[4]), person_cls=LinePerson)
        sys.exit(0)
    run_ = {"fly": _fly, "kill": _kill_at_the_fence, "parity": _parity}[mode]
    # The safety filter's numba kernel compiled (fresh install: ~25 s of both cores) before
    # an autopilot boots: compiled while PX4 SIH ran at 2x, it starved SIH, whose simulated
    # sensors then timed out after take-off ("No valid data from Baro 0", blind land)
    from aircap.flight.cmd_demo import _warm_compiled_kernels

    _warm_compiled_kernels([])
    try:
        res = run_(kind_, work_)
    except Exception as e:  # noqa: BLE001 - reported to the test as the result
        import traceback

        res = {"error": repr(e), "trace": traceback.format_exc()[-3000:]}
    print("RESULT " + json.dumps(res, default=str), flush=True)
