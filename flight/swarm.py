"""The swarm channel: each drone shares its pose with its teammates over UDP (MAVLink 2).

Each drone sends ODOMETRY (331, LOCAL_NED about the shared declared origin) from its own
system id (= drone id) to every peer at the swarm rate; MAVLink 2 signing is optional
(``swarm.signing_key_hex``; then unsigned or forged packets are dropped and counted).

:class:`SwarmCore` is pure (bytes + ``now`` in, teammate table out); :class:`SwarmChannel`
is its asyncio UDP shell. A teammate that goes silent stays in the table with its age
growing: the safety layer and the failsafe machine decide when it has aged out.

Person measurements (cooperative fusion, ``flight.person_source = "detector"``) travel on
the same channel as DEBUG_FLOAT_ARRAY (350) named ``aircap_pm``: aircap's own payload, world
ENU (not a MAVLink frame), carrying the measurement's *age* at sending rather than its time
stamp, so the receiver stamps it in its own clock (arrival time - age), the way poses are
stamped on arrival. Received ones wait in a bounded queue (:meth:`SwarmCore.drain_measurements`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from aircap.core.messages import DroneState
from aircap.flight.mavwire import (
    MavCodec,
    SourceAllowList,
    odometry_from_state,
    state_from_odometry,
)
from aircap.flight.udpfeed import UdpFeed

PM_NAME = "aircap_pm"
_PM_KINDS = ("box", "marker")
MAX_MEASUREMENT_AGE_S = 5.0


@dataclass
class SwarmCounters:
    sent: int = 0
    received: int = 0
    own_echo: int = 0
    dropped: int = 0
    send_errors: int = 0
    measurements_sent: int = 0
    measurements_received: int = 0
    measurements_dropped: int = 0
    wrong_source: int = 0
    gated: int = 0  # teammate poses that failed the plausibility gate


class SwarmCore:
    """Teammate table of one drone, fed with datagrams."""

    def __init__(self, drone_id: int, signing_key: bytes | None = None, max_teammates: int = 32,
                 allow: SourceAllowList | None = None, gate_limits=None,
                 unix_offset_s: float | None = None):
        self.drone_id = drone_id
        self.codec = MavCodec(drone_id, signing_key=signing_key, unix_offset_s=unix_offset_s)
        self.max_teammates = max_teammates
        self.allow = allow if allow is not None else SourceAllowList()
        self.gate_limits = gate_limits  # aircap.safety.plausibility.Limits, or None
        self._gates: dict = {}
        self._mates: dict[int, DroneState] = {}
        self.counters = SwarmCounters()
        self._pm: deque = deque(maxlen=64)  # received person measurements, newest kept

    def encode_measurement(self, m, now: float) -> bytes | None:
        """One PersonMeasurement as DEBUG_FLOAT_ARRAY ``aircap_pm`` (None if not sendable)."""
        from pymavlink.dialects.v20 import common as mav2

        age = now - m.t_s
        c = m.covariance
        vals = [age, *m.position_enu_m, c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2], c[2, 2],
                m.yaw_rad, m.yaw_std_rad, float(_PM_KINDS.index(m.kind)
                                                 if m.kind in _PM_KINDS else 0)]
        if not (math.isfinite(age) and all(math.isfinite(v) for v in vals[:10])):
            return None
        data = [float(v) for v in vals] + [0.0] * (58 - len(vals))
        t_us = int(max(now, 0.0) * 1e6) if math.isfinite(now) else 0
        msg = mav2.MAVLink_debug_float_array_message(t_us, PM_NAME.encode(), m.source_id, data)
        self.counters.measurements_sent += 1
        return self.codec.pack(msg, now)

    def _decode_measurement(self, m, now: float):
        from aircap.detectors.types import PersonMeasurement

        name = m.name.decode("latin-1") if isinstance(m.name, bytes) else str(m.name)
        if name.rstrip("\x00") != PM_NAME:
            return None
        d = list(m.data)
        age = d[0]
        if not (math.isfinite(age) and -0.5 <= age <= MAX_MEASUREMENT_AGE_S):
            return None
        xx, xy, xz, yy, yz, zz = d[4:10]
        kind = int(d[12]) if math.isfinite(d[12]) else 0
        pm = PersonMeasurement(
            t_s=now - max(age, 0.0), source_id=int(m.array_id),
            position_enu_m=(d[1], d[2], d[3]),
            covariance_m2=(xx, xy, xz, xy, yy, yz, xz, yz, zz), yaw_rad=d[10],
            yaw_std_rad=d[11], kind=_PM_KINDS[kind] if 0 <= kind < len(_PM_KINDS) else "box")
        return pm if pm.is_valid() else None

    def drain_measurements(self) -> list:
        """Teammates' person measurements received since the last call (our time base)."""
        out = list(self._pm)
        self._pm.clear()
        return out

    def encode(self, own: DroneState, now: float) -> bytes:
        self.counters.sent += 1
        t_us = int(max(now, 0.0) * 1e6) if math.isfinite(now) else 0
        return self.codec.pack(odometry_from_state(own, t_us), now)

    def _plausible(self, st: DroneState) -> bool:
        if self.gate_limits is None:
            return True
        g = self._gates.get(st.drone_id)
        if g is None:
            from aircap.safety.plausibility import PlausibilityGate

            g = self._gates[st.drone_id] = PlausibilityGate(self.gate_limits)
        if g.offer(st):
            return True
        self.counters.gated += 1
        return False

    @property
    def suspect_teammates(self) -> tuple[int, ...]:
        """Ids of teammates whose latest poses failed the plausibility gate."""
        return tuple(sorted(i for i, g in self._gates.items() if g.suspect))

    def receive(self, data: bytes, now: float, addr=None) -> int:
        """Take one datagram; returns how many teammate updates it carried."""
        if not self.allow.allows(addr):
            self.counters.wrong_source += 1
            return 0
        n = 0
        for m in self.codec.parse(data, now):
            typ = m.get_type()
            if typ == "DEBUG_FLOAT_ARRAY" and m.get_srcSystem() != self.drone_id:
                pm = self._decode_measurement(m, now)
                if pm is None or pm.source_id == self.drone_id:
                    self.counters.measurements_dropped += 1
                else:
                    self._pm.append(pm)
                    self.counters.measurements_received += 1
                continue
            if typ != "ODOMETRY":
                self.codec.counters.ignored += 1
                continue
            sid = m.get_srcSystem()
            if sid == self.drone_id:
                self.counters.own_echo += 1
                continue
            if sid not in self._mates and len(self._mates) >= self.max_teammates:
                self.counters.dropped += 1
                continue
            st = state_from_odometry(m, sid, now)  # stamped on arrival, in our clock
            if st is None:
                self.counters.dropped += 1
                continue
            if not self._plausible(st):
                continue
            self._mates[sid] = st
            self.counters.received += 1
            n += 1
        return n

    def ingest(self, state: DroneState, now: float) -> None:
        """A teammate flown by this same process: no wire, stamped on arrival like the rest."""
        if state.drone_id == self.drone_id or not state.is_finite():
            return
        st = DroneState(now, state.drone_id, state.position_enu_m, state.velocity_enu_m_s,
                        state.yaw_rad, state.roll_rad, state.pitch_rad)
        if not self._plausible(st):
            return
        self._mates[state.drone_id] = st
        self.counters.received += 1

    def teammates(self, now: float) -> tuple[tuple[DroneState, float], ...]:
        """Every teammate ever heard, with its age (s), ordered by id."""
        return tuple((s, max(0.0, now - s.t_s)) for _, s in sorted(self._mates.items()))

    @property
    def bad_packets(self) -> int:
        c = self.codec.counters
        return c.bad + c.rejected_signature + self.counters.dropped + self.counters.wrong_source


