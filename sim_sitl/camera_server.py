"""SITL cameras: render every drone's view of the person and serve it as MJPEG on loopback.

    python -m aircap.sim_sitl.camera_server --drones 2 --camera firefly --rate 5 --port 8554

Listens to the SITL world's mocap ODOMETRY feed (UDP 127.0.0.1:14600: person id 0, drone k
id k + 1; decoded by :class:`aircap.flight.mocap.MocapCore`), rebuilds the person's joints
with :func:`aircap.task.person.skeleton_joints` (gait phase integrated from the distance
walked, as the task model does), renders each drone's camera at ``--rate`` frames per
*simulated* second with :class:`~aircap.sim_sitl.camera_render.CameraRenderer` (the vehicle's
camera model: intrinsics, mount pitch and offset) and serves them at
``http://127.0.0.1:PORT/cam/<k>`` (:class:`~aircap.sim_sitl.mjpeg.MjpegServer`), the way an
IP camera is read: ``aircap fly --target detector --camera http://127.0.0.1:8554/cam/0``.

Frame time: a frame is the scene at the simulated instant of the person's newest mocap
sample (the drones' poses brought to that instant along their velocity when their sample
is a tick apart), and each MJPEG part carries that instant as ``X-Timestamp`` (simulated
seconds, the clock ``aircap fly`` runs on under the SITL with ``flight.clock = "sim"``), so
the flight side looks up its pose at the capture time whatever the render (~20-150 ms for a
2040 x 1086 Firefly frame on a loaded 2-core box; ``--stats``: ``render_ms``, all drones'
frames of one instant rendered in parallel), JPEG,
loopback and decode took. A reader that drops part headers (OpenCV) falls back to the
arrival time minus ``detector.frame_latency_s``.

``--truth FILE`` writes the person's true track (simulated t, x, y, z, vx, vy, yaw) as
.npy at exit: the detector proof scores estimates against it.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import time

import numpy as np


class CameraScene:
    """Pure core: mocap datagrams in, per-drone (joints, pose) snapshots out."""

    def __init__(self, num_drones: int, person_id: int = 0, height_m: float = 1.75,
                 max_truth: int = 200_000):
        from aircap.flight.mocap import MocapCore

        self.num_drones = num_drones
        self.height_m = height_m
        self.mocap = MocapCore(person_id)
        self.mocap.time_sink = self._on_time
        self.mocap.on_update = self._on_body
        self.body_t: dict[int, float] = {}  # sender (simulated) time of each body's sample
        self.sim_t = math.nan
        self.phase = 0.0
        self._last_person_t = math.nan
        self.truth: list[tuple] = []
        self.max_truth = max_truth

    def _on_time(self, t: float) -> None:
        self.sim_t = t if not math.isfinite(self.sim_t) else max(self.sim_t, t)

    def _on_body(self, bid: int, _st, msg) -> None:
        if msg.time_usec > 0:
            self.body_t[bid] = msg.time_usec * 1e-6

    def receive(self, data: bytes, now: float, addr=None) -> None:
        before = self.mocap.bodies.get(self.mocap.person_id)
        self.mocap.receive(data, now)
        p = self.mocap.bodies.get(self.mocap.person_id)
        if p is not None and p is not before and math.isfinite(self.sim_t):
            v = math.hypot(*p.velocity_enu_m_s[:2])
            if math.isfinite(self._last_person_t):
                from aircap.task.person import gait_phase_rate

                dt = min(max(self.sim_t - self._last_person_t, 0.0), 0.5)
                self.phase += float(gait_phase_rate(v, self.height_m)) * dt
            self._last_person_t = self.sim_t
            if len(self.truth) < self.max_truth:
                self.truth.append((self.sim_t, *p.position_enu_m, *p.velocity_enu_m_s[:2],
                                   p.yaw_rad))

    def snapshot(self):
        """(joints (14, 3), person yaw, [(pos, yaw, roll, pitch) or None per drone])."""
        s = self.stamped_snapshot()
        return None if s is None else s[1]

    def stamped_snapshot(self, max_shift_s: float = 0.1):
        """(capture time, snapshot): the scene at the person's newest sample time (simulated
        s; NaN when the feed carries no time). A drone sample up to ``max_shift_s`` older or
        newer is moved to that instant along its velocity (bodies arrive one datagram
        each, so a snapshot can fall between the person's and a drone's sample of a tick)."""
        from aircap.task.person import skeleton_joints

        p = self.mocap.bodies.get(self.mocap.person_id)
        if p is None:
            return None
        t = self.body_t.get(self.mocap.person_id, math.nan)
        v = math.hypot(*p.velocity_enu_m_s[:2])
        J = skeleton_joints(np.asarray(p.position_enu_m, float), p.yaw_rad, self.phase, v,
                            self.height_m)
        poses = []
        for k in range(self.num_drones):
            s = self.mocap.bodies.get(k + 1)
            if s is None:
                poses.append(None)
                continue
            pos = np.asarray(s.position_enu_m, float)
            dt = t - self.body_t.get(k + 1, t)
            if math.isfinite(dt) and dt != 0.0:
                pos = pos + np.clip(dt, -max_shift_s, max_shift_s) * np.asarray(
                    s.velocity_enu_m_s, float)
            poses.append((pos, s.yaw_rad, s.roll_rad, s.pitch_rad))
        return t, (J, p.yaw_rad, poses)


async def serve(scene: CameraScene, camera, rate_hz: float, port: int, mocap_bind,
                stop: asyncio.Event, stats: dict, say=print, render_cfg=None) -> None:
    from aircap.flight.clock import MonotonicClock
    from aircap.flight.udpfeed import UdpFeed
    from aircap.sim_sitl.camera_render import CameraRenderer
    from aircap.sim_sitl.mjpeg import MjpegServer

    loop = asyncio.get_running_loop()
    feed = UdpFeed(mocap_bind, scene.receive, MonotonicClock())
    await feed.start()
    srv = MjpegServer(port=port)
    await srv.start()
    say(f"camera server: {scene.num_drones} x {camera.name} {camera.width_px}x"
        f"{camera.height_px} at {rate_hz:g} frames/s (simulated) on {srv.url(0)[:-1]}<k>; "
        f"mocap from {mocap_bind[0]}:{mocap_bind[1]}")
    renderers = [CameraRenderer(camera, render_cfg) for _ in range(scene.num_drones)]
    next_t = -math.inf
    try:
        while not stop.is_set():
            t = scene.sim_t
            if not math.isfinite(t) or t < next_t:
                await asyncio.sleep(0.005)
                continue
            next_t = max(next_t + 1.0 / rate_hz, t) if math.isfinite(next_t) else t
            ss = scene.stamped_snapshot()
            if ss is None:
                continue
            t_frame, (J, pyaw, poses) = ss
            # every drone's frame of this instant at once (worker threads: OpenCV and numpy
            # release the GIL), so the last camera's frame is not a render or two late
            ks = [k for k, pose in enumerate(poses) if pose is not None]
            w0 = time.perf_counter()
            imgs = await asyncio.gather(*(
                loop.run_in_executor(None, renderers[k].render, poses[k][0], poses[k][1], J,
                                     pyaw, poses[k][2], poses[k][3]) for k in ks))
            if ks:
                stats["render_ms"].append((time.perf_counter() - w0) * 1e3)
            for k, img in zip(ks, imgs):
                srv.publish(k, img, t_frame)
                stats["frames"] += 1
    finally:
        feed.close()
        await srv.close()
        stats["bad_packets"] = scene.mocap.bad_packets


def main(argv=None) -> int:
    from aircap.core.camera import FIREFLY, TELLO
    from aircap.flight.config import parse_hostport

    p = argparse.ArgumentParser(prog="python -m aircap.sim_sitl.camera_server",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--drones", type=int, default=2, help="drones (mocap ids 1..N)")
    p.add_argument("--camera", choices=("firefly", "tello"), default="firefly")
    p.add_argument("--rate", type=float, default=5.0, help="frames per simulated second")
    p.add_argument("--port", type=int, default=8554, help="HTTP port on 127.0.0.1")
    p.add_argument("--mocap", default="127.0.0.1:14600", help="mocap ODOMETRY feed to listen on")
    p.add_argument("--duration", type=float, default=0.0, help="wall seconds; 0 = until killed")
    p.add_argument("--truth", default="", help="write the person's true track (.npy) at exit")
    p.add_argument("--stats", action="store_true", help="print frame and render-time figures")
    p.add_argument("--side-markers", action="store_true",
                   help="the person also wears shoulder markers (ids 3 left, 4 right)")
    a = p.parse_args(argv)
    if not (1 <= a.drones <= 16) or not (0 < a.rate <= 30):
        print("camera_server: --drones 1..16, --rate in (0, 30]", file=sys.stderr)
        return 2
    import cv2

    cv2.setNumThreads(1)
    cam = {"firefly": FIREFLY, "tello": TELLO}[a.camera]
    scene = CameraScene(a.drones)
    stats = {"frames": 0, "render_ms": []}

    async def run():
        import signal

        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        if a.duration > 0:
            loop.call_later(a.duration, stop.set)
        from aircap.sim_sitl.camera_render import RenderConfig

        rc = RenderConfig(left_marker_id=3, right_marker_id=4) if a.side_markers else None
        await serve(scene, cam, a.rate, a.port, parse_hostport(a.mocap, "--mocap"), stop, stats,
                    render_cfg=rc)

    try:
        asyncio.run(run())
    except OSError as e:
        print(f"camera_server: cannot listen: {e}", file=sys.stderr)
        return 1
    if a.truth and scene.truth:
        np.save(a.truth, np.asarray(scene.truth))
    if a.stats:
        r = np.asarray(stats["render_ms"] or [math.nan])
        print(f"camera_server: {stats['frames']} frames, render_ms p50 {np.median(r):.1f} "
              f"p99 {np.percentile(r, 99):.1f}, bad mocap packets {stats.get('bad_packets', 0)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
