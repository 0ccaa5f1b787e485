import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aircap.core.camera import FIREFLY, TELLO
from aircap.detectors.aruco import ArucoConfig, ArucoDetector, FrameError
from aircap.detectors.estimate import BoxEstimator
from aircap.detectors.kalman import KalmanConfig, PersonKalman
from aircap.detectors.pipeline import PersonTracker
from aircap.detectors.simulated import SimulatedDetector
from aircap.detectors.types import Detection, PersonMeasurement
from aircap.sim_sitl.camera_render import CameraRenderer
from aircap.task.person import skeleton_joints

PELVIS_H = 0.53 * 1.75


def _joints(pos_xy=(0.0, 0.0), yaw=0.0):
    return skeleton_joints(np.array([pos_xy[0], pos_xy[1], PELVIS_H]), yaw, 0.0, 0.0, 1.75)


def _meas(t, p, std=0.2, src=1, yaw=math.nan):
    return PersonMeasurement(t_s=t, source_id=src, position_enu_m=tuple(p),
                             covariance_m2=tuple((np.eye(3) * std**2).ravel()), yaw_rad=yaw)


# ---------------------------------------------------------------- estimation from boxes
@pytest.mark.parametrize("cam,drone", [(FIREFLY, (6.0, 0.0, 6.0)), (TELLO, (4.0, 0.0, 1.2))])
def test_box_estimate_close_to_truth(cam, drone):
    rng = np.random.default_rng(0)
    sim = SimulatedDetector(cam, None, rng)
    truth = np.array([0.5, -0.3])
    J = _joints(truth)
    errs = []
    est = BoxEstimator(cam)
    for k in range(40):
        sim.observe(k * 0.1, J, np.array(drone), math.pi)
        for d in sim.ready(k * 0.1 + 1.0):
            if d.score < 0.5:
                continue
            m = est.from_box(d, 1, np.array(drone), math.pi)
            assert m is not None and m.is_valid()
            errs.append(np.hypot(*(np.array(m.position_enu_m[:2]) - truth)))
    assert len(errs) > 30
    assert np.median(errs) < 0.5


def test_clipped_or_tiny_box_gives_no_height_cue():
    est = BoxEstimator(TELLO)
    # Box clipped at top and bottom: no ground cue with pitch 0 near the horizon either.
    d = Detection(t_s=0.0, box_px=(400.0, 0.0, 500.0, 720.0))
    assert est.from_box(d, 1, np.array([0.0, 0.0, 1.2]), 0.0) is None
    tiny = Detection(t_s=0.0, box_px=(400.0, 300.0, 402.0, 303.0))
    assert est.from_box(tiny, 1, np.array([0.0, 0.0, 1.2]), 0.0) is None
    nan = Detection(t_s=0.0, box_px=(math.nan, 300.0, 402.0, 303.0))
    assert est.from_box(nan, 1, np.array([0.0, 0.0, 1.2]), 0.0) is None


# ---------------------------------------------------------------- ArUco on rendered frames
@pytest.mark.parametrize("person_yaw,expect_id", [(0.0, 1), (math.pi, 2)])
def test_aruco_on_rendered_frame_gives_position_and_heading(person_yaw, expect_id):
    drone = np.array([4.0, 0.3, 1.3])
    truth = np.array([0.2, 0.1])
    img = CameraRenderer(TELLO).render(drone, math.pi, _joints(truth, person_yaw), person_yaw)
    dets = ArucoDetector(TELLO).detect(img, 1.0)
    assert [d.marker_id for d in dets] == [expect_id]
    m = BoxEstimator(TELLO).from_marker(dets[0], 1, drone, math.pi)
    assert m is not None
    assert np.hypot(*(np.array(m.position_enu_m[:2]) - truth)) < 0.25
    dyaw = (m.yaw_rad - person_yaw + math.pi) % (2 * math.pi) - math.pi
    assert abs(dyaw) < math.radians(15)


def test_bad_frames_are_errors_not_crashes():
    det = ArucoDetector(TELLO)
    for bad in (None, np.zeros((0, 0), np.uint8), np.zeros((720, 960), np.float32),
                np.zeros((100, 100, 3), np.uint8), np.zeros((720, 960, 7), np.uint8)):
        with pytest.raises(FrameError):
            det.detect(bad, 0.0)
    assert det.counters["bad_frames"] == 5
    # Black and noise frames: no detections.
    assert det.detect(np.zeros((720, 960, 3), np.uint8), 0.0) == []
    noise = np.random.default_rng(1).integers(0, 255, (720, 960, 3), dtype=np.uint8)
    assert det.detect(noise, 0.0) == []


