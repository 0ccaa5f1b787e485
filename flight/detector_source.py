"""Person source from the drones' own cameras: frames -> detector -> PersonTracker.

``flight.person_source = "detector"`` (or ``aircap fly --target detector --camera URL``)
flies without mocap or FOLLOW_TARGET: each drone of this process reads its camera
(:class:`aircap.detectors.sources.FrameSource`: MJPEG over HTTP, RTSP, a device, the
Tello's UDP 11111), finds the person (ArUco markers or an ONNX person detector), turns the
detection into a 3-D measurement with the drone's pose *at the frame's time* (a short pose
history, interpolated), and fuses it in its own :class:`~aircap.detectors.PersonTracker`
together with the measurements its teammates share (in-process siblings directly, other
processes over the swarm channel). The loop asks :meth:`DetectorPersonSource.person_for`
each tick; a lost person is None, which the loop's failsafe turns into hold / search.

Split as everywhere in the app: :class:`DetectorCore` is pure (frames, poses and ``now``
in; estimate out; thread-safe), :class:`DetectorPersonSource` is the asyncio shell that
pulls a frame per drone at the camera rate on the loop (so clock reads stay on the loop
thread) and runs detection in a worker thread, never in a tick.

Frame time: a frame whose stream carries its capture time (the SITL camera server's
``X-Timestamp`` part header, in the simulated time the app's ``flight.clock = "sim"`` runs
on; read by :class:`aircap.detectors.mjpeg.MjpegSource`) is stamped with it. Any other frame
(OpenCV streams, the Tello's H.264, a stamp outside the pose history: another clock) is
stamped with the app clock when the pump picks it up, minus ``detector.frame_latency_s``
(capture + JPEG + transport); an error of that figure shows up as a lag of the estimate of
the same size along the person's and the drone's motion (at 1.5 m/s, 50 ms is 7.5 cm).
"""

from __future__ import annotations

import asyncio
import bisect
import math
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from aircap.core.messages import DroneState, PersonEstimate

DETECTOR_KINDS = ("aruco", "onnx")
FRAME_STAMPS = ("auto", "arrival")
CAMERA_MODELS = ("firefly", "tello")


