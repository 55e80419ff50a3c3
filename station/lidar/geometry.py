"""Wall geometry: ray casting against segments, for tests, the bench and reference maps.

The simulator's arena is a rectangle of walls; the station does not import
``robot``, so the few lines that cast rays against segments live here too
(the same maths as ``robot.devices.sim.sensors.SimLidar``).
"""

from __future__ import annotations

import numpy as np

from station.lidar.scans import FloatArray


def arena_walls(width: float, height: float) -> FloatArray:
    """The arena rectangle as segments (x0, y0, x1, y1), as the simulator has it."""
    w, h = width, height
    return np.array([[0, 0, w, 0], [w, 0, w, h], [w, h, 0, h], [0, h, 0, 0]], dtype=np.float64)


def raycast(
    walls: FloatArray, pose: tuple[float, float, float], angles: FloatArray, max_range: float
) -> FloatArray:
    """Ranges from ``pose`` along ``angles`` (sensor frame) to the nearest wall; 0 = none."""
    ox, oy, th = pose
    ang = th + np.asarray(angles, dtype=np.float64)
    dx, dy = np.cos(ang), np.sin(ang)
    best = np.full(len(ang), np.inf)
    for x0, y0, x1, y1 in walls:
        ex, ey = x1 - x0, y1 - y0
        den = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((x0 - ox) * ey - (y0 - oy) * ex) / den
            u = ((x0 - ox) * dy - (y0 - oy) * dx) / den
        hit = (np.abs(den) > 1e-12) & (s > 0) & (u >= 0) & (u <= 1)
        best = np.where(hit & (s < best), s, best)
    best[~np.isfinite(best) | (best > max_range)] = 0.0
    return best


def wall_points(walls: FloatArray, spacing: float) -> FloatArray:
    """Points along every wall, ``spacing`` apart (a reference map's occupied cells)."""
    out = []
    for x0, y0, x1, y1 in walls:
        n = max(2, int(np.ceil(np.hypot(x1 - x0, y1 - y0) / spacing)) + 1)
        s = np.linspace(0.0, 1.0, n)
        out.append(np.column_stack((x0 + s * (x1 - x0), y0 + s * (y1 - y0))))
    return np.vstack(out)
