"""``station import rosbag SESSION_OUT BAG [--camera-topic T ...]``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

ROLES = ("camera", "imu", "scan", "joint", "cmd")


def add_rosbag_parser(isub: Any) -> None:
    p = isub.add_parser(
        "rosbag",
        help="a ROS 2 (MCAP, sqlite3) or ROS 1 bag as an odomlab session folder",
        description="One record per camera frame, with the IMU, encoder (JointState), LiDAR "
        "and drive command samples since the previous frame. Topics not given are guessed by "
        "type (the first topic of the type, by name). See docs/ros.md.",
    )
    p.add_argument("out", type=Path, metavar="SESSION_OUT", help="the session folder to make")
    p.add_argument("bag", type=Path, metavar="BAG", help="a bag folder, .mcap, .db3 or .bag")
    p.add_argument(
        "--survey", type=Path, required=True, help="the arena survey (TOML) the camera sees"
    )
    p.add_argument(
        "--robot-config",
        type=Path,
        metavar="FILE.toml",
        help="the robot's config (robotd's TOML: track width, counts per revolution, ...) "
        "for the odometry methods (default: none, the methods' defaults)",
    )
    what = {
        "camera": "overhead camera (CompressedImage or Image)",
        "imu": "Imu",
        "scan": "LaserScan",
        "joint": "JointState: wheel encoder counts",
        "cmd": "TwistStamped or Twist: the drive command",
    }
    for role in ROLES:
        p.add_argument(
            f"--{role}-topic", metavar="TOPIC", help=f"the {what[role]} topic (default: guessed)"
        )
    p.add_argument(
        "--joint-scale",
        type=float,
        default=1.0,
        metavar="F",
        help="encoder counts per JointState position unit (default 1: positions are counts; "
        "for wheel angles in rad give counts per rad)",
    )
    p.add_argument("--label", default="", help="the session's label (default: from the bag)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_import_rosbag)


def cmd_import_rosbag(args: argparse.Namespace) -> int:
    from station.interop.rosbag_import import import_rosbag

    given = {role: getattr(args, f"{role}_topic") for role in ROLES}
    manifest, topics = import_rosbag(
        args.bag,
        args.out,
        survey=args.survey,
        robot_config=args.robot_config,
        topics=given,
        joint_scale=args.joint_scale,
        label=args.label,
    )
    info = {
        "session": str(args.out),
        "records": manifest.counts.records,
        "lidar_scans": manifest.counts.lidar_scans,
        "encoder_channels": manifest.encoder_channels,
        "topics": topics,
    }
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        for role, topic in topics.items():
            print(f"{role}: {topic}")
        print(
            f"wrote {args.out}: {manifest.counts.records} records, "
            f"{manifest.counts.lidar_scans} LiDAR scans"
        )
    return 0
