"""The camera's field of view on the arena, for the console's map.

Known only when the robot's config describes the camera's geometry: the
simulated camera (``[sim.camera]``: position, tilt, yaw, focal length,
radial distortion, OpenCV's model as the simulator renders it). The image's
border is traced at the height of the robot's marker, since that is where
the marker leaves the view. A real camera's pose is not in the config (the
ground truth finds it from the floor markers), so there the console draws
no field of view and relies on the robot's own edge-of-view warnings.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

#: Points traced along each side of the image.
SIDE_POINTS = 12


def _rotation(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    r, _ = cv2.Rodrigues(np.asarray(axis, dtype=np.float64) * angle)
    return np.asarray(r)


def field_of_view(config: dict[str, Any], height: float) -> list[list[float]] | None:
    """The image border on the plane z = ``height`` as floor points [[x, y], ...], or None."""
    cam = config.get("devices", {}).get("camera", {})
    geo = config.get("sim", {}).get("camera")
    if cam.get("backend") != "sim" or not isinstance(geo, dict):
        return None
    w, h = int(cam["width"]), int(cam["height"])
    f = float(geo["focal_px"])
    k = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    dist = np.array([geo["k1"], geo["k2"], 0.0, 0.0, 0.0], dtype=np.float64)
    # as the simulator builds it: looking down, image right = +x, then yaw, then tilt
    cam_to_world = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    az = math.radians(float(geo["tilt_azimuth_deg"]))
    yaw = _rotation((0.0, 0.0, 1.0), math.radians(float(geo["yaw_deg"])))
    tilt = _rotation((math.sin(az), -math.cos(az), 0.0), math.radians(float(geo["tilt_deg"])))
    cam_to_world = tilt @ yaw @ cam_to_world
    t = np.linspace(0.0, 1.0, SIDE_POINTS, endpoint=False)
    u_max, v_max = w - 1.0, h - 1.0
    border = np.concatenate(
        [
            np.stack([t * u_max, np.zeros_like(t)], 1),
            np.stack([np.full_like(t, u_max), t * v_max], 1),
            np.stack([(1 - t) * u_max, np.full_like(t, v_max)], 1),
            np.stack([np.zeros_like(t), (1 - t) * v_max], 1),
        ]
    )
    n = cv2.undistortPoints(border.reshape(-1, 1, 2), k, dist).reshape(-1, 2)
    rays = np.concatenate([n, np.ones((len(n), 1))], axis=1) @ cam_to_world.T
    centre = np.asarray(geo["position"], dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (height - centre[2]) / rays[:, 2]
    if not np.all(s > 0):
        return None  # the view reaches the horizon: no closed outline
    pts = centre[:2] + s[:, None] * rays[:, :2]
    return [[round(float(x), 4), round(float(y), 4)] for x, y in pts]
