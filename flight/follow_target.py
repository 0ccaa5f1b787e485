"""The person from MAVLink FOLLOW_TARGET (144): QGroundControl's follow-me, or the SITL.

FOLLOW_TARGET carries WGS-84 lat/lon (degE7) and altitude (m AMSL) and a NED velocity; we
convert to the local ENU frame about the declared origin with pymap3d (geodetic -> ENU),
here and nowhere else. Heading: from attitude_q when the sender says it estimates attitude
(est_capabilities bit 8), else from the velocity when walking (> 0.2 m/s), else the last
one. Messages from other systems than ``sysid`` (0 = any) are ignored and counted.

Trust: with ``signing_key`` (``[follow_target] signing_key_hex``) only MAVLink 2 frames
signed with that key and newer than the stream's last are read; ``allow`` (a
:class:`~aircap.flight.mavwire.SourceAllowList`) limits the senders' addresses; ``gate``
(an :class:`aircap.safety.plausibility.PlausibilityGate`) drops estimates that jump
further than a person can move, so the last trusted one ages instead. Every drop is
counted by kind (:attr:`counters`).
"""

from __future__ import annotations

import math

import numpy as np
import pymap3d

from aircap.core.frames import (
    euler_from_rotation,
    rotation_from_quaternion,
    rotation_ned_frd_to_enu_flu,
)
from aircap.core.messages import PersonEstimate
from aircap.flight.mavwire import MavCodec, SourceAllowList

EST_POS, EST_VEL, EST_ACCEL, EST_ATT_RATES = 1, 2, 4, 8


class FollowTargetCore:
    def __init__(self, origin_lla: tuple[float, float, float], sysid: int = 250,
                 signing_key: bytes | None = None, allow: SourceAllowList | None = None,
                 gate=None, unix_offset_s: float | None = None):
        self.origin = origin_lla
        self.sysid = sysid
        self.codec = MavCodec(254, signing_key=signing_key, unix_offset_s=unix_offset_s)
        self.allow = allow if allow is not None else SourceAllowList()
        self.gate = gate
        self.latest: PersonEstimate | None = None
        self.updates = 0
        self.dropped = 0  # parsed FOLLOW_TARGETs that were not a usable position
        self.gated = 0  # implausible jumps (the gate's count)
        self._yaw = 0.0
        self.time_sink = None  # optional callback(sender time s): feeds a SimClock

    @property
    def counters(self):
        return self.codec.counters

    @property
    def signed(self) -> bool:
        return self.codec.signed

    def receive(self, data: bytes, now: float, addr=None) -> None:
        if not self.allow.allows(addr):
            self.codec.counters.wrong_source += 1
            return
        for m in self.codec.parse(data, now):
            if m.get_type() != "FOLLOW_TARGET" or (self.sysid and m.get_srcSystem() != self.sysid):
                self.codec.counters.ignored += 1
                continue
            # The sender's time feeds a simulated clock (SITL only): before anything is
            # trusted (that starts the clock), then only from accepted estimates, so a
            # spoofed time stamp cannot move the clock.
            bootstrap = self.gate is None or self.gate.trusted is None
            if bootstrap and self.time_sink is not None and m.timestamp > 0:
                self.time_sink(m.timestamp * 1e-3)  # ms since the sender's boot (sim time)
            est = self.convert(m, now)
            if est is None:
                self.dropped += 1
                continue
            if self.gate is not None and not self.gate.offer(est):
                self.gated += 1
                continue
            if not bootstrap and self.time_sink is not None and m.timestamp > 0:
                self.time_sink(m.timestamp * 1e-3)
            self.latest = est
            self._yaw = est.yaw_rad
            self.updates += 1

    def convert(self, m, now: float) -> PersonEstimate | None:
        lat, lon, alt = m.lat * 1e-7, m.lon * 1e-7, float(m.alt)
        if not (math.isfinite(alt) and -90 <= lat <= 90 and -180 <= lon <= 180):
            return None
        if lat == 0 and lon == 0:  # "unknown" position
            return None
        e, n, u = pymap3d.geodetic2enu(lat, lon, alt, *self.origin)
        vel = np.array(m.vel, dtype=float)
        if not (m.est_capabilities & EST_VEL) or not np.all(np.isfinite(vel)):
            vel = np.zeros(3)
        ve, vn, vu = vel[1], vel[0], -vel[2]
        q = np.asarray(m.attitude_q, dtype=float)
        yaw = self._yaw  # kept by receive() only once the estimate is accepted
        if (m.est_capabilities & EST_ATT_RATES) and np.all(np.isfinite(q)) and np.linalg.norm(q) > 0.5:
            R = rotation_ned_frd_to_enu_flu(rotation_from_quaternion(q))
            yaw = float(euler_from_rotation(R)[2])
        elif math.hypot(ve, vn) > 0.2:
            yaw = math.atan2(vn, ve)
        est = PersonEstimate(float(now), (float(e), float(n), float(u)),
                             (float(ve), float(vn), float(vu)), yaw, source="follow_target")
        return est if est.is_finite() else None

    def person(self) -> PersonEstimate | None:
        return self.latest

    @property
    def suspect(self) -> bool:
        return self.gate is not None and self.gate.suspect

    @property
    def bad_packets(self) -> int:
        c = self.codec.counters
        return c.bad + c.rejected_signature + c.wrong_source + self.dropped
