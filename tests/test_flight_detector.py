"""Flying on the detector: person_source = "detector" (flight/detector_source.py), the
[detector] config, person measurements over the swarm channel, and a short flight."""

import math
from pathlib import Path

import numpy as np
import pytest

from aircap.core.camera import FIREFLY, TELLO
from aircap.core.messages import DroneState
from aircap.detectors.types import PersonMeasurement
from aircap.flight.config import config_from_dict
from aircap.flight.detector_source import (
    DetectorConfig,
    DetectorCore,
    DetectorPersonSource,
    PoseHistory,
)
from aircap.flight.swarm import SwarmCore
from aircap.sim_sitl.camera_render import CameraRenderer
from aircap.task.person import skeleton_joints

PELVIS_H = 0.53 * 1.75
DRONE = (7.0, 0.0, 6.0)  # 7 m east of the person, 6 m up, looking west (yaw pi)


def _joints(xy=(0.0, 0.0), yaw=0.0):
    return skeleton_joints(np.array([xy[0], xy[1], PELVIS_H]), yaw, 0.0, 0.0, 1.75)


@pytest.fixture(scope="module")
def frames():
    """Firefly frames of a person facing the drone, at x = 0, 0.1, ... (a slow walk)."""
    r = CameraRenderer(FIREFLY)
    return [r.render(np.array(DRONE), math.pi, _joints((0.1 * k, 0.0)), 0.0) for k in range(4)]


def _state(t, pos=DRONE, yaw=math.pi, did=1):
    return DroneState(t, did, tuple(pos), (0.0, 0.0, 0.0), yaw)


def _core(did=1, **kw):
    return DetectorCore(did, DetectorConfig(camera="x", **kw))


def _feed(core, frames, t0=0.0, dt=0.2):
    for k in range(12):
        core.add_pose(_state(t0 + 0.1 * k))
    for k, f in enumerate(frames):
        core.process_frame(t0 + dt * k, f)


# ---------------------------------------------------------------- pose history
def test_pose_history_interpolates_and_bounds():
    h = PoseHistory(history_s=1.0)
    h.add(DroneState(0.0, 1, (0.0, 0.0, 5.0), yaw_rad=math.pi - 0.1))
    h.add(DroneState(1.0, 1, (2.0, 0.0, 5.0), yaw_rad=-math.pi + 0.1))  # across +-pi
    p, yaw, _, _ = h.at(0.5)
    assert np.allclose(p, (1.0, 0.0, 5.0))
    assert abs(abs(yaw) - math.pi) < 1e-9  # the short way round, not through 0
    assert h.at(-0.1) is None  # older than the history
    assert h.at(1.1) is not None and h.at(5.0) is None  # short extrapolation only
    h.add(DroneState(0.5, 1, (9.0, 9.0, 9.0)))  # out of order: dropped, counted
    h.add(DroneState(2.0, 1, (math.nan, 0.0, 0.0)))  # NaN: dropped
    assert h.dropped == 2
    h.add(DroneState(2.5, 1, (3.0, 0.0, 5.0)))
    assert h.at(0.5) is None  # trimmed to history_s


# ---------------------------------------------------------------- the per-drone core
def test_core_tracks_the_rendered_person(frames):
    c = _core()
    _feed(c, frames)
    e = c.estimate(0.6)
    assert e is not None and e.source == "detector"
    # truth at t = 0.6 s: x = 0.3 (0.1 m per 0.2 s)
    assert math.hypot(e.position_enu_m[0] - 0.3, e.position_enu_m[1]) < 0.35
    assert c.counters["detected"] == len(frames)
    out = c.drain_outbox()
    assert len(out) >= len(frames) and all(m.source_id == 1 for m in out)


def test_core_is_deterministic(frames):
    a, b = _core(), _core()
    _feed(a, frames)
    _feed(b, frames)
    assert a.estimate(0.7) == b.estimate(0.7)


