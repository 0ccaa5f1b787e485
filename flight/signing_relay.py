"""MAVLink 2 signing of the vehicle link: a relay between MAVSDK and the autopilot (pure).

MAVSDK does not implement MAVLink signing (mavlink/MAVSDK issue #1060, "not planned"), so
the flight app puts :class:`SigningRelayCore` between MAVSDK, which speaks unsigned MAVLink on
loopback inside the companion computer, and the vehicle (the asyncio shell is
:mod:`aircap.flight.signing_relay_udp`):

* MAVSDK -> vehicle (:meth:`SigningRelayCore.to_vehicle`): every frame is signed (MAVLink 2
  signing, https://mavlink.io/en/guide/message_signing.html): incompat flag 0x01 set, the CRC
  recomputed (it covers the header, incompat flags included, plus the message's CRC_EXTRA
  from pymavlink's ``all`` dialect), then link id, 48-bit timestamp (10 us units since
  2015-01-01 00:00 UTC) and the first 6 bytes of SHA-256(key + frame). The frame's CRC is
  checked first (a bad one, or a message id no dialect knows, is dropped and counted: the
  relay would otherwise sign garbage). MAVLink 1 frames (MAVSDK speaks MAVLink 2 from its
  first heartbeat; tests/test_flight_signing_relay.py sees it) cannot carry a signature: they
  are *converted* to MAVLink 2 (same sequence, ids and payload, trailing zeros truncated as
  MAVLink 2 senders do) and signed, and counted as ``tx_converted_v1``. SETUP_SIGNING (256)
  is never forwarded (``tx_setup_signing``): signed by the relay it would replace the
  vehicle's key, and an all-zero one turns ArduPilot's signing off.
* vehicle -> MAVSDK (:meth:`SigningRelayCore.from_vehicle`): unsigned frames (MAVLink 1
  included), frames whose signature does not match the key, and replayed frames (timestamp
  not newer than the last accepted one of their stream, a stream being (link id, system id,
  component id)) are dropped, each kind in its own counter; so is a *new* stream whose
  timestamp is more than ``new_stream_window_s`` behind the relay's own clock (``rx_stale``:
  an old capture played back, the signing spec's one-minute rule). The signature is checked
  *before* the timestamp and only a frame that verifies moves its stream's timestamp
  (pymavlink 2.4.50's ``check_signature`` stores it first, so one forged frame with a huge
  timestamp would lock the genuine stream out). Accepted frames are forwarded as they are,
  signature included: MAVSDK's MAVLink library, holding no key, accepts signed frames
  (tests/test_flight_signing_relay.py checks it against MAVSDK 4.1).

A datagram may hold several frames; each is judged alone and the accepted ones leave as one
datagram. Bytes that are not a frame (no start marker, a length that runs past the
datagram) are dropped and counted (``*_malformed``, once per run of junk); nothing raises.

Time is an argument: ``now`` is the caller's monotonic seconds, and ``timestamp0`` the
signing timestamp at ``now = 0`` (the shell reads the wall clock once for it, as MAVLink
signing timestamps are wall-clock). The outgoing timestamp is ``timestamp0 + now x 1e5``,
raised to one more than the last used when that is larger, so it never goes backwards and no
two frames share one. It is *not* raised to timestamps seen from the vehicle (pymavlink
does that): ArduPilot runs its own up to a minute ahead of the wall clock after loading a key
(``GCS_MAVLINK::load_signing_key``), and a relay restarted after following it would start
behind its own last stream and be refused as a replay for up to that minute.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
from dataclasses import dataclass
from functools import lru_cache

from pymavlink.generator.mavcrc import x25crc

SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z
SIGNING_UNITS_PER_S = 100_000  # 10 us units
MAX_TIMESTAMP = 2**48 - 1

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
IFLAG_SIGNED = 0x01  # MAVLINK_IFLAG_SIGNED, the only incompat flag MAVLink 2 defines
HEADER_V1 = 6
HEADER_V2 = 10
SIGNATURE_BLOCK = 13  # link id (1) + timestamp (6) + signature (6)
MSG_ID_SETUP_SIGNING = 256

TX_COUNTERS = (
    "tx_signed",  # frames signed and sent toward the vehicle
    "tx_converted_v1",  # ... of which arrived as MAVLink 1 and were converted
    "tx_bad_crc",  # CRC did not match: dropped
    "tx_unknown_message",  # no CRC_EXTRA for the message id (no dialect knows it): dropped
    "tx_bad_flags",  # already signed, or an incompat flag MAVLink 2 does not define: dropped
    "tx_setup_signing",  # SETUP_SIGNING: never forwarded
    "tx_malformed",  # runs of bytes that are not a frame
)
RX_COUNTERS = (
    "rx_accepted",  # frames forwarded to MAVSDK
    "rx_unsigned_allowed",  # ... of which unsigned but on allow_unsigned_msg_ids
    "rx_unsigned",  # no signature (MAVLink 1 frames included): dropped
    "rx_bad_signature",  # signed, but not with our key: dropped
    "rx_replayed",  # good signature, timestamp not newer than its stream's last: dropped
    "rx_stale",  # good signature, a new stream more than the window behind our clock
    "rx_bad_flags",  # an incompat flag MAVLink 2 does not define: dropped
    "rx_malformed",  # runs of bytes that are not a frame
)


@lru_cache(maxsize=1)
def crc_extra_table() -> dict[int, int]:
    """Message id -> CRC_EXTRA, from pymavlink's ``all`` dialect (common, ardupilotmega,
    development and the rest; loaded on first use, ~0.1 s)."""
    from pymavlink.dialects.v20 import all as dialect

    return {mid: cls.crc_extra for mid, cls in dialect.mavlink_map.items()}


def x25_crc(data: bytes, crc_extra: int) -> int:
    """The MAVLink CRC (CRC-16/MCRF4XX) of ``data`` then the CRC_EXTRA byte."""
    c = x25crc(bytes(data))
    c.accumulate(bytes((crc_extra,)))
    return c.crc


def signature(secret_key: bytes, signed_part: bytes) -> bytes:
    """The 6-byte MAVLink 2 signature of a frame up to and including its timestamp."""
    return hashlib.sha256(secret_key + bytes(signed_part)).digest()[:6]


def sign_frame(frame: bytes, crc_extra: int, secret_key: bytes, link_id: int,
               timestamp: int) -> bytes:
    """Sign an unsigned MAVLink 2 frame: set the signed flag, redo the CRC, append the block.

    The result is byte for byte what pymavlink packs for the same message, sequence number
    and signing state (tests/test_flight_signing_relay.py).
    """
    head = bytearray(frame[:-2])
    head[2] |= IFLAG_SIGNED
    head += struct.pack("<H", x25_crc(head[1:], crc_extra))
    head.append(link_id)
    head += timestamp.to_bytes(6, "little")
    return bytes(head) + signature(secret_key, head)


def signature_ok(secret_key: bytes, frame: bytes) -> bool:
    """Whether a signed MAVLink 2 frame's signature matches the key (constant time)."""
    return hmac.compare_digest(signature(secret_key, frame[:-6]), bytes(frame[-6:]))


