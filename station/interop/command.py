"""``station export SESSION_DIR --format rosbag2|csv|kitti|tum -o DIR``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

FORMATS = ("rosbag2", "csv", "kitti", "tum")


def add_export_parser(sub: Any) -> None:
    p = sub.add_parser(
        "export",
        help="a session as a ROS 2 bag (MCAP), tidy CSV files, or KITTI / TUM trajectories",
        description="Writes into a new folder -o DIR. Times: see docs/ros.md (a bag's stamps "
        "are the capture times moved onto the session's wall clock; CSV and trajectory files "
        "keep the robot's monotonic nanoseconds).",
    )
    p.add_argument("session", type=Path, metavar="SESSION_DIR", help="the session folder")
    p.add_argument(
        "--format", choices=FORMATS, default="rosbag2", help="what to write (default rosbag2)"
    )
    p.add_argument("-o", "--out", type=Path, required=True, metavar="DIR", help="a new folder")
    p.add_argument(
        "--results",
        type=Path,
        metavar="DIR",
        help="a station process -o folder: adds the ground truth, every method's odometry, "
        "/tf and the maps (default: none; kitti/tum then need the simulator's truth)",
    )
    p.add_argument(
        "--tf-method",
        metavar="NAME",
        help="the method whose poses go on /tf (default: the one with the lowest ATE)",
    )
    p.add_argument(
        "--camera", type=Path, help="camera intrinsics (calibrate-camera) for CameraInfo"
    )
    p.add_argument("--json", action="store_true", help="print the counts as one JSON object")
    p.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from shared.session import read_manifest
    from station.interop.results import load_results

    folder: Path = args.session
    manifest = read_manifest(folder)  # not a session: one line, exit 2
    results = load_results(args.results, folder) if args.results is not None else None
    if args.tf_method and results is not None:
        results.method(args.tf_method)  # an unknown name fails before the slow part
    err = Console(stderr=True)
    bar = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        console=err,
        transient=True,
        disable=not err.is_terminal,
    )
    with bar:
        task = bar.add_task(f"export {args.format}", total=manifest.counts.records or None)

        def progress(done: int) -> None:
            bar.update(task, completed=done)

        counts = _run(args, folder, results, progress)
    if args.json:
        print(json.dumps(counts, indent=2))
    else:
        for name, n in counts.items():
            print(f"{name}: {n}")
        print(f"wrote {args.out}")
    return 0


def _run(args: argparse.Namespace, folder: Path, results: Any, progress: Any) -> dict[str, int]:
    if args.format == "rosbag2":
        from station.interop.rosbag_export import Intrinsics, write_rosbag2

        camera = None
        if args.camera is not None:
            from station.camera_calibration import load_camera

            cam = load_camera(args.camera)
            camera = Intrinsics(cam.K, cam.dist, cam.width, cam.height)
        return write_rosbag2(
            folder,
            args.out,
            results=results,
            tf_method=args.tf_method,
            camera=camera,
            progress=progress,
        )
    from station.interop import tables

    if args.format == "csv":
        return tables.write_csv(folder, args.out, results, progress)
    trajs = tables.session_trajectories(folder, results)
    return tables.write_trajectories(trajs, args.out, args.format)
