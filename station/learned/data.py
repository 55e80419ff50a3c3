"""A session as the networks see it: per-record sensor readings and ground-truth poses.

The paper's networks work on the synchronised records, one step per record:
the encoder counts and IMU values *at the record time* (``encoders.counts``,
``imu.gyro``, ``imu.accel``), not the raw high-rate streams. So a session is
read into a few arrays with one row per record, and everything else in a
record (LiDAR revolutions, raw samples, camera frames: most of its bytes) is
never decoded: the session reader decodes only the fields asked for
(``SessionReader.iter_records(fields=...)``), which makes reading a 30-minute
session take a fraction of a second instead of several seconds.

Ground truth is either the simulator's truth (``sim_truth.csv``, the true pose
at every record of a simulated session) or a file from the overhead camera
(``station groundtruth``'s ``groundtruth.csv``, or any TUM trajectory) on the
records' clock, paired with the records by nearest time. A record without a
ground-truth pose (a frame where the marker was not seen) gets NaN: it can be
neither a training target nor part of a test path, and the samples next to it
are dropped rather than bridged.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt

from shared.records import ENCODER_CHANNELS
from shared.session import SessionReader, open_session, standard_counts
from shared.trajectory import Trajectory, TrajectoryError, read_tum, wrap_angle
from station.evaluation import DEFAULT_MAX_DIFF_S, EvaluationError, associate

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: ``gt`` value for the simulator's truth of a simulated session.
SIM = "sim"

#: The paper's five sensor sets, in its order.
SENSOR_SETS: tuple[str, ...] = ("rotary", "optical", "imu", "rotary+imu", "optical+imu")
#: ``paper``: world-frame motion, heading input; ``body``: robot-frame motion (ours).
VARIANTS: tuple[str, ...] = ("paper", "body")

_ENCODERS = {
    "rotary": ("rotary_left", "rotary_right"),
    "optical": ("optical_left", "optical_right"),
}
_IMU_NAMES = ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")


class LearnedError(ValueError):
    """Data, ground truth or a model the learned odometry cannot use (one line, exit 2)."""


@dataclass(frozen=True)
class SessionData:
    """One session, one row per record (or a contiguous part of one, see :meth:`part`).

    ``counts`` are in :data:`shared.records.ENCODER_CHANNELS` order whatever
    the session's own order; NaN marks a missing reading or ground-truth pose.
    ``gt`` is x, y (m) and theta (rad, unwrapped along the session).
    """

    name: str  # the folder, for messages
    key: str  # identity of the recording: manifest id @ wall-clock start (survives a copy)
    seq: IntArray
    t_ns: IntArray
    counts: FloatArray  # n x 4
    gyro: FloatArray  # n x 3
    accel: FloatArray  # n x 3
    gt: FloatArray  # n x 3
    gt_source: str

    def __len__(self) -> int:
        return len(self.t_ns)

    def part(self, start: int, stop: int) -> SessionData:
        """Records ``start`` to ``stop - 1`` only: to train and test on parts of one session.

        The record numbers (``seq``) are kept, so a model trained on one part
        can tell that another part of the same session is not its training data.
        """
        s = slice(start, stop)
        return replace(
            self,
            seq=self.seq[s],
            t_ns=self.t_ns[s],
            counts=self.counts[s],
            gyro=self.gyro[s],
            accel=self.accel[s],
            gt=self.gt[s],
        )

    def gt_trajectory(self, idx: npt.ArrayLike) -> Trajectory:
        i = np.asarray(idx, dtype=np.intp)
        g = self.gt[i]
        return Trajectory(self.t_ns[i], g[:, 0], g[:, 1], g[:, 2])


def parse_sensors(sensors: str) -> tuple[str, ...]:
    """``"rotary+imu"`` -> ``("rotary", "imu")``; only the paper's five sets are accepted."""
    if sensors not in SENSOR_SETS:
        raise LearnedError(f"unknown sensor set {sensors!r} (one of {', '.join(SENSOR_SETS)})")
    return tuple(sensors.split("+"))