def frame_timestamp(frame: bytes) -> int:
    """The 48-bit signing timestamp of a signed MAVLink 2 frame."""
    return int.from_bytes(frame[-12:-6], "little")


def v1_to_v2(frame: bytes, crc_extra: int) -> bytes:
    """An unsigned MAVLink 2 frame with a MAVLink 1 frame's sequence, ids and payload."""
    plen = frame[1]
    payload = bytes(frame[HEADER_V1:HEADER_V1 + plen])
    n = len(payload)
    while n > 1 and payload[n - 1] == 0:  # MAVLink 2 truncates trailing zeros (>= 1 byte)
        n -= 1
    payload = payload[:n]
    head = bytes((MAGIC_V2, n, 0, 0, frame[2], frame[3], frame[4], frame[5], 0, 0)) + payload
    return head + struct.pack("<H", x25_crc(head[1:], crc_extra))


def msg_id(frame: bytes) -> int:
    if frame[0] == MAGIC_V1:
        return frame[5]
    return frame[7] | (frame[8] << 8) | (frame[9] << 16)


def crc_ok(frame: bytes, crc_extra: int) -> bool:
    return x25_crc(frame[1:-2], crc_extra) == struct.unpack_from("<H", frame, len(frame) - 2)[0]


def split_frames(data: bytes) -> tuple[list[bytes], int]:
    """The frames of a datagram and the number of junk runs skipped between them.

    A frame starts with a MAVLink 1 or 2 marker and is as long as its header says; a run of
    bytes without a marker, or a marker whose frame would run past the datagram, is junk,
    skipped up to the next marker. What a frame holds is judged by the caller.
    """
    frames: list[bytes] = []
    junk = 0
    i, n = 0, len(data)
    while i < n:
        b = data[i]
        length = 0
        if b == MAGIC_V2 and n - i >= HEADER_V2 + 2:
            length = HEADER_V2 + data[i + 1] + 2
            if data[i + 2] & IFLAG_SIGNED:
                length += SIGNATURE_BLOCK
        elif b == MAGIC_V1 and n - i >= HEADER_V1 + 2:
            length = HEADER_V1 + data[i + 1] + 2
        if length and i + length <= n:
            frames.append(bytes(data[i:i + length]))
            i += length
            continue
        junk += 1
        j = i + 1
        while j < n and data[j] not in (MAGIC_V1, MAGIC_V2):
            j += 1
        i = j
    return frames, junk


