"""Calibrated kinematics: effective track width and per-side scale factors fitted to ground truth.

A tracked robot's kinematics are off in two ways that a ruler cannot fix:
its tracks skid sideways in every turn, so it turns as if its tracks were
further apart than they are (an *effective* track width, 20-50 % wider), and
they slip forward a little, so the ground sees less than the tracks travel.
Both depend on the floor and the robot, so they are fitted: on a calibration
session with ground truth (the overhead camera's TUM track, or the simulator's
truth), cut into intervals of ``interval_s``, the model

    distance  ds     = (scale_left d_L + scale_right d_R) / 2
    rotation  dtheta = (d_R - d_L) / track_width + curvature_bias (d_L + d_R) / 2

is fitted by linear least squares (both lines are linear in their unknowns:
1 / track_width and curvature_bias; scale_left and scale_right). The heading
uses the tracks' own travel, not the scaled one, because forward slip does
not turn the robot (the simulator's slip model, and the usual skid-steer
ICR model, say so); a left/right difference that does, unequal sprockets
say, shows up as ``curvature_bias``, the heading drift per metre driven.

The effective track width depends on the turn rate (the faster the turn, the
more the tracks skid), so a calibration holds for turns like the calibration
session's: the fit reports the turn rate it saw. The fitted parameters are
saved as a TOML params file, and ``--params`` applies them to other sessions.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from shared.atomic import write_atomic
from shared.trajectory import Trajectory, wrap_angle
from station.odometry.errors import Errors, errors
from station.odometry.integrate import at_records
from station.odometry.kinematics import track_odometry
from station.odometry.params import MethodParams, param
from station.odometry.source import OdometryError, OdometryInput
from station.odometry.tracks import ENCODERS, OdometryWarning, distance_per_count, track_distances


@dataclass(frozen=True)
class CalibratedParams(MethodParams):
    encoder: str = param("rotary", "which encoder the calibration is for", choices=ENCODERS)
    sprocket_radius: float = param(0.03, "m, nominal (the scale factors correct it)", gt=0)
    rotary_counts_per_rev: int = param(80, "quadrature counts per sprocket revolution", gt=0)
    optical_counts_per_rev: int = param(40, "optical counts per sprocket revolution", gt=0)
    sign_lag_s: float = param(0.12, "s, optical: motor lag of the set-points giving the sign", ge=0)
    track_width: float = param(0.36, "m, effective: the robot turns (d_R - d_L) / this", gt=0)
    scale_left: float = param(1.0, "ground distance per left track distance", gt=0)
    scale_right: float = param(1.0, "ground distance per right track distance", gt=0)
    curvature_bias: float = param(0.0, "rad per metre driven: heading drift of unequal sides")
    calibrated_from: str = param("", "the calibration session and its ground truth (fitted)")
    interval_s: float = param(0.5, "s, fitting: length of the intervals compared", gt=0)
    max_gap_s: float = param(0.5, "s, fitting: a ground-truth gap longer than this cuts", gt=0)


def _tracks(data: OdometryInput, p: CalibratedParams) -> tuple[Any, Any, Any]:
    cpr = p.rotary_counts_per_rev if p.encoder == "rotary" else p.optical_counts_per_rev
    metres = distance_per_count(p.sprocket_radius, cpr)
    return track_distances(data, p.encoder, metres, sign_lag_s=p.sign_lag_s)


def apply(data: OdometryInput, p: CalibratedParams) -> Trajectory:
    """Track kinematics with the fitted parameters (scale 1, bias 0: plain kinematics)."""
    t, left, right = _tracks(data, p)
    return at_records(
        data,
        *track_odometry(
            t,
            left,
            right,
            p.track_width,
            scale_left=p.scale_left,
            scale_right=p.scale_right,
            curvature_bias=p.curvature_bias,
        ),
    )


def calibrated(data: OdometryInput, p: CalibratedParams) -> Trajectory:
    if not p.calibrated_from:
        raise OdometryError(
            "calibrated: no calibration: fit one with --calibration-session DIR "
            "[--calibration-gt FILE.tum] (save it with --save-calibration FILE.toml), "
            "or pass a saved one with --params FILE.toml"
        )
    return apply(data, p)


@dataclass(frozen=True)
class Calibration:
    params: CalibratedParams  # the fitted parameters
    nominal: CalibratedParams  # what they replaced (physical track width, scale 1)
    intervals: int
    turn_rate: float  # rad/s, median |turn rate| of the turning intervals (ground truth)
    track_turn_rate: float  # rad/s, the same by the tracks, (v_R - v_L) / nominal track width
    heading_rms: float  # rad, residual per interval of the fitted rotation
    distance_rms: float  # m, fit residual per interval
    before: Errors  # nominal kinematics vs the ground truth of the calibration session
    after: Errors  # calibrated kinematics, same


def _intervals(t: np.ndarray, interval_ns: int, max_gap_ns: int) -> list[tuple[int, int]]:
    """Index pairs (i, j) of consecutive intervals of at least interval_ns without a gap."""
    pairs = []
    i, n = 0, len(t)
    while i < n - 1:
        j = i + 1
        while j < n and t[j] - t[i] < interval_ns and t[j] - t[j - 1] <= max_gap_ns:
            j += 1
        if j >= n:
            break
        if t[j] - t[j - 1] > max_gap_ns:
            i = j
            continue
        pairs.append((i, j))
        i = j
    return pairs


def fit(
    data: OdometryInput, truth: Trajectory, nominal: CalibratedParams, truth_name: str
) -> Calibration:
    """Fit the effective track width and the scale factors of ``data`` to its ground truth."""
    t, left, right = _tracks(data, nominal)
    inside = (truth.t_ns >= t[0]) & (truth.t_ns <= t[-1])
    gt = truth.take(np.flatnonzero(inside))
    if len(gt) < 3:
        raise OdometryError(f"{truth_name}: no ground truth within the session's times")
    ts = t.astype(np.float64)
    tg = gt.t_ns.astype(np.float64)
    dl_at, dr_at = np.interp(tg, ts, left), np.interp(tg, ts, right)
    pairs = _intervals(gt.t_ns, round(nominal.interval_s * 1e9), round(nominal.max_gap_s * 1e9))
    if len(pairs) < 5:
        raise OdometryError(f"{truth_name}: too few ground-truth intervals to fit ({len(pairs)})")
    ij = np.array(pairs, dtype=np.intp)
    i, j = ij[:, 0], ij[:, 1]
    dl, dr = dl_at[j] - dl_at[i], dr_at[j] - dr_at[i]
    dth = wrap_angle(gt.theta[j] - gt.theta[i])
    turning = np.abs(dr - dl) / nominal.track_width
    if turning.sum() < 1.0:
        raise OdometryError(
            f"{data.name}: the calibration session turns too little to fit the track width "
            f"({turning.sum():.2f} rad by the tracks; drive turns, e.g. on the spot)"
        )
    # Heading: fitted on the rotation since the start of each run of intervals, not per
    # interval. The counts' quantization error does not add up (the counts are cumulative)
    # and a camera's heading noise is per frame: on the cumulative rotation each sample
    # carries one such error, where the per-interval increments would carry two each,
    # correlated, and a short session's straight runs would fit a curvature bias to them.
    run_start = np.ones(len(i), dtype=bool)
    run_start[1:] = i[1:] != j[:-1]
    run = np.cumsum(run_start) - 1

    def since_run_start(v: np.ndarray) -> np.ndarray:
        c = np.cumsum(v)
        return np.asarray(c - (c - v)[run_start][run])

    ah = np.column_stack([since_run_start(dr - dl), since_run_start(0.5 * (dl + dr))])
    (inv_width, bias), *_ = np.linalg.lstsq(ah, since_run_start(dth), rcond=None)
    if not inv_width > 0:
        raise OdometryError(f"{data.name}: the fit gives no positive track width (bad data?)")

    # Distance: per interval (a ground-truth distance has no cumulative form without noise
    # that grows along the path), intervals in which the tracks did not move left out
    moving = (np.abs(dl) + np.abs(dr)) > 0
    i, j, dl, dr, dth = i[moving], j[moving], dl[moving], dr[moving], dth[moving]
    mid = gt.theta[i] + 0.5 * dth
    chord = (gt.x[j] - gt.x[i]) * np.cos(mid) + (gt.y[j] - gt.y[i]) * np.sin(mid)
    # ground truth gives the chord of each interval's arc; the tracks measure its length
    half = 0.5 * np.abs(dth)
    ds = chord * np.where(half > 1e-9, half / np.maximum(np.sin(half), 1e-12), 1.0)
    ad = np.column_stack([0.5 * dl, 0.5 * dr])
    sv = np.linalg.svd(ad, compute_uv=False)
    if sv[-1] < 1e-3 * sv[0]:
        # straight runs alone (d_L = d_R) tell only the sum of the scales
        warnings.warn(
            f"{data.name}: the calibration session cannot tell the sides' scales apart "
            "(it needs straight runs and turns): one scale fitted for both",
            OdometryWarning,
            stacklevel=2,
        )
        (s,), *_ = np.linalg.lstsq(ad.sum(axis=1, keepdims=True), ds, rcond=None)
        sl = sr = float(s)
    else:
        (sl, sr), *_ = np.linalg.lstsq(ad, ds, rcond=None)
    if not (sl > 0 and sr > 0):
        raise OdometryError(f"{data.name}: the fit gives a non-positive scale factor (bad data?)")
    fitted = replace(
        nominal,
        track_width=float(1.0 / inv_width),
        scale_left=float(sl),
        scale_right=float(sr),
        curvature_bias=float(bias),
        calibrated_from=f"{data.name} against {truth_name}",
    )
    res_h = (dr - dl) * inv_width + 0.5 * (dl + dr) * bias - dth
    res_d = ad @ np.array([sl, sr]) - ds
    span = (gt.t_ns[j] - gt.t_ns[i]) / 1e9
    turns = np.abs(dth) > 0.1
    rates = np.abs(dth[turns]) / span[turns]
    track_rates = np.abs(dr - dl)[turns] / nominal.track_width / span[turns]
    uncal = replace(nominal, scale_left=1.0, scale_right=1.0, curvature_bias=0.0)
    return Calibration(
        params=fitted,
        nominal=uncal,
        intervals=len(i),
        turn_rate=float(np.median(rates)) if len(rates) else 0.0,
        track_turn_rate=float(np.median(track_rates)) if len(rates) else 0.0,
        heading_rms=float(np.sqrt(np.mean(res_h**2))),
        distance_rms=float(np.sqrt(np.mean(res_d**2))),
        before=errors(apply(data, uncal), truth),
        after=errors(apply(data, fitted), truth),
    )


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    # a JSON string (ASCII, \\ \" \uXXXX escapes) is a valid TOML basic string
    return json.dumps(str(value))


def save(path: Path, cal: Calibration) -> None:
    """The fitted parameters as a params file for ``--method calibrated --params FILE``."""
    p = cal.params
    lines = [
        "# odometry calibration: station odometry SESSION --method calibrated --params THIS",
        f"# fitted on {cal.intervals} intervals; turns at about {cal.turn_rate:.2f} rad/s "
        f"({cal.track_turn_rate:.2f} rad/s by the tracks): the effective track width holds "
        "for turns like these",
        f"# calibration session: ATE {cal.before.ate_m:.4f} m before, {cal.after.ate_m:.4f} m "
        f"after (nominal track width {cal.nominal.track_width:g} m)",
    ]
    lines += [f"{k} = {_toml_value(v)}" for k, v in p.as_dict().items()]
    write_atomic(Path(path), ("\n".join(lines) + "\n").encode())


def check_overlap(data: OdometryInput, truth: Trajectory, truth_name: str) -> None:
    """A ground truth that shares no times with the session is the wrong file."""
    near = np.searchsorted(truth.t_ns, data.t_ns).clip(0, len(truth) - 1)
    gap = np.minimum(
        np.abs(truth.t_ns[near] - data.t_ns), np.abs(truth.t_ns[(near - 1).clip(0)] - data.t_ns)
    )
    if not np.any(gap <= 2_000_000):
        raise OdometryError(
            f"{truth_name}: no pose at the times of {data.name}'s records (another session's?)"
        )
