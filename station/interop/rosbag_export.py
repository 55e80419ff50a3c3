"""``station export --format rosbag2``: a session as a ROS 2 bag (MCAP storage, rosbags).

Topics (standard messages, REP 103/105 frames; see docs/ros.md):

=============================  ================================  ============================
topic                          type                              what
=============================  ================================  ============================
/camera/image/compressed       sensor_msgs/CompressedImage       the JPEG bytes as recorded
/camera/camera_info            sensor_msgs/CameraInfo            with ``--camera`` (intrinsics)
/imu/data_raw                  sensor_msgs/Imu                   every raw sample (no orientation)
/scan                          sensor_msgs/LaserScan             one per revolution
/joint_states                  sensor_msgs/JointState            raw encoder counts, 4 channels
/cmd_vel                       geometry_msgs/TwistStamped        the drive command requested
/cmd_vel_limited               geometry_msgs/TwistStamped        after the arbiter's limits
/diagnostics                   diagnostic_msgs/DiagnosticArray   device health, every record
/tf_static                     tf2_msgs/TFMessage                base_link -> laser, map -> odom,
                                                                 map -> camera (when known)
with ``--results`` (``station process``'s folder):
/groundtruth/odom, /path       nav_msgs/Odometry, nav_msgs/Path  in map
/odometry/<method>/odom, /path nav_msgs/Odometry, nav_msgs/Path  in odom
/tf                            tf2_msgs/TFMessage                odom -> base_link, one method
/map, /map/<method>            nav_msgs/OccupancyGrid            from the ground truth's poses
                                                                 and each method's
=============================  ================================  ============================
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer

from shared.session import Manifest, SessionReader
from shared.trajectory import Trajectory
from station.interop import messages as m
from station.interop.results import ProcessResults
from station.interop.timebase import Timebase

Progress = Callable[[int], None]

#: what tf2's static broadcaster and map_server offer: a subscriber joining a replay late
#: (rviz, a node started after ``ros2 bag play``) still gets the mounts and the maps
LATCHED = Qos(
    history=QosHistory.KEEP_LAST,
    depth=1,
    reliability=QosReliability.RELIABLE,
    durability=QosDurability.TRANSIENT_LOCAL,
    deadline=QosTime(sec=0, nsec=0),
    lifespan=QosTime(sec=0, nsec=0),
    liveliness=QosLiveliness.AUTOMATIC,
    liveliness_lease_duration=QosTime(sec=0, nsec=0),
    avoid_ros_namespace_conventions=False,
)

#: an RPLIDAR A1/A2's range (m) where the session's config does not say (a real robot)
RPLIDAR_RANGE = (0.15, 12.0)


@dataclass(frozen=True)
class Intrinsics:
    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int


def lidar_range(manifest: Manifest) -> tuple[float, float]:
    sim = manifest.config.get("sim", {}).get("lidar", {}) if manifest.simulated else {}
    lo, hi = RPLIDAR_RANGE
    return float(sim.get("min_range", lo)), float(sim.get("max_range", hi))


class _Bag:
    """The writer, one connection per topic made on first use, and a count per topic."""

    def __init__(self, writer: Writer) -> None:
        self.writer = writer
        self.connections: dict[str, Any] = {}
        self.counts: Counter[str] = Counter()

    def write(self, topic: str, t_ns: int, msg: Any) -> None:
        conn = self.connections.get(topic)
        if conn is None:
            qos = [LATCHED] if topic == "/tf_static" or topic.startswith("/map") else []
            conn = self.writer.add_connection(
                topic, msg.__msgtype__, typestore=m.typestore(), offered_qos_profiles=qos
            )
            self.connections[topic] = conn
        self.writer.write(conn, t_ns, m.serialize(msg))
        self.counts[topic] += 1


def write_rosbag2(
    folder: Path,
    out: Path,
    *,
    results: ProcessResults | None = None,
    tf_method: str | None = None,
    camera: Intrinsics | None = None,
    progress: Progress | None = None,
) -> dict[str, int]:
    """Write the bag into the new folder ``out`` (built beside it, renamed when whole).

    Returns the message count per topic.
    """
    if out.exists():
        raise ValueError(f"{out}: already exists (a bag is written into a new folder)")
    if not out.parent.is_dir():
        raise ValueError(f"{out}: the folder {out.parent} does not exist")
    reader = SessionReader(folder)
    # rosbags makes the bag's folder and names its file after it: a hidden parent holds the
    # bag under its final name until it is whole
    parent = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".partial"))
    tmp = parent / out.name
    try:
        with Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            bag = _Bag(writer)
            clock = Timebase(reader.manifest)
            _write_records(bag, reader, clock, camera, progress)
            _write_static(bag, reader, clock, results, tf_method)
            if results is not None:
                _write_results(bag, folder, clock, results, tf_method)
        os.rename(tmp, out)
    finally:
        shutil.rmtree(parent, ignore_errors=True)
    return dict(bag.counts)


def _write_records(
    bag: _Bag,
    reader: SessionReader,
    clock: Timebase,
    camera: Intrinsics | None,
    progress: Progress | None,
) -> None:
    channels = list(reader.channels)
    range_min, range_max = lidar_range(reader.manifest)
    last_drive = None
    for k, rec in enumerate(reader):
        if rec.camera is not None:
            t = clock(rec.camera.t_ns)
            bag.write("/camera/image/compressed", t, m.compressed_image(t, rec.camera.data))
            if camera is not None:
                info = m.camera_info(t, camera.width, camera.height, camera.K, camera.dist)
                bag.write("/camera/camera_info", t, info)
        if rec.raw_imu is not None:
            ts, gyro, accel = rec.raw_imu.as_arrays()
            for i in range(len(ts)):
                t = clock(ts[i])
                bag.write("/imu/data_raw", t, m.imu(t, gyro[i], accel[i]))
        if rec.raw_encoders is not None:
            ts, counts = rec.raw_encoders.as_arrays()
            for i in range(len(ts)):
                t = clock(ts[i])
                bag.write("/joint_states", t, m.joint_state(t, channels, counts[i]))
        for s in rec.lidar:
            a, r = s.as_arrays()
            t = clock(s.t_start_ns)
            scan = m.laser_scan(t, clock(s.t_end_ns), a, r, range_min, range_max)
            bag.write("/scan", t, scan)
        d = rec.drive
        if d is not None and (last_drive is None or d.t_ns > last_drive):
            last_drive = d.t_ns
            t = clock(d.t_ns)
            bag.write("/cmd_vel", t, m.twist_stamped(t, d.cmd_linear, d.cmd_angular))
            bag.write("/cmd_vel_limited", t, m.twist_stamped(t, d.linear, d.angular))
        if rec.health:
            t = clock(rec.t_ns)
            bag.write("/diagnostics", t, m.diagnostics(t, rec.health))
        if progress is not None:
            progress(k + 1)


def _first_t(reader: SessionReader, clock: Timebase) -> int:
    return clock(reader.manifest.start_ns)


def _write_static(
    bag: _Bag,
    reader: SessionReader,
    clock: Timebase,
    results: ProcessResults | None,
    tf_method: str | None,
) -> None:
    """The mounts: the LiDAR measures from the robot's origin (its angles are from x)."""
    t = _first_t(reader, clock)
    tfs = [m.planar_transform(t, m.BASE, m.LASER, 0.0, 0.0, 0.0)]
    if results is not None:
        chosen = results.method(tf_method) if tf_method else results.best()
        if chosen is not None:
            tfs.append(m.planar_transform(t, m.MAP, m.ODOM, *chosen.odom_in_map))
        if results.camera_position is not None:
            x, y, z = results.camera_position
            tfs.append(m.transform(t, m.MAP, m.CAMERA, x, y, z, m.camera_looking_down()))
    bag.write("/tf_static", t, m.tf_message(tfs))


