"""The real autopilot SITLs of ``../shared/autopilots`` (PX4 1.14 SIH, ArduCopter 4.7): find
them, make PX4's folder runnable, start them, and measure their real-time factor.

``python -m aircap.sim_sitl.autopilots copy SRC DST`` makes a runnable copy of the PX4
folder (scripts/px4-sitl-copy.sh calls it); ``python -m aircap.sim_sitl.autopilots rtf
KIND SPEED SECONDS`` starts one autopilot at the requested speed-up in a fresh temporary
folder, reads its ATTITUDE time stamps for SECONDS of wall time and prints one JSON line
(``aircap bench sitl`` runs it inside ``unshare -rn``: a private loopback, so the
autopilot's fixed ports cannot clash with anything).

Why a copy: PX4's startup script runs its modules through ``bin/px4-<module>`` links to
``bin/px4``; where the folder was copied without links they arrive as small text files
holding "px4" and the start fails ("px4-param: Permission denied").
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PX4_NAME = "px4-1.14.0-sih"
APM_NAME = "arducopter-4.7.0-dev"
HOME = (47.397742, 8.545594, 488.0)  # aircap's default origin
BENCH_INSTANCE = 7  # PX4's GCS link still goes to 14550; its API link moves to 14547


def autopilots_dir(repo: Path | None = None) -> Path:
    """``$AIRCAP_AUTOPILOTS``, else ``../shared/autopilots`` beside the checkout."""
    env = os.environ.get("AIRCAP_AUTOPILOTS")
    if env:
        return Path(env)
    repo = repo or Path(__file__).resolve().parents[1]
    return repo.parent / "shared" / "autopilots"


def runnable_px4_copy(src: Path, dst: Path) -> int:
    """Copy the PX4 folder ``src`` to ``dst`` with its module links restored; returns how
    many were restored. Raises FileNotFoundError when ``src`` has no ``bin/px4``."""
    src, dst = Path(src), Path(dst)
    if not (src / "bin" / "px4").is_file():
        raise FileNotFoundError(f"no PX4 SITL at {src} (bin/px4 missing)")
    shutil.copytree(src, dst, symlinks=True, dirs_exist_ok=True)
    restored = 0
    for f in sorted((dst / "bin").glob("px4-*")):
        if f.is_symlink() or f.suffix == ".sh" or f.stat().st_size >= 64:
            continue
        if f.read_text(errors="replace").strip() == "px4":
            f.chmod(0o644)
            f.unlink()
            f.symlink_to("px4")
            restored += 1
    for p in [dst, *dst.rglob("*")]:  # a copy of a read-only tree: writable, removable
        if not p.is_symlink():
            p.chmod(p.stat().st_mode | 0o200)
    return restored


class _Detached:
    """The part of Popen that measure_rtf uses, for a process started detached (PX4)."""

    def __init__(self, pid: int):
        self.pid = pid

    def terminate(self) -> None:
        try:
            os.kill(self.pid, 15)
        except ProcessLookupError:  # already gone: nothing to stop
            return

    def kill(self) -> None:
        self.terminate()

    def wait(self, timeout: float) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                os.kill(self.pid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.1)
        raise subprocess.TimeoutExpired(str(self.pid), timeout)


def start(kind: str, root: Path, work: Path, speed: float, instance: int = 0,
          home: tuple[float, float, float] = HOME):
    """Start one autopilot (``kind`` px4 or ardupilot) from ``root`` in ``work``. PX4 by
    its start.sh, detached; ArduCopter with this process its parent (its SITL exits when
    the parent does). PX4 talks to udpin 14540 + instance (API) and 14550 (GCS), ArduCopter
    to 14550 + instance (SERIAL0) as system id instance + 1."""
    work.mkdir(parents=True, exist_ok=True)
    if kind == "px4":  # its own start script (PX4 runs detached; stop it by the PID)
        env = dict(os.environ, PX4_SIM_SPEED_FACTOR=f"{speed:g}", PX4_HOME_LAT=str(home[0]),
                   PX4_HOME_LON=str(home[1]), PX4_HOME_ALT=str(home[2]))
        r = subprocess.run(["bash", str(root / "start.sh"), str(work), str(instance)], env=env,
                           capture_output=True, text=True, timeout=60)
        if r.returncode != 0:
            raise RuntimeError(f"px4 start.sh failed: {(r.stderr or r.stdout).strip()[-300:]}")
        return _Detached(int(r.stdout.split()[-1]))
    if kind == "ardupilot":
        log = open(work / "arducopter.log", "w")  # noqa: SIM115 - open for the child's life
        (work / "instance.parm").write_text(f"SYSID_THISMAV {instance + 1}\n")
        env = dict(os.environ)
        argv = [str(root / "arducopter"), "--model", "+", "--speedup", f"{speed:g}",
                "--home", f"{home[0]},{home[1]},{home[2]},0", "--defaults",
                f"{root / 'copter.parm'},{work / 'instance.parm'}", "-I", str(instance), "-w",
                "--serial0", f"udpclient:127.0.0.1:{14550 + instance}"]
    else:
        raise ValueError(f"kind must be 'px4' or 'ardupilot', got {kind!r}")
    return subprocess.Popen(argv, cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL)


def measure_rtf(kind: str, speed: float, seconds: float, base: Path | None = None) -> dict:
    """Simulated seconds per wall second of one real autopilot asked for ``speed``: its
    ATTITUDE time_boot_ms over ``seconds`` of wall time, after its first 3 s."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    base = base or autopilots_dir()
    with tempfile.TemporaryDirectory(prefix=f"aircap-{kind}-") as tmp:
        tmp = Path(tmp)
        if kind == "px4":
            root = tmp / "px4"
            runnable_px4_copy(base / PX4_NAME, root)
            url = "udpin:127.0.0.1:14550"  # the GCS link streams ATTITUDE unasked
        else:
            root = base / APM_NAME
            url = "udpin:127.0.0.1:14550"
        # PX4 keeps its instance lock and socket in /tmp (/tmp/px4_lock-N, /tmp/px4-sock-N),
        # which a network namespace does not separate: an instance of its own, not 0
        proc = start(kind, root, tmp / "run", speed, instance=BENCH_INSTANCE)
        c = mavutil.mavlink_connection(url, source_system=245, source_component=190)
        try:
            if c.wait_heartbeat(timeout=30) is None:
                raise RuntimeError(f"{kind}: no heartbeat in 30 s")
            if kind == "ardupilot":  # streams only on request
                c.mav.command_long_send(c.target_system, c.target_component,
                                        mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                        mavutil.mavlink.MAVLINK_MSG_ID_ATTITUDE, 50_000,
                                        0, 0, 0, 0, 0)
            samples = []
            end = time.monotonic() + 3.0 + seconds
            while time.monotonic() < end:
                m = c.recv_match(type="ATTITUDE", blocking=True, timeout=1.0)
                if m is not None:
                    samples.append((time.monotonic(), m.time_boot_ms * 1e-3))
            cpu = _cpu_s(proc.pid)
        finally:
            c.close()
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        t0 = samples[0][0] + 3.0 if samples else 0.0
        s = [x for x in samples if x[0] >= t0]
        if len(s) < 2:
            raise RuntimeError(f"{kind}: too few ATTITUDE samples ({len(samples)})")
        wall, sim = s[-1][0] - s[0][0], s[-1][1] - s[0][1]
        return {"kind": kind, "speed_asked": speed, "realtime_factor": round(sim / wall, 2),
                "sim_s": round(sim, 2), "wall_s": round(wall, 2), "cpu_s": cpu}


