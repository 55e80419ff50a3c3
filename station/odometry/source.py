"""What the odometry methods read: a session's sensor streams as plain arrays.

Every method works on an :class:`OdometryInput`, not on records: the streams
are pulled out of the records once (decoding msgpack per method would cost
more than the methods), and a source that is not a session folder (an
imported LiDAR log, later) only has to fill the same arrays in
:func:`load_source`, the one place that knows where data comes from.

The high-rate streams are what the robot's sensors produced: the raw samples
of every record concatenated (record k holds those in (t_{k-1}, t_k]), with
the record's own interpolated encoder counts merged in, so that integrating
the stream lands exactly on every record time.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from shared.records import ENCODER_CHANNELS
from shared.session import SessionReader
from shared.trajectory import Trajectory

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


class OdometryError(ValueError):
    """A source or a parameter the methods cannot work with (one line for the user)."""


@dataclass(frozen=True)
class OdometryInput:
    """A session's streams. Arrays of the records are one entry per record, in order."""

    name: str  # for messages: the folder it came from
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
    truth: Trajectory | None  # the simulator's true pose per record (simulated sessions)

    def __len__(self) -> int:
        return len(self.t_ns)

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


def load_session(folder: Path) -> OdometryInput:
    """Read a session folder into arrays (records without a reading are just skipped)."""
    reader = SessionReader(folder)
    m = reader.manifest
    channels = tuple(m.encoder_channels) or ENCODER_CHANNELS
    width = len(channels)
    t_rec: list[int] = []
    enc_t: list[IntArray] = []
    enc_v: list[FloatArray] = []
    imu_t: list[IntArray] = []
    imu_g: list[FloatArray] = []
    imu_a: list[FloatArray] = []
    left: list[float] = []
    right: list[float] = []
    for r in reader:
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
    )


def load_source(path: Path) -> OdometryInput:
    """The one place that turns a SOURCE argument into streams (a session folder, for now)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such session folder")
    if path.is_dir():
        return load_session(path)
    raise OdometryError(f"{path}: not a session folder (odometry reads session folders)")