@pytest.mark.parametrize("bad", [
    None, np.zeros((0, 0, 3), np.uint8), np.zeros((1086, 2040, 3), np.uint8),  # empty, black
    np.zeros((1086, 2040, 3), np.float32), "not an image", np.zeros((10, 10), np.uint8),
    np.random.default_rng(0).integers(0, 255, (1086, 2040, 3), dtype=np.uint8),  # noise
    lambda: (_ for _ in ()).throw(RuntimeError("render failed")),  # a failing deferred frame
])
def test_bad_frames_never_crash_or_jump(frames, bad):
    c = _core()
    _feed(c, frames)
    before = c.estimate(0.6)
    for k in range(3):
        assert c.process_frame(0.65 + 0.01 * k, bad) == 0
    after = c.estimate(0.6)
    assert after == before  # nothing fused, no jump
    bad_count = c.counters["bad_frames"] + c.counters["detector_errors"] + c.counters["empty"]
    assert bad_count == 3
    # and the lost state comes on its own when frames stay bad
    assert c.estimate(0.6 + DetectorConfig().lost_after_s + 0.5) is None


def test_wrong_camera_config_is_a_clear_error(frames):
    c = DetectorCore(1, DetectorConfig(camera="x", camera_model="tello"))
    _feed(c, frames)  # Firefly-sized frames into a Tello-configured pipeline
    assert c.counters["bad_frames"] == len(frames) and c.estimate(0.6) is None
    assert "2040x1086" in c.last_error and "tello" in c.last_error


def test_frame_older_than_the_pose_history_is_dropped(frames):
    c = _core()
    c.add_pose(_state(10.0))
    assert c.process_frame(2.0, frames[0]) == 0
    assert c.counters["no_pose"] == 1 and c.estimate(2.0) is None


@pytest.mark.parametrize("pointing,aside", [(0.0, 2.5), (0.05, 4.0)])
def test_second_person_far_away_does_not_jump_the_track(frames, pointing, aside):
    """A wider pointing uncertainty (the SITL/real default 0.05 rad) widens the gate too."""
    c = _core(pointing_std_rad=pointing)
    _feed(c, frames)
    r = CameraRenderer(FIREFLY)
    other = r.render(np.array(DRONE), math.pi, _joints((0.5, aside)), 0.0)
    assert c.detector.detect(other, 0.8), "the other person must be in view"
    for k in range(12):
        c.add_pose(_state(0.7 + 0.1 * k))
    c.process_frame(0.8, other)
    e = c.estimate(0.8)
    assert e is not None and abs(e.position_enu_m[1]) < 0.5  # gated, still the first one


# ---------------------------------------------------------------- cooperative fusion
def test_blind_drone_tracks_on_its_teammates_measurements(frames):
    class _Clock:
        t = 0.0

        def now(self):
            return self.t

    clock = _Clock()
    src = DetectorPersonSource(DetectorConfig(camera="x"), [1, 2], clock)
    black = np.zeros_like(frames[0])
    for k in range(12):
        src.add_pose(1, _state(0.1 * k, did=1))
        src.add_pose(2, _state(0.1 * k, pos=(-7.0, 0.0, 6.0), yaw=0.0, did=2))
    for k, f in enumerate(frames):
        src.cores[1].process_frame(0.2 * k, f)
        src.cores[2].process_frame(0.2 * k, black)  # drone 2 sees nothing
        src._share(1)
        src._share(2)
    clock.t = 0.6
    e1, e2 = src.person_for(1), src.person_for(2)
    assert e1 is not None and e2 is not None
    assert math.hypot(e2.position_enu_m[0] - 0.3, e2.position_enu_m[1]) < 0.35
    assert src.cores[2].tracker.counters["remote"] >= len(frames)
    no_share = DetectorPersonSource(DetectorConfig(camera="x", share=False), [1, 2], clock)
    for k, f in enumerate(frames):
        no_share.cores[1].add_pose(_state(0.2 * k))
        no_share.cores[1].process_frame(0.2 * k, f)
        no_share._share(1)
    assert no_share.person_for(2) is None


