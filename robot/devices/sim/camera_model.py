"""The simulated overhead camera's geometry: an OpenCV pinhole with radial distortion.

The renderer and the ground-truth code must agree on every pixel, so this is
nothing but OpenCV's own model (``cv2.projectPoints`` / ``cv2.undistortPoints``)
with intrinsics and extrinsics built from ``SimCameraConfig``. World (floor)
coordinates are metres with z up; the camera frame is OpenCV's: x right, y down
in the image, z forward along the optical axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from robot.config import SimCameraConfig

F64 = npt.NDArray[np.float64]

# Undistortion is iterative; OpenCV's default (5 iterations) leaves ~1e-3 px of
# error in the image corners, far too much for a ground-truth reference.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)


def _axis_angle(axis: F64, angle: float) -> F64:
    """Rotation matrix about a unit axis (Rodrigues), right-handed."""
    rvec = np.asarray(axis, dtype=np.float64) * angle
    r, _ = cv2.Rodrigues(rvec)
    return np.asarray(r, dtype=np.float64)


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics, distortion and world->camera extrinsics of one camera.

    ``rvec``/``tvec`` map world points into the camera frame exactly as
    ``cv2.projectPoints`` expects: ``X_cam = R(rvec) @ X_world + tvec``.
    """

    K: F64  # 3 x 3
    dist: F64  # (k1, k2, p1, p2, k3)
    rvec: F64  # (3,)
    tvec: F64  # (3,)
    width: int
    height: int

    @classmethod
    def from_config(cls, cam: SimCameraConfig, width: int, height: int) -> CameraModel:
        """Build the camera described by ``cam`` for a ``width`` x ``height`` image.

        Untilted and unyawed, the camera looks straight down with image right =
        floor +x and image up = floor +y. ``yaw_deg`` then turns the camera about
        the vertical, counter-clockwise seen from above (image right moves from
        floor +x towards +y); ``tilt_deg`` tips the optical axis away from
        vertical so that it points towards floor azimuth ``tilt_azimuth_deg``
        (counter-clockwise from +x). The principal point is the geometric image
        centre, ((width - 1) / 2, (height - 1) / 2) in OpenCV's pixel-centre
        convention.
        """
        f = float(cam.focal_px)
        K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        dist = np.array([cam.k1, cam.k2, 0.0, 0.0, 0.0], dtype=np.float64)
        # Columns: the camera's x, y, z axes in world coordinates (looking down).
        cam_to_world = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
        yaw = _axis_angle(np.array([0.0, 0.0, 1.0]), math.radians(cam.yaw_deg))
        az = math.radians(cam.tilt_azimuth_deg)
        # Rotating -z about (sin az, -cos az, 0) by +tilt swings it towards (cos az, sin az).
        tilt = _axis_angle(np.array([math.sin(az), -math.cos(az), 0.0]), math.radians(cam.tilt_deg))
        cam_to_world = tilt @ yaw @ cam_to_world
        world_to_cam = cam_to_world.T
        centre = np.asarray(cam.position, dtype=np.float64)
        rvec, _ = cv2.Rodrigues(world_to_cam)
        return cls(
            K=K,
            dist=dist,
            rvec=np.asarray(rvec, dtype=np.float64).reshape(3),
            tvec=-world_to_cam @ centre,
            width=width,
            height=height,
        )

    @property
    def rotation(self) -> F64:
        """World->camera rotation matrix (3 x 3)."""
        r, _ = cv2.Rodrigues(self.rvec)
        return np.asarray(r, dtype=np.float64)

    @property
    def center(self) -> F64:
        """The camera centre in world coordinates (3,)."""
        return np.asarray(-self.rotation.T @ self.tvec, dtype=np.float64)

    def project(self, points_world: npt.ArrayLike) -> F64:
        """Pixel coordinates (N x 2) of world points (N x 3), distortion included."""
        pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 1, 3)
        if len(pts) == 0:
            return np.zeros((0, 2))
        uv, _ = cv2.projectPoints(pts, self.rvec, self.tvec, self.K, self.dist)
        return np.asarray(uv, dtype=np.float64).reshape(-1, 2)

    def rays(self, u: npt.ArrayLike, v: npt.ArrayLike) -> F64:
        """World-frame unit ray directions through pixels (u, v), shape (..., 3)."""
        uu, vv = np.broadcast_arrays(
            np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
        )
        pts = np.stack([uu.ravel(), vv.ravel()], axis=-1).reshape(-1, 1, 2)
        if len(pts) == 0:
            return np.zeros((*uu.shape, 3))
        n = cv2.undistortPoints(pts, self.K, self.dist, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)
        d = np.concatenate([n, np.ones((len(n), 1))], axis=1) @ self.rotation  # = R.T @ d_cam
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.asarray(d.reshape(*uu.shape, 3), dtype=np.float64)

    def floor_from_pixels(self, uv: npt.ArrayLike, h: float = 0.0) -> F64:
        """Where the rays through pixels uv (N x 2) meet the plane z = h, (N x 2).

        Rays that do not come down to the plane (horizon and above) give NaN.
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        d = self.rays(uv[:, 0], uv[:, 1])
        c = self.center
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (h - c[2]) / d[:, 2]
        s[~(s > 0)] = np.nan
        return np.asarray(c[:2] + s[:, None] * d[:, :2], dtype=np.float64)