def test_wrong_camera_config_is_named():
    img = np.zeros((720, 960, 3), np.uint8)
    with pytest.raises(FrameError, match="firefly"):
        ArucoDetector(FIREFLY).detect(img, 0.0)


def test_foreign_marker_ignored():
    import cv2

    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    img = np.full((720, 960), 255, np.uint8)
    img[300:420, 400:520] = cv2.aruco.generateImageMarker(d, 9, 120)
    det = ArucoDetector(TELLO, ArucoConfig(target_ids=(1, 2)))
    assert det.detect(img, 0.0) == []
    assert det.counters["foreign_markers"] == 1


# ---------------------------------------------------------------- Kalman filter
def test_kalman_tracks_constant_velocity():
    kf = PersonKalman()
    rng = np.random.default_rng(2)
    vel = []
    for k in range(60):
        t = k * 0.1
        p = np.array([1.0 * t, 0.5 * t, PELVIS_H]) + rng.normal(0, 0.1, 3)
        assert kf.update(_meas(t, p, 0.1))
        vel.append(kf.predict(t)[0][3:5])
    x, P = kf.predict(6.0)
    # Velocity is noisy tick to tick (the filter must follow sudden turns); its mean is not.
    assert np.allclose(np.mean(vel[30:], axis=0), [1.0, 0.5], atol=0.15)
    assert np.hypot(x[0] - 6.0, x[1] - 3.0) < 0.3
    assert abs(kf.heading() - math.atan2(0.5, 1.0)) < 0.2


def test_kalman_out_of_order_equals_in_order():
    rng = np.random.default_rng(3)
    ms = [_meas(k * 0.1, [k * 0.1, 0.0, 0.9] + rng.normal(0, 0.05, 3), 0.1) for k in range(20)]
    a, b = PersonKalman(), PersonKalman()
    for m in ms:
        a.update(m)
    order = list(range(20))
    order[10], order[13] = order[13], order[10]  # two late ones
    order[5], order[6] = order[6], order[5]
    for i in order:
        b.update(ms[i])
    xa, Pa = a.predict(2.0)
    xb, Pb = b.predict(2.0)
    np.testing.assert_allclose(xa, xb, atol=1e-9)
    np.testing.assert_allclose(Pa, Pb, atol=1e-9)
    assert b.counters["replayed"] > 0


def test_kalman_rejects_jump_and_drops_too_old():
    kf = PersonKalman(KalmanConfig(history_s=1.0))
    for k in range(20):
        kf.update(_meas(k * 0.1, [0.0, 0.0, 0.9], 0.1))
    assert not kf.update(_meas(2.0, [8.0, 8.0, 0.9], 0.1))  # second person: gated out
    x, _ = kf.predict(2.0)
    assert np.hypot(x[0], x[1]) < 0.2
    assert not kf.update(_meas(0.2, [0.0, 0.0, 0.9], 0.1))  # 1.8 s late
    assert kf.counters["too_old"] == 1 and kf.counters["gated"] == 1
    bad = PersonMeasurement(t_s=2.1, source_id=1, position_enu_m=(math.nan, 0.0, 0.0))
    assert not kf.update(bad)
    assert kf.counters["invalid"] == 1


def test_kalman_lost_after_timeout():
    kf = PersonKalman(KalmanConfig(lost_after_s=2.0))
    assert kf.is_lost(0.0)
    kf.update(_meas(0.0, [0, 0, 0.9]))
    now = 0.0
    assert not kf.is_lost(now)
    now += 1.9
    assert not kf.is_lost(now)
    now += 0.2
    assert kf.is_lost(now)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 5), st.floats(-20, 20), st.floats(-20, 20)),
                min_size=1, max_size=30))
def test_kalman_never_produces_nan(meas):
    kf = PersonKalman()
    for t, x, y in sorted(meas):
        kf.update(_meas(t, [x, y, 0.9], 0.3))
    xs, P = kf.predict(6.0)
    assert np.all(np.isfinite(xs)) and np.all(np.isfinite(P))
    assert np.all(np.linalg.eigvalsh(0.5 * (P + P.T)) > 0)


