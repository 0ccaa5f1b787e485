"""The UDP shell of the feeds: bursts read per readiness, kernel drops counted, a raising
core counted and survived (loopback only, bounded)."""

import asyncio
import socket
import sys

import pytest

from aircap.flight.udpfeed import UdpFeed


class _Clock:
    def __init__(self):
        self.t = 0.0

    def now(self):
        self.t += 1e-3
        return self.t


async def _until(cond, timeout_s=5.0):
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not cond() and loop.time() < end:
        await asyncio.sleep(0.001)


def test_every_datagram_reaches_the_core_or_is_counted():
    got = []

    def core(data, now, addr):
        if data == b"boom":
            raise RuntimeError("a core bug")
        got.append((data, addr[0]))

    async def main():
        feed = UdpFeed(("127.0.0.1", 0), core, _Clock(), burst=16)
        await feed.start()
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for k in range(50):
                tx.sendto(b"boom" if k % 10 == 0 else b"d%d" % k, feed.local)
            await _until(lambda: feed.datagrams >= 50)
        finally:
            tx.close()
            feed.close()
        return feed

    feed = asyncio.run(main())
    assert feed.datagrams == 50
    assert feed.handler_errors == 5  # counted; the socket went on
    assert len(got) == 45 and got[0] == (b"d1", "127.0.0.1")
    assert feed.sock is None  # closed


def test_a_burst_is_bounded_so_the_loop_keeps_its_turn():
    passes = []

    async def main():
        feed = UdpFeed(("127.0.0.1", 0), lambda d, n, a: None, _Clock(), burst=8)
        await feed.start()
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for _ in range(100):
                tx.sendto(b"x", feed.local)
            before = feed.datagrams
            feed._readable()  # one readiness: at most one burst
            passes.append(feed.datagrams - before)
            await _until(lambda: feed.datagrams >= 100)
        finally:
            tx.close()
            feed.close()
        return feed

    feed = asyncio.run(main())
    assert passes == [8]
    assert feed.datagrams == 100


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SO_RXQ_OVFL is Linux's")
def test_a_flood_beyond_the_receive_buffer_is_counted_not_lost_silently():
    n = 20_000

    async def main():
        feed = UdpFeed(("127.0.0.1", 0), lambda d, now, a: None, _Clock())
        await feed.start()
        feed.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a small buffer
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for _ in range(n):  # the loop does not run meanwhile: the buffer overflows
                tx.sendto(b"y" * 100, feed.local)
            await asyncio.sleep(0.2)  # the loop drains what the buffer held
            # the kernel reports its drops with the next datagram it queues
            tx.sendto(b"z", feed.local)
            await _until(lambda: feed.datagrams + feed.kernel_dropped >= n + 1)
        finally:
            tx.close()
            feed.close()
        return feed

    feed = asyncio.run(main())
    assert feed.counts_kernel_drops
    assert feed.kernel_dropped > n // 2  # most of the flood could not be queued
    assert feed.datagrams + feed.kernel_dropped == n + 1  # and none went unaccounted


def test_a_bad_bind_is_a_clear_error_and_leaves_no_socket():
    async def main():
        a = UdpFeed(("127.0.0.1", 0), lambda *x: None, _Clock())
        await a.start()
        b = UdpFeed(a.local, lambda *x: None, _Clock())
        try:
            with pytest.raises(OSError):
                await b.start()
            assert b.sock is None
        finally:
            a.close()

    asyncio.run(main())
    with pytest.raises(ValueError, match="burst"):
        UdpFeed(("127.0.0.1", 0), lambda *x: None, _Clock(), burst=0)