def _traj_xyt(traj: Trajectory) -> np.ndarray:
    return np.column_stack((traj.x, traj.y, traj.theta))


def _write_trajectory(bag: _Bag, base: str, frame: str, traj: Trajectory, clock: Timebase) -> None:
    xyt = _traj_xyt(traj)
    stamps = np.array([clock(t) for t in traj.t_ns], dtype=np.int64)
    for t, p in zip(stamps, xyt, strict=True):
        bag.write(f"{base}/odom", int(t), m.odometry(int(t), frame, *p))
    if len(stamps):
        # one Path, the whole trajectory, at its last pose's time (what a viewer shows at once)
        bag.write(f"{base}/path", int(stamps[-1]), m.path(int(stamps[-1]), frame, stamps, xyt))


def in_map(traj: Trajectory, odom_in_map: tuple[float, float, float]) -> Trajectory:
    tx, ty, th = odom_in_map
    c, s = math.cos(th), math.sin(th)
    return Trajectory(
        traj.t_ns, tx + c * traj.x - s * traj.y, ty + s * traj.x + c * traj.y, traj.theta + th
    )


def _write_results(
    bag: _Bag, folder: Path, clock: Timebase, results: ProcessResults, tf_method: str | None
) -> None:
    _write_trajectory(bag, "/groundtruth", m.MAP, results.groundtruth, clock)
    for meth in results.methods:
        _write_trajectory(bag, f"/odometry/{meth.slug}", m.ODOM, meth.trajectory, clock)
    chosen = results.method(tf_method) if tf_method else results.best()
    if chosen is not None:
        tr = chosen.trajectory
        for t_ns, x, y, th in zip(tr.t_ns, tr.x, tr.y, tr.theta, strict=True):
            t = clock(t_ns)
            bag.write("/tf", t, m.tf_message([m.planar_transform(t, m.ODOM, m.BASE, x, y, th)]))
    _write_maps(bag, folder, clock, results)


def _write_maps(bag: _Bag, folder: Path, clock: Timebase, results: ProcessResults) -> None:
    from station.interop.maps import grids_for

    sources = [(f"/map/{p.slug}", in_map(p.trajectory, p.odom_in_map)) for p in results.methods]
    grids = grids_for(folder, [("/map", results.groundtruth), *sources])
    if not grids:
        return
    t = clock(int(results.groundtruth.t_ns[-1]))
    for topic, g in grids:
        msg = m.occupancy_grid(t, g.resolution, g.origin, g.probabilities(), g.known())
        bag.write(topic, t, msg)
