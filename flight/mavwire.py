"""MAVLink 2 encode/decode for the app's own channels (swarm, mocap, FOLLOW_TARGET).

pymavlink's generated ``common`` dialect does the wire format and signing; this module only
converts between our ENU/FLU messages and the NED/FRD fields of ODOMETRY (331) and
FOLLOW_TARGET (144). It is the MAVLink edge for these channels: nothing else in the app
sees NED.

Bytes that do not parse, fail their CRC or (with a signing key) are unsigned or badly
signed are dropped and counted, never raised.
"""

from __future__ import annotations

import hashlib
import ipaddress
import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mav2

from aircap.core.frames import (
    enu_to_ned,
    euler_from_rotation,
    quaternion_from_rotation,
    rotation_enu_flu_to_ned_frd,
    rotation_from_euler,
    rotation_from_quaternion,
    rotation_ned_frd_to_enu_flu,
)
from aircap.core.messages import DroneState

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_MOCAP_NED = 14
MAV_FRAME_LOCAL_FRD = 20
MAV_FRAME_BODY_FRD = 12
MAV_COMP_ID_ONBOARD_COMPUTER = 191
# Signing timestamps count 10 us units since 2015-01-01 (MAVLink 2 signing spec). We use the
# caller's clock plus this offset, so a restarted sender with a fresh clock is still newer
# than nothing; a receiver rejects a stream whose timestamps go backwards.
_SIGN_EPOCH_OFFSET = 1
SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z


@dataclass
class WireCounters:
    packets: int = 0
    messages: int = 0
    bad: int = 0  # bytes that did not parse (CRC, truncation, unknown)
    rejected_signature: int = 0  # unsigned + forged + replayed (the three below)
    unsigned: int = 0  # a signing key is set and the frame carries no signature
    forged: int = 0  # signed, but the signature does not match our key
    replayed: int = 0  # good signature, timestamp not newer than the stream's last
    wrong_source: int = 0  # from an address outside the feed's allow-list
    ignored: int = 0  # parsed but not for us (other message or system)


class _VerifyingMAVLink(mav2.MAVLink):
    """pymavlink's parser with the incoming signature check done in the safe order.

    pymavlink 2.4's ``check_signature`` stores a stream's timestamp *before* it compares
    the signature, so one forged frame with a timestamp near 2**48 makes every later
    genuine frame of that stream look replayed: a denial of service by anyone who can send
    us a datagram. Here the signature is checked first; only a frame signed with our key
    moves the stream's timestamp, and the outcome is counted by kind.
    """

    counters: WireCounters
    _signed_seen = False

    def check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:
        self._signed_seen = True  # a failed check: the unsigned callback follows, not counted
        c = self.counters
        h = hashlib.sha256()
        h.update(self.signing.secret_key)
        h.update(msgbuf[:-6])
        if h.digest()[:6] != bytes(msgbuf[-6:]):
            c.forged += 1
            return False
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        ts = tlow + (thigh << 32)
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = self.signing.stream_timestamps.get(stream)
        if last is not None and ts <= last:
            c.replayed += 1
            return False
        # A new stream more than a minute behind our own (Unix-based) signing time is an old
        # capture played back (the MAVLink signing spec's rule).
        if last is None and ts + 6_000_000 < self.signing.timestamp:
            c.replayed += 1
            return False
        self.signing.stream_timestamps[stream] = ts
        self._signed_seen = False
        return True

    def _unsigned(self, _mav, _msgid) -> bool:
        # pymavlink asks this for an unsigned frame, and again after a failed signature
        if not self._signed_seen:
            self.counters.unsigned += 1
        self._signed_seen = False
        return False


