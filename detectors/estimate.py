"""From a detection in one image to a 3-D person position with uncertainty.

Two cues for a person box, fused by their information (inverse covariance):

* **Ground plane**: the ray through the bottom-centre of the box (the feet) meets the
  ground (z = 0, the local ENU origin's level). Precise when the camera looks down steeply
  (the Firefly camera's 45 deg), useless near the horizon (the Tello's pitch 0 at 1-2 m).
  Range error from a pixel error sigma: sigma_rho = h sigma / (f sin^2(alpha)), alpha the
  ray's depression angle, h the camera's height.
* **Height prior**: a standing person of height H at range r spans about
  f H cos(beta) / r pixels (beta: the ray's elevation), so r = f H cos(beta) / h_px. Its
  error follows from the spread of people's heights and the box's pixel noise.

A box clipped by the image border gives no height cue (and no ground cue when the bottom
is clipped). A marker (ArUco, PnP pose) gives position and the person's heading directly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aircap.core.camera import CameraConfig
from aircap.detectors.types import Detection, PersonMeasurement


@dataclass(frozen=True)
class EstimatorConfig:
    person_height_m: float = 1.75
    person_height_std_m: float = 0.1
    pelvis_height_frac: float = 0.53  # pelvis above the ground as a share of height
    pixel_std_px: float = 3.0
    border_margin_px: float = 2.0  # a box edge this close to the border counts as clipped
    min_box_height_px: float = 8.0
    min_depression_rad: float = math.radians(3.0)  # ground cue needs the ray below this
    chest_marker_above_pelvis_m: float = 0.45
    torso_half_depth_m: float = 0.12
    marker_length_m: float = 0.20
    chest_marker_ids: tuple[int, ...] = (1,)
    back_marker_ids: tuple[int, ...] = (2,)
    # Optional side markers (a vest with shoulder patches: the person seen side-on still
    # gives a marker): on the outside of the upper arms, facing left / right.
    left_marker_ids: tuple[int, ...] = (3,)
    right_marker_ids: tuple[int, ...] = (4,)
    side_marker_out_m: float = 0.25  # marker face from the body's vertical axis
    side_marker_above_pelvis_m: float = 0.40
    # Uncertainty of the camera's pointing at the frame's time (attitude telemetry vs frame
    # time, mount vibration), rad: adds range x angle to every marker measurement's
    # spread. 0 = exact poses (simulated, in-process).
    pointing_std_rad: float = 0.0

    def __post_init__(self):
        for name in ("person_height_m", "person_height_std_m", "pixel_std_px",
                     "min_box_height_px", "marker_length_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"EstimatorConfig.{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.pointing_std_rad) and self.pointing_std_rad >= 0):
            raise ValueError("EstimatorConfig.pointing_std_rad must be finite and >= 0")
        if not 0 < self.pelvis_height_frac < 1:
            raise ValueError("EstimatorConfig.pelvis_height_frac must be in (0, 1)")
        groups = (self.chest_marker_ids, self.back_marker_ids, self.left_marker_ids,
                  self.right_marker_ids)
        ids = [i for g in groups for i in g]
        if len(set(ids)) != len(ids):
            raise ValueError("EstimatorConfig: chest, back, left and right marker ids must "
                             "all differ")


def _cov_along(direction, sigma_along, sigma_perp):
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    P = np.outer(d, d)
    return sigma_along**2 * P + sigma_perp**2 * (np.eye(3) - P)


def _fuse(points, covs):
    info = np.zeros((3, 3))
    vec = np.zeros(3)
    for p, c in zip(points, covs):
        Li = np.linalg.inv(c)
        info += Li
        vec += Li @ p
    cov = np.linalg.inv(info)
    return cov @ vec, cov


class BoxEstimator:
    """Turns person boxes (and markers) from one drone's camera into measurements."""

    def __init__(self, camera: CameraConfig, cfg: EstimatorConfig | None = None):
        self.camera = camera
        self.cfg = cfg or EstimatorConfig()

    def _clipped(self, box):
        m = self.cfg.border_margin_px
        u0, v0, u1, v1 = box
        cam = self.camera
        return (u0 <= m, v0 <= m, u1 >= cam.width_px - m, v1 >= cam.height_px - m)

    def from_box(self, det: Detection, source_id: int, drone_pos, drone_yaw, roll=0.0,
                 pitch=0.0) -> PersonMeasurement | None:
        """Measurement from a person box, or None when the box says nothing usable."""
        cfg, cam = self.cfg, self.camera
        box = det.box_px
        if not all(math.isfinite(v) for v in box) or box[2] <= box[0] or box[3] <= box[1]:
            return None
        if det.height_px < cfg.min_box_height_px:
            return None
        c, R = cam.pose_world(np.asarray(drone_pos, float), drone_yaw, roll, pitch)
        left, top, right, bottom = self._clipped(box)
        uc = 0.5 * (box[0] + box[2])
        pelvis_h = cfg.pelvis_height_frac * cfg.person_height_m
        points, covs = [], []
        # Ground cue from the feet.
        if not bottom:
            _, d = cam.backproject(np.array([uc, box[3]]), c, R)
            depression = -math.asin(max(-1.0, min(1.0, d[2])))
            if depression > cfg.min_depression_rad and c[2] > 0.05:
                t = -c[2] / d[2]
                feet = c + t * d
                rho = math.hypot(feet[0] - c[0], feet[1] - c[1])
                s_rho = c[2] * cfg.pixel_std_px / (cam.fy_px * math.sin(depression) ** 2)
                s_lat = t * cfg.pixel_std_px / cam.fx_px
                horiz = np.array([feet[0] - c[0], feet[1] - c[1], 0.0])
                if rho > 1e-6:
                    cov = _cov_along(horiz, s_rho, s_lat)
                    cov[2, 2] = (cfg.person_height_std_m * cfg.pelvis_height_frac) ** 2 + 1e-4
                    points.append(feet + np.array([0.0, 0.0, pelvis_h]))
                    covs.append(cov)
        # Height-prior cue from the box size.
        if not (top or bottom):
            _, d = cam.backproject(np.array([uc, 0.5 * (box[1] + box[3])]), c, R)
            cos_beta = math.sqrt(max(1e-6, 1.0 - d[2] ** 2))
            h_px = det.height_px
            r = cam.fy_px * cfg.person_height_m * cos_beta / h_px
            rel = math.hypot(cfg.person_height_std_m / cfg.person_height_m,
                             math.sqrt(2.0) * cfg.pixel_std_px / h_px)
            centre = c + r * d
            # Box centre sits at half height; the pelvis slightly above it.
            centre[2] += (cfg.pelvis_height_frac - 0.5) * cfg.person_height_m
            points.append(centre)
            covs.append(_cov_along(d, r * rel, r * cfg.pixel_std_px / cam.fx_px))
        if not points:
            return None
        p, cov = _fuse(points, covs)
        if not np.all(np.isfinite(p)):
            return None
        return PersonMeasurement(
            t_s=det.t_s, source_id=source_id, position_enu_m=tuple(float(v) for v in p),
            covariance_m2=tuple(float(v) for v in cov.ravel()), kind="box",
        )

    def _marker_plane_cue(self, c, ray, nh, out_m, above_m):
        """(pelvis, covariance) from the marker's ray and the height it is worn at, or None
        when the ray is too flat (or the camera not above the marker)."""
        cfg, cam = self.cfg, self.camera
        d = np.asarray(ray, float) / np.linalg.norm(ray)
        pelvis_h = cfg.pelvis_height_frac * cfg.person_height_m
        h_m = pelvis_h + above_m
        dh = c[2] - h_m
        depression = -math.asin(max(-1.0, min(1.0, d[2])))
        if depression < cfg.min_depression_rad or dh < 0.3:
            return None
        s = dh / -d[2]
        q = c + s * d
        rho = math.hypot(q[0] - c[0], q[1] - c[1])
        if rho < 1e-6:
            return None
        s_ang = math.hypot(cfg.pixel_std_px / cam.fx_px, cfg.pointing_std_rad)
        # the marker's height follows the person's: height error / tan(depression) in range
        s_hm = cfg.person_height_std_m * h_m / cfg.person_height_m
        s_rho = math.hypot(dh * s_ang / math.sin(depression) ** 2,
                           s_hm / math.tan(depression))
        cov = _cov_along(np.array([q[0] - c[0], q[1] - c[1], 0.0]), s_rho, s * s_ang + 0.03)
        cov[2, :2] = cov[:2, 2] = 0.0
        cov[2, 2] = (cfg.person_height_std_m * cfg.pelvis_height_frac) ** 2 + 1e-4
        pelvis = q - np.asarray(nh, float) * out_m
        pelvis[2] = h_m - above_m
        return pelvis, cov

    def from_marker(self, det: Detection, source_id: int, drone_pos, drone_yaw, roll=0.0,
                    pitch=0.0) -> PersonMeasurement | None:
        """Measurement (position and heading) from an ArUco marker pose."""
        import cv2

        cfg, cam = self.cfg, self.camera
        if det.marker_tvec_m is None or det.marker_rvec is None:
            return None
        out_m, above_m = cfg.torso_half_depth_m, cfg.chest_marker_above_pelvis_m
        if det.marker_id in cfg.chest_marker_ids:
            flip = 0.0
        elif det.marker_id in cfg.back_marker_ids:
            flip = math.pi
        elif det.marker_id in cfg.left_marker_ids:  # faces the person's left: yaw + pi/2
            flip, out_m, above_m = -math.pi / 2, cfg.side_marker_out_m, cfg.side_marker_above_pelvis_m
        elif det.marker_id in cfg.right_marker_ids:
            flip, out_m, above_m = math.pi / 2, cfg.side_marker_out_m, cfg.side_marker_above_pelvis_m
        else:
            return None
        t = np.asarray(det.marker_tvec_m, float)
        if not (np.all(np.isfinite(t)) and t[2] > 0):
            return None
        c, R = cam.pose_world(np.asarray(drone_pos, float), drone_yaw, roll, pitch)
        Rm, _ = cv2.Rodrigues(np.asarray(det.marker_rvec, float).reshape(3, 1))
        normal = R @ Rm[:, 2]  # marker z axis: out of its face
        if det.corners_px is not None:
            # A small marker seen obliquely has two IPPE poses of similar reprojection error
            # (the planar ambiguity: the wrong one tilts the face by tens of degrees and
            # flips the heading). Worn markers are vertical: take the pose whose face is.
            L = cfg.marker_length_m / 2.0
            obj = np.array([[-L, L, 0], [L, L, 0], [L, -L, 0], [-L, -L, 0]], np.float64)
            try:
                n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
                    obj, np.asarray(det.corners_px, np.float64).reshape(4, 1, 2), cam.K,
                    np.zeros(5), flags=cv2.SOLVEPNP_IPPE_SQUARE)
            except cv2.error:
                n = 0
            best = abs(normal[2])
            for k in range(n):
                Rk, _ = cv2.Rodrigues(rvecs[k])
                nk = R @ Rk[:, 2]
                tk = tvecs[k].ravel()
                if abs(nk[2]) < best - 1e-9 and tk[2] > 0 and np.all(np.isfinite(tk)):
                    best, normal, t = abs(nk[2]), nk, tk.astype(float)
        p_marker = c + R @ t
        nh = np.array([normal[0], normal[1], 0.0])
        if np.linalg.norm(nh) < 0.2:  # seen edge-on from above: no heading
            return None
        nh /= np.linalg.norm(nh)
        # Facing = direction the chest marker's face points; the back marker faces away.
        yaw = math.atan2(nh[1], nh[0]) + flip
        yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
        # Pelvis: behind the marker face by half the torso depth, below the chest.
        pelvis = p_marker - nh * out_m
        pelvis[2] -= above_m  # chest and upper-back markers alike; side markers their own
        z = float(t[2])
        s_depth = z * z * cfg.pixel_std_px / (cam.fx_px * cfg.marker_length_m)
        s_lat = z * cfg.pixel_std_px / cam.fx_px + 0.03
        if cfg.pointing_std_rad > 0:  # a pointing error moves the point across the ray and,
            # the camera looking down, along the ground too: widen both
            s_lat = math.hypot(s_lat, z * cfg.pointing_std_rad)
            s_depth = math.hypot(s_depth, z * cfg.pointing_std_rad)
        cov = _cov_along(R @ t, s_depth + 0.03, s_lat)
        # Height cue: the marker is worn at a known height (person-height prior), so the ray
        # through its centre meets that horizontal plane, as the feet's ray meets the ground
        # for a box. PnP depth from a marker of 10-20 px (12-20 m away) is poor, and worse
        # in height: fused by information, the plane fixes the height and, seen from above,
        # most of the range too.
        plane = self._marker_plane_cue(c, R @ t, nh, out_m, above_m)
        if plane is not None:
            pelvis, cov = _fuse([pelvis, plane[0]], [cov, plane[1]])
            if not np.all(np.isfinite(pelvis)):
                return None
        yaw_std = math.atan2(cfg.pixel_std_px * z / cam.fx_px, cfg.marker_length_m) + 0.05
        return PersonMeasurement(
            t_s=det.t_s, source_id=source_id, position_enu_m=tuple(float(v) for v in pelvis),
            covariance_m2=tuple(float(v) for v in cov.ravel()), yaw_rad=yaw,
            yaw_std_rad=yaw_std, kind="marker",
        )
