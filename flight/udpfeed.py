"""A bound UDP socket that hands each datagram to a pure core (the asyncio shell)."""

from __future__ import annotations

import asyncio


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, feed: UdpFeed):
        self.feed = feed

    def datagram_received(self, data, addr):
        self.feed.datagrams += 1
        try:
            self.feed.on_datagram(data, self.feed.clock.now(), addr)
        except Exception:  # noqa: BLE001 - a core bug must not kill the socket
            self.feed.handler_errors += 1

    def error_received(self, exc):  # ICMP errors of a connected peer: counted, harmless
        self.feed.socket_errors += 1


class UdpFeed:
    def __init__(self, bind: tuple[str, int], on_datagram, clock):
        self.bind = bind
        self.on_datagram = on_datagram
        self.clock = clock
        self.datagrams = 0
        self.handler_errors = 0
        self.socket_errors = 0
        self.transport = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        # No SO_REUSEPORT: a second process on the same port would get half the stream.
        self.transport, _ = await loop.create_datagram_endpoint(lambda: _Proto(self),
                                                                local_addr=self.bind)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None
