"""Marker vest: chest/back/side markers, the IPPE planar ambiguity resolved by the
vertical-face constraint, sub-pixel corners (detectors/estimate.py, detectors/aruco.py)."""

import math

import numpy as np
import pytest

from aircap.core.camera import FIREFLY
from aircap.detectors.aruco import ArucoConfig, ArucoDetector
from aircap.detectors.estimate import BoxEstimator, EstimatorConfig
from aircap.sim_sitl.camera_render import CameraRenderer, RenderConfig
from aircap.task.person import skeleton_joints

DRONE = np.array([8.0, 0.0, 8.0])  # the 2.3 policy's typical stand-off: ~7.5 m out, 8 m up


@pytest.fixture(scope="module")
def rig():
    r = CameraRenderer(FIREFLY, RenderConfig(left_marker_id=3, right_marker_id=4))
    return r, ArucoDetector(FIREFLY, ArucoConfig(target_ids=(1, 2, 3, 4))), BoxEstimator(FIREFLY)


@pytest.mark.parametrize("person_yaw", np.linspace(-math.pi, math.pi, 8, endpoint=False))
def test_every_view_gives_a_marker_with_the_right_heading(rig, person_yaw):
    r, det, est = rig
    J = skeleton_joints(np.array([0.0, 0.0, 0.93]), person_yaw, 0.3, 1.0, 1.75)
    img = r.render(DRONE, math.pi, J, person_yaw)
    ds = det.detect(img, 0.0)
    assert ds, "side-on and oblique views must still show a marker"
    for d in ds:
        m = est.from_marker(d, 1, DRONE, math.pi)
        assert m is not None
        err = (m.yaw_rad - person_yaw + math.pi) % (2 * math.pi) - math.pi
        assert abs(err) < 0.15, (d.marker_id, m.yaw_rad)  # no IPPE flip
        assert math.hypot(*m.position_enu_m[:2]) < 0.4
        assert abs(m.position_enu_m[2] - 0.93) < 0.35


def test_marker_ids_must_differ():
    with pytest.raises(ValueError, match="must all differ"):
        EstimatorConfig(left_marker_ids=(1,))


def test_side_markers_are_off_by_default():
    r = CameraRenderer(FIREFLY)
    yaw = math.pi / 2  # side-on to a drone on the +x axis: chest and back both edge-on
    J = skeleton_joints(np.array([0.0, 0.0, 0.93]), yaw, 0.3, 1.0, 1.75)
    ds = ArucoDetector(FIREFLY, ArucoConfig(target_ids=(1, 2, 3, 4))).detect(
        r.render(DRONE, math.pi, J, yaw), 0.0)
    assert [d.marker_id for d in ds] == []


def test_pointing_uncertainty_widens_marker_covariance(rig):
    r, det, est = rig
    J = skeleton_joints(np.array([0.0, 0.0, 0.93]), 0.0, 0.3, 1.0, 1.75)
    d = det.detect(r.render(DRONE, math.pi, J, 0.0), 0.0)[0]
    wide = BoxEstimator(FIREFLY, EstimatorConfig(pointing_std_rad=0.05))
    a, b = est.from_marker(d, 1, DRONE, math.pi), wide.from_marker(d, 1, DRONE, math.pi)
    # about the same point (the PnP and height cues are weighted a little differently),
    # a much wider spread
    assert np.hypot(*np.subtract(a.position_enu_m, b.position_enu_m)[:2]) < 0.1
    assert np.trace(b.covariance) > 4 * np.trace(a.covariance)
    assert b.covariance[1, 1] > 10 * a.covariance[1, 1]  # across the ray (north here)
    with pytest.raises(ValueError, match="pointing_std_rad"):
        EstimatorConfig(pointing_std_rad=-1.0)


@pytest.mark.parametrize("rng_m", [8.0, 13.5])
def test_marker_height_cue_fixes_height_and_range_far_away(rng_m):
    """A marker 14 m away is ~19 px (at 8 m up, the top of the view): its PnP depth is off by
    metres, mostly in height; the ray meeting the plane the marker is worn at keeps the pelvis
    at its height and the range within decimetres (seed-free: the render is deterministic)."""
    drone = np.array([rng_m, 0.0, 8.0])
    r = CameraRenderer(FIREFLY)
    det = ArucoDetector(FIREFLY, ArucoConfig(target_ids=(1, 2)))
    errs = []
    for k, yaw in enumerate((0.0, 0.3, -0.3, math.pi, math.pi - 0.3)):
        J = skeleton_joints(np.array([0.0, 0.0, 0.93]), yaw, 0.7 * k, 1.0, 1.75)
        ds = det.detect(r.render(drone, math.pi, J, yaw), 0.0)
        for d in ds:
            m = BoxEstimator(FIREFLY, EstimatorConfig(pointing_std_rad=0.02)).from_marker(
                d, 1, drone, math.pi)
            assert m is not None
            assert abs(m.position_enu_m[2] - 0.93) < 0.05
            errs.append(math.hypot(*m.position_enu_m[:2]))
    assert len(errs) >= 3 and max(errs) < 0.4, errs
