"""SITL cameras (sim_sitl/camera_server.py): mocap ODOMETRY in, MJPEG frames out, and the
flight side's DetectorCore finding the person in them."""

import asyncio
import math
import socket

import numpy as np
import pytest

from aircap.core.camera import FIREFLY
from aircap.core.messages import DroneState
from aircap.flight.detector_source import DetectorConfig, DetectorCore
from aircap.flight.mavwire import MavCodec, odometry_from_state
from aircap.sim_sitl.camera_server import CameraScene, serve

PERSON = DroneState(0.0, 0, (0.0, 0.0, 0.93), (1.0, 0.0, 0.0), 0.0)  # walking east
DRONE = DroneState(0.0, 1, (7.0, 0.0, 6.0), (0.0, 0.0, 0.0), math.pi)  # looking west at it


def _datagrams(t):
    out = []
    for st in (PERSON, DRONE):
        st = DroneState(t, st.drone_id, (st.position_enu_m[0] + (0.3 * t if st.drone_id == 0
                                                               else 0.0),
                                         *st.position_enu_m[1:]),
                        st.velocity_enu_m_s, st.yaw_rad)
        out.append(MavCodec(st.drone_id).pack(odometry_from_state(st, int(t * 1e6))))
    return out


def test_scene_from_mocap_gait_and_truth():
    sc = CameraScene(1)
    assert sc.snapshot() is None  # nothing heard yet
    for k in range(20):
        for d in _datagrams(0.1 * k):
            sc.receive(d, 0.0)
    sc.receive(b"\xfd\x09garbage", 0.0)  # dropped and counted (t = 0 carries no sim time)
    J, yaw, poses = sc.snapshot()
    assert J.shape == (14, 3) and abs(yaw) < 1e-6
    assert np.allclose(poses[0][0], (7.0, 0.0, 6.0), atol=1e-4)
    assert sc.phase > 0  # the gait advanced with the distance walked
    tr = np.asarray(sc.truth)
    assert tr.shape == (19, 7) and abs(tr[-1, 0] - 1.9) < 1e-6 and abs(tr[-1, 1] - 0.57) < 1e-4
    sc.receive(bytes(range(256)) * 3, 0.0)  # garbage: no crash, no new sample
    assert len(sc.truth) == 19


def test_stamped_snapshot_is_the_person_sample_time():
    sc = CameraScene(1)
    for k in range(5):
        for d in _datagrams(0.1 * k):
            sc.receive(d, 0.0)
    # the person's sample of the next tick is in, the drone's not yet: the drone's pose is
    # moved to the person's instant along its velocity
    moving = DroneState(0.5, 1, (7.0, 0.0, 6.0), (2.0, 0.0, 0.0), math.pi)
    sc.receive(MavCodec(1).pack(odometry_from_state(moving, int(0.5e6))), 0.0)
    sc.receive(_datagrams(0.52)[0], 0.0)  # person only
    t, (_J, _yaw, poses) = sc.stamped_snapshot()
    assert t == pytest.approx(0.52)
    assert poses[0][0][0] == pytest.approx(7.04, abs=1e-3)


def test_camera_server_serves_frames_the_detector_reads():
    from aircap.detectors.mjpeg import MjpegSource
    from aircap.detectors.sources import SourceConfig

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a free loopback UDP port
        s.bind(("127.0.0.1", 0))
        mport = s.getsockname()[1]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        hport = s.getsockname()[1]

    async def main():
        sc = CameraScene(1)
        stop = asyncio.Event()
        stats = {"frames": 0, "render_ms": []}
        task = asyncio.create_task(serve(sc, FIREFLY, 5.0, hport, ("127.0.0.1", mport), stop,
                                         stats, say=lambda _s: None))
        await asyncio.sleep(0.2)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        src = MjpegSource(SourceConfig(f"http://127.0.0.1:{hport}/cam/0", reconnect_s=0.2))
        src.start()
        got = None
        try:
            for k in range(150):  # bounded: 150 x 40 ms of simulated mocap at 25 Hz
                for d in _datagrams(0.04 * k):
                    tx.sendto(d, ("127.0.0.1", mport))
                await asyncio.sleep(0.04)
                got = src.latest()
                if got is not None and stats["frames"] >= 2:
                    break
        finally:
            src.stop()
            tx.close()
            stop.set()
            await asyncio.wait_for(task, 5.0)
        return got, stats

    got, stats = asyncio.run(main())
    assert got is not None and stats["frames"] >= 1
    frame = got.image
    assert frame.shape == (FIREFLY.height_px, FIREFLY.width_px, 3)
    # stamped with the simulated time of the mocap sample it shows (the feed's 25 Hz grid)
    assert 0.0 <= got.stamp_s <= 6.0 and abs(got.stamp_s / 0.04 - round(got.stamp_s / 0.04)) < 1e-3
    core = DetectorCore(1, DetectorConfig(camera="x"))
    for k in range(5):
        core.add_pose(DroneState(0.1 * k, 1, DRONE.position_enu_m, yaw_rad=math.pi))
    assert core.process_frame(0.3, frame) >= 1  # the chest marker, through JPEG
    e = core.estimate(0.3)
    assert e is not None and abs(e.position_enu_m[1]) < 0.3 and -0.5 < e.position_enu_m[0] < 3.0
