"""`aircap bench detect`: per-frame latency of the detection paths on 960 x 720 frames.

* aruco: ArUco detection + PnP + marker -> person measurement (+ Kalman update), on frames
  rendered by the SITL camera renderer (person walking in front of a Tello camera);
* onnx: letterbox + onnxruntime + decoding + NMS with the tiny test model (the model's own
  cost is near zero: this measures aircap's overhead around a real detector);
* kalman: one filter update.
OpenCV and onnxruntime are held to one thread ("one core"). Wall-clock figures grow with
the machine's load; the ``*_cpu_ms_*`` figures (this thread's CPU time) do not, and the
load average is printed with them.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np


def add_arguments(p):
    p.add_argument("--frames", type=int, default=150, help="frames per path")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _pct(xs):
    a = np.asarray(xs) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def run(args) -> int:
    import cv2

    from aircap.core.camera import TELLO
    from aircap.detectors.aruco import ArucoDetector
    from aircap.detectors.estimate import BoxEstimator
    from aircap.detectors.kalman import PersonKalman
    from aircap.detectors.onnx_detector import OnnxDetectorConfig, OnnxPersonDetector
    from aircap.detectors.testing import make_box_model
    from aircap.sim_sitl.camera_render import CameraRenderer
    from aircap.task.person import skeleton_joints

    cv2.setNumThreads(1)
    n = max(10, int(args.frames))
    rend = CameraRenderer(TELLO)
    frames, poses = [], []
    for k in range(n):
        x = 0.8 * math.sin(k * 0.07)
        J = skeleton_joints(np.array([x, 0.0, 0.93]), 0.0, k * 0.3, 1.0, 1.75)
        drone = np.array([4.0 + 0.5 * math.cos(k * 0.05), 0.3, 1.3])
        frames.append(rend.render(drone, math.pi, J, 0.0))
        poses.append(drone)
    det = ArucoDetector(TELLO)
    est = BoxEstimator(TELLO)
    kf = PersonKalman()
    t_aruco, t_kf, c_aruco, found = [], [], [], 0
    for k, (img, drone) in enumerate(zip(frames, poses)):
        c0 = time.thread_time()
        t0 = time.perf_counter()
        ds = det.detect(img, k / 30.0)
        ms = [m for m in (est.from_marker(d, 1, drone, math.pi) for d in ds) if m is not None]
        t1 = time.perf_counter()
        for m in ms:
            kf.update(m)
        t2 = time.perf_counter()
        c_aruco.append(time.thread_time() - c0)
        t_aruco.append(t2 - t0)
        if ms:
            found += 1
            t_kf.append(t2 - t1)
    with tempfile.TemporaryDirectory() as d:
        p = make_box_model(Path(d) / "tiny.onnx", [(160, 160, 40, 80), (100, 100, 30, 60)],
                           [0.9, 0.7], input_size=(640, 640))
        od = OnnxPersonDetector(TELLO, OnnxDetectorConfig(str(p)))
        t_onnx, c_onnx = [], []
        for k, img in enumerate(frames):
            c0 = time.thread_time()
            t0 = time.perf_counter()
            od.detect(img, k / 30.0)
            t_onnx.append(time.perf_counter() - t0)
            c_onnx.append(time.thread_time() - c0)
    a50, a99 = _pct(t_aruco)
    o50, o99 = _pct(t_onnx)
    ac50, ac99 = _pct(c_aruco)
    oc50, oc99 = _pct(c_onnx)
    import os

    load = os.getloadavg()[0]
    k50, k99 = _pct(t_kf or [0.0])
    res = {
        "frames": n, "frame_size": [TELLO.width_px, TELLO.height_px],
        "aruco_ms_p50": a50, "aruco_ms_p99": a99, "aruco_detect_rate": found / n,
        "onnx_ms_p50": o50, "onnx_ms_p99": o99, "onnx_input": [640, 640],
        "kalman_update_ms_p50": k50, "kalman_update_ms_p99": k99,
        "aruco_cpu_ms_p50": ac50, "aruco_cpu_ms_p99": ac99,
        "onnx_cpu_ms_p50": oc50, "onnx_cpu_ms_p99": oc99, "load_average_1min": load,
        "target": "aruco_ms_p99 < 10",
    }
    if args.json:
        print(json.dumps(res))
    else:
        print(f"{'path':<22}{'p50 ms':>10}{'p99 ms':>10}")
        print(f"{'aruco + estimate + KF':<22}{a50:>10.2f}{a99:>10.2f}   (marker found in {found}/{n})")
        print(f"{'onnx (letterbox 640)':<22}{o50:>10.2f}{o99:>10.2f}")
        print(f"{'kalman update':<22}{k50:>10.3f}{k99:>10.3f}")
        print(f"CPU time (this thread): aruco p50 {ac50:.2f} p99 {ac99:.2f} ms, onnx p50 "
              f"{oc50:.2f} p99 {oc99:.2f} ms; load average {load:.2f}")
    return 0
