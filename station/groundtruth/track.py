"""From per-frame detections to a ground-truth track: outliers out, short gaps filled.

Every row says how its pose was obtained:
- ``status``: ``detected`` (this frame's marker), ``interpolated`` (a short gap,
  at most ``max_gap_s``, filled linearly between the detections around it) or
  ``missing`` (a longer gap: no pose);
- ``detection``: what the detector did in this frame: ``found``, ``not_found``
  or ``rejected`` (found, but implying a speed or turn rate the robot cannot
  reach: an outlier).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

#: How many consecutive detections that agree with each other but not with the
#: last accepted one make a new start (the last accepted one was the outlier).
RESEED_AFTER = 3
#: How the pose's error scale follows from its parts (``track``): the map's share of its
#: held-out residual (held out, a marker is extrapolated to; the robot is mostly between
#: markers), the share of the height correction's error propagated per frame from the camera
#: fit's covariance (``CameraFit.parallax_sigma``), and the heading's corner noise in pixels
#: (the map moves all four corners alike). Fitted by ``bench/groundtruth.py --fit-sigma`` on
#: the 20 cameras of seeds 7 and 3 (``FIT_SEEDS``) to bring each mode's share within 2 sigma
#: nearest 95 % there (93.7 % calibrated, 93.2 % estimated, 97.5 % with a measured height;
#: the covariance taken as propagated, factor 1, would be within 3.4 % of it), and reported
#: by the bench on other seeds' cameras, held out (seed 11: 93.8 %, 100.0 %, 97.7 %; with
#: nothing else each camera's error is one draw of its height's error, all ten within 1
#: sigma there, so the share is over the 99 % goal).
XY_MAP = 0.30
XY_PARALLAX = 0.85
TH_PX = 0.0575
FIT_SEEDS = (7, 3)


@dataclass(frozen=True)
class TrackOptions:
    max_gap_s: float = 0.5
    max_speed: float = 1.5  # m/s: faster than any command the robot accepts, with margin
    max_turn_rate: float = 8.0  # rad/s
    slack_m: float = 0.01  # allowed on top of speed x time (detection noise)


@dataclass(frozen=True)
class Track:
    t_ns: npt.NDArray[np.int64]
    x: F64
    y: F64
    theta: F64
    status: list[str]
    detection: list[str]
    sigma_xy: F64  # m, an estimate (see ``track``)
    sigma_theta: F64  # rad

    def coverage(self) -> dict[str, float]:
        n = max(len(self.status), 1)
        return {
            s: sum(v == s for v in self.status) / n for s in ("detected", "interpolated", "missing")
        }


def _plausible(
    a: tuple[int, float, float, float], b: tuple[int, float, float, float], opts: TrackOptions
) -> bool:
    dt = abs(b[0] - a[0]) / 1e9
    dist = math.hypot(b[1] - a[1], b[2] - a[2])
    turn = abs(math.remainder(b[3] - a[3], math.tau))
    return dist <= opts.max_speed * dt + opts.slack_m and turn <= opts.max_turn_rate * dt + 0.02


def track(
    t_ns: npt.NDArray[np.int64],
    measurements: list[tuple[float, float, float, float] | None],
    *,
    sigma_corner_m: float,
    marker_half_diagonal_m: float,
    opts: TrackOptions,
    sigma_extra: F64 | None = None,
    pixel_m: float | None = None,
) -> Track:
    """``measurements``: per frame (x, y, theta, corner misfit rms) or None.

    Uncertainty, calibrated on the benchmark's random cameras (``XY_MAP``...):
    ``sigma_xy`` is the scale of the position error's length (within 2 sigma
    in about 95 % of frames), from the map's error (``sigma_corner_m``, the
    calibration's held-out residual) and the height correction's
    (``sigma_extra`` per frame, from the camera fit's uncertainty);
    ``sigma_theta`` from the corner noise at the marker's half diagonal
    (``pixel_m``: metres per pixel at the marker). Interpolated rows add a
    quarter of the distance the robot moved across the gap, largest mid-gap.
    """
    n = len(t_ns)
    detection = ["not_found"] * n
    accepted: list[int] = []
    pending: list[int] = []
    for i, m in enumerate(measurements):
        if m is None:
            continue
        cur = (int(t_ns[i]), m[0], m[1], m[2])
        detection[i] = "found"
        if not accepted:
            accepted.append(i)
            continue
        last = accepted[-1]
        lm = measurements[last]
        assert lm is not None
        if _plausible((int(t_ns[last]), lm[0], lm[1], lm[2]), cur, opts):
            accepted.append(i)
            pending = []
            continue
        detection[i] = "rejected"
        pending.append(i)
        # several detections agree with each other but not with the last one: that one was wrong
        if (
            len(pending) >= RESEED_AFTER
            and all(
                _plausible(
                    (int(t_ns[a]), *measurements[a][:3]),  # type: ignore[index]
                    (int(t_ns[b]), *measurements[b][:3]),  # type: ignore[index]
                    opts,
                )
                for a, b in itertools.pairwise(pending)
            )
        ):
            detection[last] = "rejected"
            accepted.pop()
            for p in pending:
                detection[p] = "found"
            accepted.extend(pending)
            pending = []
    x = np.full(n, np.nan)
    y = np.full(n, np.nan)
    th = np.full(n, np.nan)
    sxy = np.full(n, np.nan)
    sth = np.full(n, np.nan)
    status = ["missing"] * n
    for i in accepted:
        m = measurements[i]
        assert m is not None
        x[i], y[i], th[i] = m[0], m[1], m[2]
        extra = 0.0 if sigma_extra is None else float(sigma_extra[i])
        sxy[i] = math.hypot(XY_MAP * sigma_corner_m, XY_PARALLAX * extra)
        noise = sigma_corner_m if pixel_m is None else TH_PX * pixel_m
        sth[i] = noise / marker_half_diagonal_m
        status[i] = "detected"
    # fill short gaps between consecutive accepted detections
    for a, b in itertools.pairwise(accepted):
        if b - a <= 1:
            continue
        gap_s = (t_ns[b] - t_ns[a]) / 1e9
        if gap_s > opts.max_gap_s:
            continue
        dth = math.remainder(th[b] - th[a], math.tau)
        moved = math.hypot(x[b] - x[a], y[b] - y[a])
        for i in range(a + 1, b):
            f = (t_ns[i] - t_ns[a]) / (t_ns[b] - t_ns[a])
            x[i] = x[a] + f * (x[b] - x[a])
            y[i] = y[a] + f * (y[b] - y[a])
            th[i] = th[a] + f * dth
            hump = 1.0 - abs(2.0 * f - 1.0)
            sxy[i] = max(sxy[a], sxy[b]) + 0.25 * moved * hump
            sth[i] = max(sth[a], sth[b]) + 0.25 * abs(dth) * hump
            status[i] = "interpolated"
    th = np.where(np.isnan(th), th, np.remainder(th + math.pi, math.tau) - math.pi)
    return Track(np.asarray(t_ns, np.int64), x, y, th, status, detection, sxy, sth)
