"""``station map SESSION_DIR|LOG [--poses SOURCE] -o DIR``: an occupancy grid from any poses.

Poses: ``log`` (a CARMEN log's own corrected poses), ``truth`` (a simulated
session's truth), a TUM file (ground truth from ``station groundtruth``, any
odometry), or the name of an odometry method run on the session or the log.
Odometry is started at the reference's first pose. Writes the map in ROS
map_server format (PGM + YAML) and a PNG with the trajectory.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from shared.errors import InputError
from shared.session import SessionReader
from shared.trajectory import Trajectory, read_tum
from station.lidar.carmen import read_carmen
from station.lidar.deskew import deskew_along
from station.lidar.grid import OccupancyGrid, save_map_server, save_png
from station.lidar.scans import Scan2D, poses_at, session_scans


def add_map_parser(sub: Any) -> None:
    p = sub.add_parser("map", help="occupancy-grid map (ROS map_server PGM + YAML, and PNG)")
    p.add_argument(
        "source", type=Path, metavar="SESSION_DIR|LOG", help="a session folder or a CARMEN log"
    )
    p.add_argument(
        "--poses",
        default="",
        help="log | truth | FILE.tum | an odometry method "
        "(default: log for a CARMEN log, truth for a simulated session)",
    )
    p.add_argument("--resolution", type=float, default=0.05, help="m per cell (default 0.05)")
    p.add_argument(
        "--no-return-range",
        type=float,
        default=0.0,
        metavar="M",
        help="how far a beam without a return clears free space (default 0: not at all; a "
        "missing return is as often a dropout or glass as open space, and clearing it to the "
        "sensor's maximum range fills the map with a speckled fan)",
    )
    p.add_argument("-o", "--out", type=Path, required=True, help="output folder")
    p.set_defaults(func=cmd_map)


def _session_trajectory(folder: Path, poses: str) -> Trajectory:
    if poses in ("", "truth"):
        truth = SessionReader(folder).sim_truth()
        if truth is None:
            raise InputError(f"{folder}: no simulation truth: pass --poses FILE.tum or a method")
        return Trajectory(truth.t_ns, truth.x, truth.y, truth.theta)
    if poses.endswith(".tum") or Path(poses).is_file():
        return read_tum(Path(poses))
    from station.odometry.methods import get_method
    from station.odometry.source import load_session

    method = get_method(poses)
    est = method.run(load_session(folder))
    truth = SessionReader(folder).sim_truth()
    if truth is not None:
        # odometry starts at the origin: start it where the robot really was, as a run
        # started at a known pose would, so that its map lies in the arena's frame
        from station.evaluation import align_origin

        gt = Trajectory(truth.t_ns, truth.x, truth.y, truth.theta)
        est = align_origin(gt, est).apply(est)
    return est


def _log_poses(src: Path, scans: list[Scan2D], poses: str) -> np.ndarray:
    """A TUM file's or a method's poses at a log's scans, started at the log's first pose.

    The times are ``scan_times_ns``, the ones ``station odometry LOG`` writes
    (a log with coarse stamps has its scans spaced evenly), so its TUM files
    pair up with the scans one to one.
    """
    from station.evaluation import align_origin
    from station.lidar.carmen import scan_times_ns
    from station.odometry.methods import get_method
    from station.odometry.source import load_carmen

    data = load_carmen(src)
    if poses.endswith(".tum") or Path(poses).is_file():
        est = read_tum(Path(poses))
    else:
        est = get_method(poses).run(data)
    assert data.truth is not None
    # odometry starts at the origin: start it at the log's first pose, so that the map
    # lies in the log's frame like the one from its own poses (poses in that frame
    # already, like station import carmen --poses writes, do not move)
    return poses_at(align_origin(data.truth, est).apply(est), scan_times_ns(scans))


def cmd_map(args: argparse.Namespace) -> int:
    src: Path = args.source
    scans: list[Scan2D]
    if src.is_dir():
        scans = session_scans(src)
        if not scans:
            raise InputError(f"{src}: the session has no LiDAR scans")
        t = np.array([s.t_ns for s in scans], dtype=np.int64)
        traj = _session_trajectory(src, args.poses)
        poses = poses_at(traj, t)
        scans = deskew_along(scans, traj)  # each beam from the pose at its own time
        label = args.poses or "truth"
    else:
        log = read_carmen(src)
        scans = log.scans
        if not scans:
            raise InputError(f"{src}: neither a session folder nor a CARMEN log with scans")
        if args.poses not in ("", "log"):
            poses = _log_poses(src, scans, args.poses)
        else:
            poses = np.array([s.pose for s in scans], dtype=np.float64)
        label = args.poses or "the log's corrected poses"
    keep = np.flatnonzero(np.isfinite(poses).all(axis=1))
    if len(keep) == 0:
        raise InputError(f"{src}: no scan has a pose from {label}")
    kept = [scans[i] for i in keep]
    pose_list = [tuple(float(v) for v in poses[i]) for i in keep]
    grid = OccupancyGrid.from_scans(
        kept,
        pose_list,  # type: ignore[arg-type]
        resolution=args.resolution,
        no_return_range=args.no_return_range,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    pgm, yaml = save_map_server(grid, args.out, "map")
    png = args.out / "map.png"
    save_png(grid, png, trajectory_xy=poses[keep, :2], title=f"{src.name}: poses from {label}")
    print(
        f"map from {len(kept)} scans ({label}), {args.resolution:g} m cells: {pgm}, {yaml}, {png}"
    )
    return 0
