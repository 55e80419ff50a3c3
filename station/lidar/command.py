"""``station import carmen FILE[.gz] [--json] [--icp FILE.tum] [--poses FILE.tum]``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from shared.errors import MissingFileError
from shared.trajectory import Trajectory, write_tum


def add_import_parser(sub: Any) -> None:
    imp = sub.add_parser("import", help="read external data sets (CARMEN LiDAR logs, ROS bags)")
    isub = imp.add_subparsers(dest="import_command", required=True)
    c = isub.add_parser("carmen", help="read a CARMEN log (FLASER, ROBOTLASER1, ODOM, PARAM)")
    c.add_argument("file", type=Path, metavar="FILE", help="the log (.log or .log.gz)")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.add_argument("--poses", type=Path, metavar="FILE.tum", help="write the scans' log poses")
    c.add_argument("--icp", type=Path, metavar="FILE.tum", help="write ICP odometry (TUM)")
    c.set_defaults(func=run_import)

    from station.interop.import_command import add_rosbag_parser

    add_rosbag_parser(isub)


def run_import(args: argparse.Namespace) -> int:
    import numpy as np

    from station.lidar.carmen import read_carmen, scan_times_ns

    if not args.file.is_file():
        raise MissingFileError(f"{args.file}: no such log file")
    log = read_carmen(args.file)  # malformed: "file:line: ...", exit 2
    info = log.summary()
    t = scan_times_ns(log.scans)
    if args.poses is not None:
        p = np.array([s.pose for s in log.scans])
        write_tum(Trajectory(t, p[:, 0], p[:, 1], np.unwrap(p[:, 2])), args.poses)
        info["poses_written"] = str(args.poses)
    if args.icp is not None:
        # the registered method, so the file equals `station odometry LOG --method icp`'s
        from station.odometry.lidar_methods import scan_matching
        from station.odometry.methods import METHODS
        from station.odometry.source import load_carmen

        data = load_carmen(args.file)
        params = METHODS["icp"].params_for(data)
        write_tum(METHODS["icp"].run(data, params), args.icp)
        info["icp_written"] = str(args.icp)
        lo = scan_matching(data, params, "icp odometry")  # the run's, remembered
        info["icp_degenerate_share"] = lo.degenerate_share
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        for k, v in info.items():
            print(f"{k}: {v}")
    return 0
