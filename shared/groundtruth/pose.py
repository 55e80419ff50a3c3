"""The robot's pose from its marker's four corners, measured on the floor."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from shared.groundtruth.detect import RobotMarkerTracker, make_detector
from shared.groundtruth.mapping import FloorMapping, correct_parallax
from shared.survey import Survey

F64 = npt.NDArray[np.float64]


def rigid_fit_2d(local: F64, world: F64) -> tuple[float, float, float, float]:
    """(x, y, theta, rms) of the rotation + translation taking ``local`` points onto ``world``.

    Least squares in closed form (Kabsch in 2-D; no scale: the marker's size is
    known, and a fitted scale would hide a wrong height correction).
    """
    lc, wc = local.mean(axis=0), world.mean(axis=0)
    a, b = local - lc, world - wc
    theta = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b)))
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    t = wc - rot @ lc
    rms = float(np.sqrt(np.mean(np.sum((a @ rot.T - b) ** 2, axis=1))))
    return float(t[0]), float(t[1]), theta, rms


@dataclass(frozen=True)
class PoseMeasurement:
    x: float
    y: float
    theta: float
    rms_m: float  # how far the corrected corners are from the marker's true square
    corners_px: F64


class PoseEstimator:
    """Raw frame -> robot pose on the floor: detect, map, correct for height, fit."""

    def __init__(self, mapping: FloorMapping, survey: Survey) -> None:
        self.mapping = mapping
        self.marker = survey.robot_marker
        self.local = survey.robot_marker.corners_in_robot()
        self.tracker = RobotMarkerTracker(
            make_detector(survey.dictionary, refine="contour"), survey.robot_marker.id
        )

    def from_corners(self, corners_px: F64) -> PoseMeasurement:
        on_floor = self.mapping(corners_px)
        m = self.mapping
        true_xy = correct_parallax(on_floor, m.camera_xy, m.camera_height, self.marker.height)
        x, y, th, rms = rigid_fit_2d(self.local, true_xy)
        return PoseMeasurement(x, y, th, rms, corners_px)

    def estimate(self, gray: npt.NDArray[np.uint8]) -> PoseMeasurement | None:
        corners = self.tracker.find(gray)
        return None if corners is None else self.from_corners(corners)


def decode_gray(jpeg: bytes) -> npt.NDArray[np.uint8] | None:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    return None if img is None else np.asarray(img, dtype=np.uint8)
