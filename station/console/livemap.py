"""The live occupancy map: each LiDAR scan at the camera's pose, into a log-odds grid.

``station.lidar.grid`` does the integration; this turns a ``scan`` reply into
a ``Scan2D``, and the grid into a small transparent PNG for the page (unknown
cells clear, free bluish, occupied bright), rows flipped so that the image's
top is the arena's far side (+y), as the page draws the arena.

The camera's pose reaches the station later than the scan (the pose thread
works on a frame for a while), so a scan is held until a pose at or after
its mid-revolution time has arrived and is then drawn at the pose
interpolated between the two that bracket it (``PoseHistory``). Taking the
newest pose instead smears the walls into double lines while the robot turns.
"""

from __future__ import annotations

import base64
import math
from typing import Any

import cv2
import numpy as np

from station.lidar.grid import OccupancyGrid, Pose
from station.lidar.scans import Scan2D

RESOLUTION = 0.02  # m per cell
MARGIN = 0.3  # m of grid beyond the arena's walls
#: No-return beams clear nothing: in an arena they are dropouts, not open space, and
#: clearing along them would streak the map through its walls.
NO_RETURN_RANGE = 0.0
MAX_RANGE = 8.0


#: Two poses further apart than this do not bracket a scan (the marker was lost between).
MAX_POSE_GAP_S = 0.5
#: Poses kept; a scan older than the oldest is dropped.
HISTORY = 64


class PoseHistory:
    """Recent (t_ns, x, y, theta) of the camera's live pose, oldest first."""

    def __init__(self) -> None:
        self.poses: list[tuple[int, float, float, float]] = []

    def add(self, t_ns: int, x: float, y: float, theta: float) -> None:
        if self.poses and t_ns <= self.poses[-1][0]:
            return  # the same pose again (telemetry repeats it until a new frame is done)
        self.poses.append((t_ns, x, y, theta))
        del self.poses[:-HISTORY]

    def newest_t(self) -> int | None:
        return self.poses[-1][0] if self.poses else None

    def at(self, t_ns: int) -> Pose | None:
        """The pose at ``t_ns``, interpolated; None outside the history or across a gap."""
        for (t0, x0, y0, a0), (t1, x1, y1, a1) in zip(self.poses, self.poses[1:], strict=False):
            if t0 <= t_ns <= t1:
                if (t1 - t0) / 1e9 > MAX_POSE_GAP_S:
                    return None
                f = (t_ns - t0) / (t1 - t0)
                da = math.atan2(math.sin(a1 - a0), math.cos(a1 - a0))
                return (x0 + f * (x1 - x0), y0 + f * (y1 - y0), a0 + f * da)
        return None


class LiveMap:
    def __init__(self, width: float, height: float) -> None:
        self.grid = OccupancyGrid.empty(
            RESOLUTION, (-MARGIN, -MARGIN, width + MARGIN, height + MARGIN)
        )
        self.scans = 0

    def add(self, scan: dict[str, Any], pose: Pose) -> dict[str, Any]:
        """Integrate one scan reply seen from ``pose``; the page's message to draw it."""
        angles = np.frombuffer(scan["angles"], dtype="<f4").astype(np.float64)
        ranges = np.frombuffer(scan["ranges"], dtype="<f4").astype(np.float64)
        t_ns = (scan["t_start_ns"] + scan["t_end_ns"]) // 2
        s2d = Scan2D(t_ns=t_ns, angles=angles, ranges=ranges, max_range=MAX_RANGE)
        self.grid.integrate(s2d, pose, no_return_range=NO_RETURN_RANGE)
        self.scans += 1
        hit = ranges > 0
        a = angles[hit] + pose[2]
        xs = pose[0] + ranges[hit] * np.cos(a)
        ys = pose[1] + ranges[hit] * np.sin(a)
        pts = np.stack([xs, ys], axis=1).round(3)
        return {"type": "scan", "pose": [round(v, 4) for v in pose], "points": pts.tolist()}

    def message(self) -> dict[str, Any]:
        p = self.grid.probabilities()
        known = self.grid.known()
        # on the page's dark background: free cells a faint blue, occupied ones bright
        occ = np.clip((p - 0.5) * 2.0, 0.0, 1.0)
        free = np.clip((0.5 - p) * 2.0, 0.0, 1.0)
        b = (90 + 140 * occ).astype(np.uint8)
        g = (70 + 150 * occ).astype(np.uint8)
        r = (50 + 190 * occ).astype(np.uint8)
        alpha = np.where(known, np.maximum(occ * 255, free * 70), 0).astype(np.uint8)
        bgra = np.dstack([b, g, r, alpha])[::-1]  # row 0 = highest y
        ok, png = cv2.imencode(".png", bgra)
        assert ok
        xmin, ymin, xmax, ymax = self.grid.extent
        return {
            "type": "map",
            "png": base64.b64encode(png.tobytes()).decode(),
            "extent": [xmin, ymin, xmax, ymax],
            "scans": self.scans,
        }
