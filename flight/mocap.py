"""Motion-capture feed: MAVLink ODOMETRY (331) of every tracked body on one UDP port.

The SITL (and a Vicon/OptiTrack bridge) sends one ODOMETRY per body in MOCAP_NED or
LOCAL_NED about the hall's origin; the body id is the sender's MAVLink system id
(person = ``person_id``, default 0; drone i = i + 1, as the SITL does). Pure core; the
socket is :class:`aircap.flight.udpfeed.UdpFeed`. Each pose is stamped with our clock on
arrival, so ages are measured in the loop's time base.

Trust, as for FOLLOW_TARGET (:mod:`aircap.flight.follow_target`): an optional MAVLink 2
signing key (``[mocap] signing_key_hex``), a source allow-list, and a plausibility gate on
the person's body (``gate``) and on every other body (``body_gate``: a factory of one gate
per body, with a drone's limits), so that a forged or glitching pose of a drone ages
instead of jumping; drops are counted by kind.
"""

from __future__ import annotations

import math

from aircap.core.messages import DroneState, PersonEstimate
from aircap.flight.mavwire import MavCodec, SourceAllowList, state_from_odometry


class MocapCore:
    def __init__(self, person_id: int = 0, max_bodies: int = 64,
                 signing_key: bytes | None = None, allow: SourceAllowList | None = None,
                 gate=None, unix_offset_s: float | None = None, body_gate=None):
        self.person_id = person_id
        self.codec = MavCodec(254, signing_key=signing_key, unix_offset_s=unix_offset_s)
        self.allow = allow if allow is not None else SourceAllowList()
        self.gate = gate  # PlausibilityGate of the person's body, or None
        self.body_gate = body_gate  # callable -> a PlausibilityGate for another body, or None
        self._body_gates: dict = {}
        self.bodies_gated = 0
        self.bodies: dict[int, DroneState] = {}
        self.max_bodies = max_bodies
        self.dropped = 0
        self.gated = 0
        self.updates = 0
        self.on_update = None  # optional callback(body_id, state, msg)
        self.time_sink = None  # optional callback(sender time s): feeds a SimClock

    @property
    def counters(self):
        return self.codec.counters

    @property
    def signed(self) -> bool:
        return self.codec.signed

    @property
    def suspect(self) -> bool:
        return self.gate is not None and self.gate.suspect

    def receive(self, data: bytes, now: float, addr=None) -> None:
        if not self.allow.allows(addr):
            self.codec.counters.wrong_source += 1
            return
        for m in self.codec.parse(data, now):
            if m.get_type() != "ODOMETRY":
                self.codec.counters.ignored += 1
                continue
            bid = m.get_srcSystem()
            if bid not in self.bodies and len(self.bodies) >= self.max_bodies:
                self.dropped += 1
                continue
            gate = self._gate(bid)
            # the sender's time feeds a simulated clock (SITL only); a gated body's only once
            # accepted, or while nothing is trusted yet (that starts the clock)
            bootstrap = gate is None or gate.trusted is None
            if bootstrap and self.time_sink is not None and m.time_usec > 0:
                self.time_sink(m.time_usec * 1e-6)
            st = state_from_odometry(m, bid, now)
            if st is None:
                self.dropped += 1
                continue
            if gate is not None and not gate.offer(st):
                if bid == self.person_id:
                    self.gated += 1
                else:
                    self.bodies_gated += 1
                continue
            if not bootstrap and self.time_sink is not None and m.time_usec > 0:
                self.time_sink(m.time_usec * 1e-6)
            self.bodies[bid] = st
            self.updates += 1
            if self.on_update is not None:
                self.on_update(bid, st, m)

    def _gate(self, bid: int):
        if bid == self.person_id:
            return self.gate
        if self.body_gate is None:
            return None
        g = self._body_gates.get(bid)
        if g is None:  # bounded: only bodies that fit max_bodies get here
            g = self._body_gates[bid] = self.body_gate()
        return g

    def body(self, body_id: int) -> DroneState | None:
        return self.bodies.get(body_id)

    def person(self) -> PersonEstimate | None:
        s = self.bodies.get(self.person_id)
        if s is None:
            return None
        return PersonEstimate(s.t_s, s.position_enu_m, s.velocity_enu_m_s, s.yaw_rad,
                              position_std_m=math.nan, source="mocap")

    @property
    def bad_packets(self) -> int:
        c = self.codec.counters
        return c.bad + c.rejected_signature + c.wrong_source + self.dropped
