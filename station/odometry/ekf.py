"""An extended Kalman filter fusing encoder speeds and the gyro's turn rate.

State (x, y, theta, v, w): planar pose, forward speed and turn rate, with a
constant-speed, constant-turn-rate motion model whose speed and turn rate
wander as random walks (``accel_sigma``, ``alpha_sigma``). Measurements, all
from the raw high-rate streams:

- every gyro sample (bias taken out as in ``inertial``) measures w, with the
  gyro's white noise ``gyro_sigma``;
- every ``encoder_window_s`` of encoder counts gives the tracks' mean speed
  (measures v) and their speed difference over the track width (measures w).
  Their noise is the counts' quantization over the window plus a model error:
  ``encoder_v_sigma`` for the tracks' forward slip, and a large
  ``encoder_w_sigma`` because a skid-steer robot turns tens of percent slower
  than its tracks say. So the gyro decides the rotation, and the encoders the
  distance, but neither is thrown away.

Each measurement is an average over its sampling interval, which is the value
at the interval's middle for a linearly changing quantity, so it is applied
at that middle time. Offline, every measurement is known in advance and this
costs nothing, and it removes the half-window lag that applying the encoder
speeds at the window's end would put into every acceleration.

Why not filterpy (a well-kept library): its ExtendedKalmanFilter predicts with
a linear ``x = F x``, so the non-linear motion model and its Jacobian would
have to be written here anyway (as an override of ``predict_x``); what is left
for the library is the update, three lines that are clearer written out for
the two measurement kinds (a scalar and a 2-vector, both selecting state
entries), and a dependency for those would buy nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.trajectory import Trajectory
from station.odometry.inertial import StillParams, imu_bias
from station.odometry.params import param
from station.odometry.source import OdometryInput
from station.odometry.tracks import ENCODERS, distance_per_count, track_distances


@dataclass(frozen=True)
class EkfParams(StillParams):
    encoder: str = param("rotary", "which encoder gives the track speeds", choices=ENCODERS)
    track_width: float = param(0.36, "m, to turn the tracks' speed difference into w", gt=0)
    sprocket_radius: float = param(0.03, "m, the encoders sit on the sprocket shafts", gt=0)
    rotary_counts_per_rev: int = param(80, "quadrature counts per sprocket revolution", gt=0)
    optical_counts_per_rev: int = param(40, "optical counts per sprocket revolution", gt=0)
    sign_lag_s: float = param(0.12, "s, optical: motor lag of the set-points giving the sign", ge=0)
    encoder_window_s: float = param(0.05, "s of counts per encoder speed measurement", gt=0)
    gyro_sigma: float = param(0.0015, "rad/s, gyro white noise per sample", ge=0)
    encoder_v_sigma: float = param(0.02, "m/s, model error of the tracks' mean speed", ge=0)
    encoder_w_sigma: float = param(0.3, "rad/s, model error of the tracks' turn rate", ge=0)
    accel_sigma: float = param(1.0, "m/s^2 per sqrt(s), random walk of the speed", gt=0)
    alpha_sigma: float = param(1.0, "rad/s^2 per sqrt(s), random walk of the turn rate", gt=0)


_GYRO, _ENC, _OUT = 0, 1, 2


def ekf(data: OdometryInput, p: EkfParams) -> Trajectory:
    data.require_imu("the ekf")
    cpr = p.rotary_counts_per_rev if p.encoder == "rotary" else p.optical_counts_per_rev
    q = distance_per_count(p.sprocket_radius, cpr)
    t_enc, left, right = track_distances(data, p.encoder, q, sign_lag_s=p.sign_lag_s)

    # gyro: bias-corrected samples, each at the middle of the interval it covers
    windows = p.windows(data)
    gz = data.gyro[:, 2:3]
    rate = (gz - imu_bias(data, gz, windows, "gyro"))[:, 0]
    ti = data.imu_t.astype(np.float64)
    gyro_t = np.concatenate([ti[:1], 0.5 * (ti[1:] + ti[:-1])])

    # encoder speeds over windows of the stream, at each window's middle
    te = t_enc.astype(np.float64)
    step = p.encoder_window_s * 1e9
    cuts = np.unique(np.searchsorted(te, np.arange(te[0], te[-1] + step, step)))
    cuts = cuts[cuts < len(te)]
    a, b = cuts[:-1], cuts[1:]
    span = (te[b] - te[a]) / 1e9
    ok = span > 0
    a, b, span = a[ok], b[ok], span[ok]
    vl = (left[b] - left[a]) / span
    vr = (right[b] - right[a]) / span
    enc_t = 0.5 * (te[a] + te[b])
    enc_v = 0.5 * (vl + vr)
    enc_w = (vr - vl) / p.track_width
    quant = q * q / (12.0 * span * span)  # one side's speed: two uniform count errors
    r_v = quant / 2 + p.encoder_v_sigma**2
    r_w = 2 * quant / p.track_width**2 + p.encoder_w_sigma**2

    # all events in time order (a record's output after the measurements at its time)
    rec_t = data.t_ns.astype(np.float64)
    times = np.concatenate([gyro_t, enc_t, rec_t])
    kinds = np.concatenate(
        [np.full(len(gyro_t), _GYRO), np.full(len(enc_t), _ENC), np.full(len(rec_t), _OUT)]
    )
    index = np.concatenate([np.arange(len(gyro_t)), np.arange(len(enc_t)), np.arange(len(rec_t))])
    order = np.lexsort((kinds, times))

    s = np.zeros(5)
    cov = np.diag([0.0, 0.0, 0.0, 0.05**2, 0.05**2])
    qa, qw = p.accel_sigma**2, p.alpha_sigma**2
    # a noiseless (simulated) gyro still reads in float32: keep the update well-posed
    r_gyro = max(p.gyro_sigma, 1e-5) ** 2
    out = np.zeros((len(rec_t), 3))
    eye = np.eye(5)
    t_now = float(times[order[0]])
    for e in order:
        t_e = float(times[e])
        dt = (t_e - t_now) / 1e9
        if dt > 0:
            th, v, w = s[2], s[3], s[4]
            m = th + 0.5 * w * dt
            cm, sm = math.cos(m), math.sin(m)
            s[0] += v * cm * dt
            s[1] += v * sm * dt
            s[2] += w * dt
            f = eye.copy()
            f[0, 2], f[0, 3], f[0, 4] = -v * sm * dt, cm * dt, -0.5 * v * sm * dt * dt
            f[1, 2], f[1, 3], f[1, 4] = v * cm * dt, sm * dt, 0.5 * v * cm * dt * dt
            f[2, 4] = dt
            cov = f @ cov @ f.T
            cov[3, 3] += qa * dt
            cov[4, 4] += qw * dt
            t_now = t_e
        kind, i = kinds[e], index[e]
        if kind == _GYRO:
            # scalar update of w: gain is the w column of the covariance
            k = cov[:, 4] / (cov[4, 4] + r_gyro)
            s += k * (rate[i] - s[4])
            cov -= np.outer(k, cov[4, :])
        elif kind == _ENC:
            innov = np.array([enc_v[i] - s[3], enc_w[i] - s[4]])
            sm2 = cov[3:5, 3:5] + np.diag([r_v[i], r_w[i]])
            k2 = cov[:, 3:5] @ np.linalg.inv(sm2)
            s += k2 @ innov
            cov -= k2 @ cov[3:5, :]
        else:
            out[i] = s[:3]
        cov = 0.5 * (cov + cov.T)
    x, y, th = out[:, 0], out[:, 1], out[:, 2]
    c, sn = math.cos(th[0]), math.sin(th[0])
    dx, dy = x - x[0], y - y[0]
    return Trajectory(data.t_ns, c * dx + sn * dy, -sn * dx + c * dy, th - th[0])
