"""A live occupancy grid on the station, from the robot's scans at its live pose."""

from __future__ import annotations

import numpy as np

from station.lidar.grid import OccupancyGrid
from station.lidar.scans import Scan2D

HALF_SIZE_M = 5.0  # the grid spans this far around the first pose: a room, not a building
RESOLUTION_M = 0.05


class LiveMap:
    def __init__(self, max_range: float = 8.0) -> None:
        self.grid: OccupancyGrid | None = None
        self.max_range = max_range

    def add(self, angles: np.ndarray, ranges: np.ndarray, pose: tuple[float, float, float]) -> None:
        """One revolution seen from ``pose`` (map frame); no-return beams clear nothing."""
        if self.grid is None:
            x, y, _ = pose
            h = HALF_SIZE_M
            self.grid = OccupancyGrid.empty(RESOLUTION_M, (x - h, y - h, x + h, y + h))
        scan = Scan2D(0, angles, ranges, self.max_range)
        self.grid.integrate(scan, pose, no_return_range=0.0)
