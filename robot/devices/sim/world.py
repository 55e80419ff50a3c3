"""The simulated world: a tracked (skid-steer) robot in a walled arena.

Physics advances lazily on a fixed grid (``physics_hz``) up to whatever time a
device asks about, so it runs the same on the monotonic clock and on a virtual
one, and costs nothing while nobody looks. Every step is kept for a few seconds
in a history that the simulated sensors read: the encoders see the tracks, the
IMU sees the body's motion, the camera and LiDAR see the pose.

Slip model (why kinematic odometry over-estimates rotation on tracked robots):
the tracks' instantaneous centres of rotation lie outside the tracks, so the
body turns at (v_r - v_l) / (B * chi) with chi = icr_base + icr_per_rad_s * |w|,
not at (v_r - v_l) / B; forward speed loses a small, noisy share to the ground.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from robot.config import SimConfig

#: History columns, one row per physics step.
T, X, Y, TH, V, W, VL, VR, AX, DL, DR, AL, AR = range(13)
COLUMNS = 13
HISTORY_S = 5.0


@dataclass(frozen=True)
class Pose:
    x: float
    y: float
    theta: float
    v: float
    w: float


class World:
    """Robot dynamics on a fixed time grid starting at ``start_ns``."""

    def __init__(self, cfg: SimConfig, start_ns: int) -> None:
        self.cfg = cfg
        r = cfg.robot
        self.dt_ns = round(1e9 / cfg.physics_hz)
        self.dt = self.dt_ns / 1e9
        self._alpha = 1.0 - math.exp(-self.dt / r.motor_time_constant)
        self._rng = np.random.default_rng(cfg.seed)
        self._lock = threading.RLock()
        self._setpoint = (0.0, 0.0)
        x, y, th = r.start_pose
        # state: x, y, theta, v, w, vl, vr, dist_l, dist_r, absdist_l, absdist_r, slip
        self._state = [x, y, th, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, r.longitudinal_slip]
        self._step = 0
        self.start_ns = start_ns
        cap = int(HISTORY_S * cfg.physics_hz) + 1
        self._hist = np.zeros((cap, COLUMNS))
        self._hist_t = np.zeros(cap, dtype=np.int64)
        self._base = 0  # absolute step index of row 0
        self._rows = 0
        self._noise = self._rng.standard_normal(4096)
        self._noise_i = 0
        self._ax = 0.0
        self._record_row()

    # -- inputs ---------------------------------------------------------------

    def set_tracks(self, t_ns: int, left: float, right: float) -> None:
        """New track speed set-points (m/s), effective from the first step after t_ns."""
        with self._lock:
            self.advance_to(t_ns)
            self._setpoint = (left, right)

    def reset_pose(self, x: float, y: float, theta: float) -> None:
        with self._lock:
            s = self._state
            s[0], s[1], s[2] = x, y, theta
            self._hist[self._rows - 1, X : TH + 1] = (x, y, theta)

    # -- physics ----------------------------------------------------------------

    @property
    def now_step(self) -> int:
        return self._step

    def step_time(self, step: int) -> int:
        return self.start_ns + step * self.dt_ns

    def advance_to(self, t_ns: int) -> None:
        with self._lock:
            target = (t_ns - self.start_ns) // self.dt_ns
            while self._step < target:
                self._physics_step()
                self._step += 1
                self._record_row()

    def _next_noise(self) -> float:
        i = self._noise_i
        if i >= len(self._noise):
            self._noise = self._rng.standard_normal(4096)
            i = 0
        self._noise_i = i + 1
        return float(self._noise[i])

    def _physics_step(self) -> None:
        r = self.cfg.robot
        dt = self.dt
        s = self._state
        x, y, th, v_prev, _w, vl, vr, dl, dr, al, ar, slip = s
        sl, sr = self._setpoint
        vl += (sl - vl) * self._alpha
        vr += (sr - vr) * self._alpha
        w_track = (vr - vl) / r.track_width
        chi = r.icr_base + r.icr_per_rad_s * abs(w_track)
        # the slip share wanders (a bounded random walk around its mean)
        slip += r.slip_noise * math.sqrt(dt) * self._next_noise()
        slip += (r.longitudinal_slip - slip) * min(1.0, dt / 2.0)
        slip = min(max(slip, 0.0), 0.5)
        v = 0.5 * (vl + vr) * (1.0 - slip)
        w = w_track / chi
        th_mid = th + 0.5 * w * dt
        x += v * math.cos(th_mid) * dt
        y += v * math.sin(th_mid) * dt
        th += w * dt
        s[:] = [x, y, th, v, w, vl, vr, dl + vl * dt, dr + vr * dt]
        s += [al + abs(vl) * dt, ar + abs(vr) * dt, slip]
        self._ax = (v - v_prev) / dt

    def _record_row(self) -> None:
        if self._rows == len(self._hist):
            keep = len(self._hist) // 2
            self._hist[:keep] = self._hist[-keep:]
            self._hist_t[:keep] = self._hist_t[-keep:]
            self._base += self._rows - keep
            self._rows = keep
        s = self._state
        row = self._hist[self._rows]
        row[X], row[Y], row[TH], row[V], row[W] = s[0], s[1], s[2], s[3], s[4]
        row[VL], row[VR], row[DL], row[DR], row[AL], row[AR] = s[5], s[6], s[7], s[8], s[9], s[10]
        row[AX] = self._ax
        t = self.step_time(self._step)
        row[T] = t
        self._hist_t[self._rows] = t
        self._rows += 1

    # -- queries ----------------------------------------------------------------

    def history(self, first_step: int, last_step: int) -> npt.NDArray[np.float64]:
        """Rows for absolute steps [first_step, last_step] that are still kept (copy)."""
        with self._lock:
            lo = max(first_step - self._base, 0)
            hi = min(last_step - self._base + 1, self._rows)
            return self._hist[lo:hi].copy() if hi > lo else np.zeros((0, COLUMNS))

    def history_times(self, first_step: int, last_step: int) -> npt.NDArray[np.int64]:
        with self._lock:
            lo = max(first_step - self._base, 0)
            hi = min(last_step - self._base + 1, self._rows)
            return self._hist_t[lo:hi].copy()

    def pose_at(self, t_ns: int) -> Pose:
        """The true pose at t_ns, interpolated between physics steps (advances if needed)."""
        with self._lock:
            self.advance_to(t_ns)
            ts = self._hist_t[: self._rows]
            i = int(np.searchsorted(ts, t_ns, side="right")) - 1
            i = min(max(i, 0), self._rows - 1)
            a = self._hist[i]
            if i + 1 >= self._rows or t_ns <= ts[i]:
                return Pose(a[X], a[Y], a[TH], a[V], a[W])
            b = self._hist[i + 1]
            f = (t_ns - ts[i]) / (ts[i + 1] - ts[i])
            dth = math.remainder(b[TH] - a[TH], math.tau)
            return Pose(
                a[X] + f * (b[X] - a[X]),
                a[Y] + f * (b[Y] - a[Y]),
                a[TH] + f * dth,
                a[V] + f * (b[V] - a[V]),
                a[W] + f * (b[W] - a[W]),
            )

    def poses_at(self, t_ns: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
        """Vectorised true (x, y, theta) at many times within the kept history."""
        with self._lock:
            self.advance_to(int(t_ns.max()))
            ts = self._hist_t[: self._rows].astype(np.float64)
            h = self._hist[: self._rows]
            tq = t_ns.astype(np.float64)
            th = np.unwrap(h[:, TH])
            return np.stack(
                [np.interp(tq, ts, h[:, X]), np.interp(tq, ts, h[:, Y]), np.interp(tq, ts, th)],
                axis=1,
            )
