"""``station dataset SESSION_DIR... -o DIR``: the sessions as a Parquet data set."""

from __future__ import annotations

import argparse
from concurrent.futures import Future
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from shared.errors import InputError
from shared.session import read_manifest
from station.report.schedule import default_workers, executor


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "dataset",
        help="sessions as a Parquet data set (streams, ground truth, every method's poses)",
    )
    p.add_argument(
        "sessions", nargs="+", type=Path, metavar="SESSION_DIR", help="session folders to write"
    )
    p.add_argument("-o", "--out", type=Path, required=True, metavar="DIR", help="the data set")
    p.add_argument("--camera", type=Path, help="camera intrinsics (station calibrate-camera)")
    p.add_argument(
        "--workers", type=int, default=default_workers(), metavar="N",
        help="sessions written at once by local processes (default: one per core)",
    )  # fmt: skip
    p.add_argument("--scheduler", metavar="ADDRESS", help="a Dask scheduler, as for process")
    p.set_defaults(func=cmd_dataset)


def cmd_dataset(args: argparse.Namespace) -> int:
    from station.dataset.write import write_index, write_session
    from station.odometry.methods import METHODS

    if args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    if args.out.exists() and not args.out.is_dir():
        raise InputError(f"{args.out}: exists and is not a folder")
    ids: dict[str, Path] = {}
    for s in args.sessions:  # before the slow part: every folder a session, no id twice
        sid = read_manifest(s).id
        if sid in ids:
            raise InputError(f"{s}: the same session as {ids[sid]} (id {sid})")
        ids[sid] = s
    args.out.mkdir(parents=True, exist_ok=True)
    console = Console(stderr=True)
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeElapsedColumn(),
    )
    with (
        Progress(*columns, console=console, transient=True) as bar,
        executor(args.workers, args.scheduler) as ex,
    ):
        task = bar.add_task("sessions", total=len(args.sessions))
        futures: list[Future[Any]] = []
        for s in args.sessions:
            f = ex.submit(write_session, s, args.out, args.camera, list(METHODS))
            f.add_done_callback(lambda _f: bar.update(task, advance=1))
            futures.append(f)
        written = [f.result() for f in futures]
    index = write_index(args.out, written)
    for w in written:
        console.print(
            f"{w.id}: {w.rows['records']} records, {w.rows['imu']} IMU and "
            f"{w.rows['encoders']} encoder samples, {w.rows['scans']} scans, poses of "
            f"{len(w.methods)} methods and the ground truth ({w.ground_truth})",
            highlight=False,
        )
    print(f"data set: {index.parent} ({len(written)} sessions)")
    return 0
