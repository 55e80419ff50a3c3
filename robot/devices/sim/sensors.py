"""Simulated encoders, IMU, LiDAR and motors, all reading one ``World``.

Each sensor keeps a cursor into the world's step history and, when read,
turns the steps it has not seen yet into measurements: no threads, so the same
code runs on real and virtual time. Samples are only ever produced for times
the clock has reached (the world is advanced to ``clock.now_ns()`` first).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from robot.clock import Clock
from robot.config import SimImuConfig, SimLidarConfig
from robot.devices.base import EncoderBatch, Health, ImuBatch, Scan
from robot.devices.sim import world as W
from shared.occupancy_map import raycast_occupied, read_map_server
from shared.records import ENCODER_CHANNELS
from shared.survey import Arena

GRAVITY = 9.80665
FloatArray = npt.NDArray[np.float64]


class _Cursor:
    """Reads every ``every``-th world step exactly once."""

    def __init__(self, world: W.World, clock: Clock, every: int) -> None:
        self.world = world
        self.clock = clock
        self.every = max(1, every)
        self.next_step = world.now_step

    def take(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        self.world.advance_to(self.clock.now_ns())
        last = self.world.now_step
        rows = self.world.history(self.next_step, last)
        times = self.world.history_times(self.next_step, last)
        self.next_step = last + 1
        # keep steps on this sensor's own grid
        steps = np.arange(last + 1 - len(rows), last + 1)
        keep = steps % self.every == 0
        return times[keep], rows[keep]


class SimEncoders:
    """A rotary quadrature encoder (signed) and an optical slot encoder (unsigned) per track.

    Both sit on the sprocket shafts, so they measure the tracks, not the
    ground: track slip is invisible to them, as on the real robot.
    """

    name = "encoders"
    channels = ENCODER_CHANNELS

    def __init__(
        self, world: W.World, clock: Clock, rotary_cpr: int, optical_cpr: int, rate_hz: float
    ) -> None:
        self._cursor = _Cursor(world, clock, round(world.cfg.physics_hz / rate_hz))
        circumference = 2 * math.pi * world.cfg.robot.sprocket_radius
        self._rotary_per_m = rotary_cpr / circumference
        self._optical_per_m = optical_cpr / circumference

    def read(self) -> EncoderBatch:
        t, rows = self._cursor.take()
        counts = np.empty((len(t), 4), dtype=np.int64)
        counts[:, 0] = np.floor(rows[:, W.DL] * self._rotary_per_m)
        counts[:, 1] = np.floor(rows[:, W.DR] * self._rotary_per_m)
        counts[:, 2] = np.floor(rows[:, W.AL] * self._optical_per_m)
        counts[:, 3] = np.floor(rows[:, W.AR] * self._optical_per_m)
        return EncoderBatch(t_ns=t, counts=counts)

    def health(self) -> Health:
        return Health()

    def close(self) -> None:
        pass


class SimImu:
    """MPU-6050-like: white noise, a constant bias and a slowly drifting bias per axis."""

    name = "imu"

    def __init__(
        self, world: W.World, clock: Clock, cfg: SimImuConfig, rate_hz: float, seed: int
    ) -> None:
        every = round(world.cfg.physics_hz / rate_hz)
        self._cursor = _Cursor(world, clock, every)
        self._dt = every / world.cfg.physics_hz
        self._cfg = cfg
        self._rng = np.random.default_rng([seed, 7])
        self._gyro_bias = self._rng.normal(0.0, cfg.gyro_bias_sigma, 3)
        self._accel_bias = self._rng.normal(0.0, cfg.accel_bias_sigma, 3)

    def read(self) -> ImuBatch:
        t, rows = self._cursor.take()
        n = len(t)
        c = self._cfg
        rng = self._rng
        sq = math.sqrt(self._dt)
        # one draw for the four noises (normal(0, s) is s times the standard normal, in order)
        z = rng.standard_normal((4, n, 3))
        g_drift = np.cumsum(c.gyro_bias_walk * sq * z[0], axis=0)
        a_drift = np.cumsum(c.accel_bias_walk * sq * z[1], axis=0)
        g_bias = self._gyro_bias + g_drift
        a_bias = self._accel_bias + a_drift
        if n:
            self._gyro_bias = g_bias[-1].copy()
            self._accel_bias = a_bias[-1].copy()
        true_g = np.zeros((n, 3))
        true_g[:, 2] = rows[:, W.W]
        true_a = np.zeros((n, 3))
        true_a[:, 0] = rows[:, W.AX]
        true_a[:, 1] = rows[:, W.V] * rows[:, W.W]  # centripetal
        true_a[:, 2] = GRAVITY
        gyro = true_g + g_bias + c.gyro_noise * z[2]
        accel = true_a + a_bias + c.accel_noise * z[3]
        return ImuBatch(t_ns=t, gyro=gyro, accel=accel)

    def health(self) -> Health:
        return Health()

    def close(self) -> None:
        pass


class SimLidar:
    """A 360-beam spinning LiDAR at the robot's centre, seeing the arena's walls.

    Each beam is cast from the pose at its own time within the revolution, so a
    moving robot gets the skewed scans a real spinning LiDAR gives.
    """

    name = "lidar"

    def __init__(
        self,
        world: W.World,
        clock: Clock,
        cfg: SimLidarConfig,
        arena: Arena,
        rate_hz: float,
        seed: int,
    ) -> None:
        self._world = world
        self._clock = clock
        self._cfg = cfg
        self._period_ns = round(1e9 / rate_hz)
        self._next_start = world.start_ns
        self._rng = np.random.default_rng([seed, 11])
        self._angles = np.linspace(0.0, 2 * math.pi, cfg.beams, endpoint=False)
        # walls as segments (x0, y0, x1, y1): the arena's rectangle
        w, h = arena.width, arena.height
        self._size = (w, h)
        self._walls = np.array([[0, 0, w, 0], [w, 0, w, h], [w, h, 0, h], [0, h, 0, 0]], float)
        self._map = read_map_server(cfg.world_map) if cfg.world_map else None

    def read(self) -> list[Scan]:
        now = self._clock.now_ns()
        scans = []
        n = self._cfg.beams
        while self._next_start + self._period_ns <= now:
            t0 = self._next_start
            t1 = t0 + self._period_ns * (n - 1) // n
            times = t0 + (np.arange(n) * (self._period_ns // n)).astype(np.int64)
            poses = self._world.poses_at(times)
            ranges = self._cast(poses)
            scans.append(
                Scan(t_start_ns=t0, t_end_ns=t1, angles=self._angles.copy(), ranges=ranges)
            )
            self._next_start += self._period_ns
        return scans

    def _cast(self, poses: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        if self._map is not None:
            m = self._map
            best = raycast_occupied(
                m.occupied, m.origin, m.resolution, poses, self._angles, self._cfg.max_range
            )
            best[best <= 0] = np.inf
            return self._noisy(best)
        ang = poses[:, 2] + self._angles
        dx, dy = np.cos(ang), np.sin(ang)
        ox, oy = poses[:, 0], poses[:, 1]
        w, h = self._size
        if ox.min() > 0 and oy.min() > 0 and ox.max() < w and oy.max() < h:
            best = self._inside(ox, oy, dx, dy)
        else:
            best = self._outside(ox, oy, dx, dy)
        return self._noisy(best)

    def _noisy(self, best: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        c = self._cfg
        ranges = best + self._rng.normal(0.0, c.range_noise, len(best))
        lost = (
            ~np.isfinite(best)
            | (best > c.max_range)
            | (best < c.min_range)
            | (self._rng.random(len(best)) < c.dropout)
        )
        ranges[lost] = 0.0
        return ranges

    def _inside(self, ox: FloatArray, oy: FloatArray, dx: FloatArray, dy: FloatArray) -> FloatArray:
        """Ray lengths to the walls from inside the rectangle: the nearer of its x and y walls."""
        w, h = self._size
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(dx > 1e-12, (w - ox) / dx, np.where(dx < -1e-12, -ox / dx, np.inf))
            ty = np.where(dy > 1e-12, (h - oy) / dy, np.where(dy < -1e-12, -oy / dy, np.inf))
        return np.minimum(tx, ty)

    def _outside(
        self, ox: FloatArray, oy: FloatArray, dx: FloatArray, dy: FloatArray
    ) -> FloatArray:
        """Ray lengths from anywhere: every ray against every wall segment (rows: walls)."""
        x0, y0, x1, y1 = (self._walls[:, i : i + 1] for i in range(4))
        ex, ey = x1 - x0, y1 - y0
        den = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((x0 - ox) * ey - (y0 - oy) * ex) / den  # distance along the ray
            u = ((x0 - ox) * dy - (y0 - oy) * dx) / den  # position along the wall
        hit = (np.abs(den) > 1e-12) & (s > 0) & (u >= 0) & (u <= 1)
        best: FloatArray = np.where(hit, s, np.inf).min(axis=0)
        return best

    def health(self) -> Health:
        return Health()

    def close(self) -> None:
        pass


class SimMotors:
    """Track speed set-points straight into the world (its motor model adds the lag)."""

    name = "motors"

    def __init__(self, world: W.World, clock: Clock, max_track_speed: float) -> None:
        self._world = world
        self._clock = clock
        self._max = max_track_speed
        self.last = (0.0, 0.0)
        self.sets = 0

    def set_tracks(self, left: float, right: float) -> None:
        left = max(-self._max, min(self._max, left))
        right = max(-self._max, min(self._max, right))
        self._world.set_tracks(self._clock.now_ns(), left, right)
        self.last = (left, right)
        self.sets += 1

    def neutral(self) -> None:
        self.set_tracks(0.0, 0.0)

    def health(self) -> Health:
        return Health()

    def close(self) -> None:
        self.neutral()
