"""Per frame: is it a usable image, and where are the robot marker's corners.

Two sets of corners: the tracker's (lines fitted to the marker's edges: the
best heading, measured in ``detect.make_detector``), and on every ``stride``-th
frame a second detection refined by OpenCV's AprilTag method for the camera
fit. The camera fit reads the camera's height off the marker's apparent size,
so it needs corners without a bias in size: on simulated frames the edge-line
corners sit 0.7 px inside the true ones and sub-pixel corner search 0.15 px,
while AprilTag refinement is within 0.01 px of the true size (its corners are
offset by half a pixel, a different pixel-centre convention, which is undone).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from shared.groundtruth.detect import RobotMarkerTracker, detect_markers, make_detector
from shared.survey import Survey

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]
#: A frame whose grey levels span less than this is blank (black, white, a lens cap).
BLANK_SPAN = 8


@dataclass(frozen=True)
class Detection:
    status: str  # "ok", "undecodable" or "blank"
    corners: F64 | None  # the tracker's corners (px), for the pose
    calibration_corners: F64 | None  # unbiased in size (px), for the camera fit


class FrameDetector:
    def __init__(self, survey: Survey, stride: int) -> None:
        self.tracker = RobotMarkerTracker(
            make_detector(survey.dictionary, refine="contour"), survey.robot_marker.id
        )
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, survey.dictionary))
        self._april = cv2.aruco.ArucoDetector(d, params)
        self.stride = max(1, stride)
        self.marker_id = survey.robot_marker.id

    def _unbiased(self, gray: U8, corners: F64) -> F64 | None:
        # AprilTag's cost grows with the window: a third of the marker's side on each side
        # is as accurate as eight tenths (measured on two bench cameras: the same corners
        # to 0.001 px rms, none missed) at a quarter of the cost
        pad = 0.15 * float(np.ptp(corners[:, 0]) + np.ptp(corners[:, 1])) + 8
        x0, y0 = (int(max(0.0, v)) for v in np.floor(corners.min(axis=0) - pad))
        x1, y1 = (int(v) for v in np.ceil(corners.max(axis=0) + pad))
        roi = np.ascontiguousarray(gray[y0:y1, x0:x1])
        c = detect_markers(roi, self._april).get(self.marker_id)
        return None if c is None else c + np.array([x0 - 0.5, y0 - 0.5])

    def detect(self, i: int, gray: U8 | None) -> Detection:
        if gray is None:
            self.tracker.last = self.tracker.prev = None
            return Detection("undecodable", None, None)
        if int(gray.max()) - int(gray.min()) < BLANK_SPAN:
            self.tracker.last = self.tracker.prev = None
            return Detection("blank", None, None)
        c = self.tracker.find(gray)
        cal = self._unbiased(gray, c) if c is not None and i % self.stride == 0 else None
        return Detection("ok", c, cal)
