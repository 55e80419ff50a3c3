"""Odometry methods: a session's records to a timed SE(2) trajectory, one module per idea.

- ``source``: the one place a SOURCE becomes streams (:func:`load_source`)
- ``params``: per-method parameters, defaults from the session's config, TOML overrides
- ``tracks``: each track's travel from the rotary or optical encoders
- ``integrate``: dead reckoning, and poses at the record times
- ``kinematics``: ``rotary``, ``optical`` (differential / skid-steer kinematics)
- ``inertial``: gyro heading and IMU biases from standstills
- ``imu``: purely inertial odometry
- ``encoder_gyro``: ``rotary+gyro``, ``optical+gyro``
- ``ekf``: the extended Kalman filter
- ``calibrated``: fitted effective track width and scale factors
- ``errors``: anchored / aligned comparison with a reference (ATE)
- ``methods``: the registry :data:`METHODS`
"""

from station.odometry.methods import METHODS, Method, get_method
from station.odometry.source import OdometryError, OdometryInput, load_source

__all__ = ["METHODS", "Method", "OdometryError", "OdometryInput", "get_method", "load_source"]
