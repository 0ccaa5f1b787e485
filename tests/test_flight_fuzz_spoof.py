"""Fuzz and spoof a flying `aircap fly` (SITL, loopback only, bounded in count and time).

The flight app flies the shipped policy 1.4 through MAVSDK against the SITL, which sends
the real person as FOLLOW_TARGET. While it tracks, 100,000 random and mutated-valid
datagrams go to each port it listens on (the person feed, the mocap feed, the signed swarm
channel) and 100,000 random and mutated request lines to its policy control socket; then a
spoofed person 30 m away, with the person feed's own system id, is sent beside the real
one. The flight must go on and land, every datagram must be accounted for (parsed and
dropped by kind, or gated), the person estimate and the drone must never go to the spoofed
person, and nothing may crash.
"""

import asyncio
import math
import os
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from aircap.core.messages import DroneState
from aircap.flight import exitcodes as X
from aircap.flight.app import FlightApp
from aircap.flight.config import AppConfig, DroneConfig, FeedConfig, FlightConfig, SwarmConfig
from aircap.flight.flightlog import read_log
from aircap.flight.mavwire import MavCodec, odometry_from_state

pytestmark = pytest.mark.sitl

POLICY = Path("policies/1.4.onnx")
BASE = 38540  # ports private to this file (38540..38620)
# 100,000 per port, as the issue asks: about 1.5 min on 2 cores (50 s of it the fuzz).
# AIRCAP_FUZZ_N sets another count for a quick local run.
N_FUZZ = int(os.environ.get("AIRCAP_FUZZ_N", "100000"))
WINDOW = 32  # datagrams per send burst; two bursts in flight at most (the kernel holds ~160)
SWARM_KEY = bytes(range(1, 33))


def _mutants(rng, valid: list[bytes], n: int):
    """n datagrams: half random bytes, half valid frames mutated (bit flips, truncation,
    duplication, splicing, garbage around them)."""
    out = []
    for k in range(n):
        if k % 2 == 0:
            out.append(rng.bytes(int(rng.integers(0, 300))))
            continue
        f = bytearray(valid[int(rng.integers(len(valid)))])
        op = int(rng.integers(6))
        if op == 0:
            for _ in range(int(rng.integers(1, 5))):
                f[int(rng.integers(len(f)))] ^= 1 << int(rng.integers(8))
        elif op == 1:
            f = f[: int(rng.integers(len(f)))]
        elif op == 2:
            f = f + f
        elif op == 3:
            f = bytearray(rng.bytes(int(rng.integers(1, 20)))) + f
        elif op == 4:
            g = valid[int(rng.integers(len(valid)))]
            cut = int(rng.integers(len(f)))
            f = f[:cut] + g[cut:]
        else:
            f[int(rng.integers(len(f)))] = int(rng.integers(256))
            f = f + bytearray(rng.bytes(int(rng.integers(1, 30))))
        out.append(bytes(f))
    return out


def _control_lines(rng, n: int):
    valid = [b'{"cmd": "status"}', b'{"cmd": "rollback"}', b'{"cmd": "promote"}',
             b'{"cmd": "swap", "path": "/nonexistent/x.onnx"}', b'{"cmd": "shadow_stop"}']
    out = []
    for k in range(n):
        if k % 2 == 0:
            line = rng.bytes(int(rng.integers(0, 120))).replace(b"\n", b" ")
        else:
            f = bytearray(valid[int(rng.integers(len(valid)))])
            for _ in range(int(rng.integers(1, 4))):
                f[int(rng.integers(len(f)))] = int(rng.integers(32, 127))
            line = bytes(f)
        out.append(line + b"\n")
    return out


