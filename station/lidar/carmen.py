"""Reader for CARMEN log files (``FLASER``, ``ROBOTLASER1``, ``ODOM``, ``PARAM``; gzip allowed).

The public 2-D SLAM data sets (Radish, the "corrected" logs of the SLAM
evaluation community) are CARMEN logs, so reading them gives real scans to
test scan matching and mapping on. Lines are whitespace-separated, one
message a line; every message ends with ``ipc_timestamp hostname
logger_timestamp``. Other message types (``NEFF``, ``SYNC``, ``RAWLASER*``,
...) and ``#`` comments are counted and skipped: they carry nothing the tools
use. A line of a type we read that does not parse raises
:class:`CarmenFormatError` naming the file and the line, because silently
dropping a scan would shift every relative-pose comparison after it.

A range at or above the sensor's maximum (50 m or 81.9 m in these logs)
means "no return"; it is stored as 0, the session convention.
"""

from __future__ import annotations

import gzip
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from shared.errors import UserError
from station.lidar.scans import FloatArray, Scan2D

#: readings at or beyond this are "no return" in FLASER logs (SICK maxima 50, 81.9 m)
DEFAULT_MAX_RANGE = 49.9


class CarmenFormatError(UserError, ValueError):
    """A malformed line; the message starts with ``file:line:`` (one line for the CLI)."""


@dataclass(frozen=True)
class CarmenLog:
    path: Path
    scans: list[Scan2D]
    #: ODOM messages: time (ns), x, y, theta, tv, rv (n x 6, time as float64 ns)
    odom: FloatArray
    params: dict[str, str] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)  # message type -> lines skipped

    def summary(self) -> dict[str, object]:
        beams = sorted({len(s.ranges) for s in self.scans})
        t = [s.t_ns for s in self.scans]
        poses = np.array([s.pose for s in self.scans if s.pose is not None])
        length = float(np.sum(np.hypot(*np.diff(poses[:, :2], axis=0).T))) if len(poses) > 1 else 0
        return {
            "file": str(self.path),
            "scans": len(self.scans),
            "beams": beams,
            "odom": len(self.odom),
            "params": len(self.params),
            "skipped": dict(self.skipped),
            "duration_s": (t[-1] - t[0]) / 1e9 if len(t) > 1 else 0.0,
            "stamps_changed": monotonic_times(np.array(t, dtype=np.int64))[1],
            "path_length_m": length,
            "valid_beam_share": float(np.mean(np.concatenate([s.valid for s in self.scans])))
            if self.scans
            else 0.0,
        }


def _open(path: Path) -> IO[str]:
    with open(path, "rb") as f:
        gz = f.read(2) == b"\x1f\x8b"
    if gz:
        return gzip.open(path, "rt", encoding="ascii", errors="replace")
    return open(path, encoding="ascii", errors="replace")


def _floats(fields: list[str]) -> list[float]:
    out = [float(v) for v in fields]
    if not all(math.isfinite(v) for v in out):
        raise ValueError("a value is not finite")
    return out


def _count(fields: list[str], i: int) -> int:
    n = int(fields[i])
    if n < 0:
        raise ValueError(f"negative reading count {n}")
    return n


def _scan(
    ranges: list[float],
    start: float,
    step: float,
    max_range: float,
    t: float,
    pose: list[float],
    odom: list[float] | None,
) -> Scan2D:
    n = len(ranges)
    r = np.asarray(ranges, dtype=np.float64)
    r[(r >= max_range) | (r <= 0)] = 0.0
    angles = np.asarray(start + step * np.arange(n), dtype=np.float64)
    return Scan2D(
        t_ns=round(t * 1e9),
        angles=angles,
        ranges=r,
        max_range=max_range,
        pose=(pose[0], pose[1], pose[2]),
        odom=(odom[0], odom[1], odom[2]) if odom is not None else None,
    )


def _flaser(f: list[str], max_range: float) -> Scan2D:
    # FLASER n r1..rn x y theta odom_x odom_y odom_theta ipc_ts host logger_ts
    n = _count(f, 1)
    if len(f) != 2 + n + 6 + 3:
        raise ValueError(f"FLASER with {n} readings needs {n + 11} fields, has {len(f)}")
    ranges = _floats(f[2 : 2 + n])
    rest = _floats(f[2 + n : 2 + n + 7])
    # 180-degree SICK front laser: beam i at -90 deg + i * 180/n deg (GMapping's reading
    # of FLASER). Measured on ACES: spreading the n beams over the full 180 degrees
    # instead (endpoint included) leaves a 0.08 deg / 8 mm median bias in scan matching.
    return _scan(ranges, -math.pi / 2, math.pi / n, max_range, rest[6], rest[0:3], rest[3:6])


