"""MJPEG over HTTP with capture time stamps: a part parser (pure) and a reader thread.

An MJPEG camera answers ``GET`` with ``multipart/x-mixed-replace; boundary=B`` and sends one
JPEG per part. The SITL camera server (:mod:`aircap.sim_sitl.mjpeg`) adds an
``X-Timestamp: <seconds>`` header to each part: the simulated instant of the scene it
rendered, so the flight side can look up the drone's pose at the frame's capture time
instead of guessing a fixed latency from the arrival time. OpenCV's ``VideoCapture`` reads
the same stream but drops the part headers, and no HTTP client among the dependencies
parses a never-ending multipart stream part by part (``requests``/``urllib3`` hand out the
raw bytes), hence this small parser of our own on top of the standard ``http.client``.

* :class:`MjpegParser` (pure): bytes in, complete parts ``(headers, body)`` out. Buffer
  bounded; a part with a bad ``Content-Length``, headers that never end, a body that is not
  a JPEG, or bytes between parts are dropped and counted, and the parser resynchronises on
  the next boundary. A part without ``Content-Length`` ends at the next boundary.
* :class:`MjpegSource` (thread shell): the same ``start / latest / stop`` interface as
  :class:`aircap.detectors.sources.FrameSource`, keeps the newest decoded frame only,
  reconnects with exponential backoff, and hands a response that is not multipart (an
  ``http://`` URL of a file or another stream type) over to OpenCV's ``VideoCapture``.
"""

from __future__ import annotations

import math
import threading
import time
from typing import NamedTuple

import numpy as np

from aircap.detectors.sources import Frame, FrameSource, SourceConfig

STAMP_HEADER = "x-timestamp"


class Part(NamedTuple):
    headers: dict[str, str]  # lower-case names
    body: bytes

    @property
    def stamp_s(self) -> float:
        """The part's ``X-Timestamp`` in seconds, NaN when absent or not a finite number."""
        v = self.headers.get(STAMP_HEADER)
        if v is None:
            return math.nan
        try:
            t = float(v)
        except ValueError:
            return math.nan
        return t if math.isfinite(t) else math.nan


def boundary_of(content_type: str) -> bytes | None:
    """The boundary of a ``multipart/x-mixed-replace`` content type, None if not one."""
    kind, _, params = content_type.partition(";")
    if kind.strip().lower() != "multipart/x-mixed-replace":
        return None
    for p in params.split(";"):
        k, _, v = p.strip().partition("=")
        if k.strip().lower() == "boundary" and v.strip().strip('"'):
            return v.strip().strip('"').encode("latin-1")
    return None


class MjpegParser:
    """Splits a ``multipart/x-mixed-replace`` byte stream into parts (pure, bounded)."""

    def __init__(
        self, boundary: bytes, max_part_bytes: int = 16 << 20, max_header_bytes: int = 8192
    ):
        if not boundary:
            raise ValueError("MjpegParser: empty boundary")
        # Some cameras announce the boundary with its leading "--": match the bare token.
        self._delim = b"--" + boundary.lstrip(b"-")
        self.max_part_bytes = max_part_bytes
        self.max_header_bytes = max_header_bytes
        self._buf = bytearray()
        self.counters = {
            "parts": 0,
            "malformed": 0,
            "not_jpeg": 0,
            "skipped_bytes": 0,
            "truncated": 0,
        }

    def feed(self, data: bytes) -> list[Part]:
        self._buf += data
        out: list[Part] = []
        while True:
            r = self._next()
            if r is None:
                break
            if isinstance(r, Part):
                out.append(r)
        if len(self._buf) > self.max_part_bytes + self.max_header_bytes:
            self.counters["malformed"] += 1  # a part that never ends: drop it, resync
            self._resync(len(self._delim))
        return out

    def close(self) -> None:
        """End of stream: a part begun and not finished counts as truncated."""
        if self._buf.startswith(self._delim) and len(self._buf) > len(self._delim) + 2:
            self.counters["truncated"] += 1
        self._buf.clear()

    def _skip(self, n: int) -> None:
        if self._buf[:n].strip():  # CRLF between parts is normal; anything else is junk
            self.counters["skipped_bytes"] += n
        del self._buf[:n]

    def _resync(self, start: int) -> None:
        """Drop the buffer up to the next boundary after ``start`` (or all but a tail)."""
        i = self._buf.find(self._delim, start)
        if i < 0:
            i = max(len(self._buf) - len(self._delim) + 1, start)
        self.counters["skipped_bytes"] += i
        del self._buf[:i]

    def _next(self):
        buf, d = self._buf, self._delim
        i = buf.find(d)
        if i < 0:  # keep a tail: a boundary may straddle two reads
            if len(buf) >= len(d):
                self._skip(len(buf) - len(d) + 1)
            return None
        if i > 0:
            self._skip(i)
        j = buf.find(b"\r\n\r\n", len(d))
        if j < 0:
            if len(buf) > self.max_header_bytes:
                self.counters["malformed"] += 1
                self._resync(len(d))
                return False
            return None
        lines = bytes(buf[len(d) : j]).split(b"\r\n")
        if lines[0].startswith(b"--"):  # the closing delimiter "--B--"
            del buf[: len(d) + 2]
            return False
        headers = {}
        for ln in lines[1:]:
            k, sep, v = ln.partition(b":")
            if sep:
                headers[k.strip().lower().decode("latin-1")] = v.strip().decode("latin-1")
        start = j + 4
        cl = headers.get("content-length")
        if cl is not None:
            try:
                n = int(cl)
            except ValueError:
                n = -1
            if not 0 < n <= self.max_part_bytes:
                self.counters["malformed"] += 1
                self._resync(start)
                return False
            if len(buf) < start + n:
                return None  # the rest of the body is still on its way
            body = bytes(buf[start : start + n])
            del buf[: start + n]
        else:
            k = buf.find(b"\r\n" + d, start)
            if k < 0:
                return None
            body = bytes(buf[start:k])
            del buf[: k + 2]
        # A JPEG starts with SOI and ends with EOI: a wrong Content-Length or a cut part fails
        # here instead of in the decoder (which would hand out a half-grey image).
        if not (body[:2] == b"\xff\xd8" and body.rstrip(b"\r\n")[-2:] == b"\xff\xd9"):
            self.counters["not_jpeg"] += 1
            return False
        self.counters["parts"] += 1
        return Part(headers, body)