@dataclass(frozen=True)
class DetectorConfig:
    """The ``[detector]`` table of a flight config.

    ``camera``: the stream URL; ``{index}`` (0-based drone index in this process) and
    ``{id}`` (drone id) are replaced, so one line serves a swarm config
    (``http://127.0.0.1:8554/cam/{index}``). ``camera_model``: the intrinsics and mount the
    detector assumes; a stream of another size is refused frame by frame and counted (a
    wrong camera configuration never becomes a wrong position).
    """

    kind: str = "aruco"
    camera: str = ""
    camera_model: str = "firefly"
    model: str = ""  # ONNX person detector (kind = "onnx")
    score_threshold: float = 0.4
    marker_length_m: float = 0.20
    chest_marker_ids: tuple[int, ...] = (1,)
    back_marker_ids: tuple[int, ...] = (2,)
    left_marker_ids: tuple[int, ...] = (3,)  # optional shoulder patches (a vest)
    right_marker_ids: tuple[int, ...] = (4,)
    aruco_dictionary: str = "DICT_4X4_50"
    rate_hz: float = 5.0  # frames processed per second and drone (at most)
    frame_latency_s: float = 0.05
    # "auto": a frame's capture stamp (X-Timestamp) when it lies in the pose history, else
    # arrival - frame_latency_s; "arrival": always arrival - frame_latency_s.
    frame_stamps: str = "auto"
    pose_history_s: float = 3.0
    # No accepted measurement (own or a teammate's) for lost_after_s: the filter has coasted
    # on its constant-velocity prediction so far and goes on coasting, up to max_coast_s,
    # only while the prediction's spread (coast_sigma x its horizontal std) stays inside the
    # camera's half field of view at the drone's range to it, i.e. while flying on the
    # prediction still keeps the person in the frame; then lost. With two drones on the
    # person's sides (side-on views show no chest or back marker), gaps of 2-5 s are common.
    lost_after_s: float = 2.0
    max_coast_s: float = 6.0
    coast_sigma: float = 1.5
    # Off by default (0): after the coasting, keep giving the loop the track's position
    # frozen at lost_after_s past the last measurement, standing still, for up to this long
    # after that measurement, so the policy goes on flying its formation around where the
    # person was (its views change: a chest or back marker comes into a side-on camera)
    # instead of the failsafe's hold. The loop's person age (and so the failsafe's hold and
    # return) only starts after it; the safety filter's person keep-out is kept from the
    # frozen point, not the person: an option for the SITL and open spaces.
    search_orbit_s: float = 0.0
    # The filter's white-acceleration density, (m/s^2)^2/Hz. 2.0 lets the gate take a walker
    # who stops at a goal, turns and walks off at up to 3 m/s; 0.5 (a spread of 1.6 m instead
    # of 2.9 m after 2 s without a measurement, so longer coasting) gated those out and lost
    # the person at the first turn-around in the in-process flight.
    accel_psd: float = 2.0
    # Pointing uncertainty of a frame's pose (attitude telemetry interpolated to the frame's
    # time), rad: widens each measurement so that the filter averages pose jitter instead of
    # following it. Still 0.05 with capture stamps: the telemetry's own time stamps are its
    # arrival, and at the 20-25 deg depression a 12-18 m view has, 1 deg of pitch is ~1 m of
    # range (with 0.02 the SITL estimate jumped by metres on single frames).
    pointing_std_rad: float = 0.05
    share: bool = True  # share measurements with teammates (siblings and swarm channel)

    def __post_init__(self):
        if self.kind not in DETECTOR_KINDS:
            raise ValueError(f"detector.kind must be one of {DETECTOR_KINDS}, got {self.kind!r}")
        if self.frame_stamps not in FRAME_STAMPS:
            raise ValueError(f"detector.frame_stamps must be one of {FRAME_STAMPS}, got "
                             f"{self.frame_stamps!r}")
        if self.camera_model not in CAMERA_MODELS:
            raise ValueError(f"detector.camera_model must be one of {CAMERA_MODELS}, got "
                             f"{self.camera_model!r}")
        if self.kind == "onnx" and not self.model:
            raise ValueError("detector.model must name an ONNX file when detector.kind = 'onnx'")
        for n in ("marker_length_m", "rate_hz", "pose_history_s", "lost_after_s", "max_coast_s",
                  "coast_sigma", "accel_psd"):
            v = getattr(self, n)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"detector.{n} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.search_orbit_s) and 0 <= self.search_orbit_s <= 60):
            raise ValueError("detector.search_orbit_s must be in [0, 60] s")
        if self.max_coast_s < self.lost_after_s:
            raise ValueError("detector.max_coast_s must be >= detector.lost_after_s")
        if not (math.isfinite(self.pointing_std_rad) and 0 <= self.pointing_std_rad < 0.5):
            raise ValueError("detector.pointing_std_rad must be in [0, 0.5) rad")
        if not (math.isfinite(self.frame_latency_s) and 0 <= self.frame_latency_s < 2.0):
            raise ValueError("detector.frame_latency_s must be in [0, 2) s")
        if not 0 < self.score_threshold < 1:
            raise ValueError("detector.score_threshold must be in (0, 1)")
        ids = self.marker_ids
        if len(set(ids)) != len(ids):
            raise ValueError("detector: chest, back, left and right marker ids must all differ")
        if not (self.chest_marker_ids or self.back_marker_ids):
            raise ValueError("detector: name at least one marker id")

    @property
    def marker_ids(self) -> tuple[int, ...]:
        return tuple(self.chest_marker_ids + self.back_marker_ids + self.left_marker_ids
                     + self.right_marker_ids)

    @property
    def camera_config(self):
        from aircap.core.camera import FIREFLY, TELLO

        return {"firefly": FIREFLY, "tello": TELLO}[self.camera_model]

    def url_for(self, index: int, drone_id: int) -> str:
        return self.camera.replace("{index}", str(index)).replace("{id}", str(drone_id))


