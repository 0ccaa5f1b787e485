"""A bound UDP socket that hands each datagram to a pure core (the asyncio shell).

asyncio's own datagram transport reads one datagram per pass of the event loop. Under a
flood (a fuzzer, a misconfigured sender) that lets the kernel's receive buffer overflow and
drop datagrams with no word. This shell reads up to ``burst`` datagrams per readiness (the
control tick still gets its turn between bursts) and, on Linux, asks the kernel to report
how many datagrams it dropped for a full buffer (``SO_RXQ_OVFL``), so every datagram that
reached the host is either handed to the core or counted in ``kernel_dropped``.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
import sys

BURST = 64  # datagrams read per readiness; a pass of the loop stays well under 10 ms
_MAX_DATAGRAM = 65536
# Linux socket option (asm-generic/socket.h); Python exposes no constant for it.
_SO_RXQ_OVFL = 40 if sys.platform.startswith("linux") else None


class UdpFeed:
    """Receive (and optionally send) datagrams on ``bind``; ``on_datagram(data, now, addr)``
    is the core's receive. Counters: ``datagrams`` handed over, ``handler_errors`` (the core
    raised: counted, the socket lives on), ``socket_errors``, ``kernel_dropped``."""

    def __init__(self, bind: tuple[str, int], on_datagram, clock, burst: int = BURST,
                 name: str = "udp"):
        if not (isinstance(burst, int) and burst >= 1):
            raise ValueError("UdpFeed: burst must be an int >= 1")
        self.bind = bind
        self.name = name
        self.on_datagram = on_datagram
        self.clock = clock
        self.burst = burst
        self.datagrams = 0
        self.handler_errors = 0
        self.socket_errors = 0
        self.kernel_dropped = 0  # stays 0 where the kernel cannot report its drops
        self.counts_kernel_drops = False
        self.sock: socket.socket | None = None
        self._cmsg = socket.CMSG_SPACE(4)

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        family = socket.AF_INET6 if ":" in self.bind[0] else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            # No SO_REUSEPORT: a second process on the same port would get half the stream.
            sock.bind(self.bind)
            if _SO_RXQ_OVFL is not None:
                try:
                    sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
                    self.counts_kernel_drops = True
                except OSError:  # an old kernel: drops are then not visible to us
                    self.counts_kernel_drops = False
            loop.add_reader(sock.fileno(), self._readable)
        except BaseException:
            sock.close()
            raise
        self.sock = sock

    @property
    def local(self) -> tuple:
        return self.sock.getsockname()[:2] if self.sock is not None else self.bind

    def _readable(self) -> None:
        sock = self.sock
        if sock is None:
            return
        for _ in range(self.burst):
            try:
                data, anc, _flags, addr = sock.recvmsg(_MAX_DATAGRAM, self._cmsg)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable after a send: counted, harmless
                self.socket_errors += 1
                return
            for level, kind, value in anc:
                if level == socket.SOL_SOCKET and kind == _SO_RXQ_OVFL and len(value) >= 4:
                    # the kernel's running count of drops on this socket (uint32)
                    self.kernel_dropped = struct.unpack("=I", value[:4])[0]
            self.datagrams += 1
            try:
                self.on_datagram(data, self.clock.now(), addr)
            except Exception:  # noqa: BLE001 - a core bug must not kill the socket
                self.handler_errors += 1

    def sendto(self, data: bytes, addr) -> bool:
        """Send one datagram; False (and counted) when the socket is closed or the kernel
        refuses (a full send buffer drops it: UDP is best-effort)."""
        if self.sock is None:
            return False
        try:
            self.sock.sendto(data, addr)
            return True
        except OSError:
            self.socket_errors += 1
            return False

    def close(self) -> None:
        sock, self.sock = self.sock, None
        if sock is None:
            return
        # RuntimeError: no running loop (closed after the loop ended): nothing to unregister
        with contextlib.suppress(RuntimeError):
            asyncio.get_running_loop().remove_reader(sock.fileno())
        sock.close()
