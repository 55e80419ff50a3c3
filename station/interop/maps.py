"""Occupancy grids of a session for export: the report's maps, as grids rather than pictures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shared.trajectory import Trajectory
from station.lidar.deskew import deskew_along
from station.lidar.grid import OccupancyGrid
from station.lidar.scans import poses_at, session_scans
from station.report.maps import MARGIN_M, RESOLUTION_M


def grids_for(
    folder: Path, sources: list[tuple[str, Trajectory]]
) -> list[tuple[str, OccupancyGrid]]:
    """One grid per (name, trajectory in map), all on the first source's area; [] without scans.

    As in the report, only the scans inside every trajectory's time span are
    drawn, each beam from its own time's pose, and a no-return beam clears
    nothing (in the simulator it is a dropout, not free space).
    """
    scans = session_scans(folder)
    if not scans or not sources:
        return []
    t = np.array([s.t_ns for s in scans], dtype=np.int64)
    poses = [poses_at(traj, t) for _, traj in sources]
    keep = np.logical_and.reduce([np.isfinite(p).all(axis=1) for p in poses])
    idx = np.flatnonzero(keep)
    if not len(idx):
        return []
    used = [scans[i] for i in idx]
    out: list[tuple[str, OccupancyGrid]] = []
    box: tuple[float, float, float, float] | None = None
    for (name, traj), p in zip(sources, poses, strict=True):
        own = deskew_along(used, traj)
        ps = [(float(a), float(b), float(c)) for a, b, c in p[idx]]
        if box is None:
            box = OccupancyGrid.extent_for(own, ps, MARGIN_M)
        grid = OccupancyGrid.from_scans(own, ps, RESOLUTION_M, extent=box, no_return_range=0.0)
        out.append((name, grid))
    return out
