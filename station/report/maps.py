"""The report's occupancy-grid maps: one from the ground truth, one per pose source, and scores.

A map drawn from a method's poses is as good as the poses: a heading error
turns the walls, drift doubles them. So every pose source of a session with
LiDAR scans draws a map from the same scans, and each map is scored against
the reference map, drawn from the ground-truth poses, with
:func:`station.lidar.grid.map_agreement`: the share of the map's occupied
cells within one cell of the reference's ("its walls are real walls") and
the share of the reference's found in the map ("the real walls are there").
A method's poses are its trajectory anchored at the ground truth's first pose
(what a robot started at a known pose would have drawn), as in the report's
trajectory figures.

Choices, measured on a 60 s simulated session (419 scans of 360 beams):

- 0.05 m cells (``station map``'s default): a map of a minute's scans takes
  about 0.1 s to build; its PNG 0.02 s (:mod:`station.lidar.map_picture`, 100 dpi,
  800 px wide; through matplotlib it was 0.28 s).
- A no-return beam clears nothing: in the simulator a missing return is a
  dropout in front of a wall, not free space out to the maximum range, and
  clearing along it fills the outside of the arena with noise (the scores
  count occupied cells only, so they do not change).
- Every beam is drawn from its pose at its own time along the trajectory
  (:func:`station.lidar.deskew.deskew_along`): drawn from the scan's one
  pose, a robot turning at 1.7 rad/s smears the walls a quarter metre thick.
- At most :data:`MAX_SCANS` scans, evenly spaced over the session: an hour
  (25,000 scans) drawn into ten maps took 40 s, and a map of one room does
  not change from its thousandth scan on (a 10-minute simulated session of
  4,199 scans, maps from rotary, rotary+gyro and the IMU: both shares
  within 0.03 of those from 2,000 scans but the IMU's reference share, a
  noisy 0.64 / 0.48 / 0.58 at 2,000 / 1,000 / 600 scans; 0.6 s of CPU a map
  against 1.4 s). A minute's session (420 scans) draws all its scans.
- Every map uses the same scans: those inside the time span of every
  trajectory (ground truth and methods), so no map is scored on more or
  fewer walls than another.
- A map covers the reference's area and its own walls, cut at
  :data:`MAX_GROWTH_M` around the reference (a method that drifts away
  kilometres would otherwise ask for a grid of gigabytes); its lattice is
  the reference's, so cells line up exactly.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.trajectory import Trajectory
from station.lidar.deskew import deskew_along
from station.lidar.grid import OccupancyGrid, map_agreement, save_png
from station.lidar.scans import FloatArray, Scan2D, poses_at

RESOLUTION_M = 0.05
TOLERANCE_CELLS = 1
MARGIN_M = 0.5  # around the walls and the path
MAX_GROWTH_M = 10.0  # how far a method's map may reach beyond the reference's area
MAX_SCANS = 1000  # scans drawn into each map, evenly spaced over the session
DPI = 100

Box = tuple[float, float, float, float]
Pose = tuple[float, float, float]


@dataclass(frozen=True)
class MapScore:
    name: str
    in_reference: float | None  # share of its occupied cells near the reference's; None: none
    reference_in: float | None  # share of the reference's occupied cells near its own
    occupied_cells: int
    png: Path
    clipped: bool  # part of its walls fell beyond MAX_GROWTH_M and are not in the map


@dataclass(frozen=True)
class MapSection:
    reference_source: str
    resolution_m: float
    tolerance_cells: int
    scans: int  # scans drawn into every map
    scans_total: int
    reference: MapScore
    methods: list[MapScore]
    seconds: float  # building, scoring and drawing them all

    def to_json(self, relative_to: Path) -> dict[str, object]:
        def one(m: MapScore) -> dict[str, object]:
            return {
                "in_reference": m.in_reference,
                "reference_in": m.reference_in,
                "occupied_cells": m.occupied_cells,
                "png": str(_relative(m.png, relative_to)),
                "clipped": m.clipped,
            }

        return {
            "reference_poses": self.reference_source,
            "resolution_m": self.resolution_m,
            "tolerance_cells": self.tolerance_cells,
            "scans": self.scans,
            "scans_total": self.scans_total,
            "reference": one(self.reference),
            "methods": {m.name: one(m) for m in self.methods},
        }


def _relative(path: Path, root: Path) -> Path:
    try:
        return path.relative_to(root)
    except ValueError:
        return path


def slug(name: str) -> str:
    """A file name for a method (``rotary+gyro`` -> ``rotary_gyro``)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "map"


def _grow(ref: Box, own: Box, res: float) -> tuple[Box, bool]:
    """``ref`` grown by whole cells to cover ``own``, at most MAX_GROWTH_M a side."""
    cap = math.floor(MAX_GROWTH_M / res)
    grow = [
        math.ceil(max(ref[0] - own[0], 0.0) / res - 1e-9),
        math.ceil(max(ref[1] - own[1], 0.0) / res - 1e-9),
        math.ceil(max(own[2] - ref[2], 0.0) / res - 1e-9),
        math.ceil(max(own[3] - ref[3], 0.0) / res - 1e-9),
    ]
    clipped = any(g > cap for g in grow)
    g = [min(v, cap) for v in grow]
    box = (ref[0] - g[0] * res, ref[1] - g[1] * res, ref[2] + g[2] * res, ref[3] + g[3] * res)
    return box, clipped


