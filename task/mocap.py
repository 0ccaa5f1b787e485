"""A model of the MoCap back-ends (AlphaPose, SPIN, Multiview HMR) for the task model.

The paper rewards its policies with the output of real pose estimators run on rendered
images. Those cannot run here (no renderer, no weights), so this module models how their
error depends on the geometry that a policy controls, closely enough that a learned policy
can exploit it the same ways (a sweet spot in distance, frontal views for one camera,
spread views for several), and smoothly enough to learn from.

Pieces (shapes: N scenes, K cameras, J = 14 joints; world ENU, metres, pixels):

- ``detect_2d``: a 2-D joint detector (AlphaPose-like). Joints are projected into each
  camera; a joint outside the image, or behind the camera, is missing; a joint hidden by
  the body itself (seen from the far side; a smooth probability of the view angle, see
  ``MocapModelConfig.hide_cos_lo``) is missing; the others get
  Gaussian pixel noise whose std grows continuously as the person's image gets smaller,
  as the body is truncated by the image border, for back views and for joints turning
  away from the camera. A person whose image is too small or mostly outside the image is
  not detected at all.
- ``single_view_estimate``: a monocular 3-D estimate (SPIN-like): a root (translation)
  error, mostly along the viewing ray (depth from scale), growing with range, plus a
  root-relative articulation error growing with side views, truncation, small images and
  self-occlusion. SPIN always returns all joints, so a joint is missing only when it is
  outside the image (the reference counted those as 10 m) or the person is not detected.
- ``triangulate``: least-squares (non-homogeneous DLT) triangulation of 2-D joints from
  K >= 2 calibrated views, Prince, "Computer Vision: Models, Learning and Inference",
  eq. 14.42, solved per joint as 3 x 3 normal equations in closed form.
- ``multiview_estimate`` (Multiview HMR-like): by default a precision-weighted fusion of
  the single-view estimates of all views that see a joint, using each view's (known)
  anisotropic error covariance: two views 90 deg apart resolve each other's depth
  ambiguity, two views 10 deg apart hardly do. ``MocapModelConfig.multiview_mode =
  "triangulate"`` instead triangulates the model's 2-D detections where >= 2 views see a
  joint and falls back to the fused single-view estimate elsewhere.
- ``joint_error``: d_J (mean joint error, paper eq. for r_SPIN) or the weighted d_W.

``MocapBackend`` names the four separate pieces (2-D detection, triangulation, single- and
multi-view estimates) as a Protocol and ``SimulatedBackend`` wraps the functions here behind
it, but nothing takes a backend today: the environment (task/env.py) calls ``scene_errors``
below directly, so a real estimator cannot be plugged into the task model through this
Protocol (only tests/test_mocap.py uses ``SimulatedBackend``). The seam the environment has
is ``scene_errors``'s contract (the per-scene error arrays its rewards read), called by name.
Every random draw comes from the injected ``numpy.random.Generator`` with shapes that do not
depend on the data (same seed, same result).

Calibration (Firefly camera, drones at 8 m altitude aimed at the pelvis, mean d_J over
4000 seeded draws; reproduce with the helpers in tests/test_mocap.py):

- single view, frontal, by horizontal distance: 3 m: 10 (person below the image), 4 m:
  0.47, 6 m: 0.54, 8 m: 0.63, 12 m: 0.93, 15 m: 3.9 (head leaving the top), 20 m: 10.
  The paper's single-drone median MPE with SPIN is ~0.7 m.
- single view at 6 m by azimuth about the person's facing: 0 deg 0.55, 90 deg 0.67,
  180 deg 0.56; the 2-D detector starts losing the far-side limbs beyond 45 deg and
  loses them all from 75 to 105 deg (a pure side view).
- two views at 6 m, separation 10 / 60 / 90 deg (symmetric about the front): triangulation
  0.46 / 0.11 / 0.10, fusion 0.34 / 0.18 / 0.19 (paper, two drones with MHMR: ~0.22 m).
  With one drone at the person's side the triangulation loses the far limbs (10 m each).

Speed: the public functions run numba kernels (one fused loop over scenes, views and
joints); the ``*_numpy`` functions are the plain vectorised references they are tested
against, and ``triangulate_reference`` builds eq. 14.42 literally and calls lstsq. The
environment calls ``scene_errors`` instead: every error its rewards need in one pass over
the views (geometry computed once, no per-joint arrays, noise drawn inside, view by view;
``SceneNoise`` and ``scene_errors_reference`` replay the same numbers through the pieces
above for the differential tests).

Why hand-written: the DLT and the 3 x 3 solves are a few lines each, and the batched closed
forms here are several times faster than ``np.linalg.lstsq``/``solve`` on (N, J) stacks of
tiny systems (OpenCV's ``triangulatePoints`` is two-view only and not batched).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from aircap.core.camera import CameraConfig

NUM_JOINTS = 14

# Reference code weights (single drone): pelvis 0.025, head 0.075, shoulders 0.025 each,
# elbows 0.05, wrists 0.2, hips 0.025, knees 0.05, ankles 0.15 (joint order of
# aircap.task.person.JOINT_NAMES). They sum to 1.1, not to 1 as the paper says; we keep the
# reference's numbers here and ``joint_error`` divides by their sum, so d_W is a weighted
# *mean* in metres on the same scale as d_J. (The paper's d_W = 1/14 sum w_j e_j with
# sum w_j = 1 would be 14 times smaller than d_J and make r_WSPIN nearly constant.)
JOINT_WEIGHTS: np.ndarray = np.array(
    [0.025, 0.075, 0.025, 0.025, 0.05, 0.05, 0.2, 0.2, 0.025, 0.025, 0.05, 0.05, 0.15, 0.15]
)
JOINT_WEIGHTS.setflags(write=False)
MISSING_JOINT_ERROR_M = 10.0  # reference: a joint the estimator cannot see counts as 10 m

# Lateral side of each joint: +1 left, -1 right, 0 centre (for self-occlusion).
_SIDE = np.array([0, 0, 1, -1, 1, -1, 1, -1, 1, -1, 1, -1, 1, -1], dtype=float)
# The outward "visible hemisphere" normal of each joint in the body frame (x forward,
# y left): limbs face sideways; wrists face sideways and a little forward (a hand at the
# side is hidden by the torso from the back-far-side, too). Centre joints never hide.
_N_FWD = np.array([0, 0, 0, 0, 0, 0, 0.5, 0.5, 0, 0, 0, 0, 0, 0], dtype=float)
_N_LEFT = _SIDE * np.where(_N_FWD != 0, math.sqrt(0.75), 1.0)


@dataclass(frozen=True)
class MocapModelConfig:
    """Constants of the MoCap back-end model. Sources are given per field.

    The reference detector added 50 px noise when the horizontal distance was outside
    5-10 m and none inside, a step we do not copy: the noise here grows smoothly with
    what actually degrades a detector (a small image, truncation, viewpoint), tuned so that
    ~50 px is reached for a very small person (~45 px tall, ~65 m away with the Firefly
    camera) or a badly truncated one (most of the body out of the image). Inside the
    reference's 5-10 m sweet spot (a 200-300 px tall person) the noise is ~7-8 px.
    """

    # Visibility / detection
    near_m: float = 0.3  # a joint nearer than this along the optical axis is not imaged
    detect_min_height_px: float = 15.0  # smaller people are not detected (detectors' ~ limit)
    detect_min_joints: int = 4  # fewer joints in the image: no detection in that view
    box_pad_frac: float = 0.08  # body outline beyond the joints (head top, feet, hands)
    # 2-D pixel noise: std = floor * (1 + (small_ref / s)^2) * factors, where s is the
    # person's image height: it grows continuously as the image gets smaller. The floor,
    # 6 px, is ~2-3 % of a 200-300 px person, a typical keypoint error of a good detector
    # (PCKh-style, about a tenth of a head length); the growth below ~120 px models the
    # detectors' loss of accuracy on small people (detector crops are upsampled to a fixed
    # input of ~256 px, so detail is missing).
    px_floor: float = 6.0
    px_small_ref_px: float = 120.0
    px_trunc_gain: float = 8.0  # x (1 + gain * truncated fraction): x 5 with half the box out
    px_back_gain: float = 0.5  # x (1 + gain * (1 - cos(view angle)) / 2): 1.5 seen from behind
    px_occl_gain: float = 1.0  # x (1 + gain * o_j), o_j in [0, 1]: joint turning away
    # Self-occlusion (2-D detector only; SPIN-like estimates still return hidden joints).
    # With s_j = n_j . v (outward joint normal, horizontal unit vector to the camera), a
    # joint is hidden with probability smoothstep((-s_j - hide_cos_lo) / (hide_cos_hi -
    # hide_cos_lo)): never when the camera is more than 45 deg away from the direction
    # opposite the normal, always within 15 deg of it (a pure far-side view). A random
    # draw with a smooth probability (rather than a hard angle threshold) keeps the
    # expected reward smooth in the viewpoint. No hiding when the camera looks down more
    # steeply than hide_max_elev_rad (seen from above, the torso hides little).
    hide_cos_lo: float = math.cos(math.radians(45.0))
    hide_cos_hi: float = math.cos(math.radians(15.0))
    hide_max_elev_rad: float = math.radians(60.0)
    # Single-view 3-D (SPIN-like). Depth from scale: a 6 % range error (human height varies
    # by ~ 4 % s.d., plus SPIN's weak-perspective scale error). Articulation: 5 cm per axis
    # (~ 8 cm mean joint error, SPIN's MPJPE on Human3.6M is 62 mm after alignment).
    sv_depth_rel: float = 0.06
    sv_art_m: float = 0.05
    # articulation x (1 + gain * sin^2(view angle)): 2 x at the side (limb depth ambiguity);
    # 1.0 keeps the two-view optimum near 60-90 deg apart (2.0 pulls it below 60 deg)
    sv_side_gain: float = 1.0
    # articulation x (1 + gain * (1 - cos(view angle)) / 2): 2 x from behind (front/back and
    # left/right ambiguity of monocular regressors seen from the back)
    sv_back_gain: float = 1.0
    sv_trunc_gain: float = 3.0  # articulation and depth x (1 + gain * truncated fraction)
    sv_occl_gain: float = 1.0  # articulation x (1 + gain * o_j)
    multiview_mode: str = "fusion"  # "fusion" or "triangulate" (see module docstring)
    # Triangulation is rejected (joint missing) when the normal matrix is this ill-conditioned
    # (ratio of its smallest to largest eigenvalue, estimated by det / (trace / 3)^3).
    tri_min_conditioning: float = 1e-9

    def __post_init__(self):
        for name in ("near_m", "detect_min_height_px", "box_pad_frac", "px_floor",
                     "px_small_ref_px", "px_trunc_gain", "px_back_gain", "px_occl_gain",
                     "sv_depth_rel", "sv_art_m", "sv_side_gain", "sv_back_gain", "sv_trunc_gain",
                     "sv_occl_gain", "tri_min_conditioning", "hide_max_elev_rad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"MocapModelConfig.{name} must be finite and >= 0, got {v!r}")
        if self.near_m <= 0:
            raise ValueError("MocapModelConfig.near_m must be > 0")
        if not (isinstance(self.detect_min_joints, int) and 1 <= self.detect_min_joints <= 14):
            raise ValueError("MocapModelConfig.detect_min_joints must be an int in [1, 14]")
        if not (0.0 < self.hide_cos_lo < self.hide_cos_hi <= 1.0):
            raise ValueError("MocapModelConfig: need 0 < hide_cos_lo < hide_cos_hi <= 1")
        if self.multiview_mode not in ("fusion", "triangulate"):
            raise ValueError("MocapModelConfig.multiview_mode must be 'fusion' or 'triangulate'")

    @classmethod
    def noise_free(cls) -> MocapModelConfig:
        """All noise off (visibility rules kept): for tests and upper bounds."""
        return cls(px_floor=0.0, sv_depth_rel=0.0, sv_art_m=0.0)


# --------------------------------------------------------------------------------------
# Geometry shared by the detector and the estimators
# --------------------------------------------------------------------------------------
@dataclass
class ViewGeometry:
    """Per-view quantities of one call (arrays over (N, K) or (N, K, J))."""

    uv: np.ndarray  # (N, K, J, 2) true projections (NaN behind the camera)
    depth: np.ndarray  # (N, K, J) along the optical axis
    in_image: np.ndarray  # (N, K, J) bool
    detected: np.ndarray  # (N, K) bool: the person is detected in this view
    height_px: np.ndarray  # (N, K) image height of the person (0 if not in front)
    trunc: np.ndarray  # (N, K) in [0, 1]: fraction of the body box outside the image
    p_hide: np.ndarray  # (N, K, J) in [0, 1]: probability that the joint is self-occluded
    occl: np.ndarray  # (N, K, J) in [0, 1]: how far the joint has turned away
    cos_view: np.ndarray  # (N, K): cos of the camera's azimuth about the person's facing
    sin_view: np.ndarray  # (N, K)
    ray: np.ndarray  # (N, K, 3): unit direction camera -> pelvis
    range_m: np.ndarray  # (N, K): distance camera -> pelvis


def _check_shapes(joints, cam_pos, r_world_cam, person_yaw):
    joints = np.asarray(joints, dtype=float)
    cam_pos = np.asarray(cam_pos, dtype=float)
    r = np.asarray(r_world_cam, dtype=float)
    yaw = np.asarray(person_yaw, dtype=float)
    if joints.ndim != 3 or joints.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"joints must be (N, 14, 3), got {joints.shape}")
    n = joints.shape[0]
    if cam_pos.ndim != 3 or cam_pos.shape[0] != n or cam_pos.shape[2] != 3:
        raise ValueError(f"cam_pos must be (N, K, 3) with N = {n}, got {cam_pos.shape}")
    k = cam_pos.shape[1]
    if r.shape != (n, k, 3, 3):
        raise ValueError(f"r_world_cam must be ({n}, {k}, 3, 3), got {r.shape}")
    yaw = np.broadcast_to(yaw, (n,))
    return joints, cam_pos, r, yaw


def project_joints(camera: CameraConfig, joints, cam_pos, r_world_cam):
    """uv (N, K, J, 2) and depth (N, K, J) of joints (N, J, 3) in cameras (N, K)."""
    p = joints[:, None, :, :] - cam_pos[:, :, None, :]  # (N, K, J, 3)
    r = r_world_cam[:, :, None, :, :]  # (N, K, 1, 3, 3); camera axis i = column i
    px, py, pz = p[..., 0], p[..., 1], p[..., 2]
    xc = px * r[..., 0, 0] + py * r[..., 1, 0] + pz * r[..., 2, 0]
    yc = px * r[..., 0, 1] + py * r[..., 1, 1] + pz * r[..., 2, 1]
    zc = px * r[..., 0, 2] + py * r[..., 1, 2] + pz * r[..., 2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = np.where(zc > 1e-9, zc, np.nan)
        uv = np.stack([camera.fx_px * xc / zs + camera.cx_px,
                       camera.fy_px * yc / zs + camera.cy_px], axis=-1)
    return uv, zc


def view_geometry(cfg: MocapModelConfig, camera: CameraConfig, joints, cam_pos, r_world_cam,
                  person_yaw) -> ViewGeometry:
    """Everything the error model needs about how each camera sees the person."""
    joints, cam_pos, r, yaw = _check_shapes(joints, cam_pos, r_world_cam, person_yaw)
    uv, depth = project_joints(camera, joints, cam_pos, r)
    u, v = uv[..., 0], uv[..., 1]
    w, h = float(camera.width_px), float(camera.height_px)
    with np.errstate(invalid="ignore"):
        in_img = (depth > cfg.near_m) & (u >= 0.0) & (u <= w) & (v >= 0.0) & (v <= h)
    front = (depth > cfg.near_m).all(axis=-1)  # (N, K): the whole body in front of the camera

    # Person's image height: body height over pelvis depth (smooth, ignores foreshortening).
    body_m = joints[:, :, 2].max(axis=1) - joints[:, :, 2].min(axis=1)  # (N,)
    body_m = body_m * (1.0 + 2.0 * cfg.box_pad_frac)
    z_pel = depth[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        height_px = np.where(front, camera.fy_px * body_m[:, None] / np.where(front, z_pel, 1.0),
                             0.0)
    # Truncation: fraction of the padded joint box outside the image.
    uf = np.where(front[..., None], u, 0.0)
    vf = np.where(front[..., None], v, 0.0)
    u0, u1, v0, v1 = uf.min(-1), uf.max(-1), vf.min(-1), vf.max(-1)
    pad = cfg.box_pad_frac * np.maximum(v1 - v0, u1 - u0)
    u0, u1, v0, v1 = u0 - pad, u1 + pad, v0 - pad, v1 + pad
    area = np.maximum((u1 - u0) * (v1 - v0), 1e-9)
    inside = (np.clip(np.minimum(u1, w) - np.maximum(u0, 0.0), 0.0, None)
              * np.clip(np.minimum(v1, h) - np.maximum(v0, 0.0), 0.0, None))
    trunc = np.where(front, np.clip(1.0 - inside / area, 0.0, 1.0), 1.0)
    n_in = in_img.sum(axis=-1)
    detected = front & (height_px >= cfg.detect_min_height_px) & (n_in >= cfg.detect_min_joints)

    # Viewpoint relative to the person's facing (pelvis -> camera, in the body frame).
    d = cam_pos - joints[:, None, 0, :]  # (N, K, 3) pelvis -> camera
    rng_m = np.linalg.norm(d, axis=-1)
    dh = np.hypot(d[..., 0], d[..., 1])
    az = np.arctan2(d[..., 1], d[..., 0]) - yaw[:, None]
    cos_v, sin_v = np.cos(az), np.sin(az)
    elev = np.arctan2(d[..., 2], dh)
    # s_j = n_j . v (v = horizontal unit vector to the camera, body frame). o_j grows from
    # 0 at s_j = 0 (camera edge-on) to 1 at s_j = -1 (camera opposite the joint's normal).
    s = cos_v[..., None] * _N_FWD + sin_v[..., None] * _N_LEFT  # (N, K, J)
    steep = elev >= cfg.hide_max_elev_rad
    t = np.clip((-s - cfg.hide_cos_lo) / (cfg.hide_cos_hi - cfg.hide_cos_lo), 0.0, 1.0)
    p_hide = np.where(steep[..., None], 0.0, t * t * (3.0 - 2.0 * t))
    occl = np.clip(-s, 0.0, 1.0) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        ray = -d / np.maximum(rng_m, 1e-12)[..., None]
    return ViewGeometry(uv=uv, depth=depth, in_image=in_img, detected=detected,
                        height_px=height_px, trunc=trunc, p_hide=p_hide, occl=occl,
                        cos_view=cos_v, sin_view=sin_v, ray=ray, range_m=rng_m)


def pixel_sigma(cfg: MocapModelConfig, g: ViewGeometry) -> np.ndarray:
    """2-D detector noise std (N, K, J) in pixels, per image axis."""
    s = np.maximum(g.height_px, 1e-6)
    base = cfg.px_floor * (1.0 + (cfg.px_small_ref_px / s) ** 2)
    view = (1.0 + cfg.px_trunc_gain * g.trunc) * (
        1.0 + cfg.px_back_gain * 0.5 * (1.0 - g.cos_view))
    return (base * view)[..., None] * (1.0 + cfg.px_occl_gain * g.occl)


# --------------------------------------------------------------------------------------
# 2-D detector
# --------------------------------------------------------------------------------------
def detect_2d_numpy(cfg: MocapModelConfig, camera: CameraConfig, joints, cam_pos, r_world_cam,
                    person_yaw, rng: np.random.Generator):
    """Simulated 2-D joint detections (plain numpy reference of ``detect_2d``).

    joints (N, 14, 3); cam_pos (N, K, 3); r_world_cam (N, K, 3, 3); person_yaw (N,).
    Returns uv (N, K, 14, 2) pixels (NaN where not visible) and visible (N, K, 14) bool.
    Draws rng.standard_normal((N, K, 14, 2)) then rng.random((N, K, 14)) (self-occlusion).
    """
    g = view_geometry(cfg, camera, joints, cam_pos, r_world_cam, person_yaw)
    sigma = pixel_sigma(cfg, g)
    noise = rng.standard_normal(g.uv.shape)
    hidden = rng.random(g.p_hide.shape) < g.p_hide
    visible = g.in_image & ~hidden & g.detected[..., None]
    uv = np.where(visible[..., None], g.uv + sigma[..., None] * noise, np.nan)
    return uv, visible


# --------------------------------------------------------------------------------------
# Triangulation (Prince eq. 14.42)
# --------------------------------------------------------------------------------------
def _solve_sym3(m00, m01, m02, m11, m12, m22, b0, b1, b2):
    """Closed-form solve of symmetric 3 x 3 systems (adjugate / determinant), batched.

    Returns (x0, x1, x2, det, trace)."""
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    det = m00 * c00 + m01 * c01 + m02 * c02
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        x0 = (c00 * b0 + c01 * b1 + c02 * b2) * inv
        x1 = (c01 * b0 + c11 * b1 + c12 * b2) * inv
        x2 = (c02 * b0 + c12 * b1 + c22 * b2) * inv
    return x0, x1, x2, det, m00 + m11 + m22


def triangulate_numpy(camera: CameraConfig, uv, visible, cam_pos, r_world_cam,
                      min_conditioning: float = 1e-9):
    """Least-squares DLT triangulation of every joint from the views that see it (numpy).

    Prince (2012), eq. 14.42: with normalised image coordinates x' = (u - cx) / fx,
    y' = (v - cy) / fy, rotation Omega = R_world_cam^T (rows omega_i) and translation
    tau = -Omega c, each view gives two linear equations in the world point w:
        (x' omega_3 - omega_1) . w = tau_x - x' tau_z,
        (y' omega_3 - omega_2) . w = tau_y - y' tau_z,
    whose right-hand sides equal a . c for the row a. The 2K x 3 system A w = b is solved
    in the least-squares sense through the 3 x 3 normal equations A^T A w = A^T b.

    uv (N, K, J, 2); visible (N, K, J); cam_pos (N, K, 3); r_world_cam (N, K, 3, 3).
    Returns est (N, J, 3) (NaN where invalid) and valid (N, J): >= 2 views and a
    well-conditioned system. Non-finite uv of a visible joint drops that view.
    """
    uv = np.asarray(uv, dtype=float)
    r = np.asarray(r_world_cam, dtype=float)
    c = np.asarray(cam_pos, dtype=float)
    vis = np.asarray(visible, dtype=bool) & np.isfinite(uv).all(axis=-1)
    xn = np.where(vis, (uv[..., 0] - camera.cx_px) / camera.fx_px, 0.0)  # (N, K, J)
    yn = np.where(vis, (uv[..., 1] - camera.cy_px) / camera.fy_px, 0.0)
    wv = vis.astype(float)
    # omega_i = column i of R_world_cam (camera axis i in world coordinates), (N, K, 1).
    o = [[r[:, :, a, i][..., None] for a in range(3)] for i in range(3)]  # o[i][a]
    # Rows a1 = x' o3 - o1, a2 = y' o3 - o2, weighted 0/1 by visibility.
    a1 = [(xn * o[2][a] - o[0][a]) * wv for a in range(3)]
    a2 = [(yn * o[2][a] - o[1][a]) * wv for a in range(3)]
    cc = [c[:, :, a][..., None] for a in range(3)]
    rhs1 = a1[0] * cc[0] + a1[1] * cc[1] + a1[2] * cc[2]  # (N, K, J)
    rhs2 = a2[0] * cc[0] + a2[1] * cc[1] + a2[2] * cc[2]

    def s(x):
        return x.sum(axis=1)  # over views -> (N, J)

    m00 = s(a1[0] * a1[0] + a2[0] * a2[0])
    m01 = s(a1[0] * a1[1] + a2[0] * a2[1])
    m02 = s(a1[0] * a1[2] + a2[0] * a2[2])
    m11 = s(a1[1] * a1[1] + a2[1] * a2[1])
    m12 = s(a1[1] * a1[2] + a2[1] * a2[2])
    m22 = s(a1[2] * a1[2] + a2[2] * a2[2])
    b0 = s(a1[0] * rhs1 + a2[0] * rhs2)
    b1 = s(a1[1] * rhs1 + a2[1] * rhs2)
    b2 = s(a1[2] * rhs1 + a2[2] * rhs2)
    x0, x1, x2, det, tr = _solve_sym3(m00, m01, m02, m11, m12, m22, b0, b1, b2)
    n_views = vis.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cond = det / np.maximum((tr / 3.0) ** 3, 1e-300)
    est = np.stack([x0, x1, x2], axis=-1)
    valid = (n_views >= 2) & (cond > min_conditioning) & np.isfinite(est).all(axis=-1)
    est = np.where(valid[..., None], est, np.nan)
    return est, valid


def triangulate_reference(camera: CameraConfig, uv, visible, cam_pos, r_world_cam):
    """Plain per-joint reference: build A, b of eq. 14.42 and call np.linalg.lstsq.

    Slow (Python loops); for differential tests of ``triangulate`` only.
    """
    uv = np.asarray(uv, dtype=float)
    n, k, j = uv.shape[:3]
    est = np.full((n, j, 3), np.nan)
    valid = np.zeros((n, j), dtype=bool)
    for i in range(n):
        for jj in range(j):
            rows, rhs = [], []
            for kk in range(k):
                if not (visible[i, kk, jj] and np.isfinite(uv[i, kk, jj]).all()):
                    continue
                om = np.asarray(r_world_cam[i, kk]).T  # Omega: world -> camera
                tau = -om @ np.asarray(cam_pos[i, kk])
                xp = (uv[i, kk, jj, 0] - camera.cx_px) / camera.fx_px
                yp = (uv[i, kk, jj, 1] - camera.cy_px) / camera.fy_px
                rows.append(xp * om[2] - om[0])
                rhs.append(tau[0] - xp * tau[2])
                rows.append(yp * om[2] - om[1])
                rhs.append(tau[1] - yp * tau[2])
            if len(rows) >= 4:
                sol, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
                est[i, jj] = sol
                valid[i, jj] = True
    return est, valid


# --------------------------------------------------------------------------------------
# Single-view and multi-view 3-D estimates
# --------------------------------------------------------------------------------------
def single_view_numpy(cfg, camera, joints, cam_pos, r_world_cam, person_yaw, rng):
    """Single-view estimates plus the model's per-joint covariance parameters (numpy).

    Returns est (N, K, J, 3), valid (N, K, J), and for the fusion: sigma_perp (N, K, J)
    (std across the ray), sigma_par (N, K, J) (std along it), ray (N, K, 3).
    Draws rng.standard_normal((N, K, 3)) then rng.standard_normal((N, K, J, 3)).
    """
    joints, cam_pos, r, yaw = _check_shapes(joints, cam_pos, r_world_cam, person_yaw)
    g = view_geometry(cfg, camera, joints, cam_pos, r, yaw)
    n, k = cam_pos.shape[:2]
    z_root = rng.standard_normal((n, k, 3))
    z_art = rng.standard_normal((n, k, NUM_JOINTS, 3))

    sig_px = pixel_sigma(cfg, g)[..., 0]  # (N, K): pelvis joint's pixel noise
    trunc_f = 1.0 + cfg.sv_trunc_gain * g.trunc
    small_f = 1.0 + (cfg.px_small_ref_px / np.maximum(g.height_px, 1e-6)) ** 2
    sig_depth = cfg.sv_depth_rel * g.range_m * trunc_f * small_f  # along the ray
    sig_lat = sig_px * g.range_m / camera.fx_px  # across the ray, from 2-D localisation
    art0 = (cfg.sv_art_m * trunc_f * (1.0 + cfg.sv_side_gain * g.sin_view ** 2)
            * (1.0 + cfg.sv_back_gain * 0.5 * (1.0 - g.cos_view)))
    sig_art = art0[..., None] * (1.0 + cfg.sv_occl_gain * g.occl)  # (N, K, J), isotropic
    # Root error: depth along the ray plus lateral error perpendicular to it.
    ray = g.ray
    zr_par = (z_root * ray).sum(-1, keepdims=True)
    root_err = (sig_lat[..., None] * (z_root - zr_par * ray)
                + (sig_depth[..., None] * zr_par) * ray)  # (N, K, 3)
    est = joints[:, None] + root_err[:, :, None, :] + sig_art[..., None] * z_art
    valid = g.in_image & g.detected[..., None]
    est = np.where(valid[..., None], est, np.nan)
    sigma_perp = np.sqrt(sig_art ** 2 + (sig_lat ** 2)[..., None])
    sigma_par = np.sqrt(sig_art ** 2 + (sig_depth ** 2)[..., None])
    return est, valid, sigma_perp, sigma_par, ray


def fuse_estimates_numpy(est, valid, sigma_perp, sigma_par, ray):
    """Precision-weighted fusion over views of per-view estimates (N, K, J, 3) (numpy).

    Each view's covariance is sigma_perp^2 (I - d d^T) + sigma_par^2 d d^T (d = ray); the
    fused estimate is (sum P_k)^-1 sum P_k x_k with P_k its inverse. Returns est (N, J, 3)
    and valid (N, J) (at least one view).
    """
    wv = valid.astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        ip = np.where(valid, 1.0 / np.maximum(sigma_perp, 1e-9) ** 2, 0.0)  # (N, K, J)
        iq = np.where(valid, 1.0 / np.maximum(sigma_par, 1e-9) ** 2, 0.0)
    x = np.where(valid[..., None], est, 0.0)
    d = ray[:, :, None, :] * wv[..., None]  # (N, K, J, 3)
    dd = iq - ip  # P = ip I + (iq - ip) d d^T
    dx = (d * x).sum(-1)
    px = ip[..., None] * x + (dd * dx)[..., None] * d  # P x, (N, K, J, 3)
    b = px.sum(axis=1)  # (N, J, 3)
    sip = ip.sum(axis=1)

    def m(a, c):
        return sip * (a == c) + (dd * d[..., a] * d[..., c]).sum(axis=1)

    x0, x1, x2, det, _ = _solve_sym3(m(0, 0), m(0, 1), m(0, 2), m(1, 1), m(1, 2), m(2, 2),
                                     b[..., 0], b[..., 1], b[..., 2])
    out = np.stack([x0, x1, x2], axis=-1)
    ok = valid.any(axis=1) & np.isfinite(out).all(axis=-1)
    return np.where(ok[..., None], out, np.nan), ok


# --------------------------------------------------------------------------------------
# Fast path: numba kernels fused over (N, K, J). The numpy functions above are the
# reference; tests/test_mocap.py checks that both agree. The kernels use exactly the same
# formulas and consume the same random arrays, drawn by the wrappers below with numpy.
# numpy alone cannot reach the environment's budget (~8 ms per step for 4096 x 2 views):
# its temporaries over (N, K, J) cost ~20-50 ms per call.
# --------------------------------------------------------------------------------------
try:
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - numba is a core dependency; keep numpy working
    HAVE_NUMBA = False

    def njit(*args, **kwargs):
        def wrap(f):
            return f
        return wrap


# Indices into the packed parameter vector of the kernels.
(_FX, _FY, _CX, _CY, _W, _H, _NEAR, _MINH, _MINJ, _PAD, _PXF, _PXS, _PXT, _PXB, _PXO,
 _HLO, _HHI, _HEL, _SVD, _SVA, _SVS, _SVT, _SVO, _SVB, _HEL_ON, _HEL_C, _HEL_S) = range(27)


def _params(cfg: MocapModelConfig, camera: CameraConfig) -> np.ndarray:
    return np.array([
        camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px, camera.width_px,
        camera.height_px, cfg.near_m, cfg.detect_min_height_px, cfg.detect_min_joints,
        cfg.box_pad_frac, cfg.px_floor, cfg.px_small_ref_px, cfg.px_trunc_gain,
        cfg.px_back_gain, cfg.px_occl_gain, cfg.hide_cos_lo, cfg.hide_cos_hi,
        cfg.hide_max_elev_rad, cfg.sv_depth_rel, cfg.sv_art_m, cfg.sv_side_gain,
        cfg.sv_trunc_gain, cfg.sv_occl_gain, cfg.sv_back_gain,
        # the elevation test atan2(dz, dh) >= hide_max_elev_rad (dh >= 0, so atan2 is in
        # [-pi/2, pi/2]) as dz cos(e) >= dh sin(e) without the arctangent; never true
        # above pi/2
        1.0 if cfg.hide_max_elev_rad <= math.pi / 2 else 0.0, math.cos(cfg.hide_max_elev_rad),
        math.sin(cfg.hide_max_elev_rad),
    ], dtype=np.float64)


@njit(cache=True, fastmath={"contract", "arcp"}, inline="always")
def _k_view(P, joints, n, cam_pos, R, k, cyaw, syaw, body_m, uv, z, inimg, phide, occl,
            all_hide):
    """Geometry of view (n, k); per-joint outputs into the (J, .) scratch arrays (phide and
    occl only for a detected view unless ``all_hide``).

    Returns (detected, height_px, trunc, cos_v, sin_v, range_m, ray_x, ray_y, ray_z,
    n_view, d_px): the last two are the environment's centering quantities, as
    ``kernels.view`` computes them (joints in the image counted without the near limit;
    box centre to image centre, NaN if a joint is behind the camera).
    The rotation, the camera position and the constants are read into locals once per view
    (the stores into the scratch arrays could alias them, so the compiler would reload them
    for every joint), and the joint box is taken in the projection loop: the same
    operations in the same order as before, so the same numbers bit for bit."""
    nj = joints.shape[1]
    cxw, cyw, czw = cam_pos[n, k, 0], cam_pos[n, k, 1], cam_pos[n, k, 2]
    r00, r01, r02 = R[n, k, 0, 0], R[n, k, 0, 1], R[n, k, 0, 2]
    r10, r11, r12 = R[n, k, 1, 0], R[n, k, 1, 1], R[n, k, 1, 2]
    r20, r21, r22 = R[n, k, 2, 0], R[n, k, 2, 1], R[n, k, 2, 2]
    fx, fy, cx, cy = P[_FX], P[_FY], P[_CX], P[_CY]
    near, wpx, hpx = P[_NEAR], P[_W], P[_H]
    front = True
    behind = False
    n_in = 0
    n_view = 0
    u0 = np.inf
    u1 = -np.inf
    v0 = np.inf
    v1 = -np.inf
    z_root = 0.0
    for j in range(nj):
        px = joints[n, j, 0] - cxw
        py = joints[n, j, 1] - cyw
        pz = joints[n, j, 2] - czw
        xc = px * r00 + py * r10 + pz * r20
        yc = px * r01 + py * r11 + pz * r21
        zc = px * r02 + py * r12 + pz * r22
        z[j] = zc
        if j == 0:
            z_root = zc
        in_img = False
        if zc > 1e-9:
            # one division per joint (x * (1 / z) differs from numpy's x / z by rounding)
            iz = 1.0 / zc
            u = fx * xc * iz + cx
            v = fy * yc * iz + cy
            u0 = min(u0, u)
            u1 = max(u1, u)
            v0 = min(v0, v)
            v1 = max(v1, v)
            in_img = u >= 0.0 and u <= wpx and v >= 0.0 and v <= hpx
            if in_img:
                n_view += 1
        else:
            u = np.nan
            v = np.nan
            behind = True
        uv[j, 0] = u
        uv[j, 1] = v
        if zc > near:
            ok = in_img
        else:
            ok = False
            front = False
        inimg[j] = ok
        if ok:
            n_in += 1
    if behind:
        d_px = np.nan
    else:
        ex = 0.5 * (u0 + u1) - 0.5 * wpx  # (sqrt rather than libm's slower hypot)
        ey = 0.5 * (v0 + v1) - 0.5 * hpx
        d_px = math.sqrt(ex * ex + ey * ey)
    if front:  # (then the box holds every joint)
        height = fy * body_m / z_root
        pad = P[_PAD] * max(v1 - v0, u1 - u0)
        u0 -= pad
        u1 += pad
        v0 -= pad
        v1 += pad
        area = max((u1 - u0) * (v1 - v0), 1e-9)
        inside = (max(min(u1, wpx) - max(u0, 0.0), 0.0)
                  * max(min(v1, hpx) - max(v0, 0.0), 0.0))
        trunc = min(max(1.0 - inside / area, 0.0), 1.0)
    else:
        height = 0.0
        trunc = 1.0
    detected = front and height >= P[_MINH] and n_in >= P[_MINJ]
    dx = cxw - joints[n, 0, 0]
    dy = cyw - joints[n, 0, 1]
    dz = czw - joints[n, 0, 2]
    rng_m = np.sqrt(dx * dx + dy * dy + dz * dz)
    dh = np.sqrt(dx * dx + dy * dy)
    # cos / sin of (bearing - yaw) without trigonometry: the bearing is (dx, dy) / dh.
    if dh > 0.0:
        cos_v = (dx * cyaw + dy * syaw) / dh
        sin_v = (dy * cyaw - dx * syaw) / dh
    else:
        cos_v = cyaw
        sin_v = -syaw
    # the self-occlusion terms (every view's with ``all_hide``; else only a detected
    # view's, the only ones its callers read)
    if detected or all_hide:
        steep = P[_HEL_ON] != 0.0 and dz * P[_HEL_C] >= dh * P[_HEL_S]
        hlo = P[_HLO]
        inv_span = 1.0 / (P[_HHI] - hlo)
        for j in range(nj):
            s = cos_v * _N_FWD_K[j] + sin_v * _N_LEFT_K[j]
            t = min(max((-s - hlo) * inv_span, 0.0), 1.0)
            phide[j] = 0.0 if steep else t * t * (3.0 - 2.0 * t)
            o = min(max(-s, 0.0), 1.0)
            occl[j] = o * o
    inv = 1.0 / max(rng_m, 1e-12)
    return (detected, height, trunc, cos_v, sin_v, rng_m, -dx * inv, -dy * inv, -dz * inv,
            n_view, d_px)


_N_FWD_K = _N_FWD.copy()
_N_LEFT_K = _N_LEFT.copy()


@njit(cache=True, fastmath={"contract", "arcp"}, inline="always")
def _k_sigma_base(P, height, trunc, cos_v):
    s = max(height, 1e-6)
    base = P[_PXF] * (1.0 + (P[_PXS] / s) ** 2)
    return base * (1.0 + P[_PXT] * trunc) * (1.0 + P[_PXB] * 0.5 * (1.0 - cos_v))


@njit(cache=True, fastmath={"contract", "arcp"}, inline="always")
def _k_body_m(joints, n, pad):
    zmin = joints[n, 0, 2]
    zmax = zmin
    for j in range(1, joints.shape[1]):
        zmin = min(zmin, joints[n, j, 2])
        zmax = max(zmax, joints[n, j, 2])
    return (zmax - zmin) * (1.0 + 2.0 * pad)


@njit(cache=True, fastmath=False)
def _k_detect(P, joints, cam_pos, R, yaw, noise, u01, uv_out, vis_out):
    nn, kk = cam_pos.shape[0], cam_pos.shape[1]
    nj = joints.shape[1]
    uv = np.empty((nj, 2))
    z = np.empty(nj)
    inimg = np.empty(nj, dtype=np.bool_)
    phide = np.empty(nj)
    occl = np.empty(nj)
    for n in range(nn):
        body_m = _k_body_m(joints, n, P[_PAD])
        cyaw = np.cos(yaw[n])
        syaw = np.sin(yaw[n])
        for k in range(kk):
            det, height, trunc, cos_v, _, _, _, _, _, _, _ = _k_view(
                P, joints, n, cam_pos, R, k, cyaw, syaw, body_m, uv, z, inimg, phide, occl,
                False)
            base = _k_sigma_base(P, height, trunc, cos_v)
            for j in range(nj):
                vis = inimg[j] and det and not (u01[n, k, j] < phide[j])
                vis_out[n, k, j] = vis
                if vis:
                    sig = base * (1.0 + P[_PXO] * occl[j])
                    uv_out[n, k, j, 0] = uv[j, 0] + sig * noise[n, k, j, 0]
                    uv_out[n, k, j, 1] = uv[j, 1] + sig * noise[n, k, j, 1]
                else:
                    uv_out[n, k, j, 0] = np.nan
                    uv_out[n, k, j, 1] = np.nan


@njit(cache=True, fastmath=False)
def _k_single(P, joints, cam_pos, R, yaw, z_root, z_art, est, valid, sp, sq, ray):
    nn, kk = cam_pos.shape[0], cam_pos.shape[1]
    nj = joints.shape[1]
    uv = np.empty((nj, 2))
    z = np.empty(nj)
    inimg = np.empty(nj, dtype=np.bool_)
    phide = np.empty(nj)
    occl = np.empty(nj)
    for n in range(nn):
        body_m = _k_body_m(joints, n, P[_PAD])
        cyaw = np.cos(yaw[n])
        syaw = np.sin(yaw[n])
        for k in range(kk):
            det, height, trunc, cos_v, sin_v, rng_m, rx, ry, rz, n_view, d_pxv = _k_view(
                P, joints, n, cam_pos, R, k, cyaw, syaw, body_m, uv, z, inimg, phide, occl,
                True)  # (sp and sq of every joint, detected or not)
            ray[n, k, 0] = rx
            ray[n, k, 1] = ry
            ray[n, k, 2] = rz
            sig_px0 = _k_sigma_base(P, height, trunc, cos_v) * (1.0 + P[_PXO] * occl[0])
            trunc_f = 1.0 + P[_SVT] * trunc
            small_f = 1.0 + (P[_PXS] / max(height, 1e-6)) ** 2
            sig_depth = P[_SVD] * rng_m * trunc_f * small_f
            sig_lat = sig_px0 * rng_m / P[_FX]
            art0 = (P[_SVA] * trunc_f * (1.0 + P[_SVS] * sin_v * sin_v)
                    * (1.0 + P[_SVB] * 0.5 * (1.0 - cos_v)))
            z0, z1, z2 = z_root[n, k, 0], z_root[n, k, 1], z_root[n, k, 2]
            zp = z0 * rx + z1 * ry + z2 * rz
            e0 = sig_lat * (z0 - zp * rx) + (sig_depth * zp) * rx
            e1 = sig_lat * (z1 - zp * ry) + (sig_depth * zp) * ry
            e2 = sig_lat * (z2 - zp * rz) + (sig_depth * zp) * rz
            for j in range(nj):
                art = art0 * (1.0 + P[_SVO] * occl[j])
                ok = inimg[j] and det
                valid[n, k, j] = ok
                if ok:
                    est[n, k, j, 0] = joints[n, j, 0] + e0 + art * z_art[n, k, j, 0]
                    est[n, k, j, 1] = joints[n, j, 1] + e1 + art * z_art[n, k, j, 1]
                    est[n, k, j, 2] = joints[n, j, 2] + e2 + art * z_art[n, k, j, 2]
                else:
                    est[n, k, j, 0] = np.nan
                    est[n, k, j, 1] = np.nan
                    est[n, k, j, 2] = np.nan
                sp[n, k, j] = np.sqrt(art * art + sig_lat * sig_lat)
                sq[n, k, j] = np.sqrt(art * art + sig_depth * sig_depth)


@njit(cache=True, fastmath=False)
def _k_solve3(m00, m01, m02, m11, m12, m22, b0, b1, b2):
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    det = m00 * c00 + m01 * c01 + m02 * c02
    if det == 0.0:
        return np.nan, np.nan, np.nan, det
    inv = 1.0 / det
    x0 = (c00 * b0 + c01 * b1 + c02 * b2) * inv
    x1 = (c01 * b0 + c11 * b1 + c12 * b2) * inv
    x2 = (c02 * b0 + c12 * b1 + c22 * b2) * inv
    return x0, x1, x2, det


@njit(cache=True, fastmath=False)
def _k_fuse(est, valid, sp, sq, ray, out, ok):
    nn, kk, nj = valid.shape
    for n in range(nn):
        for j in range(nj):
            m00 = m01 = m02 = m11 = m12 = m22 = 0.0
            b0 = b1 = b2 = 0.0
            cnt = 0
            for k in range(kk):
                if not valid[n, k, j]:
                    continue
                cnt += 1
                ip = 1.0 / max(sp[n, k, j], 1e-9) ** 2
                iq = 1.0 / max(sq[n, k, j], 1e-9) ** 2
                dd = iq - ip
                d0, d1, d2 = ray[n, k, 0], ray[n, k, 1], ray[n, k, 2]
                x0, x1, x2 = est[n, k, j, 0], est[n, k, j, 1], est[n, k, j, 2]
                dx = d0 * x0 + d1 * x1 + d2 * x2
                m00 += ip + dd * d0 * d0
                m01 += dd * d0 * d1
                m02 += dd * d0 * d2
                m11 += ip + dd * d1 * d1
                m12 += dd * d1 * d2
                m22 += ip + dd * d2 * d2
                b0 += ip * x0 + dd * dx * d0
                b1 += ip * x1 + dd * dx * d1
                b2 += ip * x2 + dd * dx * d2
            x0, x1, x2, _ = _k_solve3(m00, m01, m02, m11, m12, m22, b0, b1, b2)
            good = cnt > 0 and np.isfinite(x0) and np.isfinite(x1) and np.isfinite(x2)
            ok[n, j] = good
            out[n, j, 0] = x0 if good else np.nan
            out[n, j, 1] = x1 if good else np.nan
            out[n, j, 2] = x2 if good else np.nan


@njit(cache=True, fastmath=False)
def _k_triangulate(uv, vis, cam_pos, R, fx, fy, cx, cy, min_cond, out, valid):
    nn, kk, nj = vis.shape
    for n in range(nn):
        for j in range(nj):
            m00 = m01 = m02 = m11 = m12 = m22 = 0.0
            b0 = b1 = b2 = 0.0
            cnt = 0
            for k in range(kk):
                u = uv[n, k, j, 0]
                v = uv[n, k, j, 1]
                if not (vis[n, k, j] and np.isfinite(u) and np.isfinite(v)):
                    continue
                cnt += 1
                xn = (u - cx) / fx
                yn = (v - cy) / fy
                # rows a1 = x' omega_3 - omega_1, a2 = y' omega_3 - omega_2 (eq. 14.42)
                p0 = xn * R[n, k, 0, 2] - R[n, k, 0, 0]
                p1 = xn * R[n, k, 1, 2] - R[n, k, 1, 0]
                p2 = xn * R[n, k, 2, 2] - R[n, k, 2, 0]
                q0 = yn * R[n, k, 0, 2] - R[n, k, 0, 1]
                q1 = yn * R[n, k, 1, 2] - R[n, k, 1, 1]
                q2 = yn * R[n, k, 2, 2] - R[n, k, 2, 1]
                c0, c1, c2 = cam_pos[n, k, 0], cam_pos[n, k, 1], cam_pos[n, k, 2]
                r1 = p0 * c0 + p1 * c1 + p2 * c2
                r2 = q0 * c0 + q1 * c1 + q2 * c2
                m00 += p0 * p0 + q0 * q0
                m01 += p0 * p1 + q0 * q1
                m02 += p0 * p2 + q0 * q2
                m11 += p1 * p1 + q1 * q1
                m12 += p1 * p2 + q1 * q2
                m22 += p2 * p2 + q2 * q2
                b0 += p0 * r1 + q0 * r2
                b1 += p1 * r1 + q1 * r2
                b2 += p2 * r1 + q2 * r2
            x0, x1, x2, det = _k_solve3(m00, m01, m02, m11, m12, m22, b0, b1, b2)
            tr3 = (m00 + m11 + m22) / 3.0
            cond = det / max(tr3 * tr3 * tr3, 1e-300)
            good = (cnt >= 2 and cond > min_cond and np.isfinite(x0) and np.isfinite(x1)
                    and np.isfinite(x2))
            valid[n, j] = good
            out[n, j, 0] = x0 if good else np.nan
            out[n, j, 1] = x1 if good else np.nan
            out[n, j, 2] = x2 if good else np.nan


def _c(a):
    return np.ascontiguousarray(a, dtype=np.float64)


@njit(cache=True)
def _k_normals(rng, size):
    # numba's Generator.standard_normal ports numpy's ziggurat and consumes the same bit
    # stream, so this returns exactly rng.standard_normal(size), about 3x faster.
    return rng.standard_normal(size)


# --------------------------------------------------------------------------------------
# Draws from an SFC64 Generator inside the kernels
# --------------------------------------------------------------------------------------
# numba's Generator support calls the bit generator through a function pointer for every
# number (~10 ns a normal here), which made the draws a quarter of an environment step.
# When the Generator's bit generator is numpy's SFC64 (the environment's noise Generator
# is one), the kernels instead advance a copy of its 4-word state with SFC64's own step
# function and turn the words into normals with numpy's ziggurat (numpy's tables, as
# ported by numba), inlined into the loops; the wrappers then store the state back. So the
# numbers *are* that Generator's ``standard_normal()`` / ``random()`` stream, bit for bit
# (tests/test_mocap.py compares them with numpy's), only drawn ~4x faster. Any other
# bit generator takes numba's generic path (the same numbers as numpy, slower).
# Why hand-written: SFC64's step is four lines (numpy/random/src/sfc64/sfc64.h) and no
# library exposes an inlinable, state-in-registers version of a numpy bit generator.
# Draw sources of the kernels: the noise arrays, a numba Generator, an SFC64 state.
_SRC_ARRAYS, _SRC_GENERATOR, _SRC_SFC64 = 0, 1, 2
if HAVE_NUMBA:
    from numba.np.random._constants import fi_double as _ZIG_F
    from numba.np.random._constants import ki_double as _ZIG_K_U64
    from numba.np.random._constants import wi_double as _ZIG_W
    from numba.np.random._constants import ziggurat_nor_inv_r as _ZIG_INV_R
    from numba.np.random._constants import ziggurat_nor_r as _ZIG_R

    _ZIG_K = _ZIG_K_U64.astype(np.int64)  # all < 2**52
    # Indexed by the word's low 9 bits (the ziggurat's 8-bit layer index, then its sign
    # bit): +-w[idx] and k[idx], so the sign costs no instruction (see _zig_first).
    _ZIG_WS = np.concatenate([_ZIG_W, -_ZIG_W])
    _ZIG_KS = np.concatenate([_ZIG_K, _ZIG_K])
    _U11, _U9, _U3, _U24, _U40, _U1 = (np.uint64(x) for x in (11, 9, 3, 24, 40, 1))
    _U0x1FF, _MANT = np.uint64(0x1FF), np.uint64(0x000FFFFFFFFFFFFF)
    _INV_2_53 = 1.0 / 9007199254740992.0


@njit(cache=True, inline="always")
def _sfc_step(a, b, c, w):
    """numpy's sfc64_next on the state (a, b, c, counter w): (output, new state)."""
    tmp = a + b + w
    return tmp, b ^ (b >> _U11), c + (c << _U3), ((c << _U24) | (c >> _U40)) + tmp, w + _U1


@njit(cache=True, inline="always")
def _sfc_next(st):
    """One SFC64 word from the state array st (uint64[4]: a, b, c, counter), in place."""
    r, st[0], st[1], st[2], st[3] = _sfc_step(st[0], st[1], st[2], st[3])
    return r


@njit(cache=True, inline="always")
def _sfc_double(st):
    """numpy's next_double: the top 53 bits of a word, in [0, 1)."""
    return np.float64(np.int64(_sfc_next(st) >> _U11)) * _INV_2_53


@njit(cache=True, inline="always")
def _zig_first(r):
    """The ziggurat's first try on word r: (x, accepted, idx, rabs).

    numpy's random_standard_normal, written for speed with the same numbers: the mantissa
    bits fit an int64 (signed conversion and compare are cheaper than unsigned ones), and
    the layer index and the sign bit (bits 0-7 and 8) index one 512-entry table of +-w, so
    the sign is neither a branch (it would mispredict every other draw) nor arithmetic:
    rabs x (-w) is exactly -(rabs x w), -0.0 included (~20 % fewer cycles per normal than
    the multiplication by +-1 it replaces; measured with _k_sfc_fill)."""
    i9 = np.intp(r & _U0x1FF)
    rabs = np.int64((r >> _U9) & _MANT)
    return np.float64(rabs) * _ZIG_WS[i9], rabs < _ZIG_KS[i9], i9 & 0xFF, rabs


@njit(cache=True)
def _zig_rest(st, x, idx, rabs):
    """The rest of numpy's ziggurat loop after a rejected first try (~1 % of the draws)."""
    while True:
        if idx == 0:  # the tail beyond r
            while True:
                xx = -_ZIG_INV_R * np.log1p(-_sfc_double(st))
                yy = -np.log1p(-_sfc_double(st))
                if yy + yy > xx * xx:
                    if (rabs >> 8) & 1:
                        return -(_ZIG_R + xx)
                    return _ZIG_R + xx
        elif ((_ZIG_F[idx - 1] - _ZIG_F[idx]) * _sfc_double(st) + _ZIG_F[idx]
              < np.exp(-0.5 * x * x)):
            return x
        x, ok, idx, rabs = _zig_first(_sfc_next(st))
        if ok:
            return x


@njit(cache=True, inline="always")
def _sfc_normals(st, out, start, count):
    """out[start:start + count] = standard normals from the SFC64 state st (in place):
    numpy's Generator(SFC64).standard_normal() stream.

    The state lives in registers for the loop (kept in the array, every store to ``out``
    would force a reload on the draws' dependency chain)."""
    a, b, c, w = st[0], st[1], st[2], st[3]
    for i in range(start, start + count):
        r, a, b, c, w = _sfc_step(a, b, c, w)
        x, ok, idx, rabs = _zig_first(r)
        if not ok:
            st[0], st[1], st[2], st[3] = a, b, c, w
            x = _zig_rest(st, x, idx, rabs)
            a, b, c, w = st[0], st[1], st[2], st[3]
        out[i] = x
    st[0], st[1], st[2], st[3] = a, b, c, w


@njit(cache=True, inline="always")
def _sfc_uniforms(st, out, start, count):
    """out[start:start + count] = uniforms in [0, 1) from st: numpy's random() stream."""
    a, b, c, w = st[0], st[1], st[2], st[3]
    for i in range(start, start + count):
        r, a, b, c, w = _sfc_step(a, b, c, w)
        out[i] = np.float64(np.int64(r >> _U11)) * _INV_2_53
    st[0], st[1], st[2], st[3] = a, b, c, w


@njit(cache=True, inline="always")
def _fill_normals(src, rng, st, out, start, count):
    """out[start:start + count] = standard normals, drawn in order from the source."""
    if src != _SRC_SFC64:
        for i in range(start, start + count):
            out[i] = rng.standard_normal()
        return
    _sfc_normals(st, out, start, count)


@njit(cache=True, inline="always")
def _fill_uniforms(src, rng, st, out, start, count):
    """out[start:start + count] = uniforms in [0, 1) (numpy's random()), in order."""
    if src != _SRC_SFC64:
        for i in range(start, start + count):
            out[i] = rng.random()
        return
    _sfc_uniforms(st, out, start, count)


@njit(cache=True)
def _k_sfc_fill(rng, st, out, normal):
    if normal:
        _fill_normals(_SRC_SFC64, rng, st, out, 0, out.size)
    else:
        _fill_uniforms(_SRC_SFC64, rng, st, out, 0, out.size)


# --------------------------------------------------------------------------------------
# Per-view streams of the fused pass (scene_errors, SceneNoise.draw)
# --------------------------------------------------------------------------------------
# Each call draws one 64-bit key from its Generator; view v = n K + k of that call then
# draws from its own SFC64 state: words a, b, c = SplitMix64 (Steele, Lea & Flood 2014:
# the finaliser of key + i gamma, the golden-ratio Weyl sequence) at counters 3 v + 1 ..
# 3 v + 3, counter w = 1, then 12 steps, as numpy seeds an SFC64 (so the stream of a view
# is exactly numpy's Generator(SFC64) with that state: tests/test_mocap.py builds it and
# compares). Why: a view's numbers no longer depend on how many the views before it drew,
# so a view that does not see the person (no detection: no term uses its noise) draws
# nothing. Under random actions most views lose the person after a few seconds; a
# trained policy keeps it in view, so the saving there is smaller (see task/bench.py).
# Why hand-written: SplitMix64 is three lines; numpy's SeedSequence costs microseconds a
# call, far too slow for 8,192 views a step.
_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_MIX1, _MIX2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_U30, _U27, _U31 = np.uint64(30), np.uint64(27), np.uint64(31)
_SRC_KEYED = 3  # (scene_errors / _k_draw_views: per-view streams from a key)


@njit(cache=True, inline="always")
def _splitmix(z):
    """SplitMix64's output function of the Weyl state z."""
    z = (z ^ (z >> _U30)) * _MIX1
    z = (z ^ (z >> _U27)) * _MIX2
    return z ^ (z >> _U31)


@njit(cache=True, inline="always")
def _seed_view(key, v, st):
    """st (uint64[4]) = the SFC64 state of view v under ``key`` (see above)."""
    base = key + np.uint64(3) * np.uint64(v) * _GAMMA
    st[0] = _splitmix(base + _GAMMA)
    st[1] = _splitmix(base + np.uint64(2) * _GAMMA)
    st[2] = _splitmix(base + np.uint64(3) * _GAMMA)
    st[3] = np.uint64(1)
    for _ in range(12):
        _sfc_next(st)


@njit(cache=True)
def _k_view_state(key, v):
    st = np.zeros(4, dtype=np.uint64)
    _seed_view(key, v, st)
    return st


def view_stream_state(key: int, view: int) -> np.ndarray:
    """The SFC64 state (a, b, c, counter) from which view ``view`` of a call keyed ``key``
    draws (tests; numpy's ``SFC64().state`` layout)."""
    return _k_view_state(np.uint64(key), int(view))


def _draw_key(rng: np.random.Generator) -> np.uint64:
    """One call's key: one 64-bit draw from ``rng`` (whatever the data)."""
    return np.uint64(rng.integers(0, 2**64, dtype=np.uint64))


class _DrawSource:
    """How a wrapper hands ``rng`` to a kernel: (src, rng, state); ``done`` stores the
    state back into an SFC64 Generator."""

    def __init__(self, rng):
        self.rng = rng
        self._bg = None
        if rng is None:
            self.src, self.kernel_rng, self.state = _SRC_ARRAYS, _NO_RNG, _NO_STATE
        elif HAVE_NUMBA and isinstance(rng.bit_generator, np.random.SFC64):
            self._bg = rng.bit_generator
            self._full = self._bg.state
            self.src, self.kernel_rng = _SRC_SFC64, _NO_RNG
            self.state = np.array(self._full["state"]["state"], dtype=np.uint64)
        else:
            self.src, self.kernel_rng, self.state = _SRC_GENERATOR, rng, _NO_STATE

    def done(self):
        if self._bg is not None:
            self._full["state"]["state"] = self.state
            self._bg.state = self._full


def _std_normal(rng: np.random.Generator, shape) -> np.ndarray:
    """Exactly rng.standard_normal(shape) (same numbers, same stream position)."""
    size = int(np.prod(shape))
    if HAVE_NUMBA and size > 0 and isinstance(rng, np.random.Generator):
        d = _DrawSource(rng)
        if d.src == _SRC_SFC64:
            out = np.empty(size)
            _k_sfc_fill(_NO_RNG, d.state, out, True)
            d.done()
            return out.reshape(shape)
        return _k_normals(rng, size).reshape(shape)
    return rng.standard_normal(shape)


def detect_2d(cfg: MocapModelConfig, camera: CameraConfig, joints, cam_pos, r_world_cam,
              person_yaw, rng: np.random.Generator):
    """Simulated 2-D joint detections (see the module docstring).

    joints (N, 14, 3); cam_pos (N, K, 3); r_world_cam (N, K, 3, 3); person_yaw (N,).
    Returns uv (N, K, 14, 2) pixels (NaN where not visible) and visible (N, K, 14) bool.
    Draws rng.standard_normal((N, K, 14, 2)) then rng.random((N, K, 14)) (self-occlusion),
    like ``detect_2d_numpy``, whose results it reproduces.
    """
    joints, cam_pos, r, yaw = _check_shapes(joints, cam_pos, r_world_cam, person_yaw)
    n, k = cam_pos.shape[:2]
    noise = _std_normal(rng, (n, k, NUM_JOINTS, 2))
    u01 = rng.random((n, k, NUM_JOINTS))
    uv = np.empty((n, k, NUM_JOINTS, 2))
    vis = np.empty((n, k, NUM_JOINTS), dtype=bool)
    _k_detect(_params(cfg, camera), _c(joints), _c(cam_pos), _c(r), _c(yaw), noise, u01, uv, vis)
    return uv, vis


def triangulate(camera: CameraConfig, uv, visible, cam_pos, r_world_cam,
                min_conditioning: float = 1e-9):
    """Least-squares DLT triangulation (Prince eq. 14.42) of every joint from K views.

    Same contract and results as ``triangulate_numpy`` (which documents the equations):
    uv (N, K, J, 2); visible (N, K, J); cam_pos (N, K, 3); r_world_cam (N, K, 3, 3).
    Returns est (N, J, 3) (NaN where invalid) and valid (N, J) (>= 2 views that see the
    joint with finite pixels, and a well-conditioned system).
    """
    uv = _c(uv)
    vis = np.ascontiguousarray(visible, dtype=bool)
    n, k, j = vis.shape
    if uv.shape != (n, k, j, 2):
        raise ValueError(f"uv must be {(n, k, j, 2)}, got {uv.shape}")
    cam_pos, r = _c(cam_pos), _c(r_world_cam)
    if cam_pos.shape != (n, k, 3) or r.shape != (n, k, 3, 3):
        raise ValueError("cam_pos must be (N, K, 3) and r_world_cam (N, K, 3, 3)")
    out = np.empty((n, j, 3))
    valid = np.empty((n, j), dtype=bool)
    _k_triangulate(uv, vis, cam_pos, r, float(camera.fx_px), float(camera.fy_px),
                   float(camera.cx_px), float(camera.cy_px), float(min_conditioning), out, valid)
    return out, valid


def _single_view_fast(cfg, camera, joints, cam_pos, r_world_cam, person_yaw, rng):
    joints, cam_pos, r, yaw = _check_shapes(joints, cam_pos, r_world_cam, person_yaw)
    n, k = cam_pos.shape[:2]
    z_root = _std_normal(rng, (n, k, 3))
    z_art = _std_normal(rng, (n, k, NUM_JOINTS, 3))
    est = np.empty((n, k, NUM_JOINTS, 3))
    valid = np.empty((n, k, NUM_JOINTS), dtype=bool)
    sp = np.empty((n, k, NUM_JOINTS))
    sq = np.empty((n, k, NUM_JOINTS))
    ray = np.empty((n, k, 3))
    _k_single(_params(cfg, camera), _c(joints), _c(cam_pos), _c(r), _c(yaw), z_root, z_art,
              est, valid, sp, sq, ray)
    return est, valid, sp, sq, ray


def single_view_estimate(cfg: MocapModelConfig, camera: CameraConfig, joints, cam_pos,
                         r_world_cam, person_yaw, rng: np.random.Generator):
    """Monocular 3-D estimate from each view: est (N, K, 14, 3), valid (N, K, 14).

    Same draws and results as ``single_view_numpy``."""
    est, valid, *_ = _single_view_fast(cfg, camera, joints, cam_pos, r_world_cam, person_yaw,
                                       rng)
    return est, valid


def fuse_estimates(est, valid, sigma_perp, sigma_par, ray):
    """Precision-weighted fusion over views (see ``fuse_estimates_numpy``)."""
    valid = np.ascontiguousarray(valid, dtype=bool)
    n, _, j = valid.shape
    out = np.empty((n, j, 3))
    ok = np.empty((n, j), dtype=bool)
    _k_fuse(_c(est), valid, _c(sigma_perp), _c(sigma_par), _c(ray), out, ok)
    return out, ok


def multiview_estimate(cfg: MocapModelConfig, camera: CameraConfig, joints, cam_pos,
                       r_world_cam, person_yaw, rng: np.random.Generator):
    """Multi-view (Multiview HMR-like) estimate: est (N, 14, 3), valid (N, 14).

    "fusion": precision-weighted fusion of the single-view estimates. "triangulate":
    DLT of the model's 2-D detections where >= 2 views see a joint, else the fusion.
    Draws the single-view model's numbers, then (triangulate mode) detect_2d's.
    """
    est, valid, sp, sq, ray = _single_view_fast(cfg, camera, joints, cam_pos, r_world_cam,
                                                person_yaw, rng)
    fused, ok = fuse_estimates(est, valid, sp, sq, ray)
    if cfg.multiview_mode == "fusion":
        return fused, ok
    uv, vis = detect_2d(cfg, camera, joints, cam_pos, r_world_cam, person_yaw, rng)
    tri, tok = triangulate(camera, uv, vis, cam_pos, r_world_cam, cfg.tri_min_conditioning)
    out = np.where(tok[..., None], tri, fused)
    return out, tok | ok


def multiview_numpy(cfg: MocapModelConfig, camera: CameraConfig, joints, cam_pos,
                    r_world_cam, person_yaw, rng: np.random.Generator):
    """Plain numpy reference of ``multiview_estimate`` (same draws, same results)."""
    est, valid, sp, sq, ray = single_view_numpy(cfg, camera, joints, cam_pos, r_world_cam,
                                                person_yaw, rng)
    fused, ok = fuse_estimates_numpy(est, valid, sp, sq, ray)
    if cfg.multiview_mode == "fusion":
        return fused, ok
    uv, vis = detect_2d_numpy(cfg, camera, joints, cam_pos, r_world_cam, person_yaw, rng)
    tri, tok = triangulate_numpy(camera, uv, vis, cam_pos, r_world_cam,
                                 cfg.tri_min_conditioning)
    out = np.where(tok[..., None], tri, fused)
    return out, tok | ok


# Phase 2 of _k_scene_errors: per scene, each joint's normal equations summed over the
# views (in view order, as _k_triangulate and _k_fuse sum them), solved, and the error.
# The joints are the inner loop and every branch a select (a view that does not have the
# joint adds 0.0), so that LLVM vectorises it (4 joints a ymm register). For two views
# (the common team) sums, solve and error are one loop that stores only the errors: with
# the sums stored per joint and view, the compiler cannot rule out that those stores
# alias the inputs and leaves the loop scalar.
@njit(cache=True, fastmath={"contract", "arcp"}, inline="always")
def _dlt_rows(xn, yn, R, n, k):
    """The two DLT rows a1 = x' omega_3 - omega_1, a2 = y' omega_3 - omega_2 of view k
    (Prince eq. 14.42) and their right-hand sides a . c."""
    p0 = xn * R[n, k, 0, 2] - R[n, k, 0, 0]
    p1 = xn * R[n, k, 1, 2] - R[n, k, 1, 0]
    p2 = xn * R[n, k, 2, 2] - R[n, k, 2, 0]
    q0 = yn * R[n, k, 0, 2] - R[n, k, 0, 1]
    q1 = yn * R[n, k, 1, 2] - R[n, k, 1, 1]
    q2 = yn * R[n, k, 2, 2] - R[n, k, 2, 1]
    return p0, p1, p2, q0, q1, q2


@njit(cache=True, fastmath={"contract", "arcp"}, inline="always")
def _solve_error(m00, m01, m02, m11, m12, m22, b0, b1, b2, tj, j):
    """(|x - truth_j|, det, conditioning) for x the solution of the symmetric system
    (_k_solve3's cofactors; det 0 gives a non-finite x, which the callers test)."""
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    det = m00 * c00 + m01 * c01 + m02 * c02
    inv = 1.0 / det
    x0 = (c00 * b0 + c01 * b1 + c02 * b2) * inv
    x1 = (c01 * b0 + c11 * b1 + c12 * b2) * inv
    x2 = (c02 * b0 + c12 * b1 + c22 * b2) * inv
    tr3 = (m00 + m11 + m22) / 3.0
    cond = det / max(tr3 * tr3 * tr3, 1e-300)
    dx = x0 - tj[0, j]
    dy = x1 - tj[1, j]
    dz = x2 - tj[2, j]
    return math.sqrt(dx * dx + dy * dy + dz * dz), det, cond


@njit(cache=True, fastmath={"contract", "arcp"}, inline="always")
def _tri_errors2(t_ok, t_xy, R, cam_pos, n, njp, tj, min_cond, missing, err):
    """err[j]: joint j's DLT triangulation error from two views (or ``missing``: not in
    both, conditioning not above ``min_cond``, or not finite), as _k_triangulate."""
    # (the rotations and positions in locals: the compiler cannot hoist loads that the
    # stores to err might alias, and calls inside this loop kept it scalar, measured)
    a00, a01, a02 = R[n, 0, 0, 0], R[n, 0, 0, 1], R[n, 0, 0, 2]
    a10, a11, a12 = R[n, 0, 1, 0], R[n, 0, 1, 1], R[n, 0, 1, 2]
    a20, a21, a22 = R[n, 0, 2, 0], R[n, 0, 2, 1], R[n, 0, 2, 2]
    g00, g01, g02 = R[n, 1, 0, 0], R[n, 1, 0, 1], R[n, 1, 0, 2]
    g10, g11, g12 = R[n, 1, 1, 0], R[n, 1, 1, 1], R[n, 1, 1, 2]
    g20, g21, g22 = R[n, 1, 2, 0], R[n, 1, 2, 1], R[n, 1, 2, 2]
    ac0, ac1, ac2 = cam_pos[n, 0, 0], cam_pos[n, 0, 1], cam_pos[n, 0, 2]
    bc0, bc1, bc2 = cam_pos[n, 1, 0], cam_pos[n, 1, 1], cam_pos[n, 1, 2]
    for j in range(njp):
        oka = t_ok[0, j]
        okb = t_ok[1, j]
        # rows a1 = x' omega_3 - omega_1, a2 = y' omega_3 - omega_2 (eq. 14.42)
        xn, yn = t_xy[0, 0, j], t_xy[1, 0, j]
        p0, p1, p2 = xn * a02 - a00, xn * a12 - a10, xn * a22 - a20
        q0, q1, q2 = yn * a02 - a01, yn * a12 - a11, yn * a22 - a21
        r1 = p0 * ac0 + p1 * ac1 + p2 * ac2
        r2 = q0 * ac0 + q1 * ac1 + q2 * ac2
        m00 = (p0 * p0 + q0 * q0) if oka else 0.0
        m01 = (p0 * p1 + q0 * q1) if oka else 0.0
        m02 = (p0 * p2 + q0 * q2) if oka else 0.0
        m11 = (p1 * p1 + q1 * q1) if oka else 0.0
        m12 = (p1 * p2 + q1 * q2) if oka else 0.0
        m22 = (p2 * p2 + q2 * q2) if oka else 0.0
        b0 = (p0 * r1 + q0 * r2) if oka else 0.0
        b1 = (p1 * r1 + q1 * r2) if oka else 0.0
        b2 = (p2 * r1 + q2 * r2) if oka else 0.0
        xn, yn = t_xy[0, 1, j], t_xy[1, 1, j]
        p0, p1, p2 = xn * g02 - g00, xn * g12 - g10, xn * g22 - g20
        q0, q1, q2 = yn * g02 - g01, yn * g12 - g11, yn * g22 - g21
        r1 = p0 * bc0 + p1 * bc1 + p2 * bc2
        r2 = q0 * bc0 + q1 * bc1 + q2 * bc2
        m00 += (p0 * p0 + q0 * q0) if okb else 0.0
        m01 += (p0 * p1 + q0 * q1) if okb else 0.0
        m02 += (p0 * p2 + q0 * q2) if okb else 0.0
        m11 += (p1 * p1 + q1 * q1) if okb else 0.0
        m12 += (p1 * p2 + q1 * q2) if okb else 0.0
        m22 += (p2 * p2 + q2 * q2) if okb else 0.0
        b0 += (p0 * r1 + q0 * r2) if okb else 0.0
        b1 += (p1 * r1 + q1 * r2) if okb else 0.0
        b2 += (p2 * r1 + q2 * r2) if okb else 0.0
        c00 = m11 * m22 - m12 * m12
        c01 = m02 * m12 - m01 * m22
        c02 = m01 * m12 - m02 * m11
        c11 = m00 * m22 - m02 * m02
        c12 = m01 * m02 - m00 * m12
        c22 = m00 * m11 - m01 * m01
        det = m00 * c00 + m01 * c01 + m02 * c02
        inv = 1.0 / det
        x0 = (c00 * b0 + c01 * b1 + c02 * b2) * inv - tj[0, j]
        x1 = (c01 * b0 + c11 * b1 + c12 * b2) * inv - tj[1, j]
        x2 = (c02 * b0 + c12 * b1 + c22 * b2) * inv - tj[2, j]
        d = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        tr3 = (m00 + m11 + m22) / 3.0
        cond = det / max(tr3 * tr3 * tr3, 1e-300)
        good = oka and okb and cond > min_cond and det != 0.0 and np.isfinite(d)
        err[j] = d if good else missing


@njit(cache=True, fastmath={"contract", "arcp"}, inline="always")
def _fusion_errors2(f_ok, f_x, f_pq, ray, njp, tj, missing, err):
    """err[j]: joint j's multi-view fusion error from two views (_k_fuse's information
    sums; ``missing`` where neither view has the joint or it is not finite). The solve is
    written out as in _tri_errors2 and _solve_error on purpose: with a call to
    _solve_error (inline="always") inside this loop, LLVM left it scalar (measured: no
    ymm instruction), and this loop is the point of the function."""
    ad0, ad1, ad2 = ray[0, 0], ray[0, 1], ray[0, 2]
    bd0, bd1, bd2 = ray[1, 0], ray[1, 1], ray[1, 2]
    for j in range(njp):
        oka = f_ok[0, j]
        okb = f_ok[1, j]
        ip = f_pq[0, 0, j]
        dd = f_pq[1, 0, j] - ip
        x0, x1, x2 = f_x[0, 0, j], f_x[1, 0, j], f_x[2, 0, j]
        dx = ad0 * x0 + ad1 * x1 + ad2 * x2
        m00 = (ip + dd * ad0 * ad0) if oka else 0.0
        m01 = (dd * ad0 * ad1) if oka else 0.0
        m02 = (dd * ad0 * ad2) if oka else 0.0
        m11 = (ip + dd * ad1 * ad1) if oka else 0.0
        m12 = (dd * ad1 * ad2) if oka else 0.0
        m22 = (ip + dd * ad2 * ad2) if oka else 0.0
        b0 = (ip * x0 + dd * dx * ad0) if oka else 0.0
        b1 = (ip * x1 + dd * dx * ad1) if oka else 0.0
        b2 = (ip * x2 + dd * dx * ad2) if oka else 0.0
        ip = f_pq[0, 1, j]
        dd = f_pq[1, 1, j] - ip
        x0, x1, x2 = f_x[0, 1, j], f_x[1, 1, j], f_x[2, 1, j]
        dx = bd0 * x0 + bd1 * x1 + bd2 * x2
        m00 += (ip + dd * bd0 * bd0) if okb else 0.0
        m01 += (dd * bd0 * bd1) if okb else 0.0
        m02 += (dd * bd0 * bd2) if okb else 0.0
        m11 += (ip + dd * bd1 * bd1) if okb else 0.0
        m12 += (dd * bd1 * bd2) if okb else 0.0
        m22 += (ip + dd * bd2 * bd2) if okb else 0.0
        b0 += (ip * x0 + dd * dx * bd0) if okb else 0.0
        b1 += (ip * x1 + dd * dx * bd1) if okb else 0.0
        b2 += (ip * x2 + dd * dx * bd2) if okb else 0.0
        c00 = m11 * m22 - m12 * m12
        c01 = m02 * m12 - m01 * m22
        c02 = m01 * m12 - m02 * m11
        c11 = m00 * m22 - m02 * m02
        c12 = m01 * m02 - m00 * m12
        c22 = m00 * m11 - m01 * m01
        det = m00 * c00 + m01 * c01 + m02 * c02
        inv = 1.0 / det
        x0 = (c00 * b0 + c01 * b1 + c02 * b2) * inv - tj[0, j]
        x1 = (c01 * b0 + c11 * b1 + c12 * b2) * inv - tj[1, j]
        x2 = (c02 * b0 + c12 * b1 + c22 * b2) * inv - tj[2, j]
        d = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        good = (oka or okb) and det != 0.0 and np.isfinite(d)
        err[j] = d if good else missing


@njit(cache=True, fastmath={"contract", "arcp"}, inline="always")
def _tri_sums(t_ok, t_xy, R, cam_pos, n, kk, njp, acc):
    """Any number of views: acc[0:9] = each joint's DLT normal equations (m00 m01 m02 m11
    m12 m22 b0 b1 b2), acc[9] = its view count (scalar code: see above)."""
    for j in range(njp):
        for c in range(10):
            acc[c, j] = 0.0
    for k in range(kk):
        c0, c1, c2 = cam_pos[n, k, 0], cam_pos[n, k, 1], cam_pos[n, k, 2]
        for j in range(njp):
            if not t_ok[k, j]:
                continue
            p0, p1, p2, q0, q1, q2 = _dlt_rows(t_xy[0, k, j], t_xy[1, k, j], R, n, k)
            r1 = p0 * c0 + p1 * c1 + p2 * c2
            r2 = q0 * c0 + q1 * c1 + q2 * c2
            acc[0, j] += p0 * p0 + q0 * q0
            acc[1, j] += p0 * p1 + q0 * q1
            acc[2, j] += p0 * p2 + q0 * q2
            acc[3, j] += p1 * p1 + q1 * q1
            acc[4, j] += p1 * p2 + q1 * q2
            acc[5, j] += p2 * p2 + q2 * q2
            acc[6, j] += p0 * r1 + q0 * r2
            acc[7, j] += p1 * r1 + q1 * r2
            acc[8, j] += p2 * r1 + q2 * r2
            acc[9, j] += 1.0


@njit(cache=True, fastmath={"contract", "arcp"}, inline="always")
def _fusion_sums(f_ok, f_x, f_pq, ray, kk, njp, acc):
    """acc as in _tri_sums for the multi-view fusion (_k_fuse's information sums)."""
    for j in range(njp):
        for c in range(10):
            acc[c, j] = 0.0
    for k in range(kk):
        d0, d1, d2 = ray[k, 0], ray[k, 1], ray[k, 2]
        for j in range(njp):
            if not f_ok[k, j]:
                continue
            ip = f_pq[0, k, j]
            dd = f_pq[1, k, j] - ip
            x0, x1, x2 = f_x[0, k, j], f_x[1, k, j], f_x[2, k, j]
            dx = d0 * x0 + d1 * x1 + d2 * x2
            acc[0, j] += ip + dd * d0 * d0
            acc[1, j] += dd * d0 * d1
            acc[2, j] += dd * d0 * d2
            acc[3, j] += ip + dd * d1 * d1
            acc[4, j] += dd * d1 * d2
            acc[5, j] += ip + dd * d2 * d2
            acc[6, j] += ip * x0 + dd * dx * d0
            acc[7, j] += ip * x1 + dd * dx * d1
            acc[8, j] += ip * x2 + dd * dx * d2
            acc[9, j] += 1.0


@njit(cache=True, fastmath={"contract", "arcp"}, inline="always")
def _solve_errors(acc, tj, njp, min_count, min_cond, missing, err):
    """err[j] from acc (_tri_sums / _fusion_sums): the solution's error, or ``missing``
    where fewer than ``min_count`` views had the joint, the conditioning is not above
    ``min_cond`` or anything is not finite."""
    for j in range(njp):
        d, det, cond = _solve_error(acc[0, j], acc[1, j], acc[2, j], acc[3, j], acc[4, j],
                                    acc[5, j], acc[6, j], acc[7, j], acc[8, j], tj, j)
        good = (acc[9, j] >= min_count and cond > min_cond and det != 0.0
                and np.isfinite(d))
        err[j] = d if good else missing


# --------------------------------------------------------------------------------------
# Fused errors for the environment: every piece the rewards need, in one pass
# --------------------------------------------------------------------------------------
# The environment needs only the per-view or per-scene errors (d_J, d_W), never the
# estimates. ``scene_errors`` computes each view's geometry once (the separate functions
# above recompute it per call) and shares it between the single-view term, the 2-D
# detector + DLT triangulation and the multi-view fusion; per scene it then sums each
# joint's 3 x 3 normal equations over the views in registers, so no (N, K, 14, .) array
# is written. The formulas are those of detect_2d / triangulate / single_view_estimate /
# fuse_estimates / joint_error (divisions by constants as multiplications, the fusion's
# precisions without square roots: equal to rounding).
#
# Noise: the separate functions draw each array over all views at once; here the draws
# are made view by view inside the kernel, so that no multi-megabyte noise arrays are
# written and read back each step (~1 ms a step at 4096 x 2). A call takes one 64-bit
# key from its Generator; each view then draws from its own stream (_seed_view), and only
# if the detector finds the person in it (no term reads an undetected view's noise). Per
# view (n, k), in order: single-view (root 3, then 14 x 3 articulation), detector (14 x 2
# pixel normals, then 14 uniforms), multi-view (root 3, then 14 x 3). ``SceneNoise.draw``
# draws the same numbers into arrays (for every view), which ``scene_errors`` also
# accepts and ``scene_errors_reference`` replays through the separate functions:
# tests/test_mocap.py checks all three agree.
# error_model="numpy": a float division by zero gives inf / NaN instead of raising, so
# no check and branch at every division (the divisors here are guarded or nonzero).
@njit(cache=True, fastmath={"contract", "arcp"}, error_model="numpy")
def _k_scene_errors(P, joints, cam_pos, R, yaw, w, missing, min_cond, do_sv, do_tri, do_mv,
                    src, key, st, sv_root, sv_art, det_noise, det_u01, mv_root, mv_art,
                    sv_j, sv_w, tri_j, mv_j, mv_w, do_view, vw_dpx, vw_fully, vw_partly):
    nn, kk = cam_pos.shape[0], cam_pos.shape[1]
    nj = joints.shape[1]
    # a detected view's noise: drawn here from its own stream (src _SRC_KEYED: ``key``; st
    # the uint64[4] scratch state) or copied from the arrays (src _SRC_ARRAYS)
    inline = src != _SRC_ARRAYS
    # flat: root (3) then articulation (J x 3) / the pixel normals (J x 2) / uniforms (J)
    s_nz = np.empty(3 + 3 * nj)
    d_nz = np.empty(2 * nj)
    d_u = np.empty(nj)
    m_nz = np.empty(3 + 3 * nj)
    uv = np.empty((nj, 2))
    z = np.empty(nj)
    inimg = np.empty(nj, dtype=np.bool_)
    phide = np.empty(nj)
    occl = np.empty(nj)
    # Per scene, phase 1 (view by view) leaves each view's per-joint terms here, (view,
    # joint) with the joints padded to njp (a multiple of the 4-double SIMD width; the pad
    # joints are never "ok"); phase 2 sums them over the views in view order (as
    # _k_triangulate and _k_fuse do) with the joints in the inner loop, branch-free
    # (a term that is not ok adds 0.0), so that loop and the 3 x 3 solves vectorise.
    njp = (nj + 3) // 4 * 4
    t_ok = np.zeros((kk, njp), dtype=np.bool_)  # the detector sees the joint (finite pixels)
    t_xy = np.zeros((2, kk, njp))  # normalised image coordinates x', y'
    f_ok = np.zeros((kk, njp), dtype=np.bool_)  # the single-view estimate has the joint
    f_x = np.zeros((3, kk, njp))  # that estimate
    f_pq = np.zeros((2, kk, njp))  # its precisions across / along the ray
    ray = np.zeros((kk, 3))
    # phase 2's sums (normal equations, counts), errors and the scene's joints, padded
    acc = np.zeros((10, njp))
    err = np.zeros(njp)
    tj = np.zeros((3, njp))
    wsum = 0.0
    for j in range(nj):
        wsum += w[j]
    ifx, ify, cx, cy = 1.0 / P[_FX], 1.0 / P[_FY], P[_CX], P[_CY]
    pxo, svo = P[_PXO], P[_SVO]
    for n in range(nn):
        body_m = _k_body_m(joints, n, P[_PAD])
        cyaw = np.cos(yaw[n])
        syaw = np.sin(yaw[n])
        det_any = False  # a view of this scene detects the person
        for k in range(kk):
            det, height, trunc, cos_v, sin_v, rng_m, rx, ry, rz, n_view, d_pxv = _k_view(
                P, joints, n, cam_pos, R, k, cyaw, syaw, body_m, uv, z, inimg, phide, occl,
                False)
            # Only a detected view's noise is used (every term below reads it behind
            # ``inimg[j] and det``), so only a detected view draws (see _seed_view).
            if det and inline and (do_sv or do_tri or do_mv):
                _seed_view(key, n * kk + k, st)
                if do_sv:
                    _sfc_normals(st, s_nz, 0, 3 + 3 * nj)
                if do_tri:
                    _sfc_normals(st, d_nz, 0, 2 * nj)
                    _sfc_uniforms(st, d_u, 0, nj)
                if do_mv:
                    _sfc_normals(st, m_nz, 0, 3 + 3 * nj)
            elif det:
                if do_sv:
                    for c in range(3):
                        s_nz[c] = sv_root[n, k, c]
                    for j in range(nj):
                        for c in range(3):
                            s_nz[3 + 3 * j + c] = sv_art[n, k, j, c]
                if do_tri:
                    for j in range(nj):
                        d_nz[2 * j] = det_noise[n, k, j, 0]
                        d_nz[2 * j + 1] = det_noise[n, k, j, 1]
                        d_u[j] = det_u01[n, k, j]
                if do_mv:
                    for c in range(3):
                        m_nz[c] = mv_root[n, k, c]
                    for j in range(nj):
                        for c in range(3):
                            m_nz[3 + 3 * j + c] = mv_art[n, k, j, c]
            if do_view:  # kernels.view's projection outputs (the environment skips its own)
                vw_dpx[n, k] = d_pxv
                vw_fully[n, k] = n_view == nj
                vw_partly[n, k] = n_view > 0
            ray[k, 0] = rx
            ray[k, 1] = ry
            ray[k, 2] = rz
            det_any = det_any or det
            if not det and not do_sv:
                # no term has this view's joints (the same flags as the loops below give)
                for j in range(nj):
                    t_ok[k, j] = False
                    f_ok[k, j] = False
                continue
            base = _k_sigma_base(P, height, trunc, cos_v)
            if do_tri:
                # detect_2d's pixels, then _k_triangulate's normalised coordinates.
                # every joint, branch-free (bitwise ands of the flags: the loop
                # vectorises); phase 2 reads only the joints that are ok
                for j in range(nj):
                    sig = base * (1.0 + pxo * occl[j])
                    u = uv[j, 0] + sig * d_nz[2 * j]
                    v = uv[j, 1] + sig * d_nz[2 * j + 1]
                    t_xy[0, k, j] = (u - cx) * ifx
                    t_xy[1, k, j] = (v - cy) * ify
                    t_ok[k, j] = (inimg[j] & det & (not (d_u[j] < phide[j]))
                                  & np.isfinite(u) & np.isfinite(v))
            if not (do_sv or do_mv):
                continue
            # _k_single's error model for this view.
            sig_px0 = base * (1.0 + pxo * occl[0])
            trunc_f = 1.0 + P[_SVT] * trunc
            small_f = 1.0 + (P[_PXS] / max(height, 1e-6)) ** 2
            sig_depth = P[_SVD] * rng_m * trunc_f * small_f
            sig_lat = sig_px0 * rng_m / P[_FX]
            art0 = (P[_SVA] * trunc_f * (1.0 + P[_SVS] * sin_v * sin_v)
                    * (1.0 + P[_SVB] * 0.5 * (1.0 - cos_v)))
            if do_sv:
                z0, z1, z2 = s_nz[0], s_nz[1], s_nz[2]
                zp = z0 * rx + z1 * ry + z2 * rz
                e0 = sig_lat * (z0 - zp * rx) + (sig_depth * zp) * rx
                e1 = sig_lat * (z1 - zp * ry) + (sig_depth * zp) * ry
                e2 = sig_lat * (z2 - zp * rz) + (sig_depth * zp) * rz
                s = 0.0
                sw = 0.0
                for j in range(nj):
                    e = missing
                    if inimg[j] and det:
                        art = art0 * (1.0 + svo * occl[j])
                        dx = (joints[n, j, 0] + e0 + art * s_nz[3 + 3 * j]) - joints[n, j, 0]
                        dy = (joints[n, j, 1] + e1 + art * s_nz[4 + 3 * j]) - joints[n, j, 1]
                        dz = (joints[n, j, 2] + e2 + art * s_nz[5 + 3 * j]) - joints[n, j, 2]
                        d = math.sqrt(dx * dx + dy * dy + dz * dz)
                        if np.isfinite(d):
                            e = d
                    s += e
                    sw += e * w[j]
                sv_j[n, k] = s / nj
                sv_w[n, k] = sw / wsum
            if do_mv:
                z0, z1, z2 = m_nz[0], m_nz[1], m_nz[2]
                zp = z0 * rx + z1 * ry + z2 * rz
                e0 = sig_lat * (z0 - zp * rx) + (sig_depth * zp) * rx
                e1 = sig_lat * (z1 - zp * ry) + (sig_depth * zp) * ry
                e2 = sig_lat * (z2 - zp * rz) + (sig_depth * zp) * rz
                for j in range(nj):
                    f_ok[k, j] = inimg[j] and det
                # every joint, branch-free (so that the loop vectorises): phase 2 reads
                # only the joints that are ok
                for j in range(nj):
                    art = art0 * (1.0 + svo * occl[j])
                    f_x[0, k, j] = joints[n, j, 0] + e0 + art * m_nz[3 + 3 * j]
                    f_x[1, k, j] = joints[n, j, 1] + e1 + art * m_nz[4 + 3 * j]
                    f_x[2, k, j] = joints[n, j, 2] + e2 + art * m_nz[5 + 3 * j]
                    # _k_fuse's precisions ip = 1 / max(sp, 1e-9)^2, iq likewise with sq,
                    # without the square roots and with one division for both (equal to
                    # rounding).
                    vp = max(art * art + sig_lat * sig_lat, 1e-18)
                    vq = max(art * art + sig_depth * sig_depth, 1e-18)
                    ipq = 1.0 / (vp * vq)
                    f_pq[0, k, j] = vq * ipq
                    f_pq[1, k, j] = vp * ipq
        if det_any and (do_tri or do_mv):
            for j in range(nj):
                tj[0, j] = joints[n, j, 0]
                tj[1, j] = joints[n, j, 1]
                tj[2, j] = joints[n, j, 2]
        if not det_any:  # no view detects the person: every joint missing, nothing to solve
            for j in range(nj):
                err[j] = missing
        if do_tri:
            if det_any and kk == 2:
                _tri_errors2(t_ok, t_xy, R, cam_pos, n, njp, tj, min_cond, missing, err)
            elif det_any:
                _tri_sums(t_ok, t_xy, R, cam_pos, n, kk, njp, acc)
                _solve_errors(acc, tj, njp, 2.0, min_cond, missing, err)
            s = 0.0
            for j in range(nj):
                s += err[j]
            tri_j[n] = s / nj
        if do_mv:
            if det_any and kk == 2:
                _fusion_errors2(f_ok, f_x, f_pq, ray, njp, tj, missing, err)
            elif det_any:
                _fusion_sums(f_ok, f_x, f_pq, ray, kk, njp, acc)
                _solve_errors(acc, tj, njp, 1.0, -np.inf, missing, err)
            s = 0.0
            sw = 0.0
            for j in range(nj):
                s += err[j]
                sw += err[j] * w[j]
            mv_j[n] = s / nj
            mv_w[n] = sw / wsum


@njit(cache=True)
def _k_draw_views(key, st, do_sv, do_tri, do_mv, sv_root, sv_art, det_noise, det_u01, mv_root,
                  mv_art):
    # every view's numbers, from its own stream in _k_scene_errors' order, into the
    # (C-contiguous) arrays
    nj = sv_art.shape[2]
    sv_r, sv_a = sv_root.reshape(-1), sv_art.reshape(-1)
    mv_r, mv_a = mv_root.reshape(-1), mv_art.reshape(-1)
    d_n, d_u = det_noise.reshape(-1), det_u01.reshape(-1)
    for v in range(mv_root.shape[0] * mv_root.shape[1]):
        _seed_view(key, v, st)
        if do_sv:
            _sfc_normals(st, sv_r, 3 * v, 3)
            _sfc_normals(st, sv_a, 3 * nj * v, 3 * nj)
        if do_tri:
            _sfc_normals(st, d_n, 2 * nj * v, 2 * nj)
            _sfc_uniforms(st, d_u, nj * v, nj)
        if do_mv:
            _sfc_normals(st, mv_r, 3 * v, 3)
            _sfc_normals(st, mv_a, 3 * nj * v, 3 * nj)


class SceneNoise:
    """The numbers ``scene_errors`` draws from its rng, as arrays (tests, numpy path).

    ``draw`` takes one key from ``rng`` (as ``scene_errors`` does) and fills the arrays of
    the requested pieces for every view v = n K + k from that view's own stream
    (``view_stream_state(key, v)``; see _seed_view), in the order of ``scene_errors``:
    single-view (sv_root[n, k] (3,), then sv_art[n, k] (14, 3)), detector (det_noise[n, k]
    (14, 2), then det_u01[n, k] (14,) uniforms), multi-view (mv_root[n, k], mv_art[n, k]).
    ``scene_errors`` draws only a detected view's numbers (no other view uses them), the
    same numbers as here. ``replay`` hands the arrays to
    the separate functions (single_view_*, detect_2d_*, multiview_* in fusion mode) as
    the draws they make, in their order.
    """

    def __init__(self, num_scenes: int, num_views: int):
        n, k, j = num_scenes, num_views, NUM_JOINTS
        self.sv_root = np.zeros((n, k, 3))
        self.sv_art = np.zeros((n, k, j, 3))
        self.det_noise = np.zeros((n, k, j, 2))
        self.det_u01 = np.zeros((n, k, j))
        self.mv_root = np.zeros((n, k, 3))
        self.mv_art = np.zeros((n, k, j, 3))

    def draw(self, rng: np.random.Generator, single: bool, tri: bool, multi: bool) -> None:
        if not HAVE_NUMBA:  # pragma: no cover - numba is a dependency
            raise RuntimeError("SceneNoise.draw needs numba")
        _k_draw_views(_draw_key(rng), np.zeros(4, dtype=np.uint64), bool(single), bool(tri),
                      bool(multi), self.sv_root, self.sv_art, self.det_noise, self.det_u01,
                      self.mv_root, self.mv_art)

    def replay(self, single: bool, tri: bool, multi: bool) -> _Replay:
        """A stand-in Generator: each draw returns (a copy of) the next array."""
        q = []
        if single:
            q += [self.sv_root, self.sv_art]
        if tri:
            q += [self.det_noise, self.det_u01]
        if multi:
            q += [self.mv_root, self.mv_art]
        return _Replay(q)


class _Replay:
    def __init__(self, arrays):
        self._q = list(arrays)

    def _next(self, shape):
        a = self._q.pop(0)
        if a.shape != tuple(np.atleast_1d(shape)):
            raise ValueError(f"replay: the next array is {a.shape}, asked for {shape}")
        return a.copy()

    standard_normal = _next
    random = _next


def scene_errors(cfg: MocapModelConfig, camera: CameraConfig, joints, cam_pos, r_world_cam,
                 person_yaw, single: bool, tri: bool, multi: bool,
                 rng: np.random.Generator | None = None, noise: SceneNoise | None = None,
                 weights=None, out: dict | None = None, view=None) -> dict:
    """MoCap errors of one step, in one pass over the views (see the comment above).

    ``single``: per-view single-view errors "sv_dj", "sv_dw" (N, K) (d_J, d_W of
    ``single_view_estimate``); ``tri``: "tri_dj" (N,) (d_J of ``triangulate`` of
    ``detect_2d``); ``multi``: "mv_dj", "mv_dw" (N,) (of ``multiview_estimate``, fusion
    mode only: the caller uses the separate functions for "triangulate" mode). The noise
    comes from ``rng`` (one 64-bit key a call, whatever the data; each detected view then
    draws from its own stream, see SceneNoise) or from ``noise`` (``SceneNoise.draw``
    gives the same numbers): exactly one of the two. d_W uses ``weights`` (default
    JOINT_WEIGHTS). ``out``: the dict of an earlier call with the same N, K, written into
    again (no allocations); keys of pieces not requested are left as they were.
    ``view``: (d_px, fully, partly), (N, K) float64 / bool / bool arrays filled in place
    with the centering quantities of ``aircap.task.kernels.view`` from this pass's
    projection (the environment then runs that kernel with ``project=False``).
    """
    if multi and cfg.multiview_mode != "fusion":
        raise ValueError("scene_errors: multi-view needs multiview_mode 'fusion'")
    joints, cam_pos, r, yaw = _check_shapes(joints, cam_pos, r_world_cam, person_yaw)
    n, k = cam_pos.shape[:2]
    if (noise is None) == (rng is None):
        raise ValueError("scene_errors: give exactly one of noise and rng")
    if noise is not None and noise.mv_root.shape[:2] != (n, k):
        raise ValueError(f"noise arrays are for {noise.mv_root.shape[:2]}, not {(n, k)}")
    src = _EMPTY_NOISE if noise is None else noise
    w = JOINT_WEIGHTS if weights is None else _check_weights(weights, NUM_JOINTS)
    if out is None or out["sv_dj"].shape != (n, k):
        out = {"sv_dj": np.full((n, k), np.nan), "sv_dw": np.full((n, k), np.nan),
               "tri_dj": np.full(n, np.nan), "mv_dj": np.full(n, np.nan),
               "mv_dw": np.full(n, np.nan)}
    if view is None:
        vw = _NO_VIEW
    else:
        vw = tuple(view)
        for a, dt in zip(vw, (np.float64, np.bool_, np.bool_), strict=True):
            if a.shape != (n, k) or a.dtype != dt or not a.flags.c_contiguous:
                raise ValueError(f"scene_errors: view arrays must be C-contiguous ({n}, {k}) "
                                 "float64, bool, bool")
    if noise is None:
        src_kind, key = _SRC_KEYED, _draw_key(rng)
    else:
        src_kind, key = _SRC_ARRAYS, np.uint64(0)
    _k_scene_errors(_params(cfg, camera), _c(joints), _c(cam_pos), _c(r), _c(yaw), _c(w),
                    MISSING_JOINT_ERROR_M, float(cfg.tri_min_conditioning), bool(single),
                    bool(tri), bool(multi), src_kind, key, np.zeros(4, dtype=np.uint64),
                    src.sv_root, src.sv_art, src.det_noise, src.det_u01, src.mv_root,
                    src.mv_art, out["sv_dj"], out["sv_dw"], out["tri_dj"], out["mv_dj"],
                    out["mv_dw"], view is not None, vw[0], vw[1], vw[2])
    return out


_EMPTY_NOISE = SceneNoise(0, 0)
_NO_RNG = np.random.default_rng(0)  # a placeholder argument: never drawn from
_NO_STATE = np.zeros(4, dtype=np.uint64)  # likewise
_NO_VIEW = (np.zeros((0, 0)), np.zeros((0, 0), dtype=bool), np.zeros((0, 0), dtype=bool))


def scene_errors_reference(cfg: MocapModelConfig, camera: CameraConfig, joints, cam_pos,
                           r_world_cam, person_yaw, noise: SceneNoise, single: bool,
                           tri: bool, multi: bool, weights=None, use_numpy: bool = True) -> dict:
    """``scene_errors`` from the separate functions (the ``*_numpy`` references, or with
    ``use_numpy=False`` the numba pieces) fed with ``noise`` through ``SceneNoise.replay``.

    Returns only the keys of the requested pieces."""
    if multi and cfg.multiview_mode != "fusion":
        raise ValueError("scene_errors_reference: multi-view needs multiview_mode 'fusion'")
    j, c, r, y = _check_shapes(joints, cam_pos, r_world_cam, person_yaw)
    w = JOINT_WEIGHTS if weights is None else weights
    sv = single_view_numpy if use_numpy else single_view_estimate
    det = detect_2d_numpy if use_numpy else detect_2d
    tr = triangulate_numpy if use_numpy else triangulate
    mv = multiview_numpy if use_numpy else multiview_estimate
    rp = noise.replay(single, tri, multi)
    out = {}
    if single:
        est, valid = sv(cfg, camera, j, c, r, y, rp)[:2]
        out["sv_dj"] = joint_error_numpy(est, valid, j)
        out["sv_dw"] = joint_error_numpy(est, valid, j, w)
    if tri:
        uv, vis = det(cfg, camera, j, c, r, y, rp)
        est, valid = tr(camera, uv, vis, c, r, cfg.tri_min_conditioning)
        out["tri_dj"] = joint_error_numpy(est, valid, j)
    if multi:
        est, valid = mv(cfg, camera, j, c, r, y, rp)
        out["mv_dj"] = joint_error_numpy(est, valid, j)
        out["mv_dw"] = joint_error_numpy(est, valid, j, w)
    return out


# --------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------
def joint_errors(est, valid, truth) -> np.ndarray:
    """Per-joint error (..., J) in metres; missing or non-finite joints count 10 m."""
    est = np.asarray(est, dtype=float)
    truth = np.asarray(truth, dtype=float)
    if truth.ndim == est.ndim - 1:
        truth = truth[:, None]  # (N, J, 3) truth for (N, K, J, 3) per-view estimates
    e = np.linalg.norm(est - truth, axis=-1)
    ok = np.asarray(valid, dtype=bool) & np.isfinite(e)
    return np.where(ok, e, MISSING_JOINT_ERROR_M)


def _check_weights(weights, nj):
    w = np.asarray(weights, dtype=float)
    if w.shape != (nj,) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("joint_error: weights must be (14,) finite, >= 0, with a positive sum")
    return w


def joint_error_numpy(est, valid, truth, weights=None) -> np.ndarray:
    """Plain numpy reference of ``joint_error``."""
    e = joint_errors(est, valid, truth)
    if weights is None:
        return e.mean(axis=-1)
    w = _check_weights(weights, e.shape[-1])
    return (e * w).sum(axis=-1) / w.sum()


@njit(cache=True, fastmath=False)
def _k_joint_error(est, valid, truth, w, missing, out):
    nn, kk, nj = valid.shape
    wsum = 0.0
    for j in range(nj):
        wsum += w[j]
    for n in range(nn):
        for k in range(kk):
            acc = 0.0
            for j in range(nj):
                e = missing
                if valid[n, k, j]:
                    d0 = est[n, k, j, 0] - truth[n, j, 0]
                    d1 = est[n, k, j, 1] - truth[n, j, 1]
                    d2 = est[n, k, j, 2] - truth[n, j, 2]
                    d = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
                    if np.isfinite(d):
                        e = d
                acc += w[j] * e
            out[n, k] = acc / wsum


def joint_error(est, valid, truth, weights=None) -> np.ndarray:
    """d_J (weights None: mean joint error) or d_W (weighted mean, sum w_j e_j / sum w_j).

    est (..., 14, 3); valid (..., 14); truth broadcastable to est (an (N, 14, 3) truth
    for (N, K, 14, 3) estimates is broadcast over K). Returns (...) metres; a missing or
    non-finite joint counts MISSING_JOINT_ERROR_M (10 m).
    """
    est = np.asarray(est, dtype=float)
    truth = np.asarray(truth, dtype=float)
    valid = np.asarray(valid, dtype=bool)
    nj = est.shape[-2] if est.ndim >= 2 else 0
    w = np.ones(nj) if weights is None else _check_weights(weights, nj)
    fast = HAVE_NUMBA and valid.shape == est.shape[:-1]
    if fast and est.ndim == 3 and truth.shape == est.shape:
        e4, t3, v3 = est[:, None], truth, valid[:, None]
    elif fast and est.ndim == 4 and truth.shape == (est.shape[0],) + est.shape[2:]:
        e4, t3, v3 = est, truth, valid
    else:
        return joint_error_numpy(est, valid, truth, weights)
    out = np.empty(v3.shape[:2])
    _k_joint_error(_c(e4), np.ascontiguousarray(v3), _c(t3), w, MISSING_JOINT_ERROR_M, out)
    return out[:, 0] if est.ndim == 3 else out


# --------------------------------------------------------------------------------------
# The separate pieces as a Protocol (not taken by the environment: see the module docstring)
# --------------------------------------------------------------------------------------
class MocapBackend(Protocol):
    """The separate MoCap pieces as one interface. Nothing in the task model takes one: the
    environment calls :func:`scene_errors` directly, so this is not (yet) a plug-in point."""

    def detect_2d(self, joints, cam_pos, r_world_cam, person_yaw): ...
    def triangulate(self, uv, visible, cam_pos, r_world_cam): ...
    def single_view(self, joints, cam_pos, r_world_cam, person_yaw): ...
    def multi_view(self, joints, cam_pos, r_world_cam, person_yaw): ...


class SimulatedBackend:
    """The model of this module behind the MocapBackend Protocol (owns its rng); used by
    tests only, the environment does not go through it."""

    def __init__(self, cfg: MocapModelConfig, camera: CameraConfig, rng: np.random.Generator):
        self.cfg, self.camera, self.rng = cfg, camera, rng

    def detect_2d(self, joints, cam_pos, r_world_cam, person_yaw):
        return detect_2d(self.cfg, self.camera, joints, cam_pos, r_world_cam, person_yaw,
                         self.rng)

    def single_view(self, joints, cam_pos, r_world_cam, person_yaw):
        return single_view_estimate(self.cfg, self.camera, joints, cam_pos, r_world_cam,
                                    person_yaw, self.rng)

    def multi_view(self, joints, cam_pos, r_world_cam, person_yaw):
        return multiview_estimate(self.cfg, self.camera, joints, cam_pos, r_world_cam,
                                  person_yaw, self.rng)

    def triangulate(self, uv, visible, cam_pos, r_world_cam):
        return triangulate(self.camera, uv, visible, cam_pos, r_world_cam,
                           self.cfg.tri_min_conditioning)


# --------------------------------------------------------------------------------------
# Benchmark (prints figures; no timing assertions anywhere)
# --------------------------------------------------------------------------------------
def benchmark(num_scenes: int = 4096, num_drones: int = 2, reps: int = 20,
              seed: int = 0) -> dict[str, float]:
    """Milliseconds per call (wall and process CPU) of each piece at N x K.

    The geometry is a walking crowd with drones 4-10 m away at 8 m altitude, cameras
    pointed at the person. Returns {name: ms}; ``python -m aircap.task.mocap`` prints it.
    """
    import time

    from aircap.core.camera import FIREFLY
    from aircap.task.person import PersonBatch, PersonConfig

    rng = np.random.default_rng(seed)
    n, k = num_scenes, num_drones
    people = PersonBatch(PersonConfig(), n, rng)
    for _ in range(80):
        people.step(0.1)
    joints = people.joints()
    az = rng.uniform(-np.pi, np.pi, (n, k))
    dist = rng.uniform(4.0, 10.0, (n, k))
    drone = np.stack([dist * np.cos(az), dist * np.sin(az), np.full((n, k), 8.0)], -1)
    drone[..., :2] += people.position[:, None, :2]
    cam_pos, r = FIREFLY.pose_world(drone, az + np.pi)
    cfg = MocapModelConfig()
    rng_sfc = np.random.Generator(np.random.SFC64(seed))  # the environment's (inline draws)
    uv, vis = detect_2d(cfg, FIREFLY, joints, cam_pos, r, people.yaw, rng)
    est, valid = multiview_estimate(cfg, FIREFLY, joints, cam_pos, r, people.yaw, rng)
    cases = {
        "person.step": lambda: people.step(0.1),
        "person.joints": people.joints,
        "detect_2d": lambda: detect_2d(cfg, FIREFLY, joints, cam_pos, r, people.yaw, rng),
        "triangulate": lambda: triangulate(FIREFLY, uv, vis, cam_pos, r),
        "single_view_estimate": lambda: single_view_estimate(cfg, FIREFLY, joints, cam_pos, r,
                                                             people.yaw, rng),
        "multiview_estimate": lambda: multiview_estimate(cfg, FIREFLY, joints, cam_pos, r,
                                                         people.yaw, rng),
        "joint_error(weighted)": lambda: joint_error(est, valid, joints, JOINT_WEIGHTS),
        # what the environment runs per step for its full reward (network 2.3 + DLT term):
        # geometry once, detector + triangulation and fusion errors, noise drawn inside
        "scene_errors(tri+multi)": lambda: scene_errors(cfg, FIREFLY, joints, cam_pos, r,
                                                        people.yaw, False, True, k > 1,
                                                        rng=rng_sfc),
        "detect_2d_numpy (reference)": lambda: detect_2d_numpy(cfg, FIREFLY, joints, cam_pos,
                                                               r, people.yaw, rng),
        "triangulate_numpy (reference)": lambda: triangulate_numpy(FIREFLY, uv, vis, cam_pos, r),
    }
    out: dict[str, float] = {}
    for name, f in cases.items():
        f()  # warm up (numba compile / cache load)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(reps):
            f()
        out[name] = 1e3 * (time.perf_counter() - t0) / reps
        out[name + " [cpu]"] = 1e3 * (time.process_time() - c0) / reps
    return out


def add_arguments(parser) -> None:
    """Bench-command arguments (for an ``aircap bench mocap`` entry in aircap.cli)."""
    parser.add_argument("--scenes", type=int, default=4096, help="N scenes")
    parser.add_argument("--drones", type=int, default=2, help="K drones per scene")
    parser.add_argument("--reps", type=int, default=20, help="timed calls per piece")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    """Print the cost of each piece of the model (wall and CPU ms per call)."""
    res = benchmark(args.scenes, args.drones, args.reps)
    if args.json:
        import json

        print(json.dumps({"scenes": args.scenes, "drones": args.drones, "ms": res}))
        return 0
    print(f"aircap.task.mocap: N = {args.scenes} scenes x K = {args.drones} drones, "
          "ms per call (cpu = this process's CPU time, the figure on a shared machine)")
    for key in [x for x in res if not x.endswith("[cpu]")]:
        print(f"  {key:32s} wall {res[key]:8.2f}   cpu {res[key + ' [cpu]']:8.2f}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    import argparse

    _p = argparse.ArgumentParser(prog="python -m aircap.task.mocap")
    add_arguments(_p)
    raise SystemExit(run(_p.parse_args()))
