"""A floor bigger than the camera's arena, for LiDAR work: a map_server map and a route.

A 20 m x 12 m floor: a loop of 2.9 m wide corridors round a block of three
rooms, with pillars and door jambs along the corridors (without them a
corridor is the same everywhere along it). The simulator's LiDAR reads it
with ``[sim.lidar] world_map`` (the camera stays over its arena); the tests
close a loop in it and ``bench/slam.py`` drives laps of its corridors.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from station.lidar.grid import OccupancyGrid, save_map_server

RES = 0.05
SIZE_M = (20.0, 12.0)
#: the corridors' centre line, anticlockwise from the bottom left corner
CORNERS = ((1.55, 1.55), (18.45, 1.55), (18.45, 10.45), (1.55, 10.45))


def write_floor(folder: Path, name: str = "floor") -> Path:
    """Write the floor as ``name``.pgm + ``name``.yaml in ``folder``; the YAML's path."""
    occ = np.zeros((int(SIZE_M[1] / RES), int(SIZE_M[0] / RES)), bool)

    def box(x0: float, y0: float, x1: float, y1: float) -> None:
        occ[int(y0 / RES) : int(y1 / RES) + 1, int(x0 / RES) : int(x1 / RES) + 1] = True

    walls = [(0, 0, 20, 0.1), (0, 11.9, 20, 12), (0, 0, 0.1, 12), (19.9, 0, 20, 12)]
    walls += [(3, 3, 17, 3.1), (3, 8.9, 17, 9), (3, 3, 3.1, 9), (16.9, 3, 17, 9)]
    walls += [(8, 3, 8.1, 9), (12, 3, 12.1, 9)]  # rooms inside the block
    for x in (5.0, 10.0, 14.5):  # pillars and doors' jambs: features along the corridors
        walls += [(x, 0.1, x + 0.2, 0.6), (x, 11.4, x + 0.2, 11.9)]
    for y in (5.0, 7.5):
        walls += [(0.1, y, 0.6, y + 0.2), (19.4, y, 19.9, y + 0.2)]
    for w in walls:
        box(*w)
    lo = np.where(occ, 4.0, -4.0)
    save_map_server(OccupancyGrid(RES, (0.0, 0.0), lo), folder, name)
    return folder / f"{name}.yaml"


def lap_script(seconds: float, speed: float = 0.3, turn_rate: float = 0.6) -> str:
    """A drive script (TOML segments) of laps round the corridors for ``seconds``.

    Open loop: it stays in the corridors only on a robot without slip (the
    bench's config turns the simulator's slip off).
    """
    segs: list[tuple[float, float, float]] = []
    total = 0.0
    k = 0
    while total < seconds:
        a, b = CORNERS[k % 4], CORNERS[(k + 1) % 4]
        for seg in (
            (speed, 0.0, math.dist(a, b) / speed),
            (0.0, turn_rate, math.pi / 2 / turn_rate),
        ):
            segs.append(seg)
            total += seg[2]
        k += 1
    return "".join(
        f"[[segments]]\nlinear = {v}\nangular = {w}\nduration = {d:.4f}\n" for v, w, d in segs
    )
