"""A session as Parquet tables: its streams, its ground truth, every method's poses.

``station dataset SESSION... -o DIR`` writes, per session, one partition
(``session=<id>``, Hive style) of each table, so a data set of many sessions
reads back as one table with pyarrow, pandas, DuckDB or Spark:

- ``records``: one row per record: ``seq``, ``t_ns``, ``late``, the encoder
  counts at the record time (``ENCODER_CHANNELS`` order whatever the
  session's), gyro and accelerometer at the record time, the drive
  set-points, the ground-truth pose at the record (NaN where there is none),
  and the camera frame by reference: the record log's path, the byte offset
  and length of the JPEG inside it (``frame_file``, ``frame_offset``,
  ``frame_bytes``: read those bytes and decode them; frames are not copied);
- ``encoders`` and ``imu``: the raw high-rate samples;
- ``scans``: one row per LiDAR revolution (angles and ranges as lists);
- ``poses``: one row per pose of each source: ``groundtruth`` and every
  odometry method that runs without a fit (``calibrated`` needs one).

``dataset.json`` (written last) lists the sessions and what their ground
truth is. Each file is written whole or not at all (shared.atomic).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from shared.atomic import write_atomic
from shared.records import ENCODER_CHANNELS
from shared.session import SessionReader, open_session, standard_counts
from shared.trajectory import Trajectory
from station.dataset import FORMAT, INDEX, TABLES
from station.report.collect import ground_truth
from station.report.tasks import run_methods

_IMU = ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
#: what the tables hold of a record (not its tick times or health)
_FIELDS = ("t_ns", "late", "camera", "encoders", "imu", "raw_encoders", "raw_imu", "lidar", "drive")


@dataclass(frozen=True)
class Written:
    """What one session's partition holds (the index's entry)."""

    id: str
    folder: str
    key: str  # manifest id @ wall-clock start, as station.learned names a recording
    rows: dict[str, int]  # table -> rows
    ground_truth: str
    methods: list[str]
    skipped: dict[str, str]


def _records(reader: SessionReader) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    """The per-record columns, and the raw streams' and scans' columns."""
    channels = reader.channels
    cols: dict[str, list[Any]] = {
        k: []
        for k in (
            "seq", "t_ns", "late", *ENCODER_CHANNELS, *_IMU, "drive_left", "drive_right",
            "frame_offset", "frame_bytes", "frame_width", "frame_height",
        )
    }  # fmt: skip
    raw: dict[str, list[Any]] = {
        "enc_t": [], "enc": [], "imu_t": [], "imu": [],
        "scan_t_start": [], "scan_t_end": [], "angles": [], "ranges": [],
    }  # fmt: skip
    counts: list[list[float]] = []
    for entry, body, r in reader.decoded(fields=_FIELDS):
        cols["seq"].append(r.seq)
        cols["t_ns"].append(r.t_ns)
        cols["late"].append(r.late)
        ok = r.encoders is not None and len(r.encoders.counts) == len(channels)
        counts.append(r.encoders.counts if ok else [math.nan] * len(channels))
        imu = [*r.imu.gyro, *r.imu.accel] if r.imu is not None else [math.nan] * 6
        for name, v in zip(_IMU, imu, strict=True):
            cols[name].append(v)
        cols["drive_left"].append(r.drive.left if r.drive is not None else math.nan)
        cols["drive_right"].append(r.drive.right if r.drive is not None else math.nan)
        cam = r.camera
        at = body.find(cam.data) if cam is not None and cam.data else -1
        cols["frame_offset"].append(entry.ref.body_offset + at if at >= 0 else None)
        cols["frame_bytes"].append(len(cam.data) if cam is not None and at >= 0 else None)
        cols["frame_width"].append(cam.width if cam is not None else None)
        cols["frame_height"].append(cam.height if cam is not None else None)
        if r.raw_encoders is not None:
            t, c = r.raw_encoders.as_arrays()
            if len(t) and c.shape[1] == len(channels):
                raw["enc_t"].append(t)
                raw["enc"].append(standard_counts(c, channels))
        if r.raw_imu is not None:
            t, g, a = r.raw_imu.as_arrays()
            if len(t):
                raw["imu_t"].append(t)
                raw["imu"].append(np.hstack([g, a]))
        for scan in r.lidar:
            angles, ranges = scan.as_arrays()
            raw["scan_t_start"].append(scan.t_start_ns)
            raw["scan_t_end"].append(scan.t_end_ns)
            raw["angles"].append(angles)
            raw["ranges"].append(ranges)
    if not cols["seq"]:
        raise ValueError(f"{reader.folder}: the session has no records")
    for ch, column in zip(ENCODER_CHANNELS, standard_counts(counts, channels).T, strict=True):
        cols[ch] = column.tolist()
    return cols, raw


def _at_records(t_ns: np.ndarray, traj: Trajectory) -> np.ndarray:
    """The trajectory's pose at each record time (exactly that time), NaN elsewhere."""
    out = np.full((len(t_ns), 3), np.nan)
    i = np.clip(np.searchsorted(traj.t_ns, t_ns), 0, len(traj.t_ns) - 1)
    hit = traj.t_ns[i] == t_ns
    out[hit] = np.column_stack([traj.x, traj.y, traj.theta])[i[hit]]
    return out


