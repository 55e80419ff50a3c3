"""``station export --format csv|kitti|tum``: tidy tables and trajectory files.

CSV: one file per stream, one row per sample, one column per variable (the
"tidy" layout pandas and PlotJuggler read as they are). Every file has
``t_ns`` (the robot's monotonic capture time, ns) and ``t`` (seconds since
the session started), so streams line up on either.
"""

from __future__ import annotations

import csv
import io
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from shared.session import SessionReader
from shared.trajectory import Trajectory, write_tum
from station.interop.results import ProcessResults

Progress = Callable[[int], None]
_FLAGS = ("estop", "deadman")


class _Table:
    def __init__(self, columns: Sequence[str]) -> None:
        self.buf = io.StringIO()
        self.w = csv.writer(self.buf, lineterminator="\n")
        self.w.writerow(columns)
        self.rows = 0

    def add(self, row: Iterable[Any]) -> None:
        self.w.writerow(row)
        self.rows += 1


def _new_folder(out: Path) -> Path:
    if out.exists():
        raise ValueError(f"{out}: already exists (the export goes into a new folder)")
    if not out.parent.is_dir():
        raise ValueError(f"{out}: the folder {out.parent} does not exist")
    return Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".partial"))


def _finish(tmp: Path, out: Path, files: dict[str, bytes]) -> None:
    try:
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _f(v: float) -> str:
    return repr(float(v))


def write_csv(
    folder: Path,
    out: Path,
    results: ProcessResults | None = None,
    progress: Progress | None = None,
) -> dict[str, int]:
    """The CSV files into the new folder ``out``; rows per file."""
    tmp = _new_folder(out)
    try:
        tables = _tables(folder, results, progress)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _finish(tmp, out, {f"{k}.csv": v.buf.getvalue().encode() for k, v in tables.items()})
    return {f"{k}.csv": v.rows for k, v in tables.items()}


def _tables(
    folder: Path, results: ProcessResults | None, progress: Progress | None
) -> dict[str, _Table]:
    reader = SessionReader(folder)
    t0 = reader.manifest.start_ns
    ch = list(reader.channels)

    def t(ns: int) -> str:
        return f"{(int(ns) - t0) / 1e9:.9f}"

    recs = _Table(["seq", "t_ns", "t", "tick_ns", "wake_ns", "late", "camera_seq", "lidar_scans"])
    frames = _Table(["t_ns", "t", "seq", "width", "height", "encoding", "bytes", "record_seq"])
    imu = _Table(["t_ns", "t", "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"])
    enc = _Table(["t_ns", "t", *ch])
    scans = _Table(["scan", "beam", "t_ns", "t", "angle", "range"])
    drive = _Table(
        ["t_ns", "t", "cmd_linear", "cmd_angular", "linear", "angular", "left", "right", *_FLAGS]
    )
    health = _Table(["t_ns", "t", "record_seq", "device", "status"])
    n_scan = 0
    last_drive = None
    for k, r in enumerate(reader):
        cam_seq = r.camera.seq if r.camera is not None else ""
        recs.add(
            [r.seq, r.t_ns, t(r.t_ns), r.tick_ns, r.wake_ns, int(r.late), cam_seq, len(r.lidar)]
        )
        if r.camera is not None:
            c = r.camera
            frames.add(
                [c.t_ns, t(c.t_ns), c.seq, c.width, c.height, c.encoding, len(c.data), r.seq]
            )
        if r.raw_imu is not None:
            ts, g, a = r.raw_imu.as_arrays()
            for i in range(len(ts)):
                imu.add([ts[i], t(ts[i]), *map(_f, g[i]), *map(_f, a[i])])
        if r.raw_encoders is not None:
            ts, counts = r.raw_encoders.as_arrays()
            for i in range(len(ts)):
                enc.add([ts[i], t(ts[i]), *counts[i].tolist()])
        for s in r.lidar:
            ang, rng = s.as_arrays()
            n = len(rng)
            bt = s.t_start_ns + np.round(np.arange(n) / max(n - 1, 1) * (s.t_end_ns - s.t_start_ns))
            for i in range(n):
                scans.add([n_scan, i, int(bt[i]), t(int(bt[i])), _f(ang[i]), _f(rng[i])])
            n_scan += 1
        d = r.drive
        if d is not None and (last_drive is None or d.t_ns > last_drive):
            last_drive = d.t_ns
            speeds = (d.cmd_linear, d.cmd_angular, d.linear, d.angular, d.left, d.right)
            drive.add([d.t_ns, t(d.t_ns), *speeds, int(d.estop), int(d.deadman)])
        for dev, status in sorted(r.health.items()):
            health.add([r.t_ns, t(r.t_ns), r.seq, dev, status])
        if progress is not None:
            progress(k + 1)
    tables = {
        "records": recs,
        "frames": frames,
        "imu": imu,
        "encoders": enc,
        "lidar": scans,
        "drive": drive,
        "health": health,
    }
    if results is not None:
        poses = _Table(["source", "t_ns", "t", "x", "y", "theta", "frame"])
        for name, frame, traj in _trajectories(results):
            for i in range(len(traj)):
                ti = int(traj.t_ns[i])
                poses.add([name, ti, t(ti), _f(traj.x[i]), _f(traj.y[i]), _f(traj.theta[i]), frame])
        tables["poses"] = poses
    return tables


def _trajectories(results: ProcessResults) -> list[tuple[str, str, Trajectory]]:
    out = [("groundtruth", "map", results.groundtruth)]
    return out + [(p.slug, "odom", p.trajectory) for p in results.methods]


def session_trajectories(folder: Path, results: ProcessResults | None) -> dict[str, Trajectory]:
    """Ground truth and methods from the results, else the simulator's truth (said so)."""
    if results is not None:
        return {name: traj for name, _frame, traj in _trajectories(results)}
    truth = SessionReader(folder).sim_truth()
    if truth is None:
        raise ValueError(
            f"{folder}: no trajectories to export: give --results (a station process folder)"
        )
    return {"sim_truth": Trajectory(truth.t_ns, truth.x, truth.y, truth.theta)}


def write_trajectories(trajs: dict[str, Trajectory], out: Path, fmt: str) -> dict[str, int]:
    """TUM (``t x y z qx qy qz qw``) or KITTI (a 3 x 4 pose matrix a line, ``times.txt``)."""
    tmp = _new_folder(out)
    files: dict[str, bytes] = {}
    try:
        for name, traj in trajs.items():
            if fmt == "tum":
                write_tum(traj, tmp / f"{name}.tum")
            else:
                files[f"{name}.txt"] = _kitti(traj)
                files[f"{name}.times.txt"] = "".join(
                    f"{(int(t) - int(traj.t_ns[0])) / 1e9:.9f}\n" for t in traj.t_ns
                ).encode()
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _finish(tmp, out, files)
    return {name: len(traj) for name, traj in trajs.items()}


def _kitti(traj: Trajectory) -> bytes:
    """KITTI's camera-frame convention is not applied: the matrix is the planar pose in 3-D."""
    lines = []
    for x, y, th in zip(traj.x, traj.y, traj.theta, strict=True):
        c, s = math.cos(th), math.sin(th)
        row = (c, -s, 0.0, x, s, c, 0.0, y, 0.0, 0.0, 1.0, 0.0)
        lines.append(" ".join(f"{v:.9e}" for v in row))
    return ("\n".join(lines) + "\n").encode()