def _as_poses(poses: FloatArray) -> list[Pose]:
    return [(float(p[0]), float(p[1]), float(p[2])) for p in poses]


def _grid(scans: list[Scan2D], poses: FloatArray, box: Box) -> OccupancyGrid:
    return OccupancyGrid.from_scans(
        scans,
        _as_poses(poses),
        RESOLUTION_M,
        extent=box,
        no_return_range=0.0,
    )


def _share(v: float) -> float | None:
    return None if math.isnan(v) else v


def _title(name: str, a: float | None, b: float | None, clipped: bool) -> str:
    if a is None or b is None:
        return f"{name}: no walls to compare"
    cut = " (cut: drifted off)" if clipped else ""
    what = f"{a:.0%} of its walls match the reference, {b:.0%} of the reference's in it{cut}"
    # a long name on a line of its own: the title would run past the figure
    return f"{name}:{chr(10) if len(name) > 14 else ' '}{what}"


def _path_in(poses: FloatArray, box: Box) -> FloatArray:
    """The path's (x, y), broken (NaN) where it leaves the map: the figure keeps the map's frame."""
    xy = poses[:, :2].copy()
    out = (xy[:, 0] < box[0]) | (xy[:, 1] < box[1]) | (xy[:, 0] > box[2]) | (xy[:, 1] > box[3])
    xy[out] = np.nan
    return xy


def session_maps(
    scans: list[Scan2D],
    scan_t_ns: np.ndarray,
    reference: Trajectory,
    reference_source: str,
    sources: list[tuple[str, Trajectory]],
    out: Path,
) -> MapSection | None:
    """Draw and score the maps; None when no scan falls inside every trajectory's time span.

    ``sources`` are (name, trajectory in the reference's frame); the PNGs go to ``out``.
    """
    start = time.perf_counter()
    t = np.asarray(scan_t_ns, dtype=np.int64)
    ref_poses = poses_at(reference, t)
    all_poses = [poses_at(traj, t) for _, traj in sources]
    keep = np.isfinite(ref_poses).all(axis=1)
    for p in all_poses:
        keep &= np.isfinite(p).all(axis=1)
    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        return None
    if len(idx) > MAX_SCANS:
        idx = idx[np.linspace(0, len(idx) - 1, MAX_SCANS).round().astype(np.intp)]
    used = [scans[i] for i in idx]
    ref_poses = ref_poses[idx]
    out.mkdir(parents=True, exist_ok=True)

    ref_scans = deskew_along(used, reference)
    ref_box = OccupancyGrid.extent_for(ref_scans, _as_poses(ref_poses), MARGIN_M)
    # one extent for every map (the reference's, grown over each method's walls, capped),
    # so the pictures compare side by side
    own_scans = [deskew_along(used, traj) for _, traj in sources]  # each beam at its pose
    box, clipped_by = ref_box, []
    for scans_k, poses in zip(own_scans, all_poses, strict=True):
        own = OccupancyGrid.extent_for(scans_k, _as_poses(poses[idx]), MARGIN_M)
        box, _ = _grow(box, own, RESOLUTION_M)
        clipped_by.append(_grow(ref_box, own, RESOLUTION_M)[1])
    box, _ = _grow(ref_box, box, RESOLUTION_M)  # (the cap holds for the union too)
    ref_grid = _grid(ref_scans, ref_poses, box)
    ref_png = save_png(
        ref_grid,
        out / "reference.png",
        ref_poses[:, :2],
        title=f"reference map: ground-truth poses ({reference_source})",
        dpi=DPI,
    )
    ref_score = MapScore(
        "reference", 1.0, 1.0, int(ref_grid.occupied().sum()), ref_png, clipped=False
    )
    scores = []
    for (name, _traj), poses, scans_k, clipped in zip(
        sources, all_poses, own_scans, clipped_by, strict=True
    ):
        p = poses[idx]
        grid = _grid(scans_k, p, box)
        a, b = (_share(v) for v in map_agreement(grid, ref_grid, TOLERANCE_CELLS))
        png = save_png(
            grid,
            out / f"{slug(name)}.png",
            _path_in(p, box),
            title=_title(name, a, b, clipped),
            dpi=DPI,
        )
        scores.append(MapScore(name, a, b, int(grid.occupied().sum()), png, clipped))
    return MapSection(
        reference_source=reference_source,
        resolution_m=RESOLUTION_M,
        tolerance_cells=TOLERANCE_CELLS,
        scans=len(used),
        scans_total=len(scans),
        reference=ref_score,
        methods=scores,
        seconds=time.perf_counter() - start,
    )