def test_measurements_over_the_swarm_wire():
    key = bytes(range(32))
    a, b = SwarmCore(1, key), SwarmCore(2, key)
    cov = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.0], [0.0, 0.0, 0.25]])
    m = PersonMeasurement(t_s=9.8, source_id=1, position_enu_m=(1.0, -2.0, 0.9),
                          covariance_m2=tuple(cov.ravel()), yaw_rad=0.5, yaw_std_rad=0.1,
                          kind="marker")
    data = a.encode_measurement(m, now=10.0)
    b.receive(data, now=50.0)  # another clock base: stamped as arrival - age
    got = b.drain_measurements()
    assert len(got) == 1
    g = got[0]
    assert g.source_id == 1 and g.kind == "marker" and abs(g.t_s - 49.8) < 1e-5
    assert np.allclose(g.position_enu_m, m.position_enu_m, atol=1e-6)
    assert np.allclose(g.covariance, cov, atol=1e-6) and abs(g.yaw_rad - 0.5) < 1e-6
    assert b.drain_measurements() == []
    # own echo, forged, stale, garbage: dropped and counted, never raised
    a.receive(data, now=10.0)
    assert a.drain_measurements() == []
    SwarmCore(3, bytes(32))  # a wrong key ...
    b.receive(SwarmCore(3, bytes(32)).encode_measurement(m, 10.0), now=50.0)
    old = PersonMeasurement(t_s=0.0, source_id=1, position_enu_m=(0.0, 0.0, 0.9))
    b.receive(a.encode_measurement(old, now=10.0), now=50.0)
    b.receive(b"\xfd\x00garbage" * 5, now=50.0)
    assert b.drain_measurements() == []
    assert b.counters.measurements_dropped >= 1
    nan = PersonMeasurement(t_s=0.0, source_id=1, position_enu_m=(math.nan, 0.0, 0.9))
    assert a.encode_measurement(nan, now=1.0) is None


# ---------------------------------------------------------------- config and CLI
def test_detector_config_table_and_errors():
    cfg = config_from_dict({"drone": {}, "flight": {"person_source": "detector"},
                            "detector": {"camera": "http://127.0.0.1:8554/cam/{index}",
                                         "rate_hz": 10, "chest_marker_ids": [7]}})
    d = cfg.detector
    assert d.rate_hz == 10.0 and d.chest_marker_ids == (7,)
    assert d.url_for(1, 2) == "http://127.0.0.1:8554/cam/1"
    with pytest.raises(ValueError, match="detector.camera"):
        config_from_dict({"drone": {}, "flight": {"person_source": "detector"}})
    with pytest.raises(ValueError, match="detector.kind"):
        config_from_dict({"drone": {}, "detector": {"kind": "yolo9000"}})
    with pytest.raises(ValueError, match="detector.model"):
        DetectorConfig(kind="onnx")
    with pytest.raises(ValueError, match="camera_model"):
        DetectorConfig(camera_model="gopro")
    with pytest.raises(ValueError, match="unknown key"):
        config_from_dict({"drone": {}, "detector": {"cam": "x"}})


def test_fly_flags_target_detector():
    import argparse

    from aircap.flight import cmd_fly

    p = argparse.ArgumentParser()
    cmd_fly.add_arguments(p)
    a = p.parse_args(["--target", "detector", "--camera", "http://127.0.0.1:9/cam/0",
                      "--camera-model", "tello", "--allow-no-fence"])
    cfg = cmd_fly.build_config(a)
    assert cfg.flight.person_source == "detector"
    assert cfg.detector.camera == "http://127.0.0.1:9/cam/0"
    assert cfg.detector.camera_config is TELLO
    with pytest.raises(ValueError, match="detector.camera"):
        cmd_fly.build_config(p.parse_args(["--target", "detector"]))


