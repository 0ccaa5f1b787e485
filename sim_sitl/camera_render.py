"""Renders a drone camera's view of the person for SITL detector tests.

Deliberately simple (OpenCV drawing, no GPU): a checkered ground plane, the person as
shaded limbs, torso and head drawn far-to-near, and two ArUco markers (chest and upper
back) warped into place with their homography. The camera model is the vehicle's
:class:`~aircap.core.camera.CameraConfig`, so the detectors see exactly the geometry the
estimator assumes. Pure: pose and joints in, BGR image out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aircap.core.camera import CameraConfig

# Joint indices in the reference order (aircap.task.person.JOINT_NAMES).
PELVIS, HEAD, LSH, RSH, LEL, REL, LWR, RWR, LHIP, RHIP, LKN, RKN, LAN, RAN = range(14)
_LIMBS = [(LSH, LEL), (LEL, LWR), (RSH, REL), (REL, RWR), (LHIP, LKN), (LKN, LAN),
          (RHIP, RKN), (RKN, RAN), (PELVIS, LHIP), (PELVIS, RHIP)]


@dataclass(frozen=True)
class RenderConfig:
    aruco_dictionary: str = "DICT_4X4_50"
    chest_marker_id: int = 1
    back_marker_id: int = 2
    # Side markers (shoulder patches facing left / right; off by default: the issue's
    # person wears chest and back only). -1 = not worn.
    left_marker_id: int = -1
    right_marker_id: int = -1
    side_marker_out_m: float = 0.25
    side_marker_above_pelvis_m: float = 0.40
    marker_length_m: float = 0.20
    marker_quiet_zone: float = 0.25  # white border, as a share of the marker length
    chest_above_pelvis_m: float = 0.45
    torso_half_depth_m: float = 0.12
    limb_radius_m: float = 0.06
    head_radius_m: float = 0.11
    checker_m: float = 1.0
    ground_downsample: int = 4
    body_bgr: tuple[int, int, int] = (60, 90, 160)

    def __post_init__(self):
        if self.chest_marker_id == self.back_marker_id:
            raise ValueError("RenderConfig: chest and back marker ids must differ")
        if self.ground_downsample < 1:
            raise ValueError("RenderConfig.ground_downsample must be >= 1")


class CameraRenderer:
    def __init__(self, camera: CameraConfig, cfg: RenderConfig | None = None):
        import cv2

        self.camera = camera
        self.cfg = cfg or RenderConfig()
        c = self.cfg
        ds = c.ground_downsample
        w, h = math.ceil(camera.width_px / ds), math.ceil(camera.height_px / ds)
        us = (np.arange(w) + 0.5) * ds
        vs = (np.arange(h) + 0.5) * ds
        uu, vv = np.meshgrid(us, vs)
        self._rays_cam = np.stack([(uu - camera.cx_px) / camera.fx_px,
                                   (vv - camera.cy_px) / camera.fy_px,
                                   np.ones_like(uu)], axis=-1).reshape(-1, 3)
        self._gshape = (h, w)
        self._rays_cam32 = self._rays_cam.astype(np.float32)
        # sky, grass a (even checker), grass b (odd), BGR
        self._palette = np.array([(200, 170, 140), (70, 130, 80), (95, 160, 105)], np.uint8)
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, c.aruco_dictionary))
        self._markers = {}
        for mid in (c.chest_marker_id, c.back_marker_id, c.left_marker_id, c.right_marker_id):
            if mid < 0:
                continue
            side = 120
            img = cv2.aruco.generateImageMarker(d, mid, side)
            pad = int(round(side * c.marker_quiet_zone))
            img = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
            self._markers[mid] = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)

    # ------------------------------------------------------------------ ground
    def _ground(self, c, R):
        import cv2

        # float32 and a palette lookup: the SITL camera server renders every drone's frame
        # in turn on a shared CPU, and this ray cast is most of a frame's cost (3x faster
        # than the float64 / masked-assignment version; metre-sized checkers need no more).
        d = self._rays_cam32 @ R.T.astype(np.float32)
        dz = d[:, 2]
        ok = dz < -1e-6
        t = np.float32(-c[2]) / np.where(ok, dz, np.float32(-1.0))
        ok &= (t < 200.0) & (t > 0.0)
        inv_k = np.float32(1.0 / self.cfg.checker_m)
        gx = (np.float32(c[0]) + t * d[:, 0]) * inv_k
        gy = (np.float32(c[1]) + t * d[:, 1]) * inv_k
        chk = (np.floor(gx).astype(np.int32) + np.floor(gy).astype(np.int32)) & 1
        idx = np.where(ok, chk + 1, 0).astype(np.uint8)
        img = self._palette[idx].reshape(*self._gshape, 3)
        return cv2.resize(img, (self.camera.width_px, self.camera.height_px),
                          interpolation=cv2.INTER_NEAREST)

    # ------------------------------------------------------------------ person
    def render(self, drone_pos, drone_yaw, joints, person_yaw, roll=0.0, pitch=0.0):
        """BGR image (H, W, 3) of the scene seen from the drone's camera."""
        import cv2

        cam, cfg = self.camera, self.cfg
        c, R = cam.pose_world(np.asarray(drone_pos, float), drone_yaw, roll, pitch)
        img = self._ground(c, R)
        J = np.asarray(joints, float)
        uv, depth = cam.project(J, c, R)
        if np.any(depth <= 0.05):
            return img  # person (partly) behind the camera: nothing sensible to draw
        f = cam.fx_px
        parts = []  # (depth, kind, data)
        for a, b in _LIMBS:
            dm = 0.5 * (depth[a] + depth[b])
            parts.append((dm, "limb", (a, b)))
        parts.append((float(np.mean(depth[[LSH, RSH, LHIP, RHIP]])), "torso", None))
        parts.append((float(depth[HEAD]), "head", None))
        facing = np.array([math.cos(person_yaw), math.sin(person_yaw), 0.0])
        chest = J[PELVIS] + np.array([0, 0, cfg.chest_above_pelvis_m])
        left = np.array([-facing[1], facing[0], 0.0])
        side_c = J[PELVIS] + np.array([0, 0, cfg.side_marker_above_pelvis_m])
        worn = [(cfg.chest_marker_id, facing, chest + facing * cfg.torso_half_depth_m),
                (cfg.back_marker_id, -facing, chest - facing * cfg.torso_half_depth_m)]
        if cfg.left_marker_id >= 0:
            worn.append((cfg.left_marker_id, left, side_c + left * cfg.side_marker_out_m))
        if cfg.right_marker_id >= 0:
            worn.append((cfg.right_marker_id, -left, side_c - left * cfg.side_marker_out_m))
        for mid, normal, centre in worn:
            if np.dot(normal, c - centre) > 0:  # face towards the camera
                # Depth along the optical axis, like the body parts' (a Euclidean distance
                # is larger off-axis and sorted the marker behind the torso: painted over).
                zc = float((R.T @ (centre - c))[2])
                parts.append((zc - 0.05, "marker", (mid, normal, centre)))
        parts.sort(key=lambda p: -p[0])
        col = np.array(cfg.body_bgr, float)
        for dm, kind, data in parts:
            shade = tuple(int(v) for v in np.clip(col * (1.0 - 0.02 * min(dm, 20)), 0, 255))
            if kind == "limb":
                a, b = data
                th = max(1, int(round(2 * cfg.limb_radius_m * f / dm)))
                cv2.line(img, tuple(int(v) for v in uv[a]), tuple(int(v) for v in uv[b]), shade,
                         th, cv2.LINE_AA)
            elif kind == "torso":
                poly = uv[[LSH, RSH, RHIP, LHIP]].astype(np.int32)
                cv2.fillConvexPoly(img, cv2.convexHull(poly), shade, cv2.LINE_AA)
                th = max(1, int(round(2 * cfg.limb_radius_m * f / dm)))
                cv2.polylines(img, [poly], True, shade, th, cv2.LINE_AA)
            elif kind == "head":
                r = max(1, int(round(cfg.head_radius_m * f / dm)))
                cv2.circle(img, tuple(int(v) for v in uv[HEAD]), r, (90, 120, 170), -1, cv2.LINE_AA)
            else:
                self._draw_marker(img, c, R, facing, *data)
        return img

    def _draw_marker(self, img, c, R, facing, mid, normal, centre):
        import cv2

        cam, cfg = self.camera, self.cfg
        z = normal  # marker normal
        up = np.array([0.0, 0.0, 1.0])
        x = np.cross(up, z)  # marker x: viewer's right when looking at its face
        half = 0.5 * cfg.marker_length_m * (1.0 + 2.0 * cfg.marker_quiet_zone)
        corners = np.array([centre - x * half + up * half, centre + x * half + up * half,
                            centre + x * half - up * half, centre - x * half - up * half])
        uv, depth = cam.project(corners, c, R)
        if np.any(depth <= 0.05) or not np.all(np.isfinite(uv)):
            return
        H, W = img.shape[:2]
        u0, v0 = np.floor(uv.min(axis=0)).astype(int)
        u1, v1 = np.ceil(uv.max(axis=0)).astype(int)
        u0c, v0c, u1c, v1c = max(u0, 0), max(v0, 0), min(u1, W), min(v1, H)
        if u1c - u0c < 2 or v1c - v0c < 2:
            return
        mk = self._markers[mid]
        s = mk.shape[0]
        src = np.array([[0, 0], [s, 0], [s, s], [0, s]], np.float32)
        dst = (uv - [u0c, v0c]).astype(np.float32)
        Hm = cv2.getPerspectiveTransform(src, dst)
        size = (u1c - u0c, v1c - v0c)
        warped = cv2.warpPerspective(mk, Hm, size, flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        mask = cv2.warpPerspective(np.full((s, s), 255, np.uint8), Hm, size, flags=cv2.INTER_NEAREST)
        roi = img[v0c:v1c, u0c:u1c]
        roi[mask > 0] = warped[mask > 0]
