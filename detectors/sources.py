"""Frame sources: OpenCV VideoCapture (device, file, RTSP/HTTP URL) and the Tello stream.

A reader thread keeps only the newest frame (a bounded queue of one), so a slow consumer
never builds latency; each frame carries the monotonic time it was read. The Tello's H.264
video arrives on UDP 11111 after `streamon`; OpenCV's FFmpeg backend reads it as
``udp://@0.0.0.0:11111`` (use the address your Tello link binds).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


class Frame(NamedTuple):
    """One camera frame: when it was read (monotonic s), the BGR image, and the capture
    time stamp the stream carried (the SITL camera's ``X-Timestamp``), NaN when none."""

    read_mono_s: float
    image: np.ndarray
    stamp_s: float = math.nan


@dataclass(frozen=True)
class SourceConfig:
    url: str  # "0" (device index), a file path, rtsp://..., http://... (MJPEG), udp://...
    reconnect_s: float = 1.0
    max_failures: int = 0  # 0 = retry forever

    def __post_init__(self):
        if not self.url:
            raise ValueError("SourceConfig.url must not be empty")
        if self.reconnect_s <= 0:
            raise ValueError("SourceConfig.reconnect_s must be > 0")


def tello_video_url(bind_host: str = "0.0.0.0", port: int = 11111) -> str:
    return f"udp://@{bind_host}:{port}"


class FrameSource:
    """Latest-frame reader over cv2.VideoCapture, in a daemon thread."""

    def __init__(self, cfg: SourceConfig):
        self.cfg = cfg
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counters = {"frames": 0, "read_failures": 0, "reconnects": 0}
        self.error: str | None = None

    def _open(self):
        import cv2

        src = int(self.cfg.url) if self.cfg.url.isdigit() else self.cfg.url
        cap = cv2.VideoCapture(src)
        return cap if cap.isOpened() else None

    def _run(self):
        cap = None
        failures = 0
        while not self._stop.is_set():
            if cap is None:
                cap = self._open()
                if cap is None:
                    failures += 1
                    self.error = f"cannot open {self.cfg.url!r}"
                    if self.cfg.max_failures and failures >= self.cfg.max_failures:
                        return
                    self._stop.wait(self.cfg.reconnect_s)
                    self.counters["reconnects"] += 1
                    continue
            ok, frame = cap.read()
            if not ok or frame is None:
                self.counters["read_failures"] += 1
                cap.release()
                cap = None
                failures += 1
                if self.cfg.max_failures and failures >= self.cfg.max_failures:
                    self.error = f"stream {self.cfg.url!r} ended"
                    return
                continue
            failures = 0
            self.counters["frames"] += 1
            with self._lock:
                self._frame = Frame(time.monotonic(), frame)
        if cap is not None:
            cap.release()

    def start(self) -> FrameSource:
        self._thread = threading.Thread(target=self._run, name="aircap-frames", daemon=True)
        self._thread.start()
        return self

    def latest(self) -> Frame | None:
        """The newest frame (no capture stamp: OpenCV drops stream metadata), or None."""
        with self._lock:
            return self._frame

    def stop(self, timeout: float = 2.0):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
