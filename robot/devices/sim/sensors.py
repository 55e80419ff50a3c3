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
        """Times and rows (a view into the world: use it before the world advances)."""
        self.world.advance_to(self.clock.now_ns())
        last = self.world.now_step
        first, self.next_step = self.next_step, last + 1
        return self.world.span(first, last, self.every)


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
        rotary, optical = rotary_cpr / circumference, optical_cpr / circumference
        # counts per metre of the world's columns DL, DR (signed), AL, AR (travelled)
        self._per_m = np.array([rotary, rotary, optical, optical])

    def read(self) -> EncoderBatch:
        t, rows = self._cursor.take()
        counts = np.floor(rows[:, W.DL : W.AR + 1] * self._per_m).astype(np.int64)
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
        gyro_bias = self._rng.normal(0.0, cfg.gyro_bias_sigma, 3)
        accel_bias = self._rng.normal(0.0, cfg.accel_bias_sigma, 3)
        # gyro and accelerometer side by side, one (n, 6) array: half the numpy calls
        self._bias = np.concatenate([gyro_bias, accel_bias])
        sq = math.sqrt(self._dt)
        self._walk = np.repeat([cfg.gyro_bias_walk * sq, cfg.accel_bias_walk * sq], 3)
        self._white = np.repeat([cfg.gyro_noise, cfg.accel_noise], 3)

    def read(self) -> ImuBatch:
        t, rows = self._cursor.take()
        n = len(t)
        # one draw for the four noises (normal(0, s) is s times the standard normal, in
        # order): gyro walk, accel walk, gyro white, accel white, each (n, 3), made into
        # [walks side by side, whites side by side], each (n, 6)
        z = self._rng.standard_normal((2, 2, n, 3)).transpose(0, 2, 1, 3).reshape(2, n, 6)
        bias = self._bias + np.add.accumulate(self._walk * z[0], axis=0)
        if n:
            self._bias = bias[-1].copy()
        true = np.zeros((n, 6))  # gyro x, y, z, accel x, y, z
        true[:, 2] = rows[:, W.W]
        true[:, 3] = rows[:, W.AX]
        true[:, 4] = rows[:, W.V] * rows[:, W.W]  # centripetal
        true[:, 5] = GRAVITY
        both = true + bias + self._white * z[1]
        return ImuBatch(t_ns=t, gyro=both[:, :3], accel=both[:, 3:])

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
        self._beam_offsets = np.arange(cfg.beams, dtype=np.int64) * (self._period_ns // cfg.beams)
        # walls as segments (x0, y0, x1, y1): the arena's rectangle
        w, h = arena.width, arena.height
        self._size = (w, h)
        self._walls = np.array([[0, 0, w, 0], [w, 0, w, h], [w, h, 0, h], [0, h, 0, 0]], float)
        self._far_walls = np.array([[w], [h]])  # per axis, the wall a positive direction meets
        self._map = read_map_server(cfg.world_map) if cfg.world_map else None

    def read(self) -> list[Scan]:
        now = self._clock.now_ns()
        scans = []
        n = self._cfg.beams
        while self._next_start + self._period_ns <= now:
            t0 = self._next_start
            t1 = t0 + self._period_ns * (n - 1) // n
            times = t0 + self._beam_offsets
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
        d = np.array((np.cos(ang), np.sin(ang)))  # ray directions, rows x and y
        o = poses[:, :2].T  # ray origins, rows x and y
        lo, hi = np.minimum.reduce(o, axis=1), np.maximum.reduce(o, axis=1)
        w, h = self._size
        if lo[0] > 0 and lo[1] > 0 and hi[0] < w and hi[1] < h:
            best = self._inside(o, d)
        else:
            best = self._outside(o[0], o[1], d[0], d[1])
        return self._noisy(best)

    def _noisy(self, best: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        c = self._cfg
        ranges = best + self._rng.normal(0.0, c.range_noise, len(best))
        # a return: within range (not inf or nan) and not dropped
        seen = (best >= c.min_range) & (best <= c.max_range)
        seen &= self._rng.random(len(best)) >= c.dropout
        return np.where(seen, ranges, 0.0)

    def _inside(self, o: FloatArray, d: FloatArray) -> FloatArray:
        """Ray lengths to the walls from inside the rectangle: the nearer of its x and y walls.

        ``o`` and ``d`` are the rays' origins and directions, (2, beams), rows x and y.
        """
        # the wall ahead on each axis: at the far side (width/height) or at 0
        ahead = np.where(d > 0, self._far_walls, 0.0) - o
        t = np.full(d.shape, np.inf)  # parallel to that axis's walls: never meets them
        np.divide(ahead, d, out=t, where=np.abs(d) > 1e-12)
        return np.minimum(t[0], t[1])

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