def _stream(t: list[np.ndarray], v: list[np.ndarray], names: tuple[str, ...]) -> pa.Table:
    tt = np.concatenate(t) if t else np.zeros(0, np.int64)
    vv = np.vstack(v) if v else np.zeros((0, len(names)))
    order = np.argsort(tt, kind="stable")
    cols = {"t_ns": pa.array(tt[order], pa.int64())}
    cols.update({n: pa.array(vv[order, k], pa.float64()) for k, n in enumerate(names)})
    return pa.table(cols)


def _poses(sources: list[tuple[str, Trajectory]]) -> pa.Table:
    return pa.table(
        {
            "source": pa.array([s for s, tr in sources for _ in range(len(tr.t_ns))], pa.string()),
            "t_ns": pa.array(np.concatenate([tr.t_ns for _, tr in sources]), pa.int64()),
            "x": pa.array(np.concatenate([tr.x for _, tr in sources]), pa.float64()),
            "y": pa.array(np.concatenate([tr.y for _, tr in sources]), pa.float64()),
            "theta": pa.array(np.concatenate([tr.theta for _, tr in sources]), pa.float64()),
        }
    )


def _save(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    write_atomic(path, sink.getvalue().to_pybytes())


def write_session(folder: Path, root: Path, camera: Path | None, methods: list[str]) -> Written:
    """Write ``folder``'s partition of every table under ``root``."""
    reader = open_session(folder)
    m = reader.manifest
    cols, raw = _records(reader)
    gt, gt_source, _quality, _g = ground_truth(folder, camera)
    t_ns = np.asarray(cols["t_ns"], dtype=np.int64)
    at = _at_records(t_ns, gt)
    log, offsets = str(reader.log_path.resolve()), cols["frame_offset"]
    records = pa.table(
        {
            **{k: pa.array(v) for k, v in cols.items() if not k.startswith("frame_")},
            "gt_x": pa.array(at[:, 0]),
            "gt_y": pa.array(at[:, 1]),
            "gt_theta": pa.array(at[:, 2]),
            "frame_file": pa.array([log if o is not None else None for o in offsets], pa.string()),
            "frame_offset": pa.array(cols["frame_offset"], pa.int64()),
            "frame_bytes": pa.array(cols["frame_bytes"], pa.int64()),
            "frame_width": pa.array(cols["frame_width"], pa.int32()),
            "frame_height": pa.array(cols["frame_height"], pa.int32()),
        }
    )
    scans = pa.table(
        {
            "t_start_ns": pa.array(raw["scan_t_start"], pa.int64()),
            "t_end_ns": pa.array(raw["scan_t_end"], pa.int64()),
            "angles": pa.array([a.tolist() for a in raw["angles"]], pa.list_(pa.float32())),
            "ranges": pa.array([r.tolist() for r in raw["ranges"]], pa.list_(pa.float32())),
        }
    )
    outcomes = run_methods(folder, [n for n in methods if n != "calibrated"], None)
    sources = [("groundtruth", gt)]
    sources += [(o.name, o.trajectory) for o in outcomes if o.trajectory is not None]
    skipped = {o.name: o.skipped or "" for o in outcomes if o.trajectory is None}
    if "calibrated" in methods:
        skipped["calibrated"] = "needs a fit on a calibration session (station process)"
    tables = {
        "records": records,
        "encoders": _stream(raw["enc_t"], raw["enc"], ENCODER_CHANNELS),
        "imu": _stream(raw["imu_t"], raw["imu"], _IMU),
        "scans": scans,
        "poses": _poses(sources),
    }
    for name, table in tables.items():
        _save(table, root / name / f"session={m.id}" / "part-0.parquet")
    return Written(
        id=m.id,
        folder=str(folder),
        key=f"{m.id}@{m.wall_clock_start}",
        rows={k: t.num_rows for k, t in tables.items()},
        ground_truth=gt_source,
        methods=[s for s, _ in sources[1:]],
        skipped=skipped,
    )


def write_index(root: Path, written: list[Written]) -> Path:
    doc = {
        "format": FORMAT,
        "tables": list(TABLES),
        "partitioning": "hive: session=<id>",
        "sessions": [w.__dict__ for w in written],
    }
    path = root / INDEX
    write_atomic(path, (json.dumps(doc, indent=2) + "\n").encode())
    return path
