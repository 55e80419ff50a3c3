"""A timed planar (SE(2)) trajectory, and the TUM text format it is exchanged in.

Every odometry estimate and every ground-truth track in this project is a list of
planar poses ``(t, x, y, theta)``: the robot drives on a floor, so z and the
roll/pitch of a 3-D pose carry no information and would only invite mistakes.
:class:`Trajectory` holds such a list with its invariants checked once, at
construction, so the code that uses it (association, alignment, metrics) can
rely on them instead of re-checking.

Times are integer nanoseconds, like the session records: a float of seconds
since the epoch cannot hold nanoseconds (it has ~16 significant digits), and a
TUM file that was written and read back must give the same stamps, or two
trajectories that were stamped by the same clock would stop matching exactly.

The TUM format (one pose a line, ``timestamp tx ty tz qx qy qz qw``, seconds and
metres, ``#`` comments) is what evo, the TUM RGB-D tools and most SLAM code read.
It is 3-D; :func:`read_tum` keeps the yaw of each quaternion and drops z, which
is right for a ground robot and wrong for anything that tilts: evaluation in
this project is planar.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from pathlib import Path

import numpy as np
import numpy.typing as npt

from shared.atomic import write_atomic
from shared.errors import UserError

TUM_HEADER = "# timestamp tx ty tz qx qy qz qw"
_NS_PER_S = 1_000_000_000
_INT64_MAX = np.iinfo(np.int64).max


class TrajectoryError(UserError, ValueError):
    """A trajectory that breaks its invariants, or a TUM file that does not parse.

    A ValueError, so the command lines report it as one line and exit 2 (a user's
    mistake, not a crash).
    """


def wrap_angle(a: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Angles wrapped into [-pi, pi].

    ``atan2(sin, cos)`` rather than ``a - 2 pi round(a / 2 pi)``: it stays exact
    to an ulp for the small differences that heading errors are, where the
    subtraction of a rounded multiple would not for large accumulated yaws.
    """
    a = np.asarray(a, dtype=np.float64)
    return np.asarray(np.arctan2(np.sin(a), np.cos(a)), dtype=np.float64)