class PoseHistory:
    """The drone's recent poses, interpolated to a frame's time (bounded, time-ordered)."""

    def __init__(self, history_s: float = 3.0, max_len: int = 256, max_extrapolate_s: float = 0.25):
        self.history_s = history_s
        self.max_extrapolate_s = max_extrapolate_s
        self._t: deque[float] = deque(maxlen=max_len)
        self._p: deque[tuple] = deque(maxlen=max_len)
        self.dropped = 0

    def add(self, s: DroneState) -> None:
        if s is None or not s.is_finite() or not math.isfinite(s.t_s):
            self.dropped += 1
            return
        if self._t and s.t_s <= self._t[-1]:
            if s.t_s == self._t[-1]:
                return  # the same telemetry sample again (ticks outpace telemetry)
            self.dropped += 1
            return
        self._t.append(s.t_s)
        self._p.append((np.asarray(s.position_enu_m, float), s.yaw_rad, s.roll_rad, s.pitch_rad))
        while self._t and self._t[0] < s.t_s - self.history_s:
            self._t.popleft()
            self._p.popleft()

    def latest(self):
        """The newest (position, yaw, roll, pitch), or None."""
        return self._p[-1] if self._p else None

    def at(self, t: float):
        """(position (3,), yaw, roll, pitch) at ``t``, or None outside the history."""
        if not self._t or not math.isfinite(t):
            return None
        ts = self._t
        if t >= ts[-1]:
            return self._p[-1] if t - ts[-1] <= self.max_extrapolate_s else None
        if t < ts[0]:
            return None
        i = bisect.bisect_right(ts, t)  # ts[i-1] <= t < ts[i]
        t0, t1 = ts[i - 1], ts[i]
        (p0, y0, r0, q0), (p1, y1, r1, q1) = self._p[i - 1], self._p[i]
        a = (t - t0) / (t1 - t0)
        dy = (y1 - y0 + math.pi) % (2 * math.pi) - math.pi
        return p0 + a * (p1 - p0), y0 + a * dy, r0 + a * (r1 - r0), q0 + a * (q1 - q0)


def make_detector(cfg: DetectorConfig):
    """The detector object of the config (refuses a bad model file with DetectorError)."""
    cam = cfg.camera_config
    if cfg.kind == "aruco":
        from aircap.detectors.aruco import ArucoConfig, ArucoDetector

        return ArucoDetector(cam, ArucoConfig(cfg.aruco_dictionary, cfg.marker_length_m,
                                              cfg.marker_ids))
    from aircap.detectors.onnx_detector import OnnxDetectorConfig, OnnxPersonDetector

    return OnnxPersonDetector(cam, OnnxDetectorConfig(cfg.model,
                                                      score_threshold=cfg.score_threshold))


