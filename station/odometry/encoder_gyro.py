"""Encoder distance with gyro heading: the usual cure for skid-steer rotation errors.

The tracks' mean travel is a good measure of distance (the tracks slip a
little forward), but their difference is a poor measure of rotation (they
skid sideways in every turn, by tens of percent). The gyro measures rotation
directly, and once its bias is taken out (estimated while the encoders say
the robot stands still, ``inertial``) it drifts by well under a degree a
minute. So: distance from the encoder, heading from the gyro.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.trajectory import Trajectory
from station.odometry.inertial import StillParams, gyro_heading
from station.odometry.integrate import at_records
from station.odometry.params import param
from station.odometry.source import OdometryInput
from station.odometry.tracks import distance_per_count, track_distances


@dataclass(frozen=True)
class RotaryGyroParams(StillParams):
    sprocket_radius: float = param(0.03, "m, the encoders sit on the sprocket shafts", gt=0)
    rotary_counts_per_rev: int = param(80, "quadrature counts per sprocket revolution", gt=0)


@dataclass(frozen=True)
class OpticalGyroParams(StillParams):
    sprocket_radius: float = param(0.03, "m, the encoders sit on the sprocket shafts", gt=0)
    optical_counts_per_rev: int = param(40, "optical counts per sprocket revolution", gt=0)
    sign_lag_s: float = param(
        0.12, "s, motor lag: a track's direction is its lagged set-point's sign", ge=0
    )


def _encoder_gyro(
    data: OdometryInput, encoder: str, metres: float, sign_lag_s: float, still: StillParams
) -> Trajectory:
    t, left, right = track_distances(data, encoder, metres, sign_lag_s=sign_lag_s)
    heading = gyro_heading(data, still)
    theta = np.interp(t.astype(np.float64), data.imu_t.astype(np.float64), heading)
    centre = 0.5 * (left + right)
    ds = np.diff(centre, prepend=centre[0])
    mid = 0.5 * (theta + np.concatenate([theta[:1], theta[:-1]]))
    x, y = np.cumsum(ds * np.cos(mid)), np.cumsum(ds * np.sin(mid))
    return at_records(data, t, x, y, theta)


def rotary_gyro(data: OdometryInput, p: RotaryGyroParams) -> Trajectory:
    m = distance_per_count(p.sprocket_radius, p.rotary_counts_per_rev)
    return _encoder_gyro(data, "rotary", m, 0.0, p)


def optical_gyro(data: OdometryInput, p: OpticalGyroParams) -> Trajectory:
    m = distance_per_count(p.sprocket_radius, p.optical_counts_per_rev)
    return _encoder_gyro(data, "optical", m, p.sign_lag_s, p)
