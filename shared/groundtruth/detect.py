"""ArUco detection in raw overhead frames: floor markers, and the robot's marker fast.

Detection runs on the raw (distorted) frame, never on a warped one: corners are
mapped to the floor afterwards (``mapping``), which is far cheaper than warping
every image and keeps the corners sharp.

The robot's marker is searched first in a window around where it should be
(where it was, moved as much as in the frame before), thresholded at one scale
sized to the marker's modules (a millisecond; measured on 1080p simulated
frames: 4x faster than OpenCV's four scales, corners as close to the true
ones), and only when it is not there in the whole frame at half resolution,
then refined at full resolution (or, failing that, in the whole frame at full
resolution).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]


def make_detector(dictionary: str, *, refine: str = "subpix") -> cv2.aruco.ArucoDetector:
    """An ArUco detector; ``refine`` is how corners are refined: "subpix" or "contour".

    Measured on simulated 1080p frames: sub-pixel corner search gives the floor
    markers (about 55 px) held-out map residuals of 0.6 mm against 2.2 mm with
    contour refinement; for the robot's larger marker (about 85 px) contour
    refinement (lines fitted to the edges) gives heading errors of p95 0.07
    degrees against 0.19, at the same position accuracy and cost. So the floor
    uses "subpix" and the robot's marker "contour".
    """
    params = cv2.aruco.DetectorParameters()
    if refine == "contour":
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
    else:
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementWinSize = 4
        params.cornerRefinementMaxIterations = 60
        # the default (0.1 px) stops refining before the corner is as good as it gets
        params.cornerRefinementMinAccuracy = 0.005
    params.adaptiveThreshWinSizeMin = 5
    params.adaptiveThreshWinSizeMax = 35
    params.adaptiveThreshWinSizeStep = 10
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    return cv2.aruco.ArucoDetector(d, params)


def detect_markers(gray: U8, detector: cv2.aruco.ArucoDetector) -> dict[int, F64]:
    """Every marker in the image: id -> 4 x 2 corners (TL, TR, BR, BL), pixels."""
    corners, ids, _rejected = detector.detectMarkers(gray)
    out: dict[int, F64] = {}
    if ids is None:
        return out
    for c, i in zip(corners, ids.ravel(), strict=True):
        if int(i) in out:  # the same id twice: ambiguous, keep neither
            out.pop(int(i))
            continue
        out[int(i)] = np.asarray(c, dtype=np.float64).reshape(4, 2)
    return out


@dataclass
class RobotMarkerTracker:
    """Finds one marker id frame after frame, searching near its last position first."""

    detector: cv2.aruco.ArucoDetector
    marker_id: int
    #: extra search margin around the predicted position, as a multiple of the marker's size
    margin: float = 1.2
    last: F64 | None = field(default=None, repr=False)
    prev: F64 | None = field(default=None, repr=False)  # the frame before ``last``
    roi_hits: int = 0
    full_searches: int = 0
    _by_window: dict[int, cv2.aruco.ArucoDetector] = field(default_factory=dict, repr=False)

    def _window_detector(self, corners: F64) -> cv2.aruco.ArucoDetector:
        """One threshold scale, about 1.3 of the marker's modules (border included)."""
        side = float(np.mean(np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1)))
        bits = int(self.detector.getDictionary().markerSize) + 2
        win = int(np.clip(2 * round(0.65 * side / bits) + 1, 5, 35))
        if win not in self._by_window:
            p = self.detector.getDetectorParameters()
            p.adaptiveThreshWinSizeMin = p.adaptiveThreshWinSizeMax = win
            self._by_window[win] = cv2.aruco.ArucoDetector(self.detector.getDictionary(), p)
        return self._by_window[win]

    def _found(self, c: F64 | None, prev: F64 | None) -> F64 | None:
        self.prev, self.last = (prev if c is not None else None), c
        return c

    def _detect_in(
        self,
        gray: U8,
        x0: int,
        y0: int,
        x1: int,
        y1: int,
        detector: cv2.aruco.ArucoDetector | None = None,
    ) -> F64 | None:
        roi = np.ascontiguousarray(gray[y0:y1, x0:x1])
        found = detect_markers(roi, detector or self.detector)
        c = found.get(self.marker_id)
        return None if c is None else c + np.array([x0, y0], dtype=np.float64)

    def _window(self, gray: U8, corners: F64, margin: float) -> tuple[int, int, int, int]:
        h, w = gray.shape[:2]
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        pad = margin * float(np.max(hi - lo)) + 8
        x0, y0 = (int(max(0, v)) for v in np.floor(lo - pad))
        x1 = int(min(w, np.ceil(hi[0] + pad)))
        y1 = int(min(h, np.ceil(hi[1] + pad)))
        return x0, y0, x1, y1

    def find(self, gray: U8) -> F64 | None:
        if self.last is not None:
            guess = self.last if self.prev is None else 2 * self.last - self.prev
            c = self._detect_in(
                gray,
                *self._window(gray, guess, self.margin),
                self._window_detector(self.last),
            )
            if c is not None:
                self.roi_hits += 1
                return self._found(c, self.last)
        self.full_searches += 1
        half = (gray.shape[1] // 2, gray.shape[0] // 2)
        small = np.asarray(cv2.resize(gray, half, interpolation=cv2.INTER_AREA), dtype=np.uint8)
        coarse = detect_markers(small, self.detector).get(self.marker_id)
        c = (
            None
            if coarse is None
            else self._detect_in(gray, *self._window(gray, coarse * 2.0, 0.5))
        )
        if c is None:
            # half resolution, or a tight window, can miss a marker the whole frame shows
            # (seen on random cameras in 1-2 % of frames); paid only while it is lost
            c = detect_markers(gray, self.detector).get(self.marker_id)
        return self._found(c, None)  # found afresh: no motion to predict from yet
