"""The core paper's method, kept only to measure ours against it (bench/groundtruth.py).

As the paper describes it: a thin-plate spline from the floor markers warps
each whole frame onto a metric floor raster, the robot's marker is detected in
the warped image, and its position is read there. No height correction: the
marker is treated as if it lay on the floor.

Implemented fairly: the warp map is computed once (the spline evaluated on a
coarse grid and upsampled, which is exact to well under a pixel for a smooth
map) and each frame is warped with OpenCV's remap.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt
from scipy.interpolate import RBFInterpolator

from shared.groundtruth.detect import detect_markers, make_detector
from shared.groundtruth.pose import rigid_fit_2d
from shared.survey import Survey

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]


class PaperMethod:
    def __init__(
        self,
        image_corners: dict[int, F64],
        survey: Survey,
        *,
        resolution_m: float = 0.001,
        margin_m: float = 0.1,
        grid_m: float = 0.01,
    ) -> None:
        floor = np.concatenate([m.corners for m in survey.floor_markers if m.id in image_corners])
        img = np.concatenate(
            [image_corners[m.id] for m in survey.floor_markers if m.id in image_corners]
        )
        # floor -> pixel, the inverse map that a warp needs
        inverse = RBFInterpolator(floor, img, kernel="thin_plate_spline", degree=1)
        a = survey.arena
        self.res = resolution_m
        self.x0, self.y1 = -margin_m, a.height + margin_m
        w = round((a.width + 2 * margin_m) / resolution_m)
        h = round((a.height + 2 * margin_m) / resolution_m)
        gx = np.arange(0, w + 1, round(grid_m / resolution_m))
        gy = np.arange(0, h + 1, round(grid_m / resolution_m))
        xx, yy = np.meshgrid(gx, gy)
        pts = np.c_[self.x0 + xx.ravel() * resolution_m, self.y1 - yy.ravel() * resolution_m]
        coarse = inverse(pts).reshape(len(gy), len(gx), 2).astype(np.float32)
        fine = cv2.resize(coarse, (gx[-1] + 1, gy[-1] + 1), interpolation=cv2.INTER_LINEAR)
        self.map_x = np.ascontiguousarray(fine[:h, :w, 0])
        self.map_y = np.ascontiguousarray(fine[:h, :w, 1])
        self.detector = make_detector(survey.dictionary)
        self.marker = survey.robot_marker
        self.local = survey.robot_marker.corners_in_robot()

    def warp(self, gray: U8) -> U8:
        out = cv2.remap(gray, self.map_x, self.map_y, cv2.INTER_LINEAR)
        return np.asarray(out, dtype=np.uint8)

    def estimate(self, gray: U8) -> tuple[float, float, float] | None:
        warped = self.warp(gray)
        c = detect_markers(warped, self.detector).get(self.marker.id)
        if c is None:
            return None
        floor = np.c_[self.x0 + c[:, 0] * self.res, self.y1 - c[:, 1] * self.res]
        x, y, th, _rms = rigid_fit_2d(self.local, floor)
        return x, y, math.remainder(th, math.tau)