def test_unreachable_camera_refuses_preflight(tmp_path):
    """A camera URL that never delivers: pre-flight refuses naming the camera (exit 3)."""
    import asyncio

    from aircap.core.contracts import ActionSpec, ObservationSpec
    from aircap.flight import exitcodes as X
    from aircap.flight.app import FlightApp
    from aircap.flight.clock import ScaledClock
    from aircap.flight.config import AppConfig, DroneConfig, FlightConfig
    from aircap.runtime.testing import make_test_policy

    pol = make_test_policy(tmp_path / "p.onnx", ObservationSpec(1), ActionSpec(), hidden=(8,),
                           seed=0)
    cfg = AppConfig(
        drones=(DroneConfig(1, "kinematic", log=str(tmp_path / "d1.parquet")),),
        flight=FlightConfig(policy=str(pol), person_source="detector", allow_no_fence=True,
                            person_timeout_s=1.0, control_socket=str(tmp_path / "s.sock"),
                            policy_team_size=1),
        detector=DetectorConfig(camera="http://127.0.0.1:9/cam/{index}"), source="test")
    lines = []
    code = asyncio.run(FlightApp(cfg, clock=ScaledClock(1.0), say=lines.append).run())
    assert code == X.PREFLIGHT_REFUSED
    assert any("camera" in s and "127.0.0.1:9/cam/0" in s for s in lines), lines


# ---------------------------------------------------------------- a short flight
def test_short_flight_on_the_detector_keeps_the_person(tmp_path):
    """Two drones fly the shipped 2.3 policy on rendered frames + ArUco (in-process)."""
    import cv2

    from aircap.flight.detector_proof import fly

    cv2.setNumThreads(1)
    repo = Path(__file__).resolve().parent.parent
    if not (repo / "policies" / "2.3.onnx").exists():
        pytest.skip("policies/2.3.onnx not shipped in this checkout")
    s = fly("detector", duration_s=10.0, speed=1.0, seed=0, out=tmp_path, camera_rate_hz=5.0,
             swarm_port=15580)
    assert s["exit_code"] == 0, s["events"]
    assert s["ticks"] >= 80
    assert max(s["lost_share"]) < 0.3, s
    assert s["estimate_error_median_m"] < 0.8, s
    assert s["visible_any"] > 0.9, s
    c = s["detector_counters"]
    assert all(v["detections"] > 0 for v in c.values())
    assert all(v["remote"] > 0 for v in c.values())  # cooperative fusion was used


# ---------------------------------------------------------------- coasting through gaps
def _fed_core(**kw):
    """A core that tracked a person walking east at 1 m/s for 2 s (measurements every 0.1 s,
    5 cm noise), the drone 20 m east of and 6 m above the track's end."""
    from aircap.detectors.types import PersonMeasurement

    c = _core(**kw)
    c.add_pose(_state(2.0, pos=(22.0, 0.0, 7.0)))
    for k in range(21):
        t = 0.1 * k
        c.tracker.add_measurement(PersonMeasurement(
            t_s=t, source_id=1, position_enu_m=(t, 0.0, 0.93),
            covariance_m2=tuple((np.eye(3) * 0.05**2).ravel())))
    return c


def test_coasting_beyond_lost_after_while_the_prediction_fits_the_view():
    c = _fed_core()
    assert c.estimate(2.0 + 1.9) is not None  # inside lost_after_s: as before
    e = c.estimate(2.0 + 2.4)  # beyond it: the 1.5-sigma spread still fits the view at ~20 m
    assert e is not None and e.position_std_m * 1.5 < 20 * 0.37
    assert abs(e.position_enu_m[0] - 4.4) < 0.3  # constant velocity: walked on
    assert c.counters["coasted"] == 1
    lost_at = next(t for t in np.arange(2.5, 9.0, 0.1) if c.estimate(2.0 + t) is None)
    assert 2.5 < lost_at <= DetectorConfig().max_coast_s + 1e-9
    assert c.counters["coast_lost"] == 1


