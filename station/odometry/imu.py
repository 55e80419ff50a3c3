"""Purely inertial odometry: gyro heading, position by integrating the accelerometer twice.

The accelerometer measures the body's acceleration in its own frame (x
forward, y left; gravity is on z and is not used on a flat floor); rotated
into the world by the gyro heading and integrated twice it gives position.
Any error in acceleration grows quadratically in position, a bias error of
0.01 m/s^2 is half a metre after 10 s, so this drifts fast, and that is the
point of having it in the comparison: it is what the IMU alone can do. The
biases are estimated while the encoders say the robot stands still (see
``inertial``); nothing else from the encoders is used, in particular no
zero-velocity resets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.trajectory import Trajectory
from station.odometry.inertial import StillParams, backward_integral, gyro_heading, imu_bias
from station.odometry.integrate import at_records
from station.odometry.source import OdometryInput


@dataclass(frozen=True)
class ImuParams(StillParams):
    """Only the standstill detection (for the biases): the IMU has no geometry."""


def imu_only(data: OdometryInput, p: ImuParams) -> Trajectory:
    data.require_imu("imu odometry")
    theta = gyro_heading(data, p)
    windows = p.windows(data)
    a = data.accel[:, :2]
    a = a - imu_bias(data, a, windows, "accelerometer")
    t = data.imu_t
    dt = np.diff(t, prepend=t[0]) / 1e9
    # the body turned during the sample's interval: rotate by the heading at its middle
    mid = theta - 0.5 * np.diff(theta, prepend=theta[0])
    c, s = np.cos(mid), np.sin(mid)
    ax = c * a[:, 0] - s * a[:, 1]
    ay = s * a[:, 0] + c * a[:, 1]
    # the robot is taken to be at rest at the first sample: nothing tells its speed
    vx, vy = backward_integral(t, ax), backward_integral(t, ay)
    x, y = np.cumsum(vx * dt), np.cumsum(vy * dt)
    return at_records(data, t, x, y, theta)
