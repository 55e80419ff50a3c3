"""The registry of odometry methods: name, one-line description, parameters, function.

``station odometry --list`` and the comparison report enumerate
:data:`METHODS`; each entry runs as ``method.run(data)`` (the session's
defaults) or ``method.run(data, method.params_for(data, overrides))`` and
gives one pose per record, at the record times, starting at the origin.
``calibrated`` alone needs parameters from a fit first (its entry's
``fit``; ``fit(...).params``, or a saved params file): without them it
refuses rather than quietly being ``rotary``. ``icp`` and ``generalized``
need LiDAR scans (``generalized`` an IMU too) and refuse a source without.
The table itself and :class:`Method` are ``station.odometry.registry``'s, so
that a method (SLAM's odometry input) can look another up without importing this.
"""

from __future__ import annotations

from station.odometry.calibrated import CalibratedParams, calibrated
from station.odometry.calibrated import fit as fit_calibrated
from station.odometry.ekf import EkfParams, ekf
from station.odometry.encoder_gyro import (
    OpticalGyroParams,
    RotaryGyroParams,
    optical_gyro,
    rotary_gyro,
)
from station.odometry.imu import ImuParams, imu_only
from station.odometry.kinematics import OpticalParams, RotaryParams, optical, rotary
from station.odometry.lidar_methods import GeneralizedParams, IcpParams, generalized, icp
from station.odometry.registry import METHODS, Method, get_method
from station.odometry.slam_methods import SlamParams, slam_graph, slam_rbpf

_OPTICAL_SIGN = (
    "optical counts have no direction: each track's sign is its drive set-point's "
    "(a zero set-point keeps the previous sign), lagged by sign_lag_s, the motors' response time"
)

METHODS.update(
    (m.name, m)
    for m in (
        Method(
            "rotary",
            "track kinematics from the rotary (signed quadrature) encoders, physical track width",
            RotaryParams,
            rotary,
        ),
        Method(
            "optical",
            f"track kinematics from the optical encoders; {_OPTICAL_SIGN}",
            OpticalParams,
            optical,
        ),
        Method(
            "imu",
            "purely inertial: gyro heading, accelerometer integrated twice (biases taken "
            "while the encoders say the robot stands still); drifts fast",
            ImuParams,
            imu_only,
        ),
        Method(
            "rotary+gyro",
            "distance from the rotary encoders, heading from the bias-corrected gyro",
            RotaryGyroParams,
            rotary_gyro,
        ),
        Method(
            "optical+gyro",
            f"distance from the optical encoders, heading from the gyro; {_OPTICAL_SIGN}",
            OpticalGyroParams,
            optical_gyro,
        ),
        Method(
            "ekf",
            "extended Kalman filter (x, y, theta, v, w) fusing the raw encoder speeds and "
            "gyro samples",
            EkfParams,
            ekf,
        ),
        Method(
            "calibrated",
            "track kinematics with an effective track width and per-side scale factors "
            "fitted to ground truth (needs a calibration)",
            CalibratedParams,
            calibrated,
            fit=fit_calibrated,
        ),
        Method(
            "icp",
            "LiDAR scan matching (ICP, scan-to-local-map by default) chained; its guesses from "
            "the source's own odometry if any (a CARMEN log's ODOM), else constant velocity",
            IcpParams,
            icp,
            shares="scan_matching",
        ),
        Method(
            "generalized",
            "generalized odometry (the Generalized Odometry paper): speed from the ICP poses, "
            "heading from the bias-corrected gyro, integrated at the IMU rate; no encoders",
            GeneralizedParams,
            generalized,
            shares="scan_matching",
        ),
        Method(
            "slam-graph",
            "pose-graph SLAM: robust ICP front end (guesses from the odometry parameter), "
            "loop closures verified by their fit, optimised with GTSAM",
            SlamParams,
            slam_graph,
            shares="slam_front",
        ),
        Method(
            "slam-rbpf",
            "Rao-Blackwellized particle filter SLAM as GMapping (the third paper's): scan-matched "
            "proposal, likelihood weights, adaptive resampling",
            SlamParams,
            slam_rbpf,
            shares="slam_front",
        ),
    )
)

__all__ = ["METHODS", "Method", "get_method"]
