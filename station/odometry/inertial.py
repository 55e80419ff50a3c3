"""The gyro's heading and the IMU's bias, estimated while the encoders say the robot stands still.

A MEMS gyro reads a bias of the order of 0.01 rad/s (half a degree per
second of heading drift) that wanders slowly. Whenever no encoder count has
changed for a while the robot stands still, so whatever the IMU reads then is
bias (and, for the accelerometer's x and y, the tilt of the floor). Each
still period gives one estimate at its middle; between them the bias is
interpolated linearly, before the first and after the last it is held. The
raw high-rate samples are used, not the records' interpolated readings: a
10 Hz record rate would average over ten times fewer samples.

Integration is by the backward rectangle: a sample at t_k is what the sensor
saw over (t_{k-1}, t_k] (the simulator's samples are exactly that, and a real
IMU's low-pass filter makes its samples look back, too).
"""

from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass

import numpy as np

from station.odometry.params import MethodParams, param
from station.odometry.source import FloatArray, IntArray, OdometryInput
from station.odometry.tracks import OdometryWarning


@dataclass(frozen=True)
class StillParams(MethodParams):
    """The standstill detection, shared by every method that uses the IMU."""

    still_min_s: float = param(1.0, "s without an encoder count that may be a standstill", gt=0)
    still_settle_s: float = param(0.5, "s cut after the last count (the tracks coast)", ge=0)
    still_lead_s: float = param(0.25, "s cut before the next count (motion shows late)", ge=0)

    def windows(self, data: OdometryInput) -> list[tuple[int, int]]:
        return still_windows(data, self.still_min_s, self.still_settle_s, self.still_lead_s)


def still_windows(
    data: OdometryInput, min_s: float, settle_s: float, lead_s: float
) -> list[tuple[int, int]]:
    """(start, stop) ns of the periods in which no encoder channel changed, trimmed.

    A gap of at least ``min_s`` between two count changes is a standstill.
    The robot coasts into it (a first-order motor decays: the last fraction of
    a count takes several time constants), so ``settle_s`` is cut after the
    last count; and it starts out of it before the first count shows, so
    ``lead_s`` is cut before that.
    """
    t = data.enc_t
    if len(t) < 2:
        return []
    changed = np.any(np.diff(data.enc_counts, axis=0) != 0, axis=1)
    # times at which something changed, plus the stream's ends as boundaries
    edges = np.concatenate([[t[0]], t[1:][changed], [t[-1]]])
    out = []
    min_ns, settle_ns, lead_ns = (round(v * 1e9) for v in (min_s, settle_s, lead_s))
    for a, b in itertools.pairwise(edges):
        if b - a >= min_ns:
            lo = a + (settle_ns if a != t[0] else 0)  # the stream's start is not a stop
            hi = b - (lead_ns if b != t[-1] else 0)
            if hi > lo:
                out.append((int(lo), int(hi)))
    return out


def imu_bias(
    data: OdometryInput, values: FloatArray, windows: list[tuple[int, int]], what: str
) -> FloatArray:
    """The bias of ``values`` (IMU samples x columns) at every IMU sample time."""
    centres, means = [], []
    for lo, hi in windows:
        inside = (data.imu_t >= lo) & (data.imu_t <= hi)
        if inside.sum() >= 10:
            centres.append(0.5 * (lo + hi))
            means.append(values[inside].mean(axis=0))
    if not centres:
        warnings.warn(
            f"{data.name}: the robot never stood still long enough to estimate the {what} "
            "bias: taken as zero",
            OdometryWarning,
            stacklevel=3,
        )
        return np.zeros_like(values)
    c = np.asarray(centres)
    m = np.asarray(means)
    t = data.imu_t.astype(np.float64)
    return np.column_stack([np.interp(t, c, m[:, j]) for j in range(values.shape[1])])


def gyro_heading(data: OdometryInput, still: StillParams) -> FloatArray:
    """Heading (rad, unwrapped, 0 at the first IMU sample) at every IMU sample time."""
    data.require_imu("the gyro heading")
    windows = still.windows(data)
    gz = data.gyro[:, 2:3]
    rate = (gz - imu_bias(data, gz, windows, "gyro"))[:, 0]
    return backward_integral(data.imu_t, rate)


def backward_integral(t: IntArray, rate: FloatArray) -> FloatArray:
    """Integral of ``rate`` from the first sample, each sample covering the interval before it."""
    dt = np.diff(t, prepend=t[0]) / 1e9
    return np.asarray(np.cumsum(rate * dt), dtype=np.float64)
