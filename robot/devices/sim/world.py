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
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from robot.config import SimConfig

#: History columns, one row per physics step.
T, X, Y, TH, V, W, VL, VR, AX, DL, DR, AL, AR = range(13)
COLUMNS = 13
HISTORY_S = 5.0
#: physics steps computed as one block, written to the history in one copy
BLOCK_STEPS = 200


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
        self._pending: deque[tuple[int, float, float]] = deque()  # (first step, left, right)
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
        """New track speed set-points (m/s), effective from the first step after t_ns.

        Kept until the world is next advanced (nobody reads it in between): the
        steps are then computed in blocks, not one call each.
        """
        with self._lock:
            first = max((t_ns - self.start_ns) // self.dt_ns, self._step) + 1
            self._pending.append((first, left, right))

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
                self._physics_steps(min(target - self._step, BLOCK_STEPS))

    def _take_noise(self, k: int) -> npt.NDArray[np.float64]:
        """The next ``k`` values of the noise stream (the same stream, however it is cut)."""
        parts = []
        while k > 0:
            if self._noise_i >= len(self._noise):
                self._noise = self._rng.standard_normal(4096)
                self._noise_i = 0
            take = min(k, len(self._noise) - self._noise_i)
            parts.append(self._noise[self._noise_i : self._noise_i + take])
            self._noise_i += take
            k -= take
        return np.concatenate(parts) if len(parts) != 1 else parts[0]

    def _physics_steps(self, k: int) -> None:
        """``k`` steps of the motor lag, the slip model and the pose.

        A plain loop on local floats: the blocks are short (the operator and the
        sensors ask for the pose every few steps), where numpy's per-call cost
        would exceed the arithmetic. The rows go into the history in one copy.
        """
        r = self.cfg.robot
        dt, dt_ns, alpha = self.dt, self.dt_ns, self._alpha
        track, icr_base, icr_per = r.track_width, r.icr_base, r.icr_per_rad_s
        q = r.slip_noise * math.sqrt(dt)
        mean_slip, pull = r.longitudinal_slip, min(1.0, dt / 2.0)
        cos, sin = math.cos, math.sin
        x, y, th, v, w, vl, vr, dl, dr, al, ar, slip = self._state
        sl, sr = self._setpoint
        pending = self._pending
        first = self._step + 1
        t0 = self.step_time(first)
        rows = []
        for j, n in enumerate(self._take_noise(k).tolist()):
            while pending and pending[0][0] <= first + j:
                _, sl, sr = pending.popleft()
            vl += (sl - vl) * alpha
            vr += (sr - vr) * alpha
            w_track = (vr - vl) / track
            chi = icr_base + icr_per * abs(w_track)
            # the slip share wanders (a bounded random walk around its mean)
            slip += q * n
            slip += (mean_slip - slip) * pull
            if slip < 0.0:  # (if, not min/max: two calls a step add up)
                slip = 0.0
            elif slip > 0.5:
                slip = 0.5
            v_prev = v
            v = 0.5 * (vl + vr) * (1.0 - slip)
            w = w_track / chi
            th_mid = th + 0.5 * w * dt
            x += v * cos(th_mid) * dt
            y += v * sin(th_mid) * dt
            th += w * dt
            dl += vl * dt
            dr += vr * dt
            al += abs(vl) * dt
            ar += abs(vr) * dt
            ax = (v - v_prev) / dt
            rows.append((t0 + j * dt_ns, x, y, th, v, w, vl, vr, ax, dl, dr, al, ar))
        self._setpoint = (sl, sr)
        self._state = [x, y, th, v, w, vl, vr, dl, dr, al, ar, slip]
        self._ax = ax
        self._append_rows(np.array(rows), t0 + dt_ns * np.arange(k, dtype=np.int64))
        self._step += k

    def _append_rows(self, rows: npt.NDArray[np.float64], t: npt.NDArray[np.int64]) -> None:
        k = len(rows)
        if self._rows + k > len(self._hist):
            keep = min(self._rows, len(self._hist) // 2)
            self._hist[:keep] = self._hist[self._rows - keep : self._rows]
            self._hist_t[:keep] = self._hist_t[self._rows - keep : self._rows]
            self._base += self._rows - keep
            self._rows = keep
        self._hist[self._rows : self._rows + k] = rows
        self._hist_t[self._rows : self._rows + k] = t
        self._rows += k

    def _record_row(self) -> None:
        s = self._state
        row = np.empty((1, COLUMNS))
        row[0, X : W + 1] = s[0:5]
        row[0, VL], row[0, VR], row[0, DL], row[0, DR] = s[5], s[6], s[7], s[8]
        row[0, AL], row[0, AR], row[0, AX] = s[9], s[10], self._ax
        t = self.step_time(self._step)
        row[0, T] = t
        self._append_rows(row, np.array([t], dtype=np.int64))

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
            # rows are consecutive steps on the fixed grid: the index is arithmetic
            i = (t_ns - self.start_ns) // self.dt_ns - self._base
            i = min(max(i, 0), self._rows - 1)
            a = self._hist[i].tolist()
            ta = self.step_time(self._base + i)
            if i + 1 >= self._rows or t_ns <= ta:
                return Pose(a[X], a[Y], a[TH], a[V], a[W])
            b = self._hist[i + 1].tolist()
            f = (t_ns - ta) / self.dt_ns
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
            # only the rows around the queried times (one revolution, not the whole history)
            lo = max(int(np.searchsorted(self._hist_t[: self._rows], t_ns.min(), "right")) - 1, 0)
            hi = min(int(np.searchsorted(self._hist_t[: self._rows], t_ns.max())) + 1, self._rows)
            ts = self._hist_t[lo:hi].astype(np.float64)
            h = self._hist[lo:hi]
            tq = t_ns.astype(np.float64)
            th = h[:, TH]
            if len(th) > 1 and np.abs(np.diff(th)).max() > math.pi:
                th = np.unwrap(th)  # a jump (reset_pose); steps alone never turn that far
            return np.stack(
                [np.interp(tq, ts, h[:, X]), np.interp(tq, ts, h[:, Y]), np.interp(tq, ts, th)],
                axis=1,
            )