def test_fuzz_then_spoof_a_flying_app(tmp_path):
    if not POLICY.exists():
        pytest.skip("policies/1.4.onnx not shipped in this checkout")
    from aircap.sim_sitl.cmd_sitl import serve
    from aircap.sim_sitl.feeds import FollowTargetFeed
    from aircap.sim_sitl.world import SitlWorld, VehicleSpec, WorldConfig

    wc = WorldConfig(vehicles=(VehicleSpec("px4", (8.0, 0.0, 0.0), yaw_rad=math.pi),),
                     dynamics="kinematic", mav_client_base_port=BASE,
                     mav_local_base_port=BASE + 40, tello_cmd_port=BASE + 1,
                     tello_state_port=BASE + 2, mocap_addr=("127.0.0.1", BASE + 60),
                     follow_target_addrs=(("127.0.0.1", BASE + 61),), person_seed=3)
    world = SitlWorld(wc)
    sock = tmp_path / "ctl" / "p.sock"
    fl = FlightConfig(policy=str(POLICY), fence="docs/examples/fence.toml", duration_s=3000.0,
                      clock="sim", log_dir=str(tmp_path), altitude_m=6.0,
                      pose_source="mocap", person_source="follow_target",
                      control_socket=str(sock), takeoff_timeout_s=30.0, land_timeout_s=30.0)
    cfg = AppConfig(drones=(DroneConfig(1, "px4", url=f"udpin://127.0.0.1:{BASE}",
                                        log=str(tmp_path / "d1.parquet")),),
                    flight=fl, mocap=FeedConfig(bind=f"127.0.0.1:{BASE + 60}"),
                    follow_target=FeedConfig(bind=f"127.0.0.1:{BASE + 61}"),
                    swarm=SwarmConfig(enabled=True, bind=f"127.0.0.1:{BASE + 70}",
                                      signing_key_hex=SWARM_KEY.hex()))
    rng = np.random.default_rng(2026)
    ft_valid = [FollowTargetFeed(*wc.origin).follow_target(0.1 * k, (k, -k, 0.0), (1, 0, 0), 0.3)
                for k in range(8)]
    mocap_valid = [MavCodec(b).pack(odometry_from_state(DroneState(0.0, b, (k, 2.0, 1.0)), k))
                   for k in range(4) for b in (0, 1, 2)]
    # what an attacker without the key can make: frames signed with another key, unsigned
    # frames (replays of frames the app has already taken are covered in test_flight_trust)
    mate = MavCodec(2, signing_key=bytes(32))
    swarm_valid = [mate.pack(odometry_from_state(DroneState(0.0, 2, (k, 0.0, 6.0)), k), 0.1 * k)
                   for k in range(8)] + [
        MavCodec(3).pack(odometry_from_state(DroneState(0.0, 3, (k, 1.0, 6.0)), k))
        for k in range(8)]
    ports = {"follow_target": (BASE + 61, _mutants(rng, ft_valid, N_FUZZ)),
             "mocap": (BASE + 60, _mutants(rng, mocap_valid, N_FUZZ)),
             "swarm": (BASE + 70, _mutants(rng, swarm_valid, N_FUZZ))}
    lines = _control_lines(rng, N_FUZZ)
    report = {}

    async def fuzz_and_spoof(app: FlightApp, stop: asyncio.Event):
        deadline = time.monotonic() + 420.0
        while app.drones == [] or app.drones[0].phase != "track":
            assert time.monotonic() < deadline, "never started tracking"
            await asyncio.sleep(0.05)
        socks = {f.name: f for f in app.feeds}
        socks["swarm"] = app.drones[0].swarm.socket

        # a plain socket: asyncio's transport silently skips empty datagrams
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.setblocking(False)
        tx.bind(("127.0.0.1", 0))
        tx_port = tx.getsockname()[1]
        ours = {}  # datagrams from the fuzzer handed to each core (the SITL's are not counted)

        def counting(name, inner):
            def on_datagram(data, now, addr):
                if addr[1] == tx_port:
                    ours[name] = ours.get(name, 0) + 1
                inner(data, now, addr)
            return on_datagram

        for name, sk in socks.items():
            sk.on_datagram = counting(name, sk.on_datagram)

        def accounted(name):  # handed to the core, or counted as lost in the kernel
            return ours.get(name, 0) + socks[name].kernel_dropped

        async def send(d, port):
            while True:
                try:
                    tx.sendto(d, ("127.0.0.1", port))
                    return
                except BlockingIOError:  # our send buffer is full: let the loop run
                    await asyncio.sleep(0)

        t_fuzz = time.monotonic()
        for name, (port, data) in ports.items():
            base = accounted(name)
            for i in range(0, len(data), WINDOW):
                for d in data[i:i + WINDOW]:
                    await send(d, port)
                # flow control: at most 2 windows in flight, far below the kernel's receive
                # buffer, so the fuzz reaches the core (a loss would still be counted)
                while accounted(name) - base < i - WINDOW and time.monotonic() < deadline:
                    await asyncio.sleep(0)
            probes = 0
            while accounted(name) - base < len(data) + probes and time.monotonic() < deadline:
                # a datagram after the fuzz brings the kernel's drop count along (again if
                # that one was dropped too)
                await send(b"probe", port)
                probes += 1
                await asyncio.sleep(0.05)
            report[name] = (ours.get(name, 0) - probes, socks[name].kernel_dropped)
        # the control socket: 100,000 lines over a few connections (each answered)
        answered = 0
        for c in range(0, len(lines), 10_000):
            reader, writer = await asyncio.open_unix_connection(str(sock), limit=2**20)
            chunk = lines[c:c + 10_000]
            for j in range(0, len(chunk), 500):
                writer.write(b"".join(chunk[j:j + 500]))
                await writer.drain()
                for _ in range(len(chunk[j:j + 500])):
                    r = await asyncio.wait_for(reader.readline(), 30)
                    answered += r.startswith(b"{")
            writer.close()
        report["control"] = answered
        report["fuzz_wall_s"] = time.monotonic() - t_fuzz
        report["after_fuzz_phase"] = app.drones[0].phase
        # the spoof: FOLLOW_TARGET from the person feed's own system id, 30 m east of the
        # real person, at 20 Hz of simulated time for 8 s, beside the real feed
        spoofer = FollowTargetFeed(*wc.origin)
        report["spoof"] = []
        t_end = world.t + 8.0
        while world.t < t_end and time.monotonic() < deadline:
            p, v, yaw = world.person_state()
            fake = (p[0] + 30.0, p[1], p[2])
            await send(spoofer.follow_target(world.t, fake, v, yaw), BASE + 61)
            report["spoof"].append((world.t, fake))
            t_next = world.t + 0.05
            while world.t < t_next and time.monotonic() < deadline:
                await asyncio.sleep(0.002)
        report["spoof_sent"] = len(report["spoof"])
        t_more = world.t + 3.0
        while world.t < t_more and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        report["control_errors"] = app._control.control_core.errors
        tx.close()
        stop.set()

    async def main():
        stop_sim = asyncio.Event()
        stop_app = asyncio.Event()
        sim = asyncio.create_task(serve(world, speed=1.0, stop=stop_sim))
        app = FlightApp(cfg, say=lambda s: report.setdefault("said", []).append(s))
        fz = asyncio.create_task(fuzz_and_spoof(app, stop_app))
        try:
            code = await asyncio.wait_for(app.run(stop_app), 560.0)
            assert fz.done() or report.get("spoof_sent"), "\n".join(report.get("said", []))
            await asyncio.wait_for(fz, 10.0)
        finally:
            fz.cancel()
            stop_sim.set()
            await asyncio.wait_for(sim, 10)
        return code, app

    code, app = asyncio.run(main())
    said = "\n".join(report.get("said", []))
    print({k: v for k, v in report.items() if k not in ("said", "spoof")})
    print("\n".join(app.trust_report()))
    assert code == X.OK, said
    assert report["after_fuzz_phase"] == "track", said  # the flight went on through the fuzz
    for name in ("follow_target", "mocap", "swarm"):
        # every fuzz datagram reached the core (plus the SITL's own traffic on the feeds)
        # (a datagram the kernel had to drop in a stall of the loop is counted, not lost)
        got, lost = report[name]
        assert got + lost >= N_FUZZ and got >= 0.99 * N_FUZZ, (name, got, lost)
    assert report["control"] == N_FUZZ  # every line answered
    assert report["control_errors"] >= N_FUZZ * 0.98  # refused (a few mutants are valid)
    ft = app.feed_cores["follow_target"]
    mc = app.feed_cores["mocap"]
    sw = app.drones[0].swarm.core
    for feed in app.feeds:
        assert feed.handler_errors == 0  # no core raised
    # every fuzz datagram is accounted for: parsed (and dropped by kind, ignored or used)
    assert sw.counters.received == 0  # no mutant of a signed frame got through
    c = sw.codec.counters
    assert c.forged + c.unsigned + c.bad > 0.9 * N_FUZZ
    assert ft.counters.bad > 0.4 * N_FUZZ and mc.counters.bad > 0.4 * N_FUZZ
    assert ft.gated >= report["spoof_sent"]  # every spoofed estimate refused
    assert len(set(t_policy := read_log(tmp_path / "d1.parquet").column(
        "policy_sha256").to_pylist())) == 1, t_policy  # no fuzzed line swapped the policy
    # the flight log shows the drops and the gate
    t = read_log(tmp_path / "d1.parquet").to_pydict()
    assert t["feed_dropped"][-1] >= 3 * 0.4 * N_FUZZ
    assert t["person_gated"][-1] >= report["spoof_sent"] and any(t["person_suspect"])
    # the estimate never went to the spoofed person, nor did the drone
    spoof_t = np.array([s[0] for s in report["spoof"]])
    spoof_p = np.array([s[1] for s in report["spoof"]])
    ts = np.array(t["t_s"])
    in_spoof = (ts >= spoof_t[0]) & (ts <= spoof_t[-1] + 3.0)
    assert in_spoof.sum() > 50
    j = np.clip(np.searchsorted(spoof_t, ts[in_spoof]), 0, len(spoof_t) - 1)
    col = {k: np.array(t[k])[in_spoof] for k in ("person_e_m", "person_n_m", "pos_e_m",
                                                  "pos_n_m")}
    d_est = np.hypot(col["person_e_m"] - spoof_p[j, 0], col["person_n_m"] - spoof_p[j, 1])
    assert np.nanmin(d_est) > 18.0, np.nanmin(d_est)  # the estimate stayed with the person
    # and the drone stayed with the estimate: nearer it than the spoof on every tick (how
    # far behind the person it flies depends on its airframe's safety settings)
    d_drone_spoof = np.hypot(col["pos_e_m"] - spoof_p[j, 0], col["pos_n_m"] - spoof_p[j, 1])
    d_drone_est = np.hypot(col["pos_e_m"] - col["person_e_m"], col["pos_n_m"] - col["person_n_m"])
    assert np.nanmin(d_drone_spoof - d_drone_est) > 0.0, np.nanmin(d_drone_spoof - d_drone_est)
    assert "feed follow_target (UNSIGNED)" in said and "gated" in said