class DetectorCore:
    """One drone's camera pipeline: pure and thread-safe (frames, poses, ``now`` in)."""

    def __init__(self, drone_id: int, cfg: DetectorConfig, detector=None):
        from aircap.detectors.estimate import EstimatorConfig
        from aircap.detectors.kalman import KalmanConfig
        from aircap.detectors.pipeline import PersonTracker, TrackerConfig

        self.drone_id = drone_id
        self.cfg = cfg
        self.detector = detector if detector is not None else make_detector(cfg)
        tc = TrackerConfig(
            estimator=EstimatorConfig(marker_length_m=cfg.marker_length_m,
                                      chest_marker_ids=tuple(cfg.chest_marker_ids),
                                      back_marker_ids=tuple(cfg.back_marker_ids),
                                      left_marker_ids=tuple(cfg.left_marker_ids),
                                      right_marker_ids=tuple(cfg.right_marker_ids),
                                      pointing_std_rad=cfg.pointing_std_rad),
            kalman=KalmanConfig(accel_psd=cfg.accel_psd, lost_after_s=cfg.max_coast_s),
            share_measurements=cfg.share)
        self.tracker = PersonTracker(drone_id, cfg.camera_config, tc)
        self.poses = PoseHistory(cfg.pose_history_s)
        self._lock = threading.Lock()
        self.counters = {"frames": 0, "bad_frames": 0, "no_pose": 0, "empty": 0,
                         "detected": 0, "detector_errors": 0, "stamped": 0, "foreign_stamps": 0,
                         "coasted": 0, "coast_lost": 0, "orbit_ticks": 0, "pose_errors": 0}
        cam = cfg.camera_config
        # the smaller half field of view (the Firefly's vertical 20 deg): the frame's margin
        self._tan_half_fov = min(cam.width_px / (2 * cam.fx_px), cam.height_px / (2 * cam.fy_px))
        self._coasting = False
        self.stamp_ages: deque[float] = deque(maxlen=4096)  # pickup - capture (s), stamped
        self.last_error = ""

    def frame_time(self, now: float, stamp_s: float) -> float:
        """The time a frame was captured: its stream stamp when it is usable, else
        ``now - frame_latency_s``. A stamp in the future (beyond a tick's clock jitter) or
        older than the pose history is in another clock: counted, not used."""
        if self.cfg.frame_stamps == "auto" and math.isfinite(stamp_s):
            if now - self.cfg.pose_history_s <= stamp_s <= now + 0.2:
                self.counters["stamped"] += 1
                self.stamp_ages.append(now - stamp_s)
                return stamp_s
            self.counters["foreign_stamps"] += 1
        return now - self.cfg.frame_latency_s

    def add_pose(self, s: DroneState | None) -> None:
        with self._lock:
            self.poses.add(s)

    def process_frame(self, t_s: float, frame) -> int:
        """Detect in one frame captured at ``t_s``; returns the detections fused (0 if none).

        Never raises: a bad frame (empty, wrong size, corrupt), a detector failure or a
        frame older than the pose history is counted and dropped.
        """
        from aircap.detectors.aruco import FrameError

        self.counters["frames"] += 1
        try:
            if callable(frame):  # a deferred frame (a SITL render), made in this thread
                frame = frame()
            dets = self.detector.detect(frame, t_s)
        except FrameError as e:
            self.counters["bad_frames"] += 1
            self.last_error = str(e)
            return 0
        except Exception as e:  # noqa: BLE001 - an onnxruntime/OpenCV failure is one frame
            self.counters["detector_errors"] += 1
            self.last_error = f"{type(e).__name__}: {e}"
            return 0
        if not dets:
            self.counters["empty"] += 1
            return 0
        with self._lock:
            pose = self.poses.at(t_s)
            if pose is None:
                self.counters["no_pose"] += 1
                return 0
            p, yaw, roll, pitch = pose
            before = self.tracker.counters["detections"]
            self.tracker.add_detections(dets, p, yaw, roll, pitch)
        self.counters["detected"] += 1
        return self.tracker.counters["detections"] - before

    def search_hint(self, now: float, hint_s: float = 10.0):
        """Where the lost person most likely is: the track's prediction at the end of its
        coasting (``max_coast_s`` after the last measurement), for ``hint_s`` after the last
        measurement; None before any track or after that."""
        with self._lock:
            kf = self.tracker.kf
            last = kf.last_update_s
            if not kf.initialised or not math.isfinite(last) or now - last > hint_s:
                return None
            x, _ = kf.predict(min(now, last + self.cfg.max_coast_s))
            return float(x[0]), float(x[1])

    def add_remote(self, m) -> None:
        with self._lock:
            self.tracker.add_remote(m)

    def drain_outbox(self) -> list:
        with self._lock:
            return self.tracker.drain_outbox()

    def estimate(self, now: float) -> PersonEstimate | None:
        """The person at ``now``, None while lost (see ``DetectorConfig.lost_after_s``)."""
        with self._lock:
            e = self.tracker.estimate(now)
            if e is None:
                self._coasting = False
                return self._orbit_point(now)
            if now - self.tracker.kf.last_update_s <= self.cfg.lost_after_s:
                self._coasting = False
                return e
            pose = self.poses.latest()
            keep = False
            if pose is not None and math.isfinite(e.position_std_m):
                r = float(np.linalg.norm(np.asarray(e.position_enu_m) - pose[0]))
                keep = self.cfg.coast_sigma * e.position_std_m <= r * self._tan_half_fov
            if keep and not self._coasting:
                self.counters["coasted"] += 1  # a gap coasted through beyond lost_after_s
            elif self._coasting and not keep:
                self.counters["coast_lost"] += 1  # ... that ended lost
            self._coasting = keep
            if keep:
                return e
            return self._orbit_point(now)

    def _orbit_point(self, now: float) -> PersonEstimate | None:
        """The frozen search point of ``search_orbit_s`` (caller holds the lock), or None."""
        kf = self.tracker.kf
        last = kf.last_update_s
        if (self.cfg.search_orbit_s <= 0 or not kf.initialised
                or not now - last <= self.cfg.search_orbit_s):
            return None
        x, P = kf.predict(min(now, last + self.cfg.lost_after_s))
        yaw = kf.heading()
        self.counters["orbit_ticks"] += 1
        return PersonEstimate(t_s=now, position_enu_m=tuple(float(v) for v in x[:3]),
                              velocity_enu_m_s=(0.0, 0.0, 0.0),
                              yaw_rad=yaw if math.isfinite(yaw) else 0.0,
                              position_std_m=float(math.sqrt(max(P[0, 0], P[1, 1]))),
                              source="detector-search")