def sensor_input_names(sensors: str) -> tuple[str, ...]:
    """Names of the per-record inputs of a sensor set, then ``dt``, in column order."""
    names: list[str] = []
    for part in parse_sensors(sensors):
        if part == "imu":
            names.extend(_IMU_NAMES)
        else:
            names.extend(f"d_{ch}" for ch in _ENCODERS[part])
    names.append("dt")
    return tuple(names)


def sensor_inputs(data: SessionData, sensors: str) -> FloatArray:
    """Per-record inputs of ``sensors`` (columns of :func:`sensor_input_names`), n x m.

    Row k: for an encoder, each channel's change of counts from record k-1 to
    k (the paper: "the variation in relation to the previous state"); for the
    IMU, gyro and accelerometer at record k (the paper: "raw data"); then the
    time step t_k - t_(k-1) in seconds. Row 0 has no previous record and is
    NaN, like every row that touches a missing reading.
    """
    n = len(data)
    cols: list[FloatArray] = []
    for part in parse_sensors(sensors):
        if part == "imu":
            cols.extend([data.gyro, data.accel])
        else:
            idx = [ENCODER_CHANNELS.index(ch) for ch in _ENCODERS[part]]
            c = data.counts[:, idx]
            d = np.full_like(c, np.nan)
            d[1:] = c[1:] - c[:-1]
            cols.append(d)
    dt = np.full((n, 1), np.nan)
    dt[1:, 0] = np.diff(data.t_ns) / 1e9
    cols.append(dt)
    return np.hstack(cols)


# -- reading ------------------------------------------------------------------------------


def _read_records(reader: SessionReader) -> tuple[IntArray, IntArray, FloatArray, FloatArray]:
    channels = reader.channels
    seq: list[int] = []
    t_ns: list[int] = []
    counts: list[list[float]] = []
    imu: list[list[float]] = []
    nan_counts = [np.nan] * len(channels)
    nan6 = [np.nan] * 6
    for r in reader.iter_records(fields=("t_ns", "encoders", "imu")):
        seq.append(r.seq)
        t_ns.append(r.t_ns)
        if r.encoders is not None and len(r.encoders.counts) == len(channels):
            counts.append(r.encoders.counts)
        else:
            counts.append(nan_counts)
        if r.imu is not None and len(r.imu.gyro) == 3 and len(r.imu.accel) == 3:
            imu.append(r.imu.gyro + r.imu.accel)
        else:
            imu.append(nan6)
    if not seq:
        raise LearnedError(f"{reader.folder}: the session has no records")
    t = np.asarray(t_ns, dtype=np.int64)
    if np.any(np.diff(t) <= 0):
        raise LearnedError(f"{reader.folder}: record times are not strictly increasing")
    return (
        np.asarray(seq, dtype=np.int64),
        t,
        standard_counts(counts, channels),
        np.asarray(imu, dtype=np.float64).reshape(-1, 6),
    )


def read_gt_csv(path: Path) -> Trajectory:
    """A ground-truth CSV: a header with ``t_ns``, ``x``, ``y``, ``theta``; ``#`` lines skipped.

    That is ``station groundtruth``'s ``groundtruth.csv`` (rows without a pose
    have empty x and are left out) and also a session's ``sim_truth.csv``.
    ``t_ns`` is required because the pairing with the records is by time on
    the records' clock; the CSV's ``t`` column counts from the first frame.
    """
    try:
        with open(path, newline="") as f:
            lines = [line for line in f if not line.startswith("#")]
    except (IsADirectoryError, UnicodeDecodeError):
        raise LearnedError(f"{path}: not a ground-truth CSV file") from None
    rows = list(csv.DictReader(lines))
    need = ("t_ns", "x", "y", "theta")
    if not rows or any(c not in rows[0] for c in need):
        found = ", ".join(rows[0].keys()) if rows else "no rows"
        raise LearnedError(f"{path}: a ground-truth CSV needs columns {', '.join(need)} ({found})")
    t: list[int] = []
    xyz: list[tuple[float, float, float]] = []
    for lineno, r in enumerate(rows, start=2):
        if not (r["x"] or "").strip():
            continue  # no pose for this frame
        try:
            t.append(int(r["t_ns"]))
            xyz.append((float(r["x"]), float(r["y"]), float(r["theta"])))
        except (TypeError, ValueError):
            raise LearnedError(f"{path}: data row {lineno}: not a number") from None
    if not t:
        raise LearnedError(f"{path}: no poses")
    a = np.asarray(xyz, dtype=np.float64)
    try:
        return Trajectory(np.asarray(t, dtype=np.int64), a[:, 0], a[:, 1], a[:, 2])
    except TrajectoryError as e:
        raise LearnedError(f"{path}: {e}") from None