class MavCodec:
    """One MAVLink 2 endpoint identity; packs and parses datagrams.

    With ``signing_key`` every outgoing frame is signed and every incoming frame must carry
    a good signature with a timestamp newer than its stream's last (MAVLink 2 signing);
    unsigned, forged and replayed frames are dropped and counted apart. ``unix_offset_s``
    (Unix time minus the caller's clock, given by the I/O shell) makes the signing
    timestamps Unix-based, as the spec asks, so that streams from other machines compare;
    without it they count from the caller's clock (fine on one machine).
    """

    def __init__(self, sysid: int, compid: int = MAV_COMP_ID_ONBOARD_COMPUTER,
                 signing_key: bytes | None = None, link_id: int = 0,
                 unix_offset_s: float | None = None):
        self._tx = mav2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx = _VerifyingMAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx.robust_parsing = True
        self.counters = WireCounters()
        self._rx.counters = self.counters
        self.signed = signing_key is not None
        self.unix_offset_s = unix_offset_s
        if signing_key is not None:
            if len(bytes(signing_key)) != 32:
                raise ValueError("MAVLink 2 signing key must be 32 bytes")
            for m in (self._tx, self._rx):
                m.signing.secret_key = bytes(signing_key)
                m.signing.link_id = link_id
            self._rx.signing.allow_unsigned_callback = self._rx._unsigned
            self._tx.signing.sign_outgoing = True

    def _signing_time(self, now: float) -> int:
        if self.unix_offset_s is not None:
            return max(0, int((now + self.unix_offset_s - SIGNING_EPOCH_UNIX_S) * 1e5))
        return int(now * 1e5) + _SIGN_EPOCH_OFFSET

    def pack(self, msg, now: float | None = None) -> bytes:
        if self.signed and now is not None and math.isfinite(now):
            self._tx.signing.timestamp = max(self._tx.signing.timestamp, self._signing_time(now))
        return msg.pack(self._tx)

    def parse(self, data: bytes, now: float | None = None) -> list:
        """Messages in one datagram (bad ones counted and dropped)."""
        c = self.counters
        c.packets += 1
        if self.signed and self.unix_offset_s is not None and now is not None \
                and math.isfinite(now):
            self._rx.signing.timestamp = self._signing_time(now)
        sig_before = c.unsigned + c.forged + c.replayed
        rx = self._rx
        # A UDP datagram holds whole frames: parse each from a clean state, so that a
        # truncated frame at the end of one datagram can never be completed by the bytes of
        # the next (pymavlink's parser is built for streams and would carry them over).
        rx.buf, rx.buf_index, rx.expected_length = bytearray(), 0, mav2.HEADER_LEN_V1 + 2
        rx.have_prefix_error = False
        try:
            msgs = rx.parse_buffer(bytes(data)) or []
        except Exception:  # noqa: BLE001 - pymavlink raises MAVError and struct errors
            c.bad += 1
            return []
        if rx.buf_len() > 0:  # a truncated frame at the end
            c.bad += 1
        sig_rejects = c.unsigned + c.forged + c.replayed - sig_before
        c.rejected_signature += sig_rejects
        out = []
        for m in msgs:
            if m.get_type() != "BAD_DATA":
                out.append(m)
            elif sig_rejects and "signature" in str(getattr(m, "reason", "")):
                sig_rejects -= 1  # counted above, by kind
            else:
                c.bad += 1
        c.messages += len(out)
        return out


def odometry_from_state(state: DroneState, time_usec: int):
    """DroneState (ENU/FLU) -> ODOMETRY in LOCAL_NED, velocity in LOCAL_NED too."""
    p = enu_to_ned(state.position_enu_m)
    v = enu_to_ned(state.velocity_enu_m_s)
    R = rotation_enu_flu_to_ned_frd(rotation_from_euler(state.roll_rad, state.pitch_rad,
                                                        state.yaw_rad))
    q = quaternion_from_rotation(R)
    nan21 = [math.nan] + [0.0] * 20
    return mav2.MAVLink_odometry_message(
        int(time_usec), MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_NED,
        float(p[0]), float(p[1]), float(p[2]), [float(x) for x in q],
        float(v[0]), float(v[1]), float(v[2]), math.nan, math.nan, math.nan,
        nan21, nan21, 0, 0, 100)


