"""A Parquet data set (``station dataset``) as a PyTorch ``Dataset`` of records.

:class:`ParquetRecords` reads the ``records`` table of a data set, one
partition per session, into :class:`~station.learned.data.SessionData` (the
same arrays ``load_session_data`` reads from a session folder: counts in
``ENCODER_CHANNELS`` order, gyro and accelerometer at the record time, the
ground-truth pose per record with its heading unwrapped) and serves one item
per record. ``station train DIR`` trains on its sessions; the ground truth is
the data set's (the overhead camera's, or the simulator's truth without
frames), so ``--gt`` does not apply.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from shared.records import ENCODER_CHANNELS
from shared.trajectory import wrap_angle
from station.dataset import FORMAT, INDEX
from station.learned.data import LearnedError, SessionData

_IMU = ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")


def is_dataset(path: Path) -> bool:
    return (path / INDEX).is_file()


def _index(root: Path) -> list[dict[str, Any]]:
    path = root / INDEX
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise LearnedError(f"{path}: not a data set index ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise LearnedError(f"{path}: not an {FORMAT} data set (station dataset)")
    sessions: list[dict[str, Any]] = doc.get("sessions", [])
    return sessions


def _session(root: Path, entry: dict[str, Any]) -> SessionData:
    import pyarrow.parquet as pq

    path = root / "records" / f"session={entry['id']}" / "part-0.parquet"
    try:
        t = pq.read_table(path).to_pydict()
    except (OSError, ValueError) as e:  # missing, or not Parquet (pyarrow's ArrowInvalid)
        raise LearnedError(f"{path}: cannot read the session's records ({e})") from None
    gt = np.column_stack([np.asarray(t[k], dtype=np.float64) for k in ("gt_x", "gt_y", "gt_theta")])
    ok = np.all(np.isfinite(gt), axis=1)
    gt[ok, 2] = np.unwrap(wrap_angle(gt[ok, 2]))
    imu = np.column_stack([np.asarray(t[k], dtype=np.float64) for k in _IMU])
    return SessionData(
        name=str(entry["folder"]),
        key=str(entry["key"]),
        seq=np.asarray(t["seq"], dtype=np.int64),
        t_ns=np.asarray(t["t_ns"], dtype=np.int64),
        counts=np.column_stack([np.asarray(t[c], dtype=np.float64) for c in ENCODER_CHANNELS]),
        gyro=np.ascontiguousarray(imu[:, :3]),
        accel=np.ascontiguousarray(imu[:, 3:]),
        gt=gt,
        gt_source=f"{entry['ground_truth']} (data set {root})",
    )


class ParquetRecords(torch.utils.data.Dataset[dict[str, torch.Tensor]]):
    """Every record of the data set at ``root``; ``sessions`` holds them per session."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.sessions = [_session(self.root, e) for e in _index(self.root)]
        if not self.sessions:
            raise LearnedError(f"{self.root}: the data set has no sessions")
        self._starts = np.cumsum([0, *(len(s) for s in self.sessions)])

    def __len__(self) -> int:
        return int(self._starts[-1])

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not 0 <= i < len(self):
            raise IndexError(i)
        k = int(np.searchsorted(self._starts, i, side="right")) - 1
        s, j = self.sessions[k], i - int(self._starts[k])
        return {
            "session": torch.tensor(k),
            "seq": torch.tensor(int(s.seq[j])),
            "t_ns": torch.tensor(int(s.t_ns[j])),
            "counts": torch.from_numpy(s.counts[j]),
            "gyro": torch.from_numpy(s.gyro[j]),
            "accel": torch.from_numpy(s.accel[j]),
            "gt": torch.from_numpy(s.gt[j]),
        }
