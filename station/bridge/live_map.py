"""A live occupancy grid on the station, from the robot's scans at its live pose.

Each revolution is placed at the pose at its own middle, interpolated
between the camera poses around it (both are the robot's capture times):
the newest pose instead, up to a few hundred ms away from the scan, smears
every wall of a turning robot into a fan (seen in Foxglove, #15).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from station.lidar.grid import OccupancyGrid
from station.lidar.scans import Scan2D

HALF_SIZE_M = 5.0  # the grid spans this far around the first pose: a room, not a building
RESOLUTION_M = 0.05
POSES_KEPT = 64  # camera poses kept for interpolation: seconds of them
MAX_GAP_NS = 300_000_000  # a scan further than this from every pose waits or is skipped

Pose = tuple[float, float, float]


class PoseHistory:
    """The recent live poses (robot capture times), interpolated at a scan's time."""

    def __init__(self) -> None:
        self._poses: deque[tuple[int, Pose]] = deque(maxlen=POSES_KEPT)

    def add(self, t_ns: int, pose: Pose) -> None:
        if not self._poses or t_ns > self._poses[-1][0]:
            self._poses.append((t_ns, pose))

    def newest_ns(self) -> int | None:
        return self._poses[-1][0] if self._poses else None

    def at(self, t_ns: int) -> Pose | None:
        """The pose at ``t_ns``: interpolated, or the nearest within MAX_GAP_NS; else None."""
        if not self._poses:
            return None
        i = int(np.searchsorted([t for t, _ in self._poses], t_ns))
        if 0 < i < len(self._poses):
            (t0, a), (t1, b) = self._poses[i - 1], self._poses[i]
            if t1 - t0 <= 2 * MAX_GAP_NS:
                f = (t_ns - t0) / (t1 - t0)
                dth = math.remainder(b[2] - a[2], math.tau)
                return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * dth)
            t, pose = min((t0, a), (t1, b), key=lambda p: abs(p[0] - t_ns))
        else:
            t, pose = self._poses[0] if i == 0 else self._poses[-1]
        return pose if abs(t_ns - t) <= MAX_GAP_NS else None


class LiveMap:
    def __init__(self, max_range: float = 8.0) -> None:
        self.grid: OccupancyGrid | None = None
        self.max_range = max_range

    def add(self, angles: np.ndarray, ranges: np.ndarray, pose: Pose) -> None:
        """One revolution seen from ``pose`` (map frame); no-return beams clear nothing."""
        if self.grid is None:
            x, y, _ = pose
            h = HALF_SIZE_M
            self.grid = OccupancyGrid.empty(RESOLUTION_M, (x - h, y - h, x + h, y + h))
        scan = Scan2D(0, angles, ranges, self.max_range)
        self.grid.integrate(scan, pose, no_return_range=0.0)