def _frozen_copy(a: npt.ArrayLike, dtype: type[np.generic]) -> npt.NDArray[np.generic]:
    out = np.array(a, dtype=dtype, copy=True)
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class Trajectory:
    """Planar poses at strictly increasing times.

    ``t_ns`` int64 nanoseconds (any epoch, but both sides of a comparison must
    use the same clock), ``x``, ``y`` metres in one fixed frame, ``theta``
    radians counter-clockwise from +x (not necessarily wrapped: an integrated
    heading may keep turning). The arrays are private read-only copies, so a
    trajectory that passed the checks cannot be changed behind their back.
    """

    t_ns: npt.NDArray[np.int64]
    x: npt.NDArray[np.float64]
    y: npt.NDArray[np.float64]
    theta: npt.NDArray[np.float64]

    def __post_init__(self) -> None:
        t = np.asarray(self.t_ns)
        if t.size and not np.issubdtype(t.dtype, np.integer):
            # A float array of seconds passed by mistake would silently become
            # t_ns = 0, 1, 2...; refuse rather than guess the unit.
            raise TrajectoryError(f"t_ns must be integer nanoseconds, got dtype {t.dtype}")
        arrays = {
            "t_ns": _frozen_copy(t, np.int64),
            "x": _frozen_copy(self.x, np.float64),
            "y": _frozen_copy(self.y, np.float64),
            "theta": _frozen_copy(self.theta, np.float64),
        }
        for name, a in arrays.items():
            if a.ndim != 1:
                raise TrajectoryError(f"{name} must be one-dimensional, got shape {a.shape}")
        lengths = {name: len(a) for name, a in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise TrajectoryError(f"t_ns, x, y, theta must have the same length, got {lengths}")
        for name in ("x", "y", "theta"):
            bad = np.flatnonzero(~np.isfinite(arrays[name]))
            if bad.size:
                raise TrajectoryError(f"{name}[{bad[0]}] is not finite ({arrays[name][bad[0]]})")
        steps = np.diff(arrays["t_ns"])
        back = np.flatnonzero(steps <= 0)
        if back.size:
            i = int(back[0])
            raise TrajectoryError(
                f"times must be strictly increasing: t_ns[{i + 1}] = {arrays['t_ns'][i + 1]} "
                f"after t_ns[{i}] = {arrays['t_ns'][i]}"
            )
        for name, a in arrays.items():
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def xy(self) -> npt.NDArray[np.float64]:
        """Positions, n x 2."""
        return np.column_stack([self.x, self.y])

    @property
    def duration_s(self) -> float:
        return float(self.t_ns[-1] - self.t_ns[0]) / 1e9 if len(self) else 0.0

    def path_length(self) -> float:
        """Metres travelled: the sum of the straight steps between consecutive poses."""
        return float(np.sum(np.hypot(np.diff(self.x), np.diff(self.y))))

    def take(self, idx: npt.ArrayLike) -> Trajectory:
        """The poses at the given indices (which must keep the times increasing)."""
        i = np.asarray(idx, dtype=np.intp)
        return Trajectory(self.t_ns[i], self.x[i], self.y[i], self.theta[i])


# -- TUM ----------------------------------------------------------------------------------


def _seconds_to_ns(text: str) -> int:
    """Exact decimal seconds to integer ns (half-even), not via a float that loses them."""
    d = Decimal(text)  # InvalidOperation for a non-number, handled by the caller
    if not d.is_finite():
        raise ValueError("not finite")
    ns = int((d * _NS_PER_S).to_integral_value(rounding=ROUND_HALF_EVEN))
    if abs(ns) > _INT64_MAX:
        raise ValueError("out of range")
    return ns


def _ns_to_seconds(ns: int) -> str:
    """Integer ns as exact decimal seconds, e.g. 1700000000123456789 -> 1700000000.123456789."""
    sign = "-" if ns < 0 else ""
    s, frac = divmod(abs(ns), _NS_PER_S)
    return f"{sign}{s}.{frac:09d}"


def read_tum(path: Path | str) -> Trajectory:
    """Read a TUM trajectory file into a planar :class:`Trajectory`.

    Each pose line is ``timestamp tx ty tz qx qy qz qw`` (seconds, metres, a
    quaternion in any scale). Blank lines and ``#`` comments are skipped. Times
    must be strictly increasing, as every tool that reads the format assumes.

    The evaluation is planar: ``tz`` is dropped and the heading is the yaw of
    the quaternion (rotation about z after roll and pitch, the ZYX convention).
    A quaternion that also rolls or pitches is accepted rather than refused,
    because camera-based trackers report small tilts that are noise, not pose;
    its tilt is simply ignored.

    Raises :class:`TrajectoryError` naming ``file:line`` for a malformed line.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except IsADirectoryError:
        raise TrajectoryError(f"{path}: is a folder, not a TUM trajectory file") from None
    except UnicodeDecodeError:
        raise TrajectoryError(f"{path}: not a text file (TUM trajectories are text)") from None
    except FileNotFoundError:
        raise
    except OSError as e:
        raise TrajectoryError(f"{path}: cannot read: {e.strerror}") from e

    t_ns: list[int] = []
    xs: list[float] = []
    ys: list[float] = []
    thetas: list[float] = []
    last_line = 0
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{path}:{lineno}"
        fields = line.split()
        if len(fields) != 8:
            raise TrajectoryError(
                f"{where}: expected 8 values (timestamp tx ty tz qx qy qz qw), got {len(fields)}"
            )
        try:
            t = _seconds_to_ns(fields[0])
        except (InvalidOperation, ValueError):
            raise TrajectoryError(
                f"{where}: timestamp {fields[0]!r} is not a finite number of seconds"
            ) from None
        values: list[float] = []
        for name, f in zip(("tx", "ty", "tz", "qx", "qy", "qz", "qw"), fields[1:], strict=True):
            try:
                v = float(f)
            except ValueError:
                raise TrajectoryError(f"{where}: {name} {f!r} is not a number") from None
            if not math.isfinite(v):
                raise TrajectoryError(f"{where}: {name} is {f}")
            values.append(v)
        x, y, _z, qx, qy, qz, qw = values
        if qx == qy == qz == qw == 0:
            raise TrajectoryError(f"{where}: the quaternion is all zeros (no rotation)")
        if t_ns and t <= t_ns[-1]:
            raise TrajectoryError(
                f"{where}: timestamp {fields[0]} is not after the one on line {last_line} "
                "(times must be strictly increasing)"
            )
        # Yaw of a quaternion of any norm: atan2 of the homogeneous form
        # 2(wz + xy), w² + x² - y² - z², so an unnormalised one needs no division.
        yaw = math.atan2(2 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)
        t_ns.append(t)
        xs.append(x)
        ys.append(y)
        thetas.append(yaw)
        last_line = lineno
    if not t_ns:
        raise TrajectoryError(f"{path}: no poses (an empty TUM file)")
    return Trajectory(np.array(t_ns, dtype=np.int64), np.array(xs), np.array(ys), np.array(thetas))


def write_tum(traj: Trajectory, path: Path | str) -> None:
    """Write ``traj`` as a TUM file (z = 0, a rotation about z), atomically.

    Timestamps are written as exact decimal seconds and positions with
    Python's shortest round-trip repr, so :func:`read_tum` gives back the same
    ``t_ns``, ``x`` and ``y`` bit for bit (``theta`` comes back wrapped to
    [-pi, pi], equal to an ulp).
    """
    lines = [TUM_HEADER]
    for t, x, y, th in zip(
        traj.t_ns.tolist(), traj.x.tolist(), traj.y.tolist(), traj.theta.tolist(), strict=True
    ):
        half = th / 2.0
        lines.append(f"{_ns_to_seconds(t)} {x!r} {y!r} 0 0 0 {math.sin(half)!r} {math.cos(half)!r}")
    write_atomic(Path(path), ("\n".join(lines) + "\n").encode())
