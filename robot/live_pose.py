"""Live ground truth on the robot: the station's per-frame code, run on each frame.

It calibrates itself from the first frames it is given (floor markers; the
camera's intrinsics are estimated, so the pose is good to a few millimetres,
plenty to drive by), then finds the robot's marker near its last position in
each frame. It also watches the paper's two collection rules: keep the robot
away from the edge of the camera's view, and keep its marker in sight.

Frames reach it through a one-slot mailbox (``submit``): a newer frame
replaces one not yet taken, so when the pose takes longer than a camera
period (a Pi at 30 Hz) frames are skipped, memory stays at one frame, and the
pose shown is always of the newest frame the worker could take.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np

from robot.devices.base import Frame
from shared.groundtruth.calibration import CalibrationError, calibrate, observe_floor
from shared.groundtruth.pose import PoseEstimator, decode_gray
from shared.protocol import PoseTelemetry
from shared.survey import Survey

log = logging.getLogger("robotd.live_pose")

CALIBRATION_FRAMES = 8
EDGE_MARGIN_FRACTION = 0.04  # of the image's width: closer than this is "near the edge"
UNSEEN_WARN_S = 1.0


@dataclass
class _Seen:
    t_ns: int
    near_edge: bool


class LivePose:
    def __init__(self, survey: Survey) -> None:
        self.survey = survey
        self._frames: list[np.ndarray] = []
        self.estimator: PoseEstimator | None = None
        self.failed = ""
        self.latest: PoseTelemetry | None = None
        self._seen: _Seen | None = None
        self._last_frame_ns: int | None = None
        self._slot: Frame | None = None
        self._cond = threading.Condition()
        self._closed = False
        self.replaced = 0  # frames replaced in the mailbox before the worker took them
        self._worker: threading.Thread | None = None

    def submit(self, frame: Frame) -> None:
        """Put a frame in the mailbox without waiting; it replaces one not yet taken."""
        with self._cond:
            if self._worker is None and not self._closed:
                self._worker = threading.Thread(target=self._run, name="pose", daemon=True)
                self._worker.start()
            if self._slot is not None:
                self.replaced += 1
            self._slot = frame
            self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._slot = None
            self._cond.notify()
        if self._worker is not None:
            self._worker.join()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._slot is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                frame, self._slot = self._slot, None
            assert frame is not None
            self.feed(frame)

    def feed(self, frame: Frame) -> None:
        """Process one frame now, in the caller's thread."""
        try:
            self._feed(frame)
        except Exception as e:  # live pose is a help for the driver, never a reason to stop
            log.warning("live pose: %s", e)

    def _feed(self, frame: Frame) -> None:
        gray = decode_gray(frame.jpeg)
        if gray is None:
            return
        self._last_frame_ns = frame.t_ns
        if self.estimator is None:
            if self.failed:
                return
            self._frames.append(gray)
            if len(self._frames) < CALIBRATION_FRAMES:
                return
            try:
                cal = calibrate(observe_floor(self._frames, self.survey), self.survey)
            except (CalibrationError, ValueError) as e:
                self.failed = str(e)
                log.warning("live pose off: %s", e)
                return
            finally:
                self._frames = []
            self.estimator = PoseEstimator(cal.mapping, self.survey)
            log.info("live pose calibrated: held-out residual %.1f mm", cal.cv.rmse * 1e3)
        m = self.estimator.estimate(gray)
        if m is None:
            return
        lo, hi = m.corners_px.min(axis=0), m.corners_px.max(axis=0)
        margin = EDGE_MARGIN_FRACTION * gray.shape[1]
        near = bool(
            lo[0] < margin
            or lo[1] < margin
            or hi[0] > gray.shape[1] - margin
            or hi[1] > gray.shape[0] - margin
        )
        self._seen = _Seen(frame.t_ns, near)
        self.latest = PoseTelemetry(
            t_ns=frame.t_ns, x=m.x, y=m.y, theta=m.theta, source="overhead camera (live)"
        )

    def warnings(self) -> list[str]:
        out = []
        if self.failed:
            out.append(f"live pose off: {self.failed}")
        if self._seen is not None and self._seen.near_edge:
            out.append("robot near the edge of the camera's view")
        if self.estimator is not None and self._last_frame_ns is not None:
            last = self._seen.t_ns if self._seen is not None else None
            if last is None or (self._last_frame_ns - last) / 1e9 > UNSEEN_WARN_S:
                since = "ever" if last is None else f"{(self._last_frame_ns - last) / 1e9:.1f} s"
                out.append(f"robot marker not seen for {since}")
        return out
