"""The UDP shell of :class:`aircap.flight.signing_relay.SigningRelayCore`, on its own thread.

Two sockets:

* the vehicle side, where MAVSDK would have been: for ``udpin://HOST:PORT`` (the usual
  ``udpin://0.0.0.0:14540`` or ArduPilot's ``:14550``) it binds HOST:PORT and answers the
  address that last sent it a frame that passed the signature checks (a datagram that fails
  them never redirects the link); for ``udpout://HOST:PORT`` it sends to HOST:PORT from an
  ephemeral port.
* the MAVSDK side, 127.0.0.1 on an ephemeral port: MAVSDK connects with
  ``udpout://127.0.0.1:PORT`` (:attr:`SigningRelay.mavsdk_url`), sends its first heartbeat at
  once, and the relay answers the address it came from (one MAVSDK per relay: datagrams
  from any other local address are dropped, ``rx_wrong_client``).

Datagrams for a side whose peer is not known yet are dropped and counted
(``tx_no_vehicle``, ``rx_no_client``).

Why a thread and not the app's event loop: the watchdog's emergency hold
(:meth:`~aircap.flight.mavsdk_link.MavsdkLink.emergency_hold_blocking`) goes through
MAVSDK's synchronous calls from its own thread precisely because the event loop may be what
hung; a relay on that loop would hang with it and the hold would never reach the vehicle.
The thread blocks in ``select`` (0.2 s timeout, to see :meth:`close`) and handles one
datagram at a time; each costs ~5-10 us of core work (tests/test_flight_signing_relay.py).

The only wall-clock read is at construction, for the signing timestamp at monotonic time 0;
every datagram is stamped with ``time.monotonic()``.
"""

from __future__ import annotations

import selectors
import socket
import threading
import time
from datetime import UTC, datetime

from aircap.flight.signing_relay import (
    SIGNING_EPOCH_UNIX_S,
    SIGNING_UNITS_PER_S,
    SigningRelayConfig,
    SigningRelayCore,
    parse_udp_url,
)

SHELL_COUNTERS = ("tx_no_vehicle", "rx_no_client", "rx_wrong_client", "send_errors")
MAX_DATAGRAM = 65535


def timestamp0_from_wall_clock() -> int:
    """The signing timestamp at ``time.monotonic() == 0``, from one read of the wall clock."""
    unix = datetime.now(UTC).timestamp()
    mono = time.monotonic()
    return max(0, int((unix - SIGNING_EPOCH_UNIX_S - mono) * SIGNING_UNITS_PER_S))


class SigningRelay:
    """Signs MAVSDK's traffic to the vehicle and checks the vehicle's traffic to MAVSDK."""

    def __init__(self, cfg: SigningRelayConfig, vehicle_url: str,
                 local_host: str = "127.0.0.1", local_port: int = 0,
                 timestamp0: int | None = None):
        self.mode, self.vehicle_host, self.vehicle_port = parse_udp_url(vehicle_url)
        self.core = SigningRelayCore(cfg, timestamp0 if timestamp0 is not None
                                     else timestamp0_from_wall_clock())
        self.local = (local_host, local_port)
        self.shell_counters = dict.fromkeys(SHELL_COUNTERS, 0)
        self.vehicle_addr = ((self.vehicle_host, self.vehicle_port)
                             if self.mode == "out" else None)
        self.client_addr = None
        self._vsock: socket.socket | None = None
        self._msock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()  # the core is touched by the relay thread only

    def start(self) -> SigningRelay:
        """Bind both sockets (OSError if the vehicle side's port is taken) and start."""
        v = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        m = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            v.bind((self.vehicle_host, self.vehicle_port) if self.mode == "in"
                   else ("0.0.0.0", 0))
            m.bind(self.local)
        except OSError:
            v.close()
            m.close()
            raise
        v.setblocking(False)
        m.setblocking(False)
        self._vsock, self._msock = v, m
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True,
                                        name=f"aircap-signing-relay-{self.mavsdk_port}")
        self._thread.start()
        return self

    @property
    def closed(self) -> bool:
        return self._vsock is None

    @property
    def mavsdk_port(self) -> int:
        return self._msock.getsockname()[1] if self._msock is not None else 0

    @property
    def mavsdk_url(self) -> str:
        """Where MAVSDK connects (after :meth:`start`)."""
        return f"udpout://{self.local[0]}:{self.mavsdk_port}"

    @property
    def counters(self) -> dict[str, int]:
        with self._lock:
            return {**self.core.counters, **self.shell_counters}

    # ------------------------------------------------------------------ relay thread
    def _run(self) -> None:
        v, m = self._vsock, self._msock
        with selectors.DefaultSelector() as sel:
            sel.register(v, selectors.EVENT_READ, self._from_vehicle)
            sel.register(m, selectors.EVENT_READ, self._from_mavsdk)
            while not self._stop.is_set():
                try:
                    ready = sel.select(0.2)
                except (OSError, ValueError):  # a socket closed under us: closing
                    return
                for key, _ in ready:
                    for _ in range(64):  # drain what is there, bounded per wake-up
                        try:
                            data, addr = key.fileobj.recvfrom(MAX_DATAGRAM)
                        except (BlockingIOError, InterruptedError):
                            break
                        except OSError:  # ICMP port unreachable from an earlier send, etc.
                            break
                        with self._lock:
                            key.data(data, addr)

    def _send(self, sock: socket.socket | None, data: bytes, addr) -> None:
        if sock is None:
            return
        try:
            sock.sendto(data, addr)
        except OSError:
            self.shell_counters["send_errors"] += 1

    def _from_vehicle(self, data: bytes, addr) -> None:
        out = self.core.from_vehicle(data, time.monotonic())
        if out is None:
            return
        if self.mode == "in":
            self.vehicle_addr = (addr[0], addr[1])  # only a datagram that passed moves it
        if self.client_addr is None:
            self.shell_counters["rx_no_client"] += 1
            return
        self._send(self._msock, out, self.client_addr)

    def _from_mavsdk(self, data: bytes, addr) -> None:
        if self.client_addr is None:
            self.client_addr = (addr[0], addr[1])
        elif (addr[0], addr[1]) != self.client_addr:
            self.shell_counters["rx_wrong_client"] += 1
            return
        out = self.core.to_vehicle(data, time.monotonic())
        if out is None:
            return
        if self.vehicle_addr is None:
            self.shell_counters["tx_no_vehicle"] += 1
            return
        self._send(self._vsock, out, self.vehicle_addr)

    def close(self, timeout_s: float = 1.0) -> None:
        """Stop the thread (bounded) and close both sockets; the counters stay readable."""
        self._stop.set()
        th = self._thread
        if th is not None and th is not threading.current_thread():
            th.join(timeout_s)
        self._thread = None
        for s in (self._vsock, self._msock):
            if s is not None:
                s.close()
        self._vsock = self._msock = None

    def __enter__(self) -> SigningRelay:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
