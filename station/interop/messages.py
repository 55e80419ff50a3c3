"""Standard ROS messages built from odomlab's numbers (rosbags' typestore, ROS 2 Humble).

One constructor per message kind, so the bag writer, the Foxglove bridge and
the tests build exactly the same messages. Angles follow REP 103 (counter-
clockwise, radians); a planar pose is a rotation about z.
"""

from __future__ import annotations

import math
from functools import cache
from typing import Any

import numpy as np
import numpy.typing as npt
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

FloatArray = npt.NDArray[np.float64]

MAP, ODOM, BASE, LASER, CAMERA = "map", "odom", "base_link", "laser", "camera"

#: device health -> DiagnosticStatus level (OK, WARN, ERROR)
_LEVELS = {"ok": 0, "degraded": 1, "lost": 2}


@cache
def typestore() -> Typestore:
    return get_typestore(Stores.ROS2_HUMBLE)


def _t(name: str) -> Any:
    return typestore().types[name]


def serialize(msg: Any) -> bytes:
    return bytes(typestore().serialize_cdr(msg, msg.__msgtype__))


def deserialize(data: bytes, msgtype: str) -> Any:
    return typestore().deserialize_cdr(data, msgtype)


def stamp_ns(msg: Any) -> int:
    """A message header's stamp in nanoseconds."""
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def header(t_ns: int, frame: str) -> Any:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return _t("std_msgs/msg/Header")(
        stamp=_t("builtin_interfaces/msg/Time")(sec=sec, nanosec=nsec), frame_id=frame
    )


def _vec(x: float, y: float, z: float) -> Any:
    return _t("geometry_msgs/msg/Vector3")(x=float(x), y=float(y), z=float(z))


def _quat_yaw(theta: float) -> Any:
    return _t("geometry_msgs/msg/Quaternion")(
        x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2)
    )


def pose(x: float, y: float, theta: float, z: float = 0.0) -> Any:
    pt = _t("geometry_msgs/msg/Point")(x=float(x), y=float(y), z=float(z))
    return _t("geometry_msgs/msg/Pose")(position=pt, orientation=_quat_yaw(theta))


def compressed_image(t_ns: int, jpeg: bytes, fmt: str = "jpeg") -> Any:
    return _t("sensor_msgs/msg/CompressedImage")(
        header=header(t_ns, CAMERA), format=fmt, data=np.frombuffer(jpeg, dtype=np.uint8)
    )