@dataclass(frozen=True)
class SigningRelayConfig:
    """Key and policy of the vehicle link's signing.

    ``secret_key``: the 32-byte key the autopilot holds (SETUP_SIGNING). ``link_id``: the
    link id signed into every outgoing frame (the vehicle keeps one replay stream per link
    id, system id and component id). ``new_stream_window_s``: how far behind the relay's
    clock a stream never seen before may start (the MAVLink spec's one minute).
    ``allow_unsigned_msg_ids``: ids forwarded without a signature (MAVLink suggests RADIO_STATUS,
    109, from a radio that cannot sign); empty: everything from the vehicle must be signed.
    """

    secret_key: bytes
    link_id: int = 0
    new_stream_window_s: float = 60.0
    allow_unsigned_msg_ids: frozenset[int] = frozenset()

    def __post_init__(self):
        if not isinstance(self.secret_key, bytes | bytearray) or len(self.secret_key) != 32:
            raise ValueError("SigningRelayConfig.secret_key must be 32 bytes (MAVLink 2 signing)")
        if not (isinstance(self.link_id, int) and not isinstance(self.link_id, bool)
                and 0 <= self.link_id <= 255):
            raise ValueError(f"SigningRelayConfig.link_id must be an int in 0..255, "
                             f"got {self.link_id!r}")
        w = self.new_stream_window_s
        if not (isinstance(w, int | float) and math.isfinite(w) and w > 0):
            raise ValueError(f"SigningRelayConfig.new_stream_window_s must be finite and > 0, "
                             f"got {w!r}")
        object.__setattr__(self, "secret_key", bytes(self.secret_key))
        object.__setattr__(self, "allow_unsigned_msg_ids", frozenset(self.allow_unsigned_msg_ids))