class DetectorPersonSource:
    """The asyncio shell: one :class:`DetectorCore` per drone of this process.

    ``grabbers``: drone id -> callable(now) returning a BGR frame, a zero-argument callable
    that makes one (run in the worker thread), a :class:`~aircap.detectors.sources.Frame`
    (its ``stamp_s``: capture time), or None (no new frame); by default the reader of the
    configured URL (:func:`aircap.detectors.mjpeg.open_source`: our MJPEG reader for
    ``http://``, OpenCV for the rest).
    ``swarm_of``: drone id -> SwarmChannel (for measurements to / from other processes).
    """

    def __init__(self, cfg: DetectorConfig, drone_ids: list[int], clock, grabbers=None,
                 detectors=None, swarm_of=None, say=print):
        self.cfg = cfg
        self.clock = clock
        self.say = say
        self.cores = {d: DetectorCore(d, cfg, (detectors or {}).get(d)) for d in drone_ids}
        self._grabbers = dict(grabbers or {})
        self._sources: list = []
        self.swarm_of = swarm_of or (lambda _id: None)
        self.pose_of = lambda _id: None  # drone id -> latest DroneState (set by the app)
        self._tasks: list[asyncio.Task] = []
        self._busy: set[int] = set()
        self.shared_local = 0

    # ------------------------------------------------------------------ app interface
    def person(self) -> PersonEstimate | None:
        """Any drone's estimate (pre-flight "person seen" check)."""
        now = self.clock.now()
        for c in self.cores.values():
            e = c.estimate(now)
            if e is not None:
                return e
        return None

    def person_for(self, drone_id: int) -> PersonEstimate | None:
        c = self.cores.get(drone_id)
        return c.estimate(self.clock.now()) if c is not None else None

    def add_pose(self, drone_id: int, s: DroneState | None) -> None:
        c = self.cores.get(drone_id)
        if c is not None:
            c.add_pose(s)

    def search_hint(self, drone_id: int, now: float | None = None):
        """(x, y) where this drone's track predicts the lost person, or None (the loop's
        ``search_hint``: the hold-and-search turns to it)."""
        c = self.cores.get(drone_id)
        return c.search_hint(self.clock.now() if now is None else now) if c else None

    # ------------------------------------------------------------------ shell
    def _url_grabber(self, index: int, drone_id: int):
        from aircap.detectors.mjpeg import open_source
        from aircap.detectors.sources import SourceConfig

        src = open_source(SourceConfig(self.cfg.url_for(index, drone_id))).start()
        self._sources.append(src)
        last = [None]

        def grab(_now):
            f = src.latest()
            if f is None or f[0] == last[0]:
                return None
            last[0] = f[0]
            return f

        return grab

    async def start(self) -> None:
        if not self.cfg.camera and len(self._grabbers) < len(self.cores):
            raise ValueError("detector.camera: no camera URL (aircap fly --camera URL)")
        import cv2

        cv2.setNumThreads(1)  # detection shares the CPU with the control loop: no pool
        for i, d in enumerate(self.cores):
            if d not in self._grabbers:
                self._grabbers[d] = self._url_grabber(i, d)
            self._tasks.append(asyncio.create_task(self._pump(d)))

    async def _pump(self, drone_id: int) -> None:
        from aircap.detectors.sources import Frame

        loop = asyncio.get_running_loop()
        core = self.cores[drone_id]
        period = 1.0 / self.cfg.rate_hz
        # Poll for a new frame often (a frame is stamped when it is picked up: polling at the
        # camera rate would add up to a whole period of unaccounted latency), process at
        # most rate_hz of them.
        poll = min(period, 0.02)
        grab = self._grabbers[drone_id]
        next_t = -math.inf
        while True:
            now = self.clock.now()
            if now < next_t:
                await self.clock.sleep_until(min(next_t, now + poll))
                await asyncio.sleep(0)
                continue
            try:
                core.add_pose(self.pose_of(drone_id))  # also before take-off, between ticks
            except Exception as e:  # noqa: BLE001 - a link whose state() failed: no pose now
                core.counters["pose_errors"] += 1
                core.last_error = f"pose: {e}"
            try:
                frame = grab(now)
            except Exception as e:  # noqa: BLE001 - a grabber failure is a missing frame
                core.counters["detector_errors"] += 1
                core.last_error = f"grab: {e}"
                frame = None
            if frame is not None:
                stamp = math.nan
                if isinstance(frame, Frame):
                    frame, stamp = frame.image, frame.stamp_s
                t_frame = core.frame_time(now, stamp)
                await loop.run_in_executor(None, core.process_frame, t_frame, frame)
                self._share(drone_id)
                next_t = now + period
            else:
                await self.clock.sleep_until(now + poll)
            await asyncio.sleep(0)

    def _share(self, drone_id: int) -> None:
        if not self.cfg.share:
            return
        out = self.cores[drone_id].drain_outbox()
        if not out:
            return
        for other, c in self.cores.items():
            if other != drone_id:
                for m in out:
                    c.add_remote(m)
                    self.shared_local += 1
        ch = self.swarm_of(drone_id)
        if ch is not None and hasattr(ch, "send_measurements"):
            ch.send_measurements(out, self.clock.now())

    def take_remote(self, drone_id: int, measurements) -> None:
        """Teammates' measurements from the swarm channel (already in our time base)."""
        c = self.cores.get(drone_id)
        if c is not None:
            for m in measurements:
                c.add_remote(m)

    def cameras_ready(self) -> bool:
        """Every drone's camera delivered at least one frame."""
        return all(c.counters["frames"] > 0 for c in self.cores.values())

    def camera_problems(self) -> str:
        out = []
        for i, (d, c) in enumerate(self.cores.items()):
            if c.counters["frames"] == 0:
                src = self._sources[i] if i < len(self._sources) else None
                why = getattr(src, "error", None) or "no frame yet"
                out.append(f"drone {d}: {self.cfg.url_for(i, d)}: {why}")
        return "; ".join(out) or "none"

    def counters(self) -> dict:
        out = {}
        for d, c in self.cores.items():
            out[d] = {**c.counters, **c.tracker.counters,
                      **{f"kf_{k}": v for k, v in c.tracker.kf.counters.items()}}
            if c.stamp_ages:
                out[d]["stamp_age_ms_p50"] = round(float(np.median(c.stamp_ages)) * 1e3, 1)
        return out

    def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for s in self._sources:
            s.stop(0.5)