# ---------------------------------------------------------------- cooperative tracking
def test_teammate_measurements_keep_a_blind_drone_tracking():
    rng = np.random.default_rng(4)
    a = PersonTracker(1, FIREFLY)
    b = PersonTracker(2, FIREFLY)
    sim = SimulatedDetector(FIREFLY, None, rng)
    drone_a = np.array([7.0, 0.0, 6.0])
    for k in range(50):
        t = k * 0.1
        truth = np.array([0.5 * t, 0.0])
        sim.observe(t, _joints(truth), drone_a, math.pi)
        a.add_detections([d for d in sim.ready(t) if d.score > 0.5], drone_a, math.pi)
        for m in a.drain_outbox():  # over the swarm channel
            b.add_remote(m)
            b.add_remote(m)  # duplicates are dropped
    assert b.counters["remote"] > 20 and b.counters["remote_dup"] > 20
    est = b.estimate(5.0)
    assert est is not None
    assert np.hypot(est.position_enu_m[0] - 2.5, est.position_enu_m[1]) < 0.6
    # Nobody sees the person any more: both go to the lost state, no jump.
    assert b.estimate(8.0) is None


def test_own_measurements_are_shared_even_when_our_gate_rejects_them():
    t = PersonTracker(1, FIREFLY)
    t.add_measurement(_meas(0.0, (0.0, 0.0, 0.93), std=0.05))
    t.add_measurement(_meas(0.1, (6.0, 0.0, 0.93), std=0.05))  # far off our track: gated
    assert t.kf.counters["gated"] == 1
    assert [m.position_enu_m[0] for m in t.drain_outbox()] == [0.0, 6.0]


def test_tracker_ignores_garbage_remote():
    t = PersonTracker(1, TELLO)
    t.add_remote("not a measurement")
    t.add_remote(PersonMeasurement(t_s=0.0, source_id=2, position_enu_m=(0.0, math.inf, 0.0)))
    assert t.counters["remote_bad"] == 2
    assert t.estimate(0.0) is None


# ---------------------------------------------------------------- ONNX detector
def test_onnx_detector_letterbox_decode_nms(tmp_path):
    from aircap.detectors.onnx_detector import OnnxDetectorConfig, OnnxPersonDetector
    from aircap.detectors.testing import make_box_model

    # 960x720 frame into a 320x320 input: scale 1/3, vertical padding 40 px.
    boxes = [(160, 160, 40, 80), (162, 161, 40, 80), (60, 100, 20, 20), (250, 150, 30, 60)]
    scores = [0.9, 0.8, 0.2, 0.6]  # second overlaps the first (NMS), third below threshold
    for fmt in ("yolov8", "yolov5"):
        p = make_box_model(tmp_path / f"{fmt}.onnx", boxes, scores, output_format=fmt)
        det = OnnxPersonDetector(TELLO, OnnxDetectorConfig(str(p), output_format=fmt))
        out = det.detect(np.zeros((720, 960, 3), np.uint8), 1.0)
        assert len(out) == 2
        best = max(out, key=lambda d: d.score)
        np.testing.assert_allclose(best.box_px, [(140) * 3, (120 - 40) * 3, 180 * 3, (200 - 40) * 3],
                                   atol=1e-3)
        # A frame of the wrong size is dropped and counted, not raised into the loop.
        assert det.detect(np.zeros((10, 10, 3), np.uint8), 0.0) == []
        assert det.counters["bad_frames"] == 1


def test_onnx_detector_bad_files(tmp_path):
    from aircap.detectors.onnx_detector import DetectorError, OnnxDetectorConfig, OnnxPersonDetector

    with pytest.raises(DetectorError, match="not found"):
        OnnxPersonDetector(TELLO, OnnxDetectorConfig(str(tmp_path / "missing.onnx")))
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(DetectorError, match="junk.onnx"):
        OnnxPersonDetector(TELLO, OnnxDetectorConfig(str(junk)))
    with pytest.raises(ValueError, match="output_format"):
        OnnxDetectorConfig("x", output_format="ssd")


# ---------------------------------------------------------------- SITL camera over MJPEG
def test_mjpeg_stream_read_by_videocapture():
    import asyncio

    from aircap.detectors.sources import FrameSource, SourceConfig
    from aircap.sim_sitl.mjpeg import MjpegServer

    drone = np.array([4.0, 0.0, 1.3])
    img = CameraRenderer(TELLO).render(drone, math.pi, _joints(), 0.0)

    async def main():
        srv = MjpegServer()
        await srv.start()
        src = FrameSource(SourceConfig(srv.url(0), reconnect_s=0.2)).start()
        got = None
        for _ in range(100):  # bounded: 100 x 50 ms
            srv.publish(0, img)
            await asyncio.sleep(0.05)
            got = src.latest()
            if got is not None:
                break
        src.stop()
        await srv.close()
        return got

    got = asyncio.run(main())
    assert got is not None
    frame = got[1]
    assert frame.shape == (720, 960, 3)
    dets = ArucoDetector(TELLO).detect(frame, 0.0)  # survives JPEG compression
    assert [d.marker_id for d in dets] == [1]
