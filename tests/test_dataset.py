"""station dataset: the Parquet data set reads back whole, and station train trains on it."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.dataset as pads
import pytest

from odomlab_testkit.sessions import Sim, SimSessions
from shared.session import read_manifest
from station.learned.data import load_session_data
from station.odometry.methods import METHODS
from station.odometry.source import load_session
from tests.conftest import station
from tests.test_process_parallel import SQUARE


@pytest.fixture(scope="module")
def sessions(sim_sessions: SimSessions) -> dict[str, Path]:
    """A short session with camera frames, a longer one without (both with LiDAR)."""
    return sim_sessions.many({"cam": Sim(2, seed=4), "nocam": SQUARE})


def _table(root: Path, name: str) -> pa.Table:
    part = pads.partitioning(pa.schema([("session", pa.string())]), flavor="hive")
    return pads.dataset(root / name, format="parquet", partitioning=part).to_table()


def test_dataset_reads_back_with_pyarrow_and_trains(
    sessions: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    r = station("dataset", *(str(s) for s in sessions.values()), "-o", str(out), timeout=300)
    assert r.returncode == 0, r.stderr
    manifests = {name: read_manifest(s) for name, s in sessions.items()}
    records = _table(out, "records")
    assert records.num_rows == sum(m.counts.records for m in manifests.values())
    imu, scans, poses = (_table(out, t) for t in ("imu", "scans", "poses"))
    by = records.to_pandas().groupby("session")
    for name, m in manifests.items():
        rec = by.get_group(m.id)
        assert len(rec) == m.counts.records and rec["seq"].is_monotonic_increasing
        data = load_session(sessions[name])
        assert np.sum(imu["session"].to_numpy(zero_copy_only=False) == m.id) == len(data.imu_t)
        assert np.sum(scans["session"].to_numpy(zero_copy_only=False) == m.id) == len(data.scans)
        mine = poses.filter(pads.field("session") == m.id).to_pandas()
        counts = mine.groupby("source").size()
        # one pose per record for each method that runs without a fit; the ground truth's own
        assert set(counts.index) == {"groundtruth", *(n for n in METHODS if n != "calibrated")}
        assert all(counts[n] == m.counts.records for n in counts.index if n != "groundtruth")
        assert rec[["gt_x", "gt_y", "gt_theta"]].notna().all(axis=None)
    # frames by reference: the bytes at the offset are the record's JPEG
    cam = by.get_group(manifests["cam"].id)
    assert cam["frame_offset"].notna().all()
    row = cam.iloc[len(cam) // 2]
    with open(row["frame_file"], "rb") as f:
        f.seek(int(row["frame_offset"]))
        jpeg = f.read(int(row["frame_bytes"]))
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape[:2] == (row["frame_height"], row["frame_width"])
    assert by.get_group(manifests["nocam"].id)["frame_offset"].isna().all()

    # the PyTorch Dataset: one item per record, the same arrays as a session folder gives
    from station.learned.parquet import ParquetRecords

    ds = ParquetRecords(out)
    assert len(ds) == records.num_rows
    nocam = next(s for s in ds.sessions if s.key.startswith(manifests["nocam"].id + "@"))
    direct = load_session_data(sessions["nocam"])
    for field in ("seq", "t_ns", "counts", "gyro", "accel", "gt"):
        np.testing.assert_array_equal(getattr(nocam, field), getattr(direct, field))
    item = ds[len(ds) - 1]
    assert item["gt"].shape == (3,) and int(item["seq"]) == int(ds.sessions[-1].seq[-1])
    r = station(
        "train", str(out), "--sensors", "rotary", "--epochs", "2", "-o", str(tmp_path / "m.pt")
    )
    assert r.returncode == 0, r.stderr
    assert f"read 2 session(s), {records.num_rows} records" in r.stdout


def test_bad_inputs_are_one_line_and_leave_no_index(
    sessions: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    r = station("dataset", str(sessions["nocam"]), str(tmp_path), "-o", str(out))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "manifest" in r.stderr and not (out / "dataset.json").exists()
    r = station("dataset", str(sessions["nocam"]), str(sessions["nocam"]), "-o", str(out))
    assert r.returncode == 2 and "the same session" in r.stderr
    out.mkdir()
    (out / "dataset.json").write_text(json.dumps({"format": "something else"}))
    r = station("train", str(out), "--sensors", "rotary", "-o", str(tmp_path / "m.pt"))
    assert r.returncode == 2 and "not an odomlab-parquet-1 data set" in r.stderr, r.stderr
