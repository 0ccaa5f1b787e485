"""Serves rendered SITL camera frames as MJPEG over HTTP on loopback.

``GET /cam/<i>`` streams ``multipart/x-mixed-replace`` JPEG frames of drone i's camera,
the way many IP cameras do, so the flight app reads a SITL camera with the same
cv2.VideoCapture("http://127.0.0.1:PORT/cam/0") it would use for a real one. The server
is a thin asyncio shell: frames are pushed in with :meth:`MjpegServer.publish` by whoever
renders them (the SITL world, in simulated time).

Each part carries ``X-Timestamp: <seconds>`` when the publisher gives one: the simulated
instant of the scene the frame shows (capture time), read by
:class:`aircap.detectors.mjpeg.MjpegSource`. Extra part headers are allowed by RFC 2046;
OpenCV and browsers ignore them, so the stream stays a plain MJPEG stream.
"""

from __future__ import annotations

import asyncio
import contextlib
import math

BOUNDARY = b"aircapframe"


class MjpegServer:
    def __init__(self, host: str = "127.0.0.1", port: int = 0, jpeg_quality: int = 80):
        if not host.startswith("127.") and host != "localhost":
            raise ValueError("MjpegServer serves loopback only (SITL cameras)")
        self.host, self.port, self.quality = host, port, jpeg_quality
        self._frames: dict[int, bytes] = {}  # the whole part header + JPEG, ready to send
        self._events: dict[int, asyncio.Event] = {}
        self._server: asyncio.base_events.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self._closing = False
        self.counters = {"clients": 0, "bad_requests": 0, "frames_sent": 0}

    def publish(self, cam: int, bgr_image, t_s: float = math.nan) -> None:
        """Send a frame to camera ``cam``'s clients; ``t_s``: its capture time (s), if any."""
        import cv2

        ok, buf = cv2.imencode(".jpg", bgr_image, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            return
        jpg = buf.tobytes()
        stamp = f"X-Timestamp: {t_s:.6f}\r\n".encode() if math.isfinite(t_s) else b""
        self._frames[cam] = (b"--" + BOUNDARY + b"\r\nContent-Type: image/jpeg\r\nContent-Length: "
                             + str(len(jpg)).encode() + b"\r\n" + stamp + b"\r\n" + jpg
                             + b"\r\n")
        ev = self._events.setdefault(cam, asyncio.Event())
        ev.set()

    async def start(self) -> int:
        self._server = await asyncio.start_server(self._client, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        return self.port

    def url(self, cam: int) -> str:
        return f"http://{self.host}:{self.port}/cam/{cam}"

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        try:
            line = await asyncio.wait_for(reader.readline(), 5.0)
            parts = line.decode("latin-1", "replace").split()
            while True:  # drain headers (bounded by the timeout)
                h = await asyncio.wait_for(reader.readline(), 5.0)
                if h in (b"\r\n", b"\n", b""):
                    break
            cam = None
            if len(parts) >= 2 and parts[0] == "GET" and parts[1].startswith("/cam/"):
                with contextlib.suppress(ValueError):
                    cam = int(parts[1][5:])
            if cam is None:
                self.counters["bad_requests"] += 1
                writer.write(b"HTTP/1.0 404 Not Found\r\nContent-Length: 0\r\n\r\n")
                await writer.drain()
                return
            self.counters["clients"] += 1
            writer.write(b"HTTP/1.0 200 OK\r\nCache-Control: no-cache\r\n"
                         b"Content-Type: multipart/x-mixed-replace; boundary=" + BOUNDARY + b"\r\n\r\n")
            ev = self._events.setdefault(cam, asyncio.Event())
            self._writers.add(writer)
            while not self._closing:
                await ev.wait()
                if self._closing:
                    break
                ev.clear()
                part = self._frames.get(cam)
                if part is None:
                    continue
                writer.write(part)
                await writer.drain()
                self.counters["frames_sent"] += 1
        except (TimeoutError, ConnectionError, OSError):
            pass
        finally:
            self._writers.discard(writer)
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    async def close(self):
        """Stop listening and end every open stream (clients see the connection close)."""
        self._closing = True
        for ev in self._events.values():
            ev.set()  # wakes the streaming handlers, which see _closing and hang up
        for w in list(self._writers):
            w.close()
        await asyncio.sleep(0)
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