def attitude_enu_from_q_ned(q) -> tuple[float, float, float] | None:
    """(roll, pitch, yaw) ENU/FLU from a NED/FRD quaternion (w, x, y, z), in scalar math.

    Same result as ``euler_from_rotation(rotation_ned_frd_to_enu_flu(R(q)))`` (a test checks
    it) at a fraction of the cost: the swarm channel decodes ~100 of these per second and
    drone. With R = R(q) in NED/FRD, R_enu_flu[0,0] = r10, [1,0] = r00, [2,0] = -r20,
    [2,1] = r21, [2,2] = r22.
    """
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (n > 1e-6 and math.isfinite(n)):
        return None
    w, x, y, z = w / n, x / n, y / n, z / n
    r00 = 1.0 - 2.0 * (y * y + z * z)
    r10 = 2.0 * (x * y + w * z)
    r20 = 2.0 * (x * z - w * y)
    r21 = 2.0 * (y * z + w * x)
    r22 = 1.0 - 2.0 * (x * x + y * y)
    return (math.atan2(r21, r22), math.asin(max(-1.0, min(1.0, r20))), math.atan2(r00, r10))


def attitude_enu_from_q_ned_reference(q) -> tuple[float, float, float]:
    R = rotation_ned_frd_to_enu_flu(rotation_from_quaternion(np.asarray(q, dtype=float)))
    return tuple(float(a) for a in euler_from_rotation(R))


def state_from_odometry(msg, drone_id: int, t_s: float) -> DroneState | None:
    """ODOMETRY -> DroneState in ENU, or None if its frame is not one we read or it is NaN."""
    if msg.frame_id not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_MOCAP_NED, MAV_FRAME_LOCAL_FRD):
        return None
    att = attitude_enu_from_q_ned(msg.q)
    if att is None:
        return None
    roll, pitch, yaw = att
    vn, ve, vd = float(msg.vx), float(msg.vy), float(msg.vz)
    if not (math.isfinite(vn) and math.isfinite(ve) and math.isfinite(vd)):
        vn = ve = vd = 0.0
    if msg.child_frame_id == MAV_FRAME_BODY_FRD:  # twist in the body frame (rare): numpy
        vn, ve, vd = (float(v) for v in rotation_from_quaternion(np.asarray(msg.q, dtype=float))
                      @ np.array([vn, ve, vd]))
    s = DroneState(float(t_s), int(drone_id), (float(msg.y), float(msg.x), -float(msg.z)),
                   (ve, vn, -vd), yaw, roll, pitch)
    return s if s.is_finite() else None


class SourceAllowList:
    """Which source addresses a feed takes datagrams from (empty: any).

    Entries are IP addresses or networks (``192.168.1.10``, ``10.0.0.0/24``, ``::1``),
    optionally with a port (``127.0.0.1:14650``: that sender socket only). Parsed once at
    construction (``ValueError`` naming the entry); :meth:`allows` is a set lookup plus one
    membership test per network.
    """

    def __init__(self, entries=(), owner: str = "allow_sources"):
        self.entries = tuple(entries)
        self._exact: set[tuple[str, int]] = set()
        self._nets: list = []
        for e in self.entries:
            self._add(str(e), owner)

    def _add(self, e: str, owner: str) -> None:
        host, port = e, None
        if e.count(":") == 1 or (e.startswith("[") and "]:" in e):
            host, _, p = e.rpartition(":")
            host = host.strip("[]")
            if not (p.isdigit() and 0 < int(p) <= 65535):
                raise ValueError(f"{owner}: {e!r} has no valid port")
            port = int(p)
        try:
            if port is not None:
                self._exact.add((str(ipaddress.ip_address(host)), port))
            else:
                self._nets.append(ipaddress.ip_network(host, strict=False))
        except ValueError:
            raise ValueError(f"{owner}: {e!r} is not an IP address, network or "
                             f"address:port") from None

    def __bool__(self) -> bool:
        return bool(self.entries)

    def allows(self, addr) -> bool:
        if not self.entries:
            return True
        if addr is None:
            return False
        try:
            host, port = str(addr[0]), int(addr[1])
            if (host, port) in self._exact:
                return True
            ip = ipaddress.ip_address(host)
        except (ValueError, TypeError, IndexError):
            return False
        return any(ip in n for n in self._nets)
