"""The signed vehicle link end to end: :class:`~aircap.flight.mavsdk_link.MavsdkLink` with
``drone.signing_key_hex`` set (MAVSDK -> signing relay -> vehicle) against aircap's
ArduCopter-like SITL holding the same key (sim_sitl/mav_signing.py), then with a wrong key;
and, where the binary is there, against the real ArduCopter 4.7 SITL keyed with
SETUP_SIGNING (marker ``autopilot``).

Loopback only; UDP 36540-36599 belong to this file; the real ArduCopter runs in its own
network namespace (``unshare -rn``). Every wait is bounded in wall time.
"""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import pytest

pytest.importorskip("mavsdk")

from pymavlink.dialects.v20 import common as M  # noqa: E402

from aircap.flight.clock import MonotonicClock  # noqa: E402
from aircap.flight.config import DroneConfig, FlightConfig  # noqa: E402
from aircap.flight.links import LinkError  # noqa: E402
from aircap.flight.signing_relay import SigningRelayConfig  # noqa: E402
from aircap.sim_sitl import mav_signing  # noqa: E402
from aircap.sim_sitl.ardupilot import ArduCopterConfig, ArduCopterVehicle, CopterMode  # noqa: E402
from aircap.sim_sitl.kinematic import KinematicVehicle  # noqa: E402
from aircap.sim_sitl.mav_udp import MavUdpConfig, Px4UdpRunner, signing_timestamp0  # noqa: E402

KEY = mav_signing.key_from_passphrase("aircap vehicle link")
WRONG = mav_signing.key_from_passphrase("not the vehicle's key")
CLIENT_PORT, VEHICLE_PORT = 36540, 36580  # the vehicle sends to 36540, listens on 36580


def _copter(key: bytes) -> ArduCopterVehicle:
    model = KinematicVehicle()
    model.reset((0.0, 0.0, 0.0), 0.0)
    cfg = ArduCopterConfig(ekf_gps_delay_s=1.0, signing=mav_signing.SigningConfig(
        secret_key=key, timestamp0=signing_timestamp0()))
    return ArduCopterVehicle(0, model, cfg)


def _runner(v) -> Px4UdpRunner:
    return Px4UdpRunner([v], speed=2.0, configs=[MavUdpConfig(
        bind_port=VEHICLE_PORT, remote_port=CLIENT_PORT)])


def _link(key: bytes, connect_timeout_s: float = 10.0):
    from aircap.flight.mavsdk_link import MavsdkLink

    d = DroneConfig(1, "ardupilot", url=f"udpin://127.0.0.1:{CLIENT_PORT}",
                    signing_key_hex=key.hex(), signing_link_id=5)
    fl = FlightConfig(connect_timeout_s=connect_timeout_s, command_timeout_s=5.0)
    return MavsdkLink(d, fl, MonotonicClock())


async def _until(pred, timeout_s: float, step_s: float = 0.05) -> bool:
    for _ in range(int(timeout_s / step_s) + 1):
        if pred():
            return True
        await asyncio.sleep(step_s)
    return pred()


@pytest.mark.sitl
def test_mavsdk_link_flies_the_signed_arducopter_emulation():
    """Same key: MAVSDK connects through the relay, telemetry flows, the vehicle arms and
    takes off on commands that reached it signed; nothing unsigned or forged anywhere."""
    v = _copter(KEY)

    async def main():
        async with _runner(v) as runner:
            link = _link(KEY)
            try:
                await asyncio.wait_for(link.connect(), 20.0)
                assert link.signing is not None
                await asyncio.wait_for(link.wait_healthy(), 10.0)
                assert link.state() is not None  # a pose from signed telemetry
                await asyncio.wait_for(link.arm(), 20.0)
                assert v.armed
                await asyncio.wait_for(link.takeoff(3.0), 10.0)
                assert await runner.wait_until(1e9, lambda: v.state.position_enu_m[2] > 2.5,
                                               15.0)
                assert await _until(lambda: (link.state() is not None
                                             and link.state().position_enu_m[2] > 2.0), 5.0)
                await asyncio.wait_for(link.land(), 10.0)
                assert await runner.wait_until(1e9, lambda: v.copter_mode is CopterMode.LAND,
                                               10.0)
            finally:
                await asyncio.wait_for(link.close(), 10.0)
            return link.signing

    c = asyncio.run(asyncio.wait_for(main(), 90.0))
    assert c["tx_signed"] >= 10 and c["rx_accepted"] > 50, c
    for k in ("rx_bad_signature", "rx_unsigned", "rx_replayed", "rx_stale", "rx_malformed",
              "tx_bad_crc", "tx_unknown_message", "tx_bad_flags", "tx_malformed"):
        assert c[k] == 0, (k, c)
    # the vehicle saw only signed frames, every one with a good signature
    assert v.drops["unsigned"] == 0 and v.drops["bad_signature"] == 0, dict(v.drops)
    assert v.stats["rx.COMMAND_LONG"] > 0 and v.stats["rx.HEARTBEAT"] > 0


