"""Dead reckoning: planar poses from increments, and those poses at the record times.

Every method ends here: it turns its sensor stream into per-sample increments
of distance and heading, :func:`dead_reckon` adds them up, and
:func:`at_records` gives one pose per record (the methods run on the
high-rate stream, which includes the record times, and only the result is
sampled). Trajectories start at the origin, heading 0, at the first record:
odometry knows only relative motion, and an evaluation aligns or anchors it.
"""

from __future__ import annotations

import numpy as np

from shared.trajectory import Trajectory
from station.odometry.source import FloatArray, IntArray, OdometryInput


def dead_reckon(
    ds: FloatArray, dtheta: FloatArray, theta0: float = 0.0
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Cumulative (x, y, theta) from per-step distance and heading change.

    Each step moves along the heading at its middle, theta_prev + dtheta / 2:
    exact for the constant-curvature arc a step is, to second order, and the
    scheme the simulator integrates with, so a simulated robot without slip
    is reproduced to the encoders' quantization.
    """
    theta = theta0 + np.cumsum(dtheta)
    mid = theta - 0.5 * dtheta
    return np.cumsum(ds * np.cos(mid)), np.cumsum(ds * np.sin(mid)), theta


def at_records(
    data: OdometryInput, t: IntArray, x: FloatArray, y: FloatArray, theta: FloatArray
) -> Trajectory:
    """The stream's poses at the record times, relative to the pose at the first record.

    The record times are in the stream (see ``source``), so the interpolation
    only matters for records without a reading, and for records before the
    first or after the last sample, which hold the nearest pose.
    """
    tq = data.t_ns.astype(np.float64)
    ts = t.astype(np.float64)
    px, py, pth = np.interp(tq, ts, x), np.interp(tq, ts, y), np.interp(tq, ts, theta)
    c, s = np.cos(pth[0]), np.sin(pth[0])
    dx, dy = px - px[0], py - py[0]
    return Trajectory(data.t_ns, c * dx + s * dy, -s * dx + c * dy, pth - pth[0])
