"""What the odometry methods read: a session's sensor streams as plain arrays.

Every method works on an :class:`OdometryInput`, not on records: the streams
are pulled out of the records once (decoding msgpack per method would cost
more than the methods), and a source that is not a session folder (a CARMEN
LiDAR log) only has to fill the same arrays in :func:`load_source`, the one
place that knows where data comes from.

The records are read through the process's one reader of the session
(``shared.session.open_session``), decoding only the fields used here; the
LiDAR scans are loaded on first use of :attr:`OdometryInput.scans`, by
``station.lidar.scans.session_scans`` (the one converter of recorded
revolutions), which decodes only the records' ``lidar`` field: each field of
a record is decoded once, and the encoder and IMU methods never pay for the
scans.

A CARMEN log has scans only: its record times are the scan times, its
``ODOM`` lines are the scan matcher's initial guesses, and its corrected
(SLAM) poses stand in for the truth, named as such in every message.

The high-rate streams are what the robot's sensors produced: the raw samples
of every record concatenated (record k holds those in (t_{k-1}, t_k]), with
the record's own interpolated encoder counts merged in, so that integrating
the stream lands exactly on every record time.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from shared.session import open_session
from shared.trajectory import Trajectory
from station.lidar.scans import Scan2D, session_scans

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
Pose = tuple[float, float, float]


class OdometryError(ValueError):
    """A source or a parameter the methods cannot work with (one line for the user)."""


@dataclass(frozen=True)
class OdometryInput:
    """A source's streams (a session, or a log). Record arrays have one entry per record."""

    name: str  # for messages: the folder or log file it came from
    config: dict[str, Any]  # the robot config in effect (manifest.config), {} if unknown
    simulated: bool
    t_ns: IntArray  # record times
    channels: tuple[str, ...]
    # encoder counts, high rate: raw samples + the records' interpolated counts, time-sorted
    enc_t: IntArray
    enc_counts: FloatArray  # len(enc_t) x len(channels)
    # IMU raw samples: gyro (rad/s) and accel (m/s^2), robot frame (x forward, y left, z up)
    imu_t: IntArray
    gyro: FloatArray  # len(imu_t) x 3
    accel: FloatArray  # len(imu_t) x 3
    # the drive arbiter's track set-points (m/s) per record; NaN where a record had none
    drive_left: FloatArray
    drive_right: FloatArray
    # the simulator's true pose per record (a simulated session), or a log's reference poses
    truth: Trajectory | None
    truth_name: str = "simulation truth"  # what ``truth`` is, for messages
    # the LiDAR scans, read on first use of ``scans`` (None: the source has none)
    scan_loader: Callable[[], list[Scan2D]] | None = field(default=None, repr=False)
    # the scans' times when they are not their stamps (a log with coarse stamps)
    scan_times: IntArray | None = field(default=None, repr=False)
    # the source's own odometry pose at a scan stamp (a CARMEN log's ODOM): ICP's guesses
    odom_guess: Callable[[int], Pose] | None = field(default=None, repr=False)
    # results several methods share (icp and generalized run the same scan matching),
    # computed once per input: see station.odometry.lidar_methods
    derived: dict[Any, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __len__(self) -> int:
        return len(self.t_ns)

    @functools.cached_property
    def scans(self) -> list[Scan2D]:
        """The LiDAR scans in time order, empty when the source has none (loaded once)."""
        return self.scan_loader() if self.scan_loader is not None else []

    @property
    def scan_t_ns(self) -> IntArray:
        """One strictly increasing time per scan, for trajectories over the scans."""
        if self.scan_times is not None:
            return self.scan_times
        return np.array([s.t_ns for s in self.scans], dtype=np.int64)

    def channel(self, name: str) -> FloatArray:
        """One encoder channel of the high-rate stream."""
        if name not in self.channels:
            raise OdometryError(f"{self.name}: no encoder channel {name!r} (has {self.channels})")
        return self.enc_counts[:, self.channels.index(name)]

    def require_encoders(self, what: str) -> None:
        if len(self.enc_t) < 2:
            raise OdometryError(f"{self.name}: {what} needs encoder readings, the source has none")

    def require_imu(self, what: str) -> None:
        if len(self.imu_t) < 2:
            raise OdometryError(f"{self.name}: {what} needs IMU samples, the source has none")

    def require_scans(self, what: str) -> None:
        n = len(self.scans)
        if n < 2:
            has = "none" if n == 0 else "only one"
            raise OdometryError(f"{self.name}: {what} needs LiDAR scans, the source has {has}")


def _sorted_stream(
    parts_t: list[IntArray], parts_v: list[FloatArray], width: int
) -> tuple[IntArray, FloatArray]:
    if not parts_t:
        return np.zeros(0, dtype=np.int64), np.zeros((0, width))
    t = np.concatenate(parts_t)
    v = np.concatenate(parts_v)
    # stable: a raw sample and a record point at the same time carry the same counts
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


#: the record fields the streams come from
STREAM_FIELDS = ("t_ns", "encoders", "raw_encoders", "raw_imu", "drive")


def load_session(folder: Path) -> OdometryInput:
    """Read a session folder into arrays (records without a reading are just skipped)."""
    reader = open_session(folder)
    m = reader.manifest
    channels = reader.channels
    width = len(channels)
    t_rec: list[int] = []
    enc_t: list[IntArray] = []
    enc_v: list[FloatArray] = []
    imu_t: list[IntArray] = []
    imu_g: list[FloatArray] = []
    imu_a: list[FloatArray] = []
    left: list[float] = []
    right: list[float] = []
    for r in reader.iter_records(fields=STREAM_FIELDS):
        t_rec.append(r.t_ns)
        if r.raw_encoders is not None:
            t, c = r.raw_encoders.as_arrays()
            if len(t) and c.shape[1] == width:
                enc_t.append(t)
                enc_v.append(c.astype(np.float64))
        if r.encoders is not None and len(r.encoders.counts) == width:
            enc_t.append(np.array([r.t_ns], dtype=np.int64))
            enc_v.append(np.array([r.encoders.counts], dtype=np.float64))
        if r.raw_imu is not None:
            t, g, a = r.raw_imu.as_arrays()
            if len(t):
                imu_t.append(t)
                imu_g.append(g)
                imu_a.append(a)
        left.append(r.drive.left if r.drive is not None else np.nan)
        right.append(r.drive.right if r.drive is not None else np.nan)
    if not t_rec:
        raise OdometryError(f"{folder}: the session has no records")
    et, ev = _sorted_stream(enc_t, enc_v, width)
    it, iga = _sorted_stream(imu_t, [np.hstack(p) for p in zip(imu_g, imu_a, strict=True)], 6)
    truth = None
    st = reader.sim_truth()
    if st is not None and len(st.t_ns) >= 2 and np.all(np.diff(st.t_ns) > 0):
        truth = Trajectory(st.t_ns, st.x, st.y, np.unwrap(st.theta))
    return OdometryInput(
        name=str(folder),
        config=dict(m.config),
        simulated=m.simulated,
        t_ns=np.asarray(t_rec, dtype=np.int64),
        channels=channels,
        enc_t=et,
        enc_counts=ev,
        imu_t=it,
        gyro=iga[:, :3],
        accel=iga[:, 3:],
        drive_left=np.asarray(left, dtype=np.float64),
        drive_right=np.asarray(right, dtype=np.float64),
        truth=truth,
        scan_loader=functools.partial(session_scans, folder),
    )


def load_carmen(path: Path) -> OdometryInput:
    """A CARMEN log: scans only, one record per scan, the corrected poses as the reference."""
    from station.lidar.carmen import read_carmen, scan_times_ns
    from station.lidar.odometry import odom_lookup

    try:
        log = read_carmen(path)  # a malformed line: CarmenFormatError "file:line: ..."
    except (OSError, EOFError) as e:  # a truncated or corrupt gzip, an unreadable file
        raise OdometryError(f"{path}: cannot read the log: {e}") from None
    if not log.scans:
        raise OdometryError(
            f"{path}: neither a session folder nor a CARMEN log (no FLASER or ROBOTLASER1 line)"
        )
    t = scan_times_ns(log.scans)
    n = len(t)
    poses = np.array([s.pose for s in log.scans], dtype=np.float64)  # every reader sets one
    empty_t = np.zeros(0, dtype=np.int64)
    return OdometryInput(
        name=str(path),
        config={},
        simulated=False,
        t_ns=t,
        channels=(),
        enc_t=empty_t,
        enc_counts=np.zeros((0, 0)),
        imu_t=empty_t,
        gyro=np.zeros((0, 3)),
        accel=np.zeros((0, 3)),
        drive_left=np.full(n, np.nan),
        drive_right=np.full(n, np.nan),
        # the log's poses are a SLAM system's, not ground truth: the messages say which
        truth=Trajectory(t, poses[:, 0], poses[:, 1], np.unwrap(poses[:, 2])),
        truth_name="the log's corrected poses",
        scan_loader=lambda: log.scans,
        scan_times=t,
        odom_guess=odom_lookup(log.odom),
    )


def load_source(path: Path) -> OdometryInput:
    """The one place that turns a SOURCE argument into streams: a session folder or a log."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such session folder or log file")
    if path.is_dir():
        return load_session(path)
    return load_carmen(path)


def load_reference(path: Path) -> Trajectory:
    """A reference trajectory for ``station evaluate``: a TUM file, or a CARMEN log's poses.

    The log's poses come at the same scan times ``station odometry LOG`` gives
    its poses, so the two files pair up one to one.
    """
    from shared.trajectory import read_tum

    path = Path(path)
    if path.is_file() and _looks_like_carmen(path):
        data = load_carmen(path)
        assert data.truth is not None
        return data.truth
    return read_tum(path)


def _looks_like_carmen(path: Path) -> bool:
    """Gzipped, or the first message starts with a word (a TUM line starts with a number)."""
    with open(path, "rb") as f:
        head = f.read(4096)
    if head[:2] == b"\x1f\x8b":
        return True
    for line in head.decode("ascii", errors="replace").splitlines():
        words = line.split()
        if words and not words[0].startswith("#"):
            return words[0][:1].isalpha()
    return False
