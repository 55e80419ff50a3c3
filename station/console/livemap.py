"""The live occupancy map: each LiDAR scan at the camera's pose, into a log-odds grid.

``station.lidar.grid`` does the integration; this turns a ``scan`` reply into
a ``Scan2D``, and the grid into a small transparent PNG for the page (unknown
cells clear, free light, occupied dark), rows flipped so that the image's
top is the arena's far side (+y), as the page draws the arena.
"""

from __future__ import annotations

import base64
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
