"""Tests of aircap.task.mocap: the MoCap back-end model.

The five properties the issue asks for are the tests marked REQUIRED below. Statistical
assertions average over thousands of seeded noise draws of the same geometry; their margins
are many standard errors wide.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from aircap.core.camera import FIREFLY, TELLO
from aircap.task import mocap as M
from aircap.task.person import skeleton_joints

CFG = M.MocapModelConfig()
PELVIS_Z = 0.53 * 1.75


def scene(az_deg, dist_m, alt_m, n=2000, person_yaw=0.0, phase=0.0, speed=0.0,
          camera=FIREFLY, aim=True, person_xy=(0.0, 0.0)):
    """n copies of one geometry: drones at azimuths az_deg (about the person's facing),
    horizontal distance dist_m, altitude alt_m, yawed to face the pelvis."""
    pos = np.zeros((n, 3))
    pos[:, :2] = person_xy
    pos[:, 2] = PELVIS_Z
    joints = skeleton_joints(pos, person_yaw, phase, speed, 1.75)
    az = np.radians(np.atleast_1d(np.asarray(az_deg, dtype=float))) + person_yaw
    d = np.broadcast_to(np.atleast_1d(np.asarray(dist_m, dtype=float)), az.shape)
    drone = np.stack([d * np.cos(az), d * np.sin(az), np.full(az.shape, float(alt_m))], -1)
    yaw = az + np.pi if aim else np.zeros_like(az)
    cam_pos, r = camera.pose_world(np.broadcast_to(drone, (n,) + drone.shape),
                                   np.broadcast_to(yaw, (n,) + yaw.shape))
    return joints, cam_pos, r, np.full(n, person_yaw)


def mean_single_error(geom, seed=0, cfg=CFG, camera=FIREFLY):
    j, c, r, y = geom
    est, valid = M.single_view_estimate(cfg, camera, j, c, r, y, np.random.default_rng(seed))
    return float(M.joint_error(est, valid, j).mean())


def mean_tri_error(geom, seed=0, cfg=CFG):
    j, c, r, y = geom
    uv, vis = M.detect_2d(cfg, FIREFLY, j, c, r, y, np.random.default_rng(seed))
    est, valid = M.triangulate(FIREFLY, uv, vis, c, r)
    return float(M.joint_error(est, valid, j).mean())


def mean_multi_error(geom, seed=0, cfg=CFG):
    j, c, r, y = geom
    est, valid = M.multiview_estimate(cfg, FIREFLY, j, c, r, y, np.random.default_rng(seed))
    return float(M.joint_error(est, valid, j).mean())


# -- REQUIRED 1: error grows when the person leaves the image ---------------------------
def test_required_error_grows_as_person_leaves_the_image():
    # The drone looks along +x from 8 m away; the person walks sideways out of the image.
    errors, visible, trunc = [], [], []
    for lateral in (0.0, 6.0, 6.9, 7.0, 7.15, 7.3, 7.45, 7.8, 12.0):
        j, c, r, y = scene([0.0], 8.0, 8.0, n=3000)
        shift = np.array([0.0, lateral, 0.0])
        j = j + shift
        errors.append(mean_single_error((j, c, r, y)))
        uv, vis = M.detect_2d(CFG, FIREFLY, j, c, r, y, np.random.default_rng(1))
        visible.append(vis.mean())
        trunc.append(M.view_geometry(CFG, FIREFLY, j, c, r, y).trunc.mean())
    assert visible[0] == 1.0 and visible[-1] == 0.0
    assert np.all(np.diff(trunc) >= 0) and trunc[0] == 0.0 and trunc[-1] == 1.0
    assert np.all(np.diff(visible) <= 0)
    assert np.all(np.diff(errors[:-2]) > 0)  # strictly worse as it leaves the image
    assert errors[-2] == errors[-1] == pytest.approx(M.MISSING_JOINT_ERROR_M)
    assert errors[0] < 1.0


# -- REQUIRED 2: a sweet spot in distance ----------------------------------------------
def test_required_sweet_spot_in_distance():
    # Frontal single view at the reference altitude of 8 m: too close truncates the body
    # at the bottom of the 45-deg pitched image, too far shrinks and truncates it at the top.
    d = [3.4, 3.6, 5.0, 8.0, 12.0, 14.5]
    e = [mean_single_error(scene([0.0], x, 8.0, n=3000)) for x in d]
    best = int(np.argmin(e))
    assert 0 < best < len(d) - 1
    assert e[0] > e[1] > e[best] and e[-1] > e[-2] > e[best]
    # Same for the two-view estimates (views 90 deg apart).
    for f in (mean_multi_error, mean_tri_error):
        e2 = [f(scene([-45.0, 45.0], x, 8.0, n=2000)) for x in (3.5, 5.0, 14.5)]
        assert e2[1] < e2[0] and e2[1] < e2[2]


def test_pixel_noise_grows_as_the_image_shrinks():
    # Keep the person centred (45-deg depression) and move away: the image shrinks.
    sig, hpx = [], []
    for dist in (5.0, 10.0, 20.0, 40.0):
        j, c, r, y = scene([0.0], dist, PELVIS_Z + dist, n=1)
        g = M.view_geometry(CFG, FIREFLY, j, c, r, y)
        assert g.trunc[0, 0] == 0.0
        sig.append(M.pixel_sigma(CFG, g)[0, 0, 0])
        hpx.append(g.height_px[0, 0])
    assert np.all(np.diff(hpx) < 0) and np.all(np.diff(sig) > 0)
    # ... and the 3-D single-view error grows with range, too
    e = [mean_single_error(scene([0.0], x, PELVIS_Z + x, n=2000)) for x in (5.0, 10.0, 20.0)]
    assert e[0] < e[1] < e[2]
    # the empirical 2-D noise matches the model's std
    j, c, r, y = scene([0.0], 20.0, PELVIS_Z + 20.0, n=4000)
    uv, vis = M.detect_2d(CFG, FIREFLY, j, c, r, y, np.random.default_rng(3))
    true_uv, _ = M.project_joints(FIREFLY, j, c, r)
    err = (uv - true_uv)[:, 0, 0, 0]
    s = M.pixel_sigma(CFG, M.view_geometry(CFG, FIREFLY, j, c, r, y))[0, 0, 0]
    assert np.std(err) == pytest.approx(s, rel=0.05)


def test_noise_grows_with_truncation():
    g0 = M.view_geometry(CFG, FIREFLY, *scene([0.0], 8.0, 8.0, n=1))
    j, c, r, y = scene([0.0], 8.0, 8.0, n=1)
    g1 = M.view_geometry(CFG, FIREFLY, j + np.array([0.0, 7.1, 0.0]), c, r, y)
    assert g1.trunc[0, 0] > 0.1 and g0.trunc[0, 0] == 0.0
    assert np.all(M.pixel_sigma(CFG, g1) > M.pixel_sigma(CFG, g0))


# -- REQUIRED 3: 90 deg apart beats 10 deg apart ---------------------------------------
def test_required_spread_views_triangulate_better():
    for dist in (5.0, 8.0):
        wide = mean_tri_error(scene([-45.0, 45.0], dist, 8.0))
        narrow = mean_tri_error(scene([-5.0, 5.0], dist, 8.0))
        assert wide < 0.5 * narrow
        # the Multiview-HMR-like fusion prefers spread views too
        assert mean_multi_error(scene([-45.0, 45.0], dist, 8.0)) < mean_multi_error(
            scene([-5.0, 5.0], dist, 8.0))


# -- REQUIRED 4: two well-placed views beat one ----------------------------------------
def test_required_two_views_beat_one():
    geom2 = scene([-45.0, 45.0], 6.0, 8.0, n=3000)
    two_tri = mean_tri_error(geom2)
    two_mv = mean_multi_error(geom2)
    best_one = min(mean_single_error(scene([a], 6.0, 8.0, n=3000)) for a in (-45.0, 0.0, 45.0))
    assert two_tri < 0.6 * best_one
    assert two_mv < 0.6 * best_one


# -- REQUIRED 5: noise-free triangulation is exact -------------------------------------
@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-180, 180), st.floats(3.0, 25.0), st.floats(0.65, 1.6)),
             min_size=2, max_size=5, unique_by=lambda t: round(t[0] / 10.0)),
    st.floats(-math.pi, math.pi), st.floats(0.0, 2 * math.pi), st.floats(0.0, 3.0),
    st.floats(-8.0, 8.0), st.floats(-8.0, 8.0),
)
def test_required_noise_free_triangulation_is_exact(views, person_yaw, phase, speed, px, py):
    # Random drones around a random person, each placed so that its 45-deg pitched camera
    # sees the person (depression angle 33-58 deg); azimuths >= ~10 deg apart (unique_by).
    j, c, r, y = scene([v[0] for v in views], [v[1] for v in views], 0.0, n=1,
                       person_yaw=person_yaw, phase=phase, speed=speed, person_xy=(px, py))
    dist = np.array([v[1] for v in views])
    drone_alt = PELVIS_Z + dist * np.array([v[2] for v in views])
    az = np.radians([v[0] for v in views]) + person_yaw
    drone = np.stack([px + dist * np.cos(az), py + dist * np.sin(az), drone_alt], -1)[None]
    c, r = FIREFLY.pose_world(drone, (az + np.pi)[None])
    uv, depth = M.project_joints(FIREFLY, j, c, r)
    vis = FIREFLY.in_image(uv, depth)
    assume((vis.sum(axis=1) >= 2).all())  # every joint seen by at least two cameras
    est, valid = M.triangulate(FIREFLY, uv, vis, c, r)
    assert valid.all()
    assert np.abs(est - j).max() < 1e-9
    est_np, valid_np = M.triangulate_numpy(FIREFLY, uv, vis, c, r)
    assert valid_np.all() and np.abs(est_np - j).max() < 1e-9


def test_noise_free_pipeline_is_exact_where_visible():
    cfg = M.MocapModelConfig.noise_free()
    j, c, r, y = scene([-45.0, 45.0], 6.0, 8.0, n=4)
    uv, vis = M.detect_2d(cfg, FIREFLY, j, c, r, y, np.random.default_rng(0))
    est, valid = M.triangulate(FIREFLY, uv, vis, c, r)
    assert valid.all() and np.abs(est - j).max() < 1e-9
    est, valid = M.multiview_estimate(cfg, FIREFLY, j, c, r, y, np.random.default_rng(0))
    assert valid.all() and np.abs(est - j).max() < 1e-9


# -- triangulation details --------------------------------------------------------------
def test_triangulation_matches_lstsq_reference_with_noise_and_gaps():
    rng = np.random.default_rng(5)
    j, c, r, y = scene([-60.0, 10.0, 80.0], [5.0, 8.0, 11.0], 7.0, n=20, phase=1.0, speed=1.4)
    uv, vis = M.detect_2d(CFG, FIREFLY, j, c, r, y, rng)
    vis = vis & (rng.random(vis.shape) > 0.3)  # drop views at random
    est, valid = M.triangulate(FIREFLY, uv, vis, c, r)
    ref, rvalid = M.triangulate_reference(FIREFLY, uv, vis, c, r)
    np.testing.assert_array_equal(valid, rvalid)
    np.testing.assert_allclose(est[valid], ref[valid], rtol=1e-9, atol=1e-9)
    assert np.all(np.isnan(est[~valid]))


def test_triangulation_needs_two_views_and_drops_bad_pixels():
    j, c, r, y = scene([-45.0, 45.0], 6.0, 8.0, n=2)
    uv, _ = M.project_joints(FIREFLY, j, c, r)
    vis = np.ones(uv.shape[:3], dtype=bool)
    vis[0, 1, :5] = False  # joints 0-4 seen by one view only in scene 0
    uv = uv.copy()
    uv[1, 0, 3] = np.nan  # a "visible" NaN detection is dropped, never propagated
    est, valid = M.triangulate(FIREFLY, uv, vis, c, r)
    assert not valid[0, :5].any() and valid[0, 5:].all()
    assert not valid[1, 3] and valid[1, np.arange(14) != 3].all()
    assert np.isnan(est[~valid]).all() and np.isfinite(est[valid]).all()
    # parallel rays (the same camera twice) are rejected as ill-conditioned
    c2 = np.repeat(c[:, :1], 2, axis=1)
    r2 = np.repeat(r[:, :1], 2, axis=1)
    uv2 = np.repeat(uv[:, :1], 2, axis=1)
    _, v2 = M.triangulate(FIREFLY, uv2, np.ones((2, 2, 14), bool), c2, r2)
    assert not v2.any()


# -- differential tests: numba kernels against the numpy references ---------------------
@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 4), st.sampled_from([FIREFLY, TELLO]),
       st.sampled_from(["fusion", "triangulate"]))
def test_kernels_match_numpy_reference(seed, k, camera, mode):
    rng = np.random.default_rng(seed)
    n = 40
    pos = np.zeros((n, 3))
    pos[:, :2] = rng.uniform(-5, 5, (n, 2))
    pos[:, 2] = PELVIS_Z
    yaw_p = rng.uniform(-np.pi, np.pi, n)
    j = skeleton_joints(pos, yaw_p, rng.uniform(0, 7, n), rng.uniform(0, 3, n), 1.75)
    az = rng.uniform(-np.pi, np.pi, (n, k))
    d = rng.uniform(0.5, 30.0, (n, k))
    drone = np.stack([d * np.cos(az), d * np.sin(az), rng.uniform(0.5, 12.0, (n, k))], -1)
    drone[..., :2] += pos[:, None, :2]
    c, r = camera.pose_world(drone, az + np.pi + rng.normal(0, 0.6, (n, k)))
    cfg = M.MocapModelConfig(multiview_mode=mode)

    a = M.detect_2d(cfg, camera, j, c, r, yaw_p, np.random.default_rng(seed))
    b = M.detect_2d_numpy(cfg, camera, j, c, r, yaw_p, np.random.default_rng(seed))
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_allclose(a[0], b[0], rtol=1e-12, atol=1e-9)
    if k >= 2:
        ta = M.triangulate(camera, *a, c, r)
        tb = M.triangulate_numpy(camera, *a, c, r)
        np.testing.assert_array_equal(ta[1], tb[1])
        np.testing.assert_allclose(ta[0], tb[0], rtol=1e-9, atol=1e-9)
    sa = M.single_view_estimate(cfg, camera, j, c, r, yaw_p, np.random.default_rng(seed))
    sb = M.single_view_numpy(cfg, camera, j, c, r, yaw_p, np.random.default_rng(seed))
    np.testing.assert_array_equal(sa[1], sb[1])
    np.testing.assert_allclose(sa[0], sb[0], rtol=1e-12, atol=1e-9)
    ma = M.multiview_estimate(cfg, camera, j, c, r, yaw_p, np.random.default_rng(seed))
    mb = M.multiview_numpy(cfg, camera, j, c, r, yaw_p, np.random.default_rng(seed))
    np.testing.assert_array_equal(ma[1], mb[1])
    np.testing.assert_allclose(ma[0], mb[0], rtol=1e-9, atol=1e-9)


# -- viewpoint: self-occlusion and the frontal preference ------------------------------
def test_side_views_hide_far_side_joints():
    right = [3, 5, 7, 9, 11, 13]
    # low camera (Tello, pitch 0) at chest height, from the person's right side
    j, c, r, y = scene([-90.0], 5.0, 1.3, n=500, camera=TELLO)
    uv, vis = M.detect_2d(CFG, TELLO, j, c, r, y, np.random.default_rng(0))
    assert vis[:, 0, right].all() and vis[:, 0, [0, 1]].all()
    limbs, wrist = [2, 4, 8, 10, 12], 6
    assert not vis[:, 0, limbs].any()  # certainly hidden from the pure far side
    assert vis[:, 0, wrist].mean() < 0.5  # the wrist's cone is centred further back
    # frontal and back views hide nothing but the wrists' back-far cone
    for az in (0.0, 180.0):
        j, c, r, y = scene([az], 5.0, 1.3, n=200, camera=TELLO)
        _, vis = M.detect_2d(CFG, TELLO, j, c, r, y, np.random.default_rng(0))
        assert vis.all()
    # steep top-down views hide nothing
    g = M.view_geometry(CFG, FIREFLY, *scene([-90.0], 1.0, 6.0, n=1))
    assert np.all(g.p_hide == 0.0)
    # the hiding probability is continuous in the viewing angle
    p = [M.view_geometry(CFG, TELLO, *scene([-a], 5.0, 1.3, n=1, camera=TELLO)).p_hide[0, 0, 2]
         for a in np.linspace(30, 90, 61)]
    assert np.all(np.diff(p) >= 0) and p[0] == 0.0 and p[-1] == 1.0
    assert np.max(np.diff(p)) < 0.1


def test_single_view_prefers_frontal_views():
    front = mean_single_error(scene([0.0], 6.0, 8.0, n=4000))
    side = mean_single_error(scene([90.0], 6.0, 8.0, n=4000))
    back = mean_single_error(scene([180.0], 6.0, 8.0, n=4000))
    assert front < side and front < back
    assert side - front > 0.05


def test_single_view_keeps_occluded_joints_but_not_unseen_ones():
    j, c, r, y = scene([-90.0], 5.0, 1.3, n=10, camera=TELLO)
    est, valid = M.single_view_estimate(CFG, TELLO, j, c, r, y, np.random.default_rng(0))
    assert valid.all()  # SPIN-like: hidden joints are still estimated
    j2 = j + np.array([30.0, 0.0, 0.0])  # out of the image
    est, valid = M.single_view_estimate(CFG, TELLO, j2, c, r, y, np.random.default_rng(0))
    assert not valid.any() and np.isnan(est).all()


def test_tiny_or_absent_person_is_not_detected():
    j, c, r, y = scene([0.0], 150.0, 130.0, n=3)  # ~ 13 px tall
    g = M.view_geometry(CFG, FIREFLY, j, c, r, y)
    assert g.height_px.max() < CFG.detect_min_height_px
    _, vis = M.detect_2d(CFG, FIREFLY, j, c, r, y, np.random.default_rng(0))
    assert not vis.any()
    # behind the camera
    j, c, r, y = scene([0.0], 8.0, 8.0, n=3, aim=False)
    _, vis = M.detect_2d(CFG, FIREFLY, j, c, r, y, np.random.default_rng(0))
    assert not vis.any()


def test_bad_input_never_crashes():
    j, c, r, y = scene([-45.0, 45.0], 6.0, 8.0, n=3)
    j = j.copy()
    j[1] = np.nan
    uv, vis = M.detect_2d(CFG, FIREFLY, j, c, r, y, np.random.default_rng(0))
    assert not vis[1].any() and vis[0].any()
    est, valid = M.triangulate(FIREFLY, uv, vis, c, r)
    assert not valid[1].any()
    d = M.joint_error(est, valid, j)
    assert d[1] == pytest.approx(10.0) and d[0] < 1.0
    est, valid = M.multiview_estimate(CFG, FIREFLY, j, c, r, y, np.random.default_rng(0))
    assert not valid[1].any()
    with pytest.raises(ValueError):
        M.detect_2d(CFG, FIREFLY, j[:, :5], c, r, y, np.random.default_rng(0))
    with pytest.raises(ValueError):
        M.triangulate(FIREFLY, uv[:, :1], vis, c, r)


# -- determinism ------------------------------------------------------------------------
def test_same_seed_same_detections_and_estimates():
    geom = scene([-30.0, 60.0], 7.0, 7.0, n=50, phase=2.0, speed=1.3)
    for f in (M.detect_2d, M.single_view_estimate, M.multiview_estimate):
        a = f(CFG, FIREFLY, *geom, np.random.default_rng(9))
        b = f(CFG, FIREFLY, *geom, np.random.default_rng(9))
        c = f(CFG, FIREFLY, *geom, np.random.default_rng(10))
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        assert not np.array_equal(a[0], c[0], equal_nan=True)
    # the number of draws does not depend on the data (the stream stays aligned)
    r1, r2 = np.random.default_rng(4), np.random.default_rng(4)
    M.detect_2d(CFG, FIREFLY, *scene([0.0, 90.0], 6.0, 8.0, n=50), r1)
    M.detect_2d(CFG, FIREFLY, *scene([0.0, 90.0], 60.0, 1.0, n=50), r2)
    assert r1.random() == r2.random()


# -- joint errors -----------------------------------------------------------------------
def test_joint_weights_as_in_the_reference():
    w = M.JOINT_WEIGHTS
    assert w.shape == (14,) and not w.flags.writeable
    assert w.sum() == pytest.approx(1.1)  # the reference's weights do not sum to 1
    assert w[6] == w[7] == 0.2 and w[12] == w[13] == 0.15 and w[1] == 0.075


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 6))
def test_joint_error_invariants(seed, n):
    rng = np.random.default_rng(seed)
    truth = rng.normal(0, 3, (n, 14, 3))
    valid = rng.random((n, 14)) > 0.3
    est = truth + rng.normal(0, 0.2, (n, 14, 3))
    e = np.linalg.norm(est - truth, axis=-1)
    dj = M.joint_error(est, valid, truth)
    np.testing.assert_allclose(dj, np.where(valid, e, 10.0).mean(-1))
    # perfect estimates: zero; nothing seen: 10 m
    np.testing.assert_allclose(M.joint_error(truth, np.ones((n, 14), bool), truth), 0.0)
    np.testing.assert_allclose(M.joint_error(est, np.zeros((n, 14), bool), truth), 10.0)
    # a common shift t of every joint gives |t|
    t = rng.normal(size=3)
    np.testing.assert_allclose(M.joint_error(truth + t, np.ones((n, 14), bool), truth),
                               np.linalg.norm(t))
    # uniform weights = unweighted; d_W is a weighted mean within [min e, max e]
    np.testing.assert_allclose(M.joint_error(est, valid, truth, np.ones(14)), dj)
    dw = M.joint_error(est, valid, truth, M.JOINT_WEIGHTS)
    ee = np.where(valid, e, 10.0)
    assert np.all(dw >= ee.min(-1) - 1e-12) and np.all(dw <= ee.max(-1) + 1e-12)
    np.testing.assert_allclose(dw, (ee * M.JOINT_WEIGHTS).sum(-1) / 1.1)
    # a NaN estimate marked valid counts as missing, not NaN
    est2 = est.copy()
    est2[:, 0] = np.nan
    assert np.isfinite(M.joint_error(est2, np.ones((n, 14), bool), truth)).all()
    # per-view estimates (N, K, 14, 3) against (N, 14, 3) truth
    per_view = M.joint_error(np.stack([est, truth], 1), np.ones((n, 2, 14), bool), truth)
    assert per_view.shape == (n, 2) and np.allclose(per_view[:, 1], 0.0)
    # the kernel agrees with the numpy reference, with and without weights
    est3 = np.where(rng.random((n, 14, 1)) < 0.1, np.nan, est)
    e4 = np.stack([est3, truth + 0.1], 1)
    v4 = rng.random((n, 2, 14)) > 0.2
    for w in (None, M.JOINT_WEIGHTS):
        np.testing.assert_allclose(M.joint_error(est3, valid, truth, w),
                                   M.joint_error_numpy(est3, valid, truth, w), rtol=1e-12)
        np.testing.assert_allclose(M.joint_error(e4, v4, truth, w),
                                   M.joint_error_numpy(e4, v4, truth, w), rtol=1e-12)
    # other shapes take the numpy path
    assert M.joint_error(est[0], valid[0], truth[0]).shape == ()


def test_joint_error_rejects_bad_weights():
    t = np.zeros((1, 14, 3))
    for w in (np.ones(13), -np.ones(14), np.zeros(14), np.full(14, np.nan)):
        with pytest.raises(ValueError):
            M.joint_error(t, np.ones((1, 14), bool), t, w)


# -- configuration and the seam ---------------------------------------------------------
@pytest.mark.parametrize("kw", [
    {"near_m": 0.0}, {"px_floor": -1.0}, {"sv_depth_rel": float("nan")},
    {"detect_min_joints": 0}, {"detect_min_joints": 15}, {"multiview_mode": "magic"},
    {"hide_cos_lo": 0.9, "hide_cos_hi": 0.8},
])
def test_config_validation(kw):
    with pytest.raises(ValueError):
        M.MocapModelConfig(**kw)


def test_simulated_backend_is_the_functions():
    geom = scene([-45.0, 45.0], 6.0, 8.0, n=5)
    be = M.SimulatedBackend(CFG, FIREFLY, np.random.default_rng(2))
    a = be.multi_view(*geom)
    b = M.multiview_estimate(CFG, FIREFLY, *geom, np.random.default_rng(2))
    np.testing.assert_array_equal(a[0], b[0])
    uv, vis = be.detect_2d(*geom)
    est, valid = be.triangulate(uv, vis, geom[1], geom[2])
    assert est.shape == (5, 14, 3) and valid.shape == (5, 14)
    assert be.single_view(*geom)[0].shape == (5, 2, 14, 3)


def test_calibration_is_near_the_papers_figures():
    # The paper: single drone (SPIN) median MPE ~0.7 m; two drones (MHMR) ~0.22 m. The model
    # at the reference geometry should be in that range (loose bounds; see the docstring).
    one = mean_single_error(scene([0.0], 8.0, 8.0, n=3000))
    two = mean_multi_error(scene([-45.0, 45.0], 8.0, 8.0, n=3000))
    assert 0.4 < one < 1.0
    assert 0.1 < two < 0.35


def test_expected_triangulation_error_is_smooth_in_the_viewpoint():
    # Rotate a 90-deg pair of views around the person in 5-deg steps. Self-occlusion makes
    # far-side joints go missing (10 m each), but through a smooth probability, so the mean
    # error moves in small steps; a hard angle threshold would jump by 6 x 10 / 14 = 4.3 m.
    errs = [mean_tri_error(scene([a - 45.0, a + 45.0], 6.0, 8.0, n=1500), seed=3)
            for a in np.arange(0.0, 95.0, 5.0)]
    assert max(errs) > 2.0  # the side view does lose joints ...
    assert np.max(np.abs(np.diff(errs))) < 1.5  # ... gradually


# -- the environment's fused pass (scene_errors) ----------------------------------------
def _random_views(seed, n, k, camera):
    rng = np.random.default_rng(seed)
    pos = np.zeros((n, 3))
    pos[:, :2] = rng.uniform(-5, 5, (n, 2))
    pos[:, 2] = PELVIS_Z
    yaw_p = rng.uniform(-np.pi, np.pi, n)
    j = skeleton_joints(pos, yaw_p, rng.uniform(0, 7, n), rng.uniform(0, 3, n), 1.75)
    az = rng.uniform(-np.pi, np.pi, (n, k))
    d = rng.uniform(0.5, 30.0, (n, k))
    drone = np.stack([d * np.cos(az), d * np.sin(az), rng.uniform(0.5, 12.0, (n, k))], -1)
    drone[..., :2] += pos[:, None, :2]
    c, r = camera.pose_world(drone, az + np.pi + rng.normal(0, 0.6, (n, k)))
    return j, c, r, yaw_p


def _gen(seed, sfc64):
    """A Generator on SFC64 (the kernels' inline draws) or PCG64 (numba's generic path)."""
    bg = np.random.SFC64(seed) if sfc64 else np.random.PCG64(seed)
    return np.random.Generator(bg)


@settings(max_examples=24, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.integers(1, 3), st.sampled_from([FIREFLY, TELLO]),
       st.booleans(), st.booleans(), st.booleans(), st.booleans())
def test_scene_errors_equal_the_separate_pieces(seed, k, camera, single, tri, multi, sfc64):
    n = 60
    geom = _random_views(seed, n, k, camera)
    rng = _gen(seed + 1, sfc64)
    got = M.scene_errors(CFG, camera, *geom, single, tri, multi, rng=rng)
    after = rng.random()
    # the same numbers drawn into arrays: the same errors, bit for bit, the same stream
    noise = M.SceneNoise(n, k)
    rng2 = _gen(seed + 1, sfc64)
    noise.draw(rng2, single, tri, multi)
    assert rng2.random() == after
    again = M.scene_errors(CFG, camera, *geom, single, tri, multi, noise=noise)
    for key in ("sv_dj", "sv_dw", "tri_dj", "mv_dj", "mv_dw"):
        np.testing.assert_array_equal(got[key], again[key])
    # the separate functions fed with those arrays: the numba pieces (the same formulas,
    # to rounding) and the plain numpy references
    keys = {"sv_dj", "sv_dw"} if single else set()
    keys |= {"tri_dj"} if tri else set()
    keys |= {"mv_dj", "mv_dw"} if multi else set()
    for use_numpy, tol in ((False, 1e-11), (True, 1e-9)):
        want = M.scene_errors_reference(CFG, camera, *geom, noise, single, tri, multi,
                                        use_numpy=use_numpy)
        assert set(want) == keys
        for key, v in want.items():
            np.testing.assert_allclose(got[key], v, rtol=tol, atol=tol)


def _splitmix64(z):
    """SplitMix64's output function (Vigna's splitmix64.c), in Python integers."""
    m = 2**64 - 1
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & m
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & m
    return z ^ (z >> 31)


def test_view_streams_are_splitmix_seeded_sfc64():
    g = 0x9E3779B97F4A7C15
    assert _splitmix64(g) == 0xE220A8397B1DCDAF  # splitmix64 seeded 0: its first output
    for key, v in ((0, 0), (12345, 7), (2**64 - 1, 8191)):
        base = key + 3 * v * g
        words = [_splitmix64((base + i * g) % 2**64) for i in (1, 2, 3)]
        bg = np.random.SFC64()
        bg.state = {"bit_generator": "SFC64", "has_uint32": 0, "uinteger": 0,
                    "state": {"state": np.array(words + [1], dtype=np.uint64)}}
        bg.random_raw(12)  # numpy's own warm-up after seeding
        np.testing.assert_array_equal(M.view_stream_state(key, v), bg.state["state"]["state"])
    # distinct views and keys: distinct streams
    states = {tuple(M.view_stream_state(k, v)) for k in (1, 2) for v in range(100)}
    assert len(states) == 200


@pytest.mark.parametrize("sfc64", [False, True])
def test_scene_errors_draw_view_by_view_and_check_arguments(sfc64):
    noise = M.SceneNoise(5, 2)
    rng = _gen(3, sfc64)
    noise.draw(rng, True, True, False)
    after = rng.random()
    ref = _gen(3, sfc64)
    key = int(ref.integers(0, 2**64, dtype=np.uint64))  # one key a call
    assert ref.random() == after
    for n in range(5):
        for k in range(2):  # view by view, each from its own stream: numpy's SFC64 there
            st = M.view_stream_state(key, n * 2 + k)
            bg = np.random.SFC64()
            bg.state = {"bit_generator": "SFC64", "has_uint32": 0, "uinteger": 0,
                        "state": {"state": st.copy()}}
            g = np.random.Generator(bg)  # single-view root, articulation, then detector
            np.testing.assert_array_equal(noise.sv_root[n, k], g.standard_normal(3))
            np.testing.assert_array_equal(noise.sv_art[n, k], g.standard_normal((14, 3)))
            np.testing.assert_array_equal(noise.det_noise[n, k], g.standard_normal((14, 2)))
            np.testing.assert_array_equal(noise.det_u01[n, k], g.random(14))
    assert not noise.mv_art.any()  # not requested, not drawn
    geom = _random_views(0, 4, 2, FIREFLY)
    with pytest.raises(ValueError):  # N = 4, arrays for N = 5
        M.scene_errors(CFG, FIREFLY, *geom, True, False, False, noise=noise)
    with pytest.raises(ValueError):  # neither noise source
        M.scene_errors(CFG, FIREFLY, *geom, True, False, False)
    with pytest.raises(ValueError):
        M.scene_errors(M.MocapModelConfig(multiview_mode="triangulate"), FIREFLY, *geom,
                       False, False, True, rng=np.random.default_rng(0))
    # same seed, same errors; another seed, other errors; the Generator gives one key a
    # call whatever the data (the stream stays aligned)
    r1, r2 = np.random.default_rng(8), np.random.default_rng(8)
    a = M.scene_errors(CFG, FIREFLY, *geom, True, True, True, rng=r1)
    b = M.scene_errors(CFG, FIREFLY, *_random_views(1, 4, 2, FIREFLY), True, True, True,
                       rng=r2)
    assert r1.random() == r2.random()
    a2 = M.scene_errors(CFG, FIREFLY, *geom, True, True, True, rng=np.random.default_rng(8))
    c = M.scene_errors(CFG, FIREFLY, *geom, True, True, True, rng=np.random.default_rng(9))
    for key in a:
        np.testing.assert_array_equal(a[key], a2[key])
    assert not np.array_equal(a["mv_dj"], c["mv_dj"])
    assert not np.array_equal(a["mv_dj"], b["mv_dj"])


@pytest.mark.parametrize("seed", [0, 1, 2**40 + 7])
def test_inline_sfc64_draws_are_numpys(seed):
    """The kernels' inline SFC64 + ziggurat give exactly numpy's Generator(SFC64) numbers
    (the same distribution by construction), rare ziggurat paths included, and leave the
    Generator where numpy would."""
    a, b = _gen(seed, True), _gen(seed, True)
    got = M._std_normal(a, (400_000,))  # ~1 % of the draws take the wedge / tail paths
    np.testing.assert_array_equal(got, b.standard_normal(400_000))
    assert (np.abs(got) > M._ZIG_R).sum() > 5  # the tail beyond r was exercised
    assert a.random() == b.random()
    u = np.empty(1000)
    st_ = np.array(a.bit_generator.state["state"]["state"], dtype=np.uint64)
    M._k_sfc_fill(M._NO_RNG, st_, u, False)
    np.testing.assert_array_equal(u, b.random(1000))
    # what the kernels do with a PCG64 Generator: numba's port, numpy's numbers too
    p, q = _gen(seed, False), _gen(seed, False)
    np.testing.assert_array_equal(M._std_normal(p, (1000,)), q.standard_normal(1000))
