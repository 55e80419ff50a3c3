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
        # state: x, y, theta, v, w, vl, vr, dist_l, dist_r, absdist_l, absdist_r
        self._state = [x, y, th, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        self._step = 0
        self.start_ns = start_ns
        cap = int(HISTORY_S * cfg.physics_hz) + 1
        self._hist = np.zeros((cap, COLUMNS))
        self._hist_t = np.zeros(cap, dtype=np.int64)
        self._base = 0  # absolute step index of row 0
        self._rows = 0
        self._reset_step = -1  # the last step whose pose reset_pose set (theta may jump there)
        self._offsets = self.dt_ns * np.arange(BLOCK_STEPS, dtype=np.int64)
        # 1 - the slip share of each step, drawn ahead (it depends on nothing but its noise)
        self._slip = r.longitudinal_slip
        self._grips: list[float] = []
        self._grip_i = 0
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
            self._reset_step = self._step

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

    def _take_grips(self, k: int) -> list[float]:
        """1 - the slip share, for the next ``k`` steps (the same values however they are cut)."""
        parts = []
        while k > 0:
            if self._grip_i >= len(self._grips):
                self._grips = self._slip_walk(self._rng.standard_normal(4096).tolist())
                self._grip_i = 0
            take = min(k, len(self._grips) - self._grip_i)
            parts.append(self._grips[self._grip_i : self._grip_i + take])
            self._grip_i += take
            k -= take
        return parts[0] if len(parts) == 1 else [s for p in parts for s in p]

    def _slip_walk(self, noise: list[float]) -> list[float]:
        """1 - the slip share, which wanders: a random walk pulled to its mean, within [0, 0.5].

        It depends on nothing but its noise, so it is drawn a few thousand steps
        ahead, in one loop that does nothing else.
        """
        r = self.cfg.robot
        q = r.slip_noise * math.sqrt(self.dt)
        mean_slip, pull = r.longitudinal_slip, min(1.0, self.dt / 2.0)
        slip = self._slip
        out = []
        for n in noise:
            slip += q * n
            slip += (mean_slip - slip) * pull
            if slip < 0.0:  # (if, not min/max: two calls a step add up)
                slip = 0.0
            elif slip > 0.5:
                slip = 0.5
            out.append(1.0 - slip)
        self._slip = slip
        return out

    def _physics_steps(self, k: int) -> None:
        """``k`` steps of the motor lag, the slip model and the pose.

        A plain loop on local floats: the blocks are short (the operator asks for
        the pose every 10 steps), where numpy's per-call cost exceeds the
        arithmetic (a numpy version over the block, same results to the bit, took
        twice as long). The rows go into the history in one copy.
        """
        r = self.cfg.robot
        dt, alpha = self.dt, self._alpha
        track, icr_base, icr_per = r.track_width, r.icr_base, r.icr_per_rad_s
        cos, sin = math.cos, math.sin
        x, y, th, v, w, vl, vr, dl, dr, al, ar = self._state
        sl, sr = self._setpoint
        pending = self._pending
        first = self._step + 1
        change = pending[0][0] if pending else first + k  # the next step with new set-points
        flat: list[float] = []  # the rows one after another (the quickest way into numpy)
        row = flat.extend
        for j, grip in enumerate(self._take_grips(k), first):
            if j >= change:
                while pending and pending[0][0] <= j:
                    _, sl, sr = pending.popleft()
                change = pending[0][0] if pending else first + k
            vl += (sl - vl) * alpha
            vr += (sr - vr) * alpha
            w_track = (vr - vl) / track
            v_prev = v
            v = 0.5 * (vl + vr) * grip
            w = w_track / (icr_base + icr_per * abs(w_track))
            turn = w * dt
            th_mid = th + 0.5 * turn  # (0.5 * w * dt, to the bit: halving is exact)
            x += v * cos(th_mid) * dt
            y += v * sin(th_mid) * dt
            th += turn
            dl += vl * dt
            dr += vr * dt
            al += abs(vl) * dt
            ar += abs(vr) * dt
            row((0.0, x, y, th, v, w, vl, vr, (v - v_prev) / dt, dl, dr, al, ar))
        self._setpoint = (sl, sr)
        self._state = [x, y, th, v, w, vl, vr, dl, dr, al, ar]
        block = np.fromiter(flat, np.float64, k * COLUMNS).reshape(k, COLUMNS)
        t = self.step_time(first) + self._offsets[:k]
        block[:, T] = t
        self._append_rows(block, t)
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
        row = np.zeros((1, COLUMNS))  # at rest: no acceleration
        row[0, X : W + 1] = s[0:5]
        row[0, VL], row[0, VR], row[0, DL], row[0, DR] = s[5], s[6], s[7], s[8]
        row[0, AL], row[0, AR] = s[9], s[10]
        t = self.step_time(self._step)
        row[0, T] = t
        self._append_rows(row, np.array([t], dtype=np.int64))

    # -- queries ----------------------------------------------------------------

    def span(
        self, first_step: int, last_step: int, every: int
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        """Times (a copy) and rows (a view, valid until the world next advances) of the
        absolute steps in [first_step, last_step] that are multiples of ``every`` and still kept.
        """
        with self._lock:
            lo = max(first_step - self._base, 0)
            lo += -(self._base + lo) % every  # onto the sensor's grid
            hi = min(last_step - self._base + 1, self._rows)
            return self._hist_t[lo:hi:every].copy(), self._hist[lo:hi:every]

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
        """Vectorised true (x, y, theta) at many ascending times within the kept history."""
        with self._lock:
            first, last = int(t_ns[0]), int(t_ns[-1])
            self.advance_to(last)
            # only the rows around the queried times (one revolution, not the whole history);
            # rows are consecutive steps on the fixed grid: the indices are arithmetic
            # (at least one row: times outside the history hold its first or last pose)
            rows = self._rows
            at_or_before = min(max((first - self.start_ns) // self.dt_ns - self._base + 1, 0), rows)
            before = min(max(-((self.start_ns - last) // self.dt_ns) - self._base, 0), rows)
            lo, hi = max(at_or_before - 1, 0), min(before + 1, rows)
            h = self._hist[lo:hi]
            ts = h[:, T]  # the step times (exact in float64)
            tq = t_ns.astype(np.float64)
            th = h[:, TH]
            jump = self._reset_step > self._base + lo  # steps alone never turn by pi
            if jump and len(th) > 1 and np.abs(np.diff(th)).max() > math.pi:
                th = np.unwrap(th)
            xyt = (np.interp(tq, ts, h[:, X]), np.interp(tq, ts, h[:, Y]), np.interp(tq, ts, th))
            return np.array(xyt).T