def _robotlaser1(f: list[str]) -> Scan2D:
    # ROBOTLASER1 type start fov res max_range accuracy remission_mode n r1..rn
    #   m rem1..remm laser_x laser_y laser_theta robot_x robot_y robot_theta
    #   tv rv forward_safety side_safety turn_axis ipc_ts host logger_ts
    start, _fov, res, max_range = _floats(f[2:6])
    n = _count(f, 8)
    ranges = _floats(f[9 : 9 + n])
    m = _count(f, 9 + n)
    tail = f[10 + n + m :]
    if len(tail) != 14:
        raise ValueError(f"ROBOTLASER1 with {n} readings, {m} remissions: wrong field count")
    v = _floats(tail[:12])
    # the laser pose is the sensor's; the scan's pose is the sensor's (what mapping needs)
    return _scan(ranges, start, res, max_range * 0.999, v[11], v[0:3], v[3:6])


def read_carmen(path: Path | str, max_range: float = DEFAULT_MAX_RANGE) -> CarmenLog:
    """Read a CARMEN log (plain or gzipped) into scans, odometry and parameters."""
    path = Path(path)
    scans: list[Scan2D] = []
    odom: list[list[float]] = []
    params: dict[str, str] = {}
    skipped: Counter[str] = Counter()
    with _open(path) as fh:
        for lineno, line in enumerate(fh, 1):
            f = line.split()
            if not f or f[0].startswith("#"):
                continue
            kind = f[0]
            try:
                if kind == "FLASER":
                    scans.append(_flaser(f, max_range))
                elif kind == "ROBOTLASER1":
                    scans.append(_robotlaser1(f))
                elif kind == "ODOM":
                    if len(f) < 10:
                        raise ValueError(f"ODOM needs at least 10 fields, has {len(f)}")
                    x, y, th, tv, rv = _floats(f[1:6])
                    ts = float(f[-3])
                    odom.append([ts * 1e9, x, y, th, tv, rv])
                elif kind == "PARAM":
                    if len(f) < 3:
                        raise ValueError("PARAM needs a name and a value")
                    params[f[1]] = f[2]
                else:
                    skipped[kind] += 1
            except (ValueError, IndexError) as e:
                raise CarmenFormatError(f"{path}:{lineno}: bad {kind} line: {e}") from None
    return CarmenLog(
        path=path,
        scans=scans,
        odom=np.asarray(odom, dtype=np.float64).reshape(-1, 6),
        params=params,
        skipped=dict(skipped),
    )


def scan_times_ns(scans: list[Scan2D]) -> np.ndarray:
    """Strictly increasing scan times for a trajectory (see :func:`monotonic_times`)."""
    return monotonic_times(np.array([s.t_ns for s in scans], dtype=np.int64))[0]


def monotonic_times(t: np.ndarray) -> tuple[np.ndarray, int]:
    """The stamps made strictly increasing, and how many were changed.

    A stamp at or before an earlier one (a clock stepped back) is replaced by
    an even spacing between the good stamps around it; every other stamp is
    the log's own. Some logs (CSAIL) print their stamps as ``1.13486e+09``:
    10 s resolution, most scans share one stamp; when over half of the steps
    fail, the scans are spaced evenly over the log's span instead (1 s apart
    when even that is zero): only the order is real.
    """
    t = np.asarray(t, dtype=np.int64)
    if len(t) < 2 or np.all(np.diff(t) > 0):
        return t, 0
    bad = np.zeros(len(t), dtype=bool)
    bad[1:] = t[1:] <= np.maximum.accumulate(t)[:-1]
    if bad.sum() > (len(t) - 1) / 2:
        span = int(t.max() - t.min())
        step = max(span // (len(t) - 1), 1) if span > 0 else 1_000_000_000
        return np.asarray(t[0] + step * np.arange(len(t), dtype=np.int64), dtype=np.int64), len(t)
    good = np.flatnonzero(~bad)
    out = t.copy()
    idx = np.flatnonzero(bad)
    # past the last good stamp: on at the log's median step
    pace = float(np.median(np.diff(t[good]))) if len(good) > 1 else 1e9
    fill = np.interp(idx, good, t[good].astype(np.float64))
    tail = idx > good[-1]
    fill[tail] = t[good[-1]] + pace * (idx[tail] - good[-1])
    out[idx] = np.round(fill).astype(np.int64)
    return out, len(idx)