class SwarmChannel:
    """UDP shell: binds ``bind``, sends to ``peers``; the clock gives receive times."""

    def __init__(self, core: SwarmCore, bind: tuple[str, int], peers: list[tuple[str, int]],
                 clock, local_peers: list | None = None):
        self.core = core
        self.bind = bind
        self.peers = list(peers)
        self.clock = clock
        # Channels of drones flown by this same process: their poses are handed over
        # directly (no encode / loopback / decode: 90 datagrams per second per pair saved).
        self.local_peers = list(local_peers or [])
        self.muted = False  # tests: a teammate that goes silent
        self.socket = UdpFeed(bind, core.receive, clock)

    async def start(self) -> None:
        await self.socket.start()

    def send(self, own: DroneState, now: float) -> None:
        if self.muted:
            return
        for ch in self.local_peers:
            ch.core.ingest(own, now)
        if self.socket.sock is None or not self.peers:
            return
        data = self.core.encode(own, now)
        for p in self.peers:
            if not self.socket.sendto(data, p):
                self.core.counters.send_errors += 1

    def teammates(self, now: float):
        return self.core.teammates(now)

    def send_measurements(self, measurements, now: float) -> None:
        """Share person measurements with the peers of other processes (siblings in this
        process get them from the detector source directly)."""
        if self.muted or self.socket.sock is None or not self.peers:
            return
        for m in measurements[-8:]:  # bounded: the newest few of one frame
            data = self.core.encode_measurement(m, now)
            if data is None:
                continue
            for p in self.peers:
                if not self.socket.sendto(data, p):
                    self.core.counters.send_errors += 1

    def close(self) -> None:
        self.socket.close()
