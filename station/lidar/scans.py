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

from shared.session import open_session
from shared.trajectory import Trajectory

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

    ``t_start_ns`` / ``t_end_ns`` are the times of the first and the last
    beam when the source knows them (a session's revolutions: beam i at
    ``t_start + i / (n - 1) (t_end - t_start)``, see ``robot.devices.base.Scan``).
    A robot that turns during the revolution skews the scan, which
    :mod:`station.lidar.deskew` undoes with these times. Without them (CARMEN
    logs) the scan is taken as instantaneous at ``t_ns``.
    """

    t_ns: int
    angles: FloatArray
    ranges: FloatArray
    max_range: float
    pose: tuple[float, float, float] | None = None
    odom: tuple[float, float, float] | None = None
    t_start_ns: int | None = None
    t_end_ns: int | None = None

    @property
    def valid(self) -> npt.NDArray[np.bool_]:
        return (self.ranges > 0) & np.isfinite(self.ranges)

    @property
    def timed(self) -> bool:
        """Whether the beams have times of their own (a sweep that may be skewed)."""
        return (
            self.t_start_ns is not None
            and self.t_end_ns is not None
            and self.t_end_ns != self.t_start_ns
            and len(self.ranges) > 1
        )

    def beam_offsets_s(self) -> FloatArray:
        """Time of each beam with a return (as :meth:`points` orders them), s after ``t_ns``.

        All zeros for an instantaneous scan.
        """
        n = len(self.ranges)
        if not self.timed:
            return np.zeros(int(np.count_nonzero(self.valid)))
        assert self.t_start_ns is not None and self.t_end_ns is not None
        # relative to t_ns in integer ns first: absolute stamps (1e18 ns) in float64
        # would lose the sub-microsecond steps between beams
        t0 = (self.t_start_ns - self.t_ns) / 1e9
        span = (self.t_end_ns - self.t_start_ns) / 1e9
        frac = np.arange(n, dtype=np.float64) / (n - 1)
        return np.asarray((t0 + frac * span)[self.valid], dtype=np.float64)

    def points(self) -> FloatArray:
        """End points (N x 2) of the beams with a return, sensor frame."""
        ok = self.valid
        r, a = self.ranges[ok], self.angles[ok]
        return np.column_stack((r * np.cos(a), r * np.sin(a)))


def session_scans(folder: Path, max_range: float = 8.0) -> list[Scan2D]:
    """Every LiDAR revolution of a session folder, in capture order.

    The time given to a revolution is its middle: without de-skewing, ICP
    aligns the scan as a whole, which is closest to the pose at mid-sweep;
    de-skewing (:mod:`station.lidar.deskew`) brings every beam to that time,
    using the first and last beams' times that each scan keeps.
    ``max_range`` defaults to the simulated LiDAR's (only the grid's clearing
    of no-return beams uses it). Only the records' ``lidar`` field is decoded.
    """
    out: list[Scan2D] = []
    for rec in open_session(Path(folder)).iter_records(fields=("lidar",)):
        for s in rec.lidar:
            a, r = s.as_arrays()
            mid = (s.t_start_ns + s.t_end_ns) // 2
            out.append(Scan2D(mid, a, r, max_range, t_start_ns=s.t_start_ns, t_end_ns=s.t_end_ns))
    out.sort(key=lambda s: s.t_ns)
    return out


def poses_at(traj: Trajectory, t_ns: np.ndarray) -> FloatArray:
    """(x, y, theta) at ``t_ns``, interpolated with the heading unwrapped; NaN outside."""
    t = traj.t_ns.astype(np.float64)
    q = np.asarray(t_ns, dtype=np.float64)
    theta = np.unwrap(traj.theta)
    out = np.column_stack(
        (np.interp(q, t, traj.x), np.interp(q, t, traj.y), np.interp(q, t, theta))
    ).astype(np.float64)
    out[(q < t[0]) | (q > t[-1])] = np.nan
    return out