def camera_info(t_ns: int, width: int, height: int, K: FloatArray, dist: FloatArray) -> Any:
    """The calibration as ROS wants it: plumb_bob (k1, k2, p1, p2, k3), P = [K | 0]."""
    d = np.zeros(5)
    d[: min(5, len(dist))] = np.asarray(dist, dtype=np.float64).ravel()[:5]
    p = np.zeros((3, 4))
    p[:, :3] = K
    roi = _t("sensor_msgs/msg/RegionOfInterest")(
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    return _t("sensor_msgs/msg/CameraInfo")(
        header=header(t_ns, CAMERA),
        height=int(height),
        width=int(width),
        distortion_model="plumb_bob",
        d=d,
        k=np.asarray(K, dtype=np.float64).ravel(),
        r=np.eye(3).ravel(),
        p=p.ravel(),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def imu(t_ns: int, gyro: FloatArray, accel: FloatArray) -> Any:
    """No orientation estimate: orientation_covariance[0] = -1 (sensor_msgs/Imu's rule)."""
    no_orientation = np.zeros(9)
    no_orientation[0] = -1.0
    return _t("sensor_msgs/msg/Imu")(
        header=header(t_ns, BASE),
        orientation=_t("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=no_orientation,
        angular_velocity=_vec(*gyro),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=_vec(*accel),
        linear_acceleration_covariance=np.zeros(9),
    )


def laser_scan(
    t_start_ns: int,
    t_end_ns: int,
    angles: FloatArray,
    ranges: FloatArray,
    range_min: float,
    range_max: float,
) -> Any:
    """One revolution, beams in capture order; no return (range 0) is +inf (REP 117).

    The stamp is the first beam's time and ``time_increment`` the time between
    beams, so a de-skewing consumer can put every beam back at its own time.
    The angles are taken as evenly spaced from the first to the last (exact
    for the simulated LiDAR, which :func:`scan_arrays` gives back to the
    float32 step; an RPLIDAR's are within a fraction of a step).
    """
    n = len(ranges)
    a = np.unwrap(np.asarray(angles, dtype=np.float64))
    inc = float((a[-1] - a[0]) / (n - 1)) if n > 1 else 0.0
    r = np.asarray(ranges, dtype=np.float32).copy()
    r[~(r > 0)] = np.inf
    dt = (t_end_ns - t_start_ns) / 1e9
    return _t("sensor_msgs/msg/LaserScan")(
        header=header(t_start_ns, LASER),
        angle_min=float(a[0]) if n else 0.0,
        angle_max=float(a[-1]) if n else 0.0,
        angle_increment=inc,
        time_increment=dt / (n - 1) if n > 1 else 0.0,
        scan_time=dt,
        range_min=float(range_min),
        range_max=float(range_max),
        ranges=r,
        intensities=np.zeros(0, dtype=np.float32),
    )


def beam_step(increment: float, n: int) -> float:
    """The angle between beams: ``2 pi / n`` when the float32 field is that, rounded.

    A LaserScan's ``angle_increment`` is float32: for a full revolution of n
    beams (the simulated LiDAR's ``i * 2 pi / n``, a spinning driver's) it is
    off by up to half a float32 step, which over the beams moves the last
    one by ~3e-7 rad, one float32 step of an angle near 2 pi. ICP chains
    (scan-to-map) turn such a change into mm (measured in #15), so the exact
    value is taken back when the field is within two float32 steps of it.
    """
    full = 2 * math.pi / n if n > 0 else 0.0
    if n > 1 and abs(increment - full) <= 2 * float(np.spacing(np.float32(full))):
        return full
    return float(increment)


def scan_arrays(msg: Any) -> tuple[FloatArray, FloatArray]:
    """(angles, ranges) of a LaserScan in odomlab's convention (no return = 0)."""
    r = np.asarray(msg.ranges, dtype=np.float64).copy()
    a = msg.angle_min + beam_step(msg.angle_increment, len(r)) * np.arange(len(r))
    r[~np.isfinite(r) | (r < msg.range_min) | (r > msg.range_max)] = 0.0
    return np.asarray(np.mod(a, 2 * math.pi), dtype=np.float64), r


def joint_state(t_ns: int, names: list[str], positions: FloatArray) -> Any:
    return _t("sensor_msgs/msg/JointState")(
        header=header(t_ns, BASE),
        name=list(names),
        position=np.asarray(positions, dtype=np.float64),
        velocity=np.zeros(0),
        effort=np.zeros(0),
    )


def twist(linear: float, angular: float) -> Any:
    return _t("geometry_msgs/msg/Twist")(linear=_vec(linear, 0, 0), angular=_vec(0, 0, angular))


def twist_stamped(t_ns: int, linear: float, angular: float) -> Any:
    return _t("geometry_msgs/msg/TwistStamped")(
        header=header(t_ns, BASE), twist=twist(linear, angular)
    )


def diagnostics(t_ns: int, health: dict[str, str]) -> Any:
    """One DiagnosticStatus per device: ok -> OK, degraded -> WARN, lost -> ERROR."""
    status = []
    for name, text in sorted(health.items()):
        kind = text.split(":", 1)[0].strip()
        status.append(
            _t("diagnostic_msgs/msg/DiagnosticStatus")(
                level=_LEVELS.get(kind, 3),
                name=f"odomlab/{name}",
                message=text,
                hardware_id=name,
                values=[],
            )
        )
    return _t("diagnostic_msgs/msg/DiagnosticArray")(header=header(t_ns, ""), status=status)


def odometry(t_ns: int, frame: str, x: float, y: float, theta: float) -> Any:
    return _t("nav_msgs/msg/Odometry")(
        header=header(t_ns, frame),
        child_frame_id=BASE,
        pose=_t("geometry_msgs/msg/PoseWithCovariance")(
            pose=pose(x, y, theta), covariance=np.zeros(36)
        ),
        twist=_t("geometry_msgs/msg/TwistWithCovariance")(
            twist=twist(0.0, 0.0), covariance=np.zeros(36)
        ),
    )


def path(t_ns: int, frame: str, t: npt.NDArray[np.int64], xyt: FloatArray) -> Any:
    poses = [
        _t("geometry_msgs/msg/PoseStamped")(header=header(int(ti), frame), pose=pose(*p))
        for ti, p in zip(t, xyt, strict=True)
    ]
    return _t("nav_msgs/msg/Path")(header=header(t_ns, frame), poses=poses)


def transform(t_ns: int, parent: str, child: str, x: float, y: float, z: float, q: Any) -> Any:
    tr = _t("geometry_msgs/msg/Transform")(translation=_vec(x, y, z), rotation=q)
    return _t("geometry_msgs/msg/TransformStamped")(
        header=header(t_ns, parent), child_frame_id=child, transform=tr
    )


def planar_transform(t_ns: int, parent: str, child: str, x: float, y: float, theta: float) -> Any:
    return transform(t_ns, parent, child, x, y, 0.0, _quat_yaw(theta))


def camera_looking_down() -> Any:
    """A camera over the floor looking straight down: 180° about x (z into the floor)."""
    return _t("geometry_msgs/msg/Quaternion")(x=1.0, y=0.0, z=0.0, w=0.0)


def tf_message(transforms: list[Any]) -> Any:
    return _t("tf2_msgs/msg/TFMessage")(transforms=transforms)


def occupancy_grid(
    t_ns: int,
    resolution: float,
    origin: tuple[float, float],
    probabilities: FloatArray,
    known: npt.NDArray[np.bool_],
) -> Any:
    """Row 0 is the lowest y, as in nav_msgs (and station.lidar.grid); -1 = unknown."""
    h, w = probabilities.shape
    data = np.where(known, np.rint(probabilities * 100), -1).astype(np.int8).ravel()
    info = _t("nav_msgs/msg/MapMetaData")(
        map_load_time=header(t_ns, MAP).stamp,
        resolution=float(resolution),
        width=int(w),
        height=int(h),
        origin=pose(origin[0], origin[1], 0.0),
    )
    return _t("nav_msgs/msg/OccupancyGrid")(header=header(t_ns, MAP), info=info, data=data)
