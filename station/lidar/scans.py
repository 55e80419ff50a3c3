"""One in-memory scan type for every LiDAR source (sessions, CARMEN logs).

Every tool in :mod:`station.lidar` (ICP, odometry, grids) works on
:class:`Scan2D`, so a public log and a recorded session go through exactly the
same code; only the readers know where the numbers came from.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from shared.session import SessionReader

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Scan2D:
    """One scan in the sensor frame.

    ``ranges`` in metres with 0 meaning "no return" (the session convention;
    readers turn max-range readings into 0 so nothing downstream has to know a
    sensor's maximum). ``max_range`` is what a no-return beam may still clear
    in a grid. ``t_ns`` is the time the scan's pose refers to (mid-revolution
    for a spinning LiDAR). ``pose`` is a reference pose when the source has
    one (a CARMEN log's corrected pose), ``odom`` its odometry pose.
    """

    t_ns: int
    angles: FloatArray
    ranges: FloatArray
    max_range: float
    pose: tuple[float, float, float] | None = None
    odom: tuple[float, float, float] | None = None

    @property
    def valid(self) -> npt.NDArray[np.bool_]:
        return (self.ranges > 0) & np.isfinite(self.ranges)

    def points(self) -> FloatArray:
        """End points (N x 2) of the beams with a return, sensor frame."""
        ok = self.valid
        r, a = self.ranges[ok], self.angles[ok]
        return np.column_stack((r * np.cos(a), r * np.sin(a)))


def session_scans(folder: Path, max_range: float = 8.0) -> list[Scan2D]:
    """Every LiDAR revolution of a session folder, in capture order.

    The time given to a revolution is its middle: without de-skewing, ICP
    aligns the scan as a whole, which is closest to the pose at mid-sweep.
    ``max_range`` defaults to the simulated LiDAR's (only the grid's clearing
    of no-return beams uses it).
    """
    out: list[Scan2D] = []
    for rec in SessionReader(Path(folder)):
        for s in rec.lidar:
            a, r = s.as_arrays()
            out.append(Scan2D((s.t_start_ns + s.t_end_ns) // 2, a, r, max_range))
    out.sort(key=lambda s: s.t_ns)
    return out
