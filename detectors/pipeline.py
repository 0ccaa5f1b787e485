"""Per-drone person tracking: frames -> detections -> measurements -> Kalman -> estimate.

:class:`PersonTracker` is the pure core a flight process runs for its drone. It takes
detections (from any detector) with the drone's pose at the frame's capture time, and
measurements shared by teammates over the swarm channel (cooperative fusion), and gives a
:class:`~aircap.core.messages.PersonEstimate` or None when the person is lost. It never
raises on bad input: bad frames, empty detections, several candidates and late or garbage
measurements are counted and dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from aircap.core.camera import CameraConfig
from aircap.core.messages import PersonEstimate
from aircap.detectors.estimate import BoxEstimator, EstimatorConfig
from aircap.detectors.kalman import KalmanConfig, PersonKalman
from aircap.detectors.types import Detection, PersonMeasurement


@dataclass(frozen=True)
class TrackerConfig:
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    kalman: KalmanConfig = field(default_factory=KalmanConfig)
    share_measurements: bool = True


class PersonTracker:
    def __init__(self, drone_id: int, camera: CameraConfig, cfg: TrackerConfig | None = None):
        self.drone_id = drone_id
        self.cfg = cfg or TrackerConfig()
        self.estimator = BoxEstimator(camera, self.cfg.estimator)
        self.kf = PersonKalman(self.cfg.kalman)
        self._seen: set[tuple[int, float]] = set()
        self._outbox: list[PersonMeasurement] = []
        self.counters = {"detections": 0, "no_measurement": 0, "ambiguous": 0,
                         "remote": 0, "remote_dup": 0, "remote_bad": 0}

    def _choose(self, dets: list[Detection], now: float) -> list[Detection]:
        """Markers win over boxes; among boxes, the one closest to the track (or largest)."""
        markers = [d for d in dets if d.kind == "marker"]
        if markers:
            return markers
        boxes = [d for d in dets if d.kind == "box"]
        if len(boxes) <= 1:
            return boxes
        self.counters["ambiguous"] += 1
        return boxes  # each is gated by the filter; the wrong one is rejected

    def add_detections(self, dets: list[Detection], drone_pos, drone_yaw, roll=0.0, pitch=0.0):
        """Fuse one frame's detections taken at the given drone pose."""
        for d in self._choose(dets, dets[0].t_s if dets else 0.0):
            self.counters["detections"] += 1
            if d.kind == "marker":
                m = self.estimator.from_marker(d, self.drone_id, drone_pos, drone_yaw, roll, pitch)
            else:
                m = self.estimator.from_box(d, self.drone_id, drone_pos, drone_yaw, roll, pitch)
            if m is None:
                self.counters["no_measurement"] += 1
                continue
            self._fuse(m, local=True)

    def add_remote(self, m: PersonMeasurement):
        """A teammate's measurement (from the swarm channel)."""
        if not isinstance(m, PersonMeasurement) or not m.is_valid():
            self.counters["remote_bad"] += 1
            return
        key = (m.source_id, m.t_s)
        if m.source_id == self.drone_id or key in self._seen:
            self.counters["remote_dup"] += 1
            return
        self.counters["remote"] += 1
        self._fuse(m, local=False)

    def add_measurement(self, m: PersonMeasurement):
        """A direct measurement (mocap, simulated truth) of the person."""
        self._fuse(m, local=True)

    def _fuse(self, m: PersonMeasurement, local: bool):
        key = (m.source_id, m.t_s)
        self._seen.add(key)
        if len(self._seen) > 4096:
            self._seen = set(sorted(self._seen, key=lambda k: k[1])[-1024:])
        self.kf.update(m)
        # Every valid own measurement is shared, also one our filter gates out: our track
        # may be the wrong one (coasted past a turn-around), each teammate gates for itself.
        if local and self.cfg.share_measurements:
            self._outbox.append(m)
            del self._outbox[:-32]

    def drain_outbox(self) -> list[PersonMeasurement]:
        """Measurements to share with teammates since the last call."""
        out, self._outbox = self._outbox, []
        return out

    def estimate(self, now: float) -> PersonEstimate | None:
        """The person at ``now``, or None while lost."""
        if self.kf.is_lost(now):
            return None
        x, P = self.kf.predict(now)
        yaw = self.kf.heading()
        if not math.isfinite(yaw):
            yaw = 0.0
        return PersonEstimate(
            t_s=now, position_enu_m=tuple(float(v) for v in x[:3]),
            velocity_enu_m_s=tuple(float(v) for v in x[3:]), yaw_rad=yaw,
            position_std_m=float(math.sqrt(max(P[0, 0], P[1, 1]))), source="detector",
        )

    def position_error(self, now: float, truth) -> float:
        """Horizontal error of the estimate against a true position (NaN while lost)."""
        e = self.estimate(now)
        if e is None:
            return math.nan
        return float(np.hypot(*(np.asarray(e.position_enu_m[:2]) - np.asarray(truth)[:2])))