def read_gt_file(path: Path) -> Trajectory:
    """A ground-truth file: ``.csv`` as :func:`read_gt_csv`, anything else as TUM."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such ground-truth file")
    if path.suffix.lower() == ".csv":
        return read_gt_csv(path)
    return read_tum(path)


def _gt_at_records(
    t_rec: IntArray, gt: Trajectory, max_diff_s: float, where: str
) -> tuple[FloatArray, int]:
    """The ground-truth pose nearest in time to each record (NaN if none within max_diff_s)."""
    rec = Trajectory(t_rec, np.zeros(len(t_rec)), np.zeros(len(t_rec)), np.zeros(len(t_rec)))
    out = np.full((len(t_rec), 3), np.nan)
    try:
        a = associate(gt, rec, max_diff_s)
    except EvaluationError as e:
        raise LearnedError(f"{where}: {e}") from None
    out[a.est_idx, 0] = a.gt.x
    out[a.est_idx, 1] = a.gt.y
    out[a.est_idx, 2] = a.gt.theta
    return out, a.matched


def load_session_data(
    folder: Path | str,
    gt: str | Path | Trajectory | None = SIM,
    max_diff_s: float = DEFAULT_MAX_DIFF_S,
) -> SessionData:
    """Read a session folder and its ground truth into :class:`SessionData`.

    ``gt``: ``"sim"`` for the simulator's truth (``sim_truth.csv``, one pose
    per record); a TUM or CSV file (paired with the records by nearest time
    within ``max_diff_s``); a :class:`Trajectory`; or None for no ground truth
    (the session can then only be rolled out from a given start).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such session folder")
    reader = open_session(folder)
    seq, t_ns, counts, imu = _read_records(reader)
    m = reader.manifest
    key = f"{m.id}@{m.wall_clock_start}"
    gt_xyz = np.full((len(t_ns), 3), np.nan)
    if gt is None:
        source = "none"
    elif isinstance(gt, str) and gt == SIM:
        st = reader.sim_truth()
        if st is None:
            raise LearnedError(
                f"{folder}: no simulation truth (sim_truth.csv); "
                "pass a ground-truth TUM or CSV file"
            )
        by_seq = {int(s): i for i, s in enumerate(st.seq)}
        rows = np.array([by_seq.get(int(s), -1) for s in seq])
        ok = rows >= 0
        gt_xyz[ok] = np.column_stack([st.x, st.y, st.theta])[rows[ok]]
        source = f"simulation truth ({folder / 'sim_truth.csv'})"
    else:
        traj = gt if isinstance(gt, Trajectory) else read_gt_file(Path(gt))
        gt_xyz, matched = _gt_at_records(t_ns, traj, max_diff_s, str(folder))
        source = "a trajectory" if isinstance(gt, Trajectory) else str(gt)
        source = f"{source} ({matched} of {len(t_ns)} records matched)"
    ok = np.all(np.isfinite(gt_xyz), axis=1)
    gt_xyz[ok, 2] = np.unwrap(wrap_angle(gt_xyz[ok, 2]))
    return SessionData(
        name=str(folder),
        key=key,
        seq=seq,
        t_ns=t_ns,
        counts=counts,
        gyro=np.ascontiguousarray(imu[:, :3]),
        accel=np.ascontiguousarray(imu[:, 3:]),
        gt=gt_xyz,
        gt_source=source,
    )