class SigningRelayCore:
    """Signs what MAVSDK sends, checks what the vehicle sends; counts every drop.

    ``timestamp0``: the signing timestamp at ``now = 0`` (10 us units since 2015).
    """

    def __init__(self, cfg: SigningRelayConfig, timestamp0: int):
        if not (isinstance(timestamp0, int) and 0 <= timestamp0 <= MAX_TIMESTAMP):
            raise ValueError("SigningRelayCore timestamp0 must be an int in [0, 2**48)")
        self.cfg = cfg
        self.timestamp0 = timestamp0
        self._crc_extra = crc_extra_table()
        self._ts = 0  # the last outgoing timestamp used
        self._window = int(cfg.new_stream_window_s * SIGNING_UNITS_PER_S)
        # Last accepted timestamp per (link id, system id, component id). An entry is made
        # only for a frame signed with our key, so nobody without it can grow the table.
        self.streams: dict[tuple[int, int, int], int] = {}
        self.counters: dict[str, int] = dict.fromkeys(TX_COUNTERS + RX_COUNTERS, 0)

    # ------------------------------------------------------------------ time
    def clock_timestamp(self, now: float) -> int:
        """The signing time of ``now`` (before the never-backwards rule)."""
        if not math.isfinite(now):
            return self._ts
        return min(MAX_TIMESTAMP, max(0, self.timestamp0 + int(now * SIGNING_UNITS_PER_S)))

    def next_timestamp(self, now: float) -> int:
        """The timestamp of the next outgoing frame: strictly increasing."""
        self._ts = min(MAX_TIMESTAMP, max(self._ts + 1, self.clock_timestamp(now)))
        return self._ts

    @property
    def last_timestamp(self) -> int:
        return self._ts

    # ------------------------------------------------------------------ MAVSDK -> vehicle
    def to_vehicle(self, data: bytes, now: float) -> bytes | None:
        """One datagram from MAVSDK: its frames signed, or None when none is left."""
        c = self.counters
        frames, junk = split_frames(data)
        c["tx_malformed"] += junk
        out = []
        for f in frames:
            s = self._sign_one(f, now)
            if s is not None:
                out.append(s)
        return b"".join(out) if out else None

    def _sign_one(self, f: bytes, now: float) -> bytes | None:
        c = self.counters
        v1 = f[0] == MAGIC_V1
        if not v1 and f[2] != 0:  # signed already, or a flag we cannot keep while signing
            c["tx_bad_flags"] += 1
            return None
        mid = msg_id(f)
        extra = self._crc_extra.get(mid)
        if extra is None:
            c["tx_unknown_message"] += 1
            return None
        if not crc_ok(f, extra):
            c["tx_bad_crc"] += 1
            return None
        if mid == MSG_ID_SETUP_SIGNING:
            c["tx_setup_signing"] += 1
            return None
        if v1:
            f = v1_to_v2(f, extra)
            c["tx_converted_v1"] += 1
        c["tx_signed"] += 1
        return sign_frame(f, extra, self.cfg.secret_key, self.cfg.link_id,
                          self.next_timestamp(now))

    # ------------------------------------------------------------------ vehicle -> MAVSDK
    def from_vehicle(self, data: bytes, now: float) -> bytes | None:
        """One datagram from the vehicle: the frames that pass, or None when none does."""
        c = self.counters
        frames, junk = split_frames(data)
        c["rx_malformed"] += junk
        out = [f for f in frames if self._check_one(f, now)]
        return b"".join(out) if out else None

    def _check_one(self, f: bytes, now: float) -> bool:
        c = self.counters
        if f[0] == MAGIC_V1 or not f[2] & IFLAG_SIGNED:
            if f[0] == MAGIC_V2 and f[2] != 0:
                c["rx_bad_flags"] += 1
                return False
            if msg_id(f) in self.cfg.allow_unsigned_msg_ids:
                c["rx_accepted"] += 1
                c["rx_unsigned_allowed"] += 1
                return True
            c["rx_unsigned"] += 1
            return False
        if f[2] & ~IFLAG_SIGNED:
            c["rx_bad_flags"] += 1
            return False
        if not signature_ok(self.cfg.secret_key, f):
            c["rx_bad_signature"] += 1
            return False
        ts = frame_timestamp(f)
        stream = (f[-SIGNATURE_BLOCK], f[5], f[6])  # link id, system id, component id
        last = self.streams.get(stream)
        if last is None:
            if ts + self._window < self.clock_timestamp(now):
                c["rx_stale"] += 1
                return False
        elif ts <= last:
            c["rx_replayed"] += 1
            return False
        self.streams[stream] = ts
        c["rx_accepted"] += 1
        return True


def parse_udp_url(url: str) -> tuple[str, str, int]:
    """A MAVSDK UDP URL -> (mode, host, port), mode "in" (we listen) or "out" (we send).

    ``udpin://HOST:PORT`` and the legacy ``udp://[HOST]:PORT`` listen (host "" means
    0.0.0.0); ``udpout://HOST:PORT`` sends. Anything else (serial, TCP) is a ValueError:
    the relay speaks UDP only.
    """
    scheme, sep, rest = str(url).partition("://")
    if not sep or scheme not in ("udpin", "udpout", "udp"):
        raise ValueError(f"{url!r} is not a MAVSDK UDP URL (udpin://HOST:PORT or "
                         f"udpout://HOST:PORT); the signing relay speaks UDP only")
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) <= 65535:
        raise ValueError(f"{url!r}: the port must be 1..65535")
    if scheme == "udpout" and not host:
        raise ValueError(f"{url!r}: udpout needs a host")
    return ("out" if scheme == "udpout" else "in"), (host or "0.0.0.0"), int(port)