@pytest.mark.sitl
def test_a_wrong_key_lets_nothing_through_either_way_and_the_counters_say_so():
    from aircap.flight.signing_relay_udp import SigningRelay

    v = _copter(KEY)

    async def main():
        async with _runner(v) as runner:
            link = _link(WRONG, connect_timeout_s=3.0)
            try:
                with pytest.raises(LinkError, match="wrong signature"):
                    await asyncio.wait_for(link.connect(), 15.0)
            finally:
                await asyncio.wait_for(link.close(), 10.0)
            c_link = link.signing
            # toward the vehicle: an arm command signed with the wrong key is refused
            drops0 = v.drops["bad_signature"]
            with SigningRelay(SigningRelayConfig(WRONG),
                              f"udpout://127.0.0.1:{VEHICLE_PORT}") as relay:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    mav = M.MAVLink(None, srcSystem=245, srcComponent=191)
                    arm = M.MAVLink_command_long_message(
                        1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
                    for _ in range(5):
                        s.sendto(arm.pack(mav), ("127.0.0.1", relay.mavsdk_port))
                        await asyncio.sleep(0.1)
                    assert await runner.wait_until(
                        1e9, lambda: v.drops["bad_signature"] >= drops0 + 5, 5.0)
                finally:
                    s.close()
                c_out = relay.counters
            return c_link, c_out, drops0

    c_link, c_out, drops0 = asyncio.run(asyncio.wait_for(main(), 60.0))
    assert c_link["rx_bad_signature"] > 5 and c_link["rx_accepted"] == 0, c_link
    assert c_link["tx_no_vehicle"] > 0  # nothing verified from the vehicle: no peer to send to
    assert c_out["tx_signed"] == 5
    assert v.drops["bad_signature"] >= drops0 + 5 and not v.armed
    assert v.stats.get("rx.COMMAND_LONG", 0) == 0


# ---------------------------------------------------------------------------- real ArduCopter
APM_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "autopilots" / \
    "arducopter-4.7.0-dev"


@pytest.mark.autopilot
@pytest.mark.sitl
def test_real_arducopter_refuses_unsigned_and_flies_through_the_relay(tmp_path):
    """ArduCopter 4.7 SITL keyed by SETUP_SIGNING on SERIAL1: unsigned and wrongly signed
    commands go unanswered there, its telemetry is signed, and MavsdkLink with the key
    connects through the relay, arms, takes off and lands. (SERIAL0 is ArduPilot's channel
    0, which accepts unsigned frames whatever the key: the probe checks that too.) The probe
    runs inside `unshare -rn` (its own loopback: no port clash), as this file run as a
    script."""
    if not (APM_DIR / "arducopter").exists():
        pytest.skip(f"real ArduCopter SITL not found at {APM_DIR}")
    from aircap.sim_sitl.autopilots import netns_ok

    why = netns_ok()
    if why:
        pytest.skip(f"no private network namespace for the real autopilot: {why}")
    r = subprocess.run(
        ["unshare", "-rn", "sh", "-c",
         f'ip link set lo up && exec "{sys.executable}" "{__file__}" apm-probe "{tmp_path}"'],
        capture_output=True, text=True, timeout=200)
    out = r.stdout + r.stderr
    assert r.returncode == 0 and "PROBE OK" in r.stdout, out[-6000:]


def _apm_probe(work: Path) -> int:
    """Inside the namespace: start ArduCopter, key it, check it, fly it through the relay."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    from aircap.flight.mavsdk_link import MavsdkLink
    from aircap.flight.signing_relay import SIGNING_EPOCH_UNIX_S

    work.mkdir(parents=True, exist_ok=True)
    (work / "instance.parm").write_text("SYSID_THISMAV 1\n")
    speedup = os.environ.get("AP_SPEEDUP", "3")
    # start.sh's command line plus SERIAL1 (start.sh gives SERIAL0 only, channel 0, which
    # ArduPilot never authenticates); this process stays its parent, as SITL needs.
    with open(work / "arducopter.log", "w") as log:
        proc = subprocess.Popen(
            [str(APM_DIR / "arducopter"), "--model", "+", "--speedup", speedup,
             "--home", "-35.363261,149.165230,584,353",
             "--defaults", f"{APM_DIR / 'copter.parm'},{work / 'instance.parm'}", "-I", "0",
             "-w", "--serial0", "udpclient:127.0.0.1:14550",
             "--serial1", "udpclient:127.0.0.1:14560"],
            cwd=work, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    print("arducopter pid", proc.pid, "speedup", speedup)

    def wall_ts() -> int:
        return int((datetime.now(UTC).timestamp() - SIGNING_EPOCH_UNIX_S) * 1e5)

    def answered(c, secs: float = 2.0):
        """The COMMAND_ACK result of REQUEST_MESSAGE(AUTOPILOT_VERSION), None if none."""
        c.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
        t = time.monotonic()
        while time.monotonic() - t < secs:
            m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
            if m is not None and m.command == M.MAV_CMD_REQUEST_MESSAGE:
                return m.result
        return None

    def signed_share(c, secs: float = 1.5) -> tuple[int, int]:
        for _ in range(10_000):  # what was sent before now (before the key) is not counted
            if c.recv_match(blocking=False) is None:
                break
        signed = unsigned = 0
        t = time.monotonic()
        while time.monotonic() - t < secs:
            m = c.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            buf = m.get_msgbuf()
            if buf[0] == 0xFD and buf[2] & 1:
                signed += 1
            else:
                unsigned += 1
        return signed, unsigned

    checks: list[tuple[str, bool, object]] = []

    def check(name: str, ok: bool, detail: object = "") -> None:
        checks.append((name, bool(ok), detail))
        print(("ok   " if ok else "FAIL ") + name, detail)

    try:
        c1 = mavutil.mavlink_connection("udpin:127.0.0.1:14560", dialect="ardupilotmega",
                                        source_system=245, source_component=191)
        c1.mav.robust_parsing = True
        check("heartbeat on SERIAL1", c1.wait_heartbeat(timeout=30) is not None)
        check("no key yet: unsigned command answered", answered(c1) == 0)
        c1.mav.setup_signing_send(1, 1, list(KEY), wall_ts())  # unsigned, on SERIAL1
        time.sleep(1.0)
        s, u = signed_share(c1)
        check("after SETUP_SIGNING: telemetry on SERIAL1 signed", s > 0 and u == 0, (s, u))
        check("unsigned command on SERIAL1 not answered", answered(c1) is None)
        c1.setup_signing(WRONG, sign_outgoing=True, initial_timestamp=wall_ts(),
                         allow_unsigned_callback=lambda _m, _i: True)
        check("wrongly signed command on SERIAL1 not answered", answered(c1) is None)
        c1.setup_signing(KEY, sign_outgoing=True, initial_timestamp=wall_ts() + 1000,
                         allow_unsigned_callback=lambda _m, _i: True)
        check("signed command on SERIAL1 answered", answered(c1) == 0)
        c1.mav.signing.sign_outgoing = False
        c1.mav.setup_signing_send(1, 1, list(WRONG), wall_ts())  # an unsigned key change
        time.sleep(0.5)
        c1.mav.signing.sign_outgoing = True
        check("unsigned SETUP_SIGNING on SERIAL1 ignored once keyed", answered(c1) == 0)
        c0 = mavutil.mavlink_connection("udpin:127.0.0.1:14550", dialect="ardupilotmega",
                                        source_system=245, source_component=191)
        c0.mav.robust_parsing = True
        c0.wait_heartbeat(timeout=10)
        check("SERIAL0 (channel 0) answers unsigned commands even when keyed",
              answered(c0) == 0)
        # ... and takes an unsigned SETUP_SIGNING from anyone: the key is replaced
        c0.mav.setup_signing_send(1, 1, list(WRONG), wall_ts())
        time.sleep(0.5)
        check("unsigned SETUP_SIGNING on SERIAL0 replaces the key", answered(c1) is None)
        c1.setup_signing(WRONG, sign_outgoing=True, initial_timestamp=wall_ts() + 2000,
                         allow_unsigned_callback=lambda _m, _i: True)
        check("... the new key works on SERIAL1", answered(c1) == 0)
        c0.mav.setup_signing_send(1, 1, list(KEY), wall_ts())  # back to the test's key
        time.sleep(0.5)
        c0.close()
        c1.close()

        async def fly():
            d = DroneConfig(1, "ardupilot", url="udpin://127.0.0.1:14560",
                            signing_key_hex=KEY.hex(), signing_link_id=7)
            fl = FlightConfig(connect_timeout_s=20.0, command_timeout_s=10.0,
                              origin_lla=(-35.363261, 149.165230, 584.0))  # start.sh's home
            link = MavsdkLink(d, fl, MonotonicClock())
            texts: list[str] = []

            async def collect():
                async for t in link.telemetry.subscribe_status_text():
                    texts.append(t.text)

            task = None
            try:
                await asyncio.wait_for(link.connect(), 30.0)
                task = asyncio.create_task(collect())
                await asyncio.wait_for(link.wait_healthy(), 30.0)
                check("telemetry through the relay", link.state() is not None)
                # ArduCopter arms in STABILIZE before its EKF uses GPS, but the take-off's
                # switch to GUIDED is refused until then (ActionResult.FAILED), and a copter
                # armed on the ground disarms again after DISARM_DELAY: arm + take off,
                # retried (bounded) until the EKF is ready.
                t0 = time.monotonic()
                refusals = []
                for _ in range(40):
                    await asyncio.wait_for(link.arm(), 100.0)
                    try:
                        await asyncio.wait_for(link.takeoff(3.0), 20.0)
                        break
                    except Exception as e:  # noqa: BLE001 - retried, reported below
                        refusals.append(repr(e))
                        await asyncio.sleep(1.0)
                check("armed through the relay", await _until(lambda: link.armed, 5.0, 0.1),
                      f"after {time.monotonic() - t0:.1f} s, take-off refused "
                      f"{len(refusals)} times {refusals[-1:]}")
                up = await _until(lambda: link.state() is not None
                                  and link.state().position_enu_m[2] > 2.0, 40.0, 0.2)
                check("took off through the relay", up,
                      None if link.state() is None else link.state().position_enu_m)
                await asyncio.wait_for(link.land(), 20.0)
            finally:
                print("vehicle mode", link.vehicle_mode, "STATUSTEXT:", texts)
                if task is not None:
                    task.cancel()
                await asyncio.wait_for(link.close(), 10.0)
            c = link.signing
            check("relay: frames accepted, none refused", c["rx_accepted"] > 100 and
                  c["rx_bad_signature"] == c["rx_unsigned"] == c["rx_replayed"] == 0, c)

        asyncio.run(fly())
    except Exception as e:  # noqa: BLE001 - reported as a failed check
        check("probe ran to the end", False, repr(e))
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    failed = [n for n, ok, _ in checks if not ok]
    print("PROBE OK" if not failed else f"PROBE FAILED: {failed}")
    return 0 if not failed else 1


if __name__ == "__main__":  # the real-ArduCopter probe, inside its network namespace
    if len(sys.argv) == 3 and sys.argv[1] == "apm-probe":
        sys.exit(_apm_probe(Path(sys.argv[2])))
    sys.exit(f"usage: {sys.argv[0]} apm-probe WORKDIR")
