"""DJI Tello link: the asyncio shell around :class:`aircap.flight.tello_client.TelloClient`.

Two UDP sockets per drone, both on configurable addresses (so several Tellos, or the SITL's
emulators on 127.0.0.2, 127.0.0.3..., can be flown from one host): the command socket
(``local_address:local_cmd_port`` -> ``address:cmd_port``) and the state socket bound to
``local_address:state_port``. The pose comes from the mocap feed (body id = drone id); the
Tello's own state gives battery and a liveness signal. Velocity goes out as ``rc`` shares
at the loop rate. A Tello has no return-to-home: ``return`` lands.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math

from aircap.core.messages import DroneState, VelocityCommand
from aircap.flight.config import DroneConfig, FlightConfig
from aircap.flight.links import LinkError, VehicleLink
from aircap.flight.tello_client import TelloClient, velocity_to_rc

_log = logging.getLogger(__name__)


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, on_data):
        self.on_data = on_data

    def datagram_received(self, data, addr):
        self.on_data(data)

    def error_received(self, exc):
        pass


class TelloLink(VehicleLink):
    kind = "tello"

    def __init__(self, d: DroneConfig, fl: FlightConfig, clock, mocap):
        super().__init__(d.id)
        self.tcfg = d.tello
        self.fl = fl
        self.clock = clock
        self.mocap = mocap
        self.client = TelloClient(self.tcfg)
        self._cmd_tr = None
        self._state_tr = None
        self._task: asyncio.Task | None = None
        self._wake = asyncio.Event()
        self._rc_active = False

    async def connect(self) -> None:
        loop = asyncio.get_running_loop()
        t = self.tcfg
        self._cmd_tr, _ = await loop.create_datagram_endpoint(
            lambda: _Proto(lambda b: self.client.receive_reply(self.clock.now(), b)),
            local_addr=(t.local_address, t.local_cmd_port), remote_addr=(t.address, t.cmd_port))
        self._state_tr, _ = await loop.create_datagram_endpoint(
            lambda: _Proto(self._on_state), local_addr=(t.local_address, t.state_port))
        self._task = asyncio.create_task(self._pump())
        res = await self._request("command")
        if not res.ok:
            raise LinkError(f"Tello at {t.address}:{t.cmd_port} did not enter SDK mode "
                            f"({res.reply})")

    def _on_state(self, data: bytes) -> None:
        st = self.client.receive_state(self.clock.now(), data)
        if st is not None:
            self.battery_remaining = st.get("bat", math.nan) / 100.0
            self.in_air = st.get("h", 0) > 20 or st.get("tof", 0) > 30

    async def _pump(self) -> None:
        while True:
            for d in self.client.poll(self.clock.now()):
                try:
                    self._cmd_tr.sendto(d)
                except OSError:
                    self.client.counters.send_errors += 1  # a command is retried, rc re-sent
            self._wake.clear()
            # The 50 ms timeout is the pump's period, not an error: the client polls again.
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), 0.05)

    # Motion commands answer when the motion is done (seconds) and must never be re-sent
    # (a second "takeoff" gets "error Already flying"): long timeout, no retry.
    MOTION = {"takeoff": 20.0, "land": 30.0, "emergency": 2.0}

    async def _request(self, text: str):
        """Send a command that answers; wait for its result (bounded by its retries)."""
        t = self.tcfg
        if text in self.MOTION:
            self.client.send(text, timeout_s=self.MOTION[text], retries=0)
            limit = self.MOTION[text] + 1.0
        else:
            self.client.send(text)
            limit = t.command_timeout_s * (t.command_retries + 1) + 1.0
        self._wake.set()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + limit * 20  # the client's time may be simulated
        while loop.time() < deadline:
            for r in self.client.results():
                if r.text == text:
                    return r
            await asyncio.sleep(0.01)
        raise LinkError(f"Tello {text!r}: no result")

    async def wait_healthy(self) -> None:
        while True:
            if self.client.state is not None and self.state() is not None:
                return
            await asyncio.sleep(0.05)

    async def arm(self) -> None:
        self.armed = True  # a Tello arms itself on take-off

    async def takeoff(self, altitude_m: float) -> None:
        res = await self._request("takeoff")
        if not res.ok:
            raise LinkError(f"Tello takeoff refused: {res.reply}")
        # climb from its ~0.8 m take-off height to the configured altitude with rc (the
        # app waits for the altitude; offboard then takes over the rc stream)
        self._climb_to = altitude_m
        self._rc_active = True
        self._climb_task = asyncio.create_task(self._climb(altitude_m))

    async def _climb(self, altitude_m: float) -> None:
        t_end = self.clock.now() + 60.0
        while self.mode not in ("offboard", "land", "hold") and self.clock.now() < t_end:
            s = self.state()
            vz = 0.0 if s is None else max(-1.0, min(1.0, altitude_m - s.position_enu_m[2]))
            self.client.rc(self.clock.now(), velocity_to_rc(
                (0.0, 0.0, vz), 0.0, self.tcfg.max_speed_m_s, self.tcfg.max_yaw_rate_rad_s))
            self._wake.set()
            await self.clock.sleep_until(self.clock.now() + 0.1)

    async def start_offboard(self) -> None:
        self._rc_active = True
        self.mode = "offboard"

    def set_command(self, cmd: VelocityCommand) -> None:
        if not self._rc_active:
            return
        if self.mode != "offboard":  # the climb task owns rc during take-off
            return
        v = cmd.velocity_heading_m_s
        rc = velocity_to_rc(v, cmd.yaw_rate_rad_s, self.tcfg.max_speed_m_s,
                            self.tcfg.max_yaw_rate_rad_s)
        self.client.rc(self.clock.now(), rc)
        self._wake.set()

    async def hold(self) -> None:
        self.client.rc(self.clock.now(), (0, 0, 0, 0))
        self._wake.set()
        self.mode = "hold"

    async def land(self) -> None:
        self._rc_active = False
        self.mode = "land"
        self.client.rc(self.clock.now(), (0, 0, 0, 0))
        res = await self._request("land")
        if not res.ok:
            raise LinkError(f"Tello land refused: {res.reply}")

    async def terminate(self) -> None:
        self._rc_active = False
        self.client.clear_queue()
        await self._request("emergency")

    async def disarm(self) -> None:
        self.armed = False

    def emergency_hold_blocking(self) -> None:
        # The Tello hovers on rc 0 0 0 0; sending from this thread is safe for UDP sockets.
        tr = self._cmd_tr
        if tr is not None:
            try:
                tr.get_extra_info("socket").send(b"rc 0 0 0 0")
            except OSError as e:  # the watchdog's hold did not go out: say so, from this thread
                self.client.counters.send_errors += 1
                _log.warning("drone %d: watchdog hold 'rc 0 0 0 0' not sent (%r)",
                             self.drone_id, e)
        self.mode = "hold (watchdog)"

    def state(self) -> DroneState | None:
        if self.mocap is None:
            return None
        return self.mocap.body(self.drone_id)

    def link_age(self, now: float) -> float:
        s = self.state()
        mocap_age = now - s.t_s if s is not None else math.inf
        return max(mocap_age, self.client.state_age(now))

    async def close(self) -> None:
        ct = getattr(self, "_climb_task", None)
        if ct is not None:
            ct.cancel()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):  # we cancelled it: its normal end
                await self._task
        for tr in (self._cmd_tr, self._state_tr):
            if tr is not None:
                tr.close()
