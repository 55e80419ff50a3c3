"""``station process SESSION_DIR... [-o DIR]``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from shared.errors import InputError
from shared.session import open_session, read_manifest
from station.odometry.methods import METHODS, get_method
from station.odometry.registry import needs_fit
from station.report.collect import summary_row
from station.report.html import write_report, write_results
from station.report.schedule import Processing, default_workers, executor
from station.report.timings import write_timings


def add_parser(sub: Any) -> None:
    p = sub.add_parser("process", help="ground truth, every odometry method, evaluation, report")
    p.add_argument("sessions", nargs="+", type=Path, metavar="SESSION_DIR", help="session folders")
    p.add_argument(
        "-o", "--out", type=Path, default=Path("report"), help="output folder (default ./report)"
    )
    p.add_argument("--camera", type=Path, help="camera intrinsics (station calibrate-camera)")
    p.add_argument(
        "--calibration-session",
        type=Path,
        help="fit the calibrated kinematics on this session (default: the first "
        "of several sessions, which is then only used for that)",
    )
    p.add_argument(
        "--methods",
        metavar="NAME,...",
        help="only these odometry methods (default: all; see station odometry --list)",
    )
    p.add_argument(
        "--model",
        type=Path,
        action="append",
        default=[],
        help="a learned model from station train (repeatable)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=default_workers(),
        metavar="N",
        help="local worker processes (default: one per core; 1: all in this process)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run the tasks on this Dask distributed scheduler (tcp://HOST:PORT) instead; "
        "its workers need odomlab and the same paths to the sessions and -o",
    )
    p.add_argument(
        "--slam-experiment",
        action="store_true",
        help="also the third paper's experiment: each SLAM method from each odometry input "
        "(ten more SLAM runs a session: most of the time with every method)",
    )
    p.set_defaults(func=cmd_process)


def cmd_process(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    sessions = list(args.sessions)
    for folder in sessions:
        read_manifest(folder)  # not a session folder: one line, before any output is made
    for folder in sessions:
        # each log's index is built here, once (workers load it from beside the log), and a
        # damaged log gets its one warning line from this process, whatever runs the tasks
        open_session(folder).index()
    methods = list(METHODS)
    if args.methods:
        methods = [get_method(m.strip()).name for m in args.methods.split(",") if m.strip()]
    cal_session = args.calibration_session if needs_fit(methods) else None
    if cal_session is None and len(sessions) > 1 and needs_fit(methods):
        # the first of several is the calibration session (only when it is needed)
        cal_session, sessions = sessions[0], sessions[1:]
    if args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    job = Processing(
        sessions, cal_session, args.camera, list(args.model), methods, out, args.slam_experiment
    )
    with (
        Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total}"),
            TimeElapsedColumn(),
            console=console,
            transient=True,
        ) as bar,
        executor(args.workers, args.scheduler) as ex,
    ):
        rows = [(name, bar.add_task(name, total=n)) for name, n in job.rows()]

        def done(row: int, what: str) -> None:
            name, task = rows[row]
            bar.update(task, advance=1, description=f"{name}: {what}")

        results = job.run(ex, done)
    calibration = job.calibration
    notes = []
    if calibration is not None:
        b, a = calibration.before, calibration.after
        fitted, nominal = calibration.params, calibration.nominal
        notes.append(
            f"Calibrated kinematics fitted on {cal_session}: effective track width "
            f"{fitted.track_width:.3f} m (physical {nominal.track_width:.3f} m), scale left "
            f"{fitted.scale_left:.3f}, right {fitted.scale_right:.3f}; on the calibration "
            f"session ATE {b.ate_m * 100:.1f} cm before, {a.ate_m * 100:.1f} cm after."
        )
    extra = {"notes": notes, "calibration_session": str(cal_session) if cal_session else None}
    report = write_report(results, out, extra)
    write_results(results, out, extra)
    write_timings(results, job.times, out)
    for r in results:
        for w in r.warnings:
            print(f"station: {r.session_id}: warning: {w}", file=sys.stderr)
        if r.methods:
            Console().print(results_table(r))
    print(f"report: {report}")
    return 0


def results_table(r: Any) -> Table:
    """The session's methods, best first (by ATE after the rigid fit), as the report ranks them."""
    t = Table(title=f"{r.session_id} ({r.label or 'no label'}): against {r.gt_source}")
    t.add_column("method")
    for col in ("ATE cm", "mean error cm", "drift %", "heading RMSE °", "RPE cm / 0.5 m"):
        t.add_column(col, justify="right")
    ranked = sorted(r.methods, key=lambda m: m.se2.ate.rmse)
    for k, m in enumerate(ranked):
        row = summary_row(m)
        rpe = row["rpe_translation_rmse_m"]
        t.add_row(
            m.name + (" (best)" if k == 0 else ""),
            f"{row['ate_rmse_m'] * 100:.2f}",
            f"{row['mean_position_error_m'] * 100:.2f}",
            f"{row['final_drift_percent']:.2f}",
            f"{row['heading_rmse_deg']:.2f}",
            "-" if rpe is None else f"{rpe * 100:.2f}",
            style="bold green" if k == 0 else None,
        )
    for name in r.skipped:  # the report says why
        t.add_row(f"{name} (skipped)", "-", "-", "-", "-", "-", style="dim")
    return t