def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of ``pid`` so far (Linux /proc), or None."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return round((int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"), 2)
    except (OSError, IndexError, ValueError):
        return None


def netns_ok() -> str:
    """'' when ``unshare -rn`` can give a process its own loopback here, else why not."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip not found"
    try:
        r = subprocess.run(["unshare", "-rn", "sh", "-c", "ip link set lo up && echo ok"],
                           capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"unshare -rn failed: {e}"
    return "" if r.stdout.strip() == "ok" else f"unshare -rn failed: {r.stderr.strip()[:200]}"


def rtf_in_netns(kind: str, speed: float, seconds: float, timeout_s: float = 90.0) -> dict:
    """:func:`measure_rtf` in a private network namespace (``unshare -rn``); a dict with
    ``error`` when that or the autopilot is not available."""
    why = netns_ok()
    if why:
        return {"kind": kind, "error": why}
    cmd = (f'ip link set lo up && exec "{sys.executable}" -m aircap.sim_sitl.autopilots rtf '
           f'{kind} {speed:g} {seconds:g}')
    try:
        r = subprocess.run(["unshare", "-rn", "sh", "-c", cmd], capture_output=True, text=True,
                           timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"kind": kind, "error": f"timed out after {timeout_s:g} s"}
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        return {"kind": kind, "error": (r.stderr or r.stdout).strip()[-300:]}
    return json.loads(lines[-1])


def main(argv: list[str]) -> int:
    if len(argv) == 3 and argv[0] == "copy":
        try:
            n = runnable_px4_copy(Path(argv[1]), Path(argv[2]))
        except (OSError, FileNotFoundError) as e:
            print(f"px4 copy: {e}", file=sys.stderr)
            return 1
        print(f"{argv[2]}: {n} module links restored")
        return 0
    if len(argv) == 4 and argv[0] == "rtf":
        try:
            print(json.dumps(measure_rtf(argv[1], float(argv[2]), float(argv[3]))), flush=True)
        except (OSError, RuntimeError, ValueError) as e:
            print(json.dumps({"kind": argv[1], "error": repr(e)}), flush=True)
            return 1
        return 0
    print("usage: python -m aircap.sim_sitl.autopilots copy SRC DST | rtf KIND SPEED SECONDS",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
