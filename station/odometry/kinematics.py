"""Wheel (track) kinematics: the robot's motion from how far each track moved.

Differential / skid-steer kinematics (seed 001, equations 3-5 and 8-10): with
the tracks' travel d_L, d_R over a step and the track width B,

    distance   ds     = (d_R + d_L) / 2
    rotation   dtheta = (d_R - d_L) / B

integrated along the heading (``integrate.dead_reckon``). On a tracked robot
the tracks skid sideways in every turn, so the body turns slower than
(d_R - d_L) / B: with the physical B this over-estimates rotation, which is
what the ``calibrated`` method corrects with an effective B.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.trajectory import Trajectory
from station.odometry.integrate import at_records, dead_reckon
from station.odometry.params import MethodParams, param
from station.odometry.source import FloatArray, IntArray, OdometryInput
from station.odometry.tracks import distance_per_count, track_distances


def track_odometry(
    t: IntArray,
    left: FloatArray,
    right: FloatArray,
    track_width: float,
    *,
    scale_left: float = 1.0,
    scale_right: float = 1.0,
    curvature_bias: float = 0.0,
) -> tuple[IntArray, FloatArray, FloatArray, FloatArray]:
    """(t, x, y, theta) on the stream from cumulative track travel.

    ``scale_*`` multiply each track's travel into distance over the ground;
    ``curvature_bias`` (rad per metre driven) is the heading drift of a robot
    whose sides differ; both are 1 and 0 except for the calibrated method.
    """
    dl = np.diff(left, prepend=left[0])
    dr = np.diff(right, prepend=right[0])
    ds = 0.5 * (scale_left * dl + scale_right * dr)
    dth = (dr - dl) / track_width + curvature_bias * 0.5 * (dl + dr)
    x, y, th = dead_reckon(ds, dth)
    return t, x, y, th


@dataclass(frozen=True)
class RotaryParams(MethodParams):
    track_width: float = param(0.36, "m, between the track centre lines", gt=0)
    sprocket_radius: float = param(0.03, "m, the encoders sit on the sprocket shafts", gt=0)
    rotary_counts_per_rev: int = param(80, "quadrature counts per sprocket revolution", gt=0)


@dataclass(frozen=True)
class OpticalParams(MethodParams):
    track_width: float = param(0.36, "m, between the track centre lines", gt=0)
    sprocket_radius: float = param(0.03, "m, the encoders sit on the sprocket shafts", gt=0)
    optical_counts_per_rev: int = param(40, "optical counts per sprocket revolution", gt=0)
    sign_lag_s: float = param(
        0.12, "s, motor lag: a track's direction is its lagged set-point's sign", ge=0
    )


def rotary(data: OdometryInput, p: RotaryParams) -> Trajectory:
    m = distance_per_count(p.sprocket_radius, p.rotary_counts_per_rev)
    t, left, right = track_distances(data, "rotary", m)
    return at_records(data, *track_odometry(t, left, right, p.track_width))


def optical(data: OdometryInput, p: OpticalParams) -> Trajectory:
    m = distance_per_count(p.sprocket_radius, p.optical_counts_per_rev)
    t, left, right = track_distances(data, "optical", m, sign_lag_s=p.sign_lag_s)
    return at_records(data, *track_odometry(t, left, right, p.track_width))