class NotMjpeg(Exception):
    """The HTTP response is not a multipart/x-mixed-replace stream."""


class MjpegSource:
    """Newest-frame reader of an MJPEG-over-HTTP URL, in a daemon thread.

    ``latest()`` is a :class:`~aircap.detectors.sources.Frame` (monotonic read time, BGR
    image, ``X-Timestamp`` or NaN). A response that is not multipart is read by OpenCV
    instead (``error`` says so); a failed connection or an ended stream is retried after
    ``reconnect_s``, doubled on each failure in a row up to ``max_backoff_s``.
    """

    def __init__(
        self,
        cfg: SourceConfig,
        timeout_s: float = 5.0,
        max_backoff_s: float = 5.0,
        read_bytes: int = 65536,
    ):
        if not cfg.url.startswith("http://"):
            raise ValueError(f"MjpegSource reads http:// URLs, got {cfg.url!r}")
        self.cfg = cfg
        self.timeout_s = timeout_s
        self.max_backoff_s = max(max_backoff_s, cfg.reconnect_s)
        self.read_bytes = read_bytes
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn = None
        self._sock = None
        self._fallback: FrameSource | None = None
        self.parser: MjpegParser | None = None
        self.counters = {
            "frames": 0,
            "stamped": 0,
            "bad_jpeg": 0,
            "reconnects": 0,
            "malformed": 0,
            "not_jpeg": 0,
            "truncated": 0,
            "skipped_bytes": 0,
        }
        self.error: str | None = None

    def _stream_once(self) -> int:
        """One connection: frames until the stream ends; returns the frames read."""
        import http.client
        from urllib.parse import urlsplit

        import cv2

        u = urlsplit(self.cfg.url)
        conn = http.client.HTTPConnection(
            u.hostname or "127.0.0.1", u.port or 80, timeout=self.timeout_s
        )
        self._conn = conn
        n = 0
        try:
            conn.request("GET", (u.path or "/") + (f"?{u.query}" if u.query else ""))
            # getresponse() hands an HTTP/1.0 socket over to the response and clears
            # conn.sock: keep it to wake a blocked read from stop()
            self._sock = conn.sock
            resp = conn.getresponse()
            if resp.status != 200:
                raise OSError(f"HTTP {resp.status} {resp.reason}")
            b = boundary_of(resp.getheader("Content-Type", ""))
            if b is None:
                raise NotMjpeg(resp.getheader("Content-Type", "no Content-Type"))
            parser = self.parser = MjpegParser(b)
            while not self._stop.is_set():
                data = resp.read1(self.read_bytes)
                if not data:
                    break
                for part in parser.feed(data):
                    img = cv2.imdecode(np.frombuffer(part.body, np.uint8), cv2.IMREAD_COLOR)
                    if img is None:
                        self.counters["bad_jpeg"] += 1
                        continue
                    stamp = part.stamp_s
                    n += 1
                    self.counters["frames"] += 1
                    self.counters["stamped"] += math.isfinite(stamp)
                    with self._lock:
                        self._frame = Frame(time.monotonic(), img, stamp)
            parser.close()
            return n
        finally:
            if self.parser is not None:
                for k in ("malformed", "not_jpeg", "truncated", "skipped_bytes"):
                    self.counters[k] += self.parser.counters[k]
                self.parser = None
            self._conn = self._sock = None
            conn.close()

    def _run(self) -> None:
        import http.client

        backoff = self.cfg.reconnect_s
        failures = 0
        while not self._stop.is_set():
            try:
                got = self._stream_once()
                self.error = f"stream {self.cfg.url!r} ended"
            except NotMjpeg as e:
                self.error = f"{self.cfg.url!r} is not MJPEG ({e}): reading it with OpenCV"
                self._fallback = FrameSource(self.cfg).start()
                return
            except (OSError, http.client.HTTPException, ValueError) as e:
                got = 0
                self.error = f"cannot read {self.cfg.url!r}: {e}"
            if self._stop.is_set():
                return
            failures = 0 if got else failures + 1
            if self.cfg.max_failures and failures >= self.cfg.max_failures:
                return
            wait = self.cfg.reconnect_s if got else backoff
            backoff = self.cfg.reconnect_s if got else min(backoff * 2, self.max_backoff_s)
            self._stop.wait(wait)
            self.counters["reconnects"] += 1

    def start(self) -> MjpegSource:
        self._thread = threading.Thread(target=self._run, name="aircap-mjpeg", daemon=True)
        self._thread.start()
        return self

    def latest(self) -> Frame | None:
        if self._fallback is not None:
            return self._fallback.latest()
        with self._lock:
            return self._frame

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        sock = self._sock
        if sock is not None:
            import socket

            try:  # wakes the reader blocked in recv
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout)
        if self._fallback is not None:
            self._fallback.stop(timeout)


def open_source(cfg: SourceConfig):
    """The reader for a URL: :class:`MjpegSource` for ``http://`` (part time stamps),
    OpenCV's :class:`~aircap.detectors.sources.FrameSource` for everything else."""
    return MjpegSource(cfg) if cfg.url.startswith("http://") else FrameSource(cfg)