def test_no_coasting_when_the_spread_exceeds_the_view_or_with_a_short_cap():
    close = _fed_core()
    close.add_pose(_state(2.1, pos=(8.0, 0.0, 5.0)))  # 6 m from the person: a small frame
    assert close.estimate(2.0 + 1.9) is not None and close.estimate(2.0 + 2.2) is None
    capped = _fed_core(max_coast_s=2.0)
    assert capped.estimate(2.0 + 2.2) is None
    with pytest.raises(ValueError, match="max_coast_s"):
        DetectorConfig(camera="x", max_coast_s=1.0)


# ---------------------------------------------------------------- search toward the track
class _StillPolicy:
    def act(self, now, obs):
        return np.zeros((1, 4)), np.array([True])


@pytest.mark.parametrize("hint,sign", [((0.0, 8.0), 1), ((0.0, -8.0), -1), (None, 0)])
def test_hold_and_search_turns_to_the_predicted_bearing(hint, sign):
    from aircap.core.contracts import ActionSpec, ObservationSpec
    from aircap.core.messages import PersonEstimate
    from aircap.flight import loop as L
    from aircap.safety import FailsafeInputs, FailsafeMachine

    fsm = FailsafeMachine()
    core = L.FlightLoop(1, ObservationSpec(1), ActionSpec(), _StillPolicy(), None, fsm,
                        FailsafeInputs, search_hint=lambda now: hint)
    own = DroneState(0.0, 1, (0.0, 0.0, 6.0), yaw_rad=0.0)
    core.tick(L.TickInputs(0.0, own, 0.05, (), PersonEstimate(0.0, (8.0, 0.0, 1.0)), 0.9))
    now, out = 0.0, None
    for _ in range(30):  # 3 s without the person
        now += 0.1
        out = core.tick(L.TickInputs(now, DroneState(now, 1, (0.0, 0.0, 6.0), yaw_rad=0.0),
                                     0.05, (), None, 0.9))
    assert out.failsafe == L.HOLD and fsm.searching
    w = out.command.yaw_rate_rad_s
    rate = fsm.cfg.search_yaw_rate_rad_s
    if sign == 0:  # no hint: the plain on-the-spot search
        assert w == pytest.approx(rate) and "hold and search" in out.row["reasons"]
    else:  # 90 deg off: turn that way, no faster than the search rate
        assert w == pytest.approx(sign * rate) and "predicted bearing" in out.row["reasons"]
    assert out.command.velocity_heading_m_s == (0.0, 0.0, 0.0)


def test_search_hint_is_the_prediction_at_the_end_of_coasting():
    c = _fed_core()
    assert c.search_hint(2.5) == pytest.approx((2.5, 0.0), abs=0.1)  # walking on at 1 m/s
    # it stops moving at max_coast_s after the last measurement, and ends after 10 s
    assert c.search_hint(9.0) == pytest.approx((2.0 + 6.0, 0.0), abs=0.3)
    assert c.search_hint(9.0) == c.search_hint(11.0)
    assert c.search_hint(12.5) is None
    assert _core().search_hint(1.0) is None  # no track yet


def test_search_orbit_keeps_a_frozen_standing_point_then_lets_go():
    off = _fed_core()
    assert off.estimate(2.0 + 9.0) is None  # default: no orbit point
    c = _fed_core(search_orbit_s=15.0)
    e = c.estimate(2.0 + 9.0)  # coasting is long over: the frozen point, standing still
    assert e is not None and e.source == "detector-search"
    assert e.position_enu_m[0] == pytest.approx(4.0, abs=0.2)  # 2 s past the last one
    assert e.velocity_enu_m_s == (0.0, 0.0, 0.0)
    assert c.estimate(2.0 + 15.5) is None and c.counters["orbit_ticks"] == 1
    with pytest.raises(ValueError, match="search_orbit_s"):
        DetectorConfig(camera="x", search_orbit_s=-1.0)
