"""How far each track has moved, from one encoder's left and right channels.

The encoders sit on the sprocket shafts, so they measure the tracks, not the
ground: distance per count = 2 pi sprocket_radius / counts_per_rev. The
rotary (quadrature) encoders are signed. The optical slot encoders only count
up, whatever the direction, so the direction of each track is taken from what
it was commanded to do: the sign of the drive arbiter's set-point for that
track. A zero set-point keeps the previous sign, because a track told to stop
still rolls on for a moment in the direction it was going.

The set-points are the motors' inputs, and the tracks follow them with a lag.
The sign is therefore read from the set-point passed through a first-order
lag of time constant ``sign_lag_s`` (the motor's, from the config), which
crosses zero when the track does: a reversal then turns the count's sign
when the track turns, not up to a time constant early (at 1.5 m/s^2 and
0.12 s that would count about 1 cm the wrong way at every reversal), and a
start from rest takes the new direction at once. A stop leaves the lagged
set-point decaying with its old sign, which is the "zero keeps the previous
sign" rule; ``sign_lag_s = 0`` is that rule on the bare set-points.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from station.odometry.source import FloatArray, IntArray, OdometryError, OdometryInput

ENCODERS = ("rotary", "optical")


class OdometryWarning(UserWarning):
    """Something a method worked around; the command line prints it as one line."""


def distance_per_count(sprocket_radius: float, counts_per_rev: int) -> float:
    return 2 * math.pi * sprocket_radius / counts_per_rev


def lagged(t: IntArray, u: FloatArray, tau_s: float) -> FloatArray:
    """``u`` (sampled at ``t``) through a first-order lag, held over each step (exact for a step).

    A loop, not scipy.signal.lfilter: the stream's steps are not uniform (the
    record points fall between raw samples, some at the same time).
    """
    if tau_s <= 0:
        return u
    decay = np.exp(-np.diff(t, prepend=t[0]) / (tau_s * 1e9)).tolist()
    out = np.empty(len(u))
    y = 0.0
    for i, (ui, ki) in enumerate(zip(u.tolist(), decay, strict=True)):
        y = ui + (y - ui) * ki
        out[i] = y
    return out


def commanded_signs(data: OdometryInput, side: str, t: IntArray, lag_s: float) -> FloatArray:
    """+1 / -1 per stream interval (t[i-1], t[i]] (entry 0: the first sample) from set-points."""
    setpoint = data.drive_left if side == "left" else data.drive_right
    ok = np.isfinite(setpoint)
    if not ok.any():
        warnings.warn(
            f"{data.name}: no drive state in the records: optical counts taken as forward",
            OdometryWarning,
            stacklevel=3,
        )
        return np.ones(len(t))
    # the set-point between records: the arbiter ramps, so a straight line is close
    u = np.interp(t.astype(np.float64), data.t_ns[ok].astype(np.float64), setpoint[ok])
    track = lagged(t, u, lag_s)
    sign = np.sign(np.where(np.abs(track) < 1e-9, 0.0, track))
    # a zero keeps the previous sign (forward before any command)
    last = np.maximum.accumulate(np.where(sign != 0, np.arange(len(sign)), -1))
    out = np.where(last >= 0, sign[np.maximum(last, 0)], 1.0)
    return np.asarray(out, dtype=np.float64)


def track_distances(
    data: OdometryInput,
    encoder: str,
    metres_per_count: float,
    *,
    sign_lag_s: float = 0.0,
) -> tuple[IntArray, FloatArray, FloatArray]:
    """(times, left, right): each track's signed travel (m) since the first sample."""
    if encoder not in ENCODERS:
        raise OdometryError(f"unknown encoder {encoder!r} (one of {', '.join(ENCODERS)})")
    data.require_encoders(f"{encoder} odometry")
    t = data.enc_t
    out = []
    for side in ("left", "right"):
        c = data.channel(f"{encoder}_{side}")
        if encoder == "rotary":
            out.append((c - c[0]) * metres_per_count)
            continue
        steps = np.diff(c, prepend=c[0])
        # an unsigned counter only goes up; a drop is a reset of the device, not motion
        steps = np.maximum(steps, 0.0)
        signs = commanded_signs(data, side, t, sign_lag_s)
        out.append(np.cumsum(steps * signs) * metres_per_count)
    return t, out[0], out[1]
