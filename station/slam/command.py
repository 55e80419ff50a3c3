"""``station slam SESSION_DIR|LOG [--method graph|rbpf] [--odometry NAME] -o DIR``.

Writes ``map.pgm`` + ``map.yaml`` (ROS map_server), ``map.png`` (the map,
the trajectory, the accepted loop closures in blue), ``trajectory.tum`` and
``summary.json`` (loop closures accepted and rejected, the particles'
effective number at every update, time per scan). Every file is written
beside its place first and renamed over it, so a failed run leaves the
previous results whole.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from shared.atomic import write_atomic
from shared.errors import InputError
from shared.trajectory import write_tum


def add_slam_parser(sub: Any) -> None:
    p = sub.add_parser("slam", help="SLAM on LiDAR scans: pose graph with loop closures, or RBPF")
    p.add_argument(
        "source", type=Path, metavar="SESSION_DIR|LOG", help="a session folder or a CARMEN log"
    )
    p.add_argument(
        "--method",
        choices=("graph", "rbpf"),
        default="graph",
        help="graph: pose graph with loop closures (GTSAM); rbpf: particle filter (default graph)",
    )
    p.add_argument(
        "--odometry",
        default="none",
        help="odometry method for the guesses, or none: the LiDAR front end alone (default none)",
    )
    p.add_argument("--particles", type=int, default=30, help="particles, rbpf (default 30)")
    p.add_argument("-o", "--out", type=Path, required=True, help="output folder")
    p.set_defaults(func=cmd_slam)


def cmd_slam(args: argparse.Namespace) -> int:
    from station.evaluation import align_origin
    from station.lidar.grid import OccupancyGrid, save_map_server, save_png
    from station.odometry.slam_methods import SlamParams, slam_result
    from station.odometry.source import load_source

    if args.particles < 1:
        raise InputError(f"--particles must be >= 1, got {args.particles}")
    data = load_source(args.source)
    data.require_scans("SLAM")
    if args.odometry != "none":
        from station.odometry.methods import get_method

        get_method(args.odometry)  # an unknown name: one line before any work
    with Progress(
        TextColumn(f"slam {args.method}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeRemainingColumn(),
        transient=True,
    ) as bar:
        task = bar.add_task("scans", total=len(data.scans))
        from station.slam import run

        def tick(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        run.PROGRESS = tick
        try:
            params = SlamParams(odometry=args.odometry, particles=args.particles)
            res = slam_result(data, args.method, params)
        finally:
            run.PROGRESS = None
    traj = res.trajectory
    if data.truth is not None:
        # start where the reference starts, so that the map lies in its frame
        traj = align_origin(data.truth, traj).apply(traj)
    poses = np.column_stack((traj.x, traj.y, traj.theta))
    pose_list = [(float(p[0]), float(p[1]), float(p[2])) for p in poses]
    grid = OccupancyGrid.from_scans(res.scans, pose_list)
    args.out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=args.out, prefix=".slam-"))
    try:
        save_map_server(grid, tmp, "map")
        links = [
            (poses[_index(c["i"]), :2], poses[_index(c["j"]), :2])
            for c in res.closures
            if c["accepted"]
        ]
        save_png(
            grid,
            tmp / "map.png",
            trajectory_xy=poses[:, :2],
            links=links,
            title=f"{args.source.name}: slam {args.method}, {len(links)} loop closures",
        )
        write_tum(traj, tmp / "trajectory.tum")
        write_atomic(tmp / "summary.json", json.dumps(res.summary(), indent=1).encode())
        for f in tmp.iterdir():
            os.replace(f, args.out / f.name)
    finally:
        for f in tmp.iterdir():
            f.unlink()
        tmp.rmdir()
    s = res.summary()
    lc: dict[str, Any] = s["loop_closures"]  # type: ignore[assignment]
    print(
        f"slam {args.method}: {len(traj)} scans, {s['scans_per_s']:.1f} scans/s, "
        f"{lc['accepted']} loop closures accepted, {lc['rejected']} rejected, "
        f"{res.flagged} front-end matches flagged: {args.out}"
    )
    return 0


def _index(v: object) -> int:
    assert isinstance(v, int)
    return v
