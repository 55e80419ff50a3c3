"""A simulated person at the keyboard, for long simulated data sets.

It drives like the paper's collection runs: forward and backward, curves and
turns on the spot, at random, and steers back inside the arena using what a
person sees (the true pose). Only the offline simulation and the daemon's
``--drive random`` use it; scripted patterns are open loop.
"""

from __future__ import annotations

import math

import numpy as np

from robot.devices.sim.world import World
from shared.survey import Arena


class RandomWalkOperator:
    def __init__(
        self,
        world: World,
        arena: Arena,
        *,
        seed: int,
        max_linear: float,
        max_angular: float,
        margin: float = 0.4,
    ) -> None:
        self._world = world
        self._rng = np.random.default_rng([seed, 23])
        self._max_v = max_linear
        self._max_w = max_angular
        self._box = (margin, arena.width - margin, margin, arena.height - margin)
        self._cmd = (0.0, 0.0)
        self._until_ns = 0

    def _inside(self, x: float, y: float, slack: float = 0.0) -> bool:
        x0, x1, y0, y1 = self._box
        return x0 - slack <= x <= x1 + slack and y0 - slack <= y <= y1 + slack

    def _rollout_ok(self, x: float, y: float, th: float, v: float, w: float, dur: float) -> bool:
        # the operator's guess of where the move ends (no slip: people guess optimistically)
        for k in range(1, 11):
            t = dur * k / 10
            if abs(w) > 1e-6:
                xe = x + v / w * (math.sin(th + w * t) - math.sin(th))
                ye = y - v / w * (math.cos(th + w * t) - math.cos(th))
            else:
                xe, ye = x + v * t * math.cos(th), y + v * t * math.sin(th)
            if not self._inside(xe, ye):
                return False
        return True

    def _choose(self, x: float, y: float, th: float) -> tuple[float, float, float]:
        rng = self._rng
        for _ in range(30):
            kind = rng.choice(
                ["forward", "backward", "arc", "spin", "pause"], p=[0.3, 0.15, 0.3, 0.2, 0.05]
            )
            dur = float(rng.uniform(0.8, 3.0))
            v = float(rng.uniform(0.1, self._max_v))
            if kind == "forward":
                cmd = (v, 0.0)
            elif kind == "backward":
                cmd = (-0.6 * v, 0.0)
            elif kind == "arc":
                cmd = (v * float(rng.choice([1, -1], p=[0.8, 0.2])), float(rng.uniform(-1.5, 1.5)))
            elif kind == "spin":
                cmd = (0.0, float(rng.choice([1, -1])) * float(rng.uniform(0.5, self._max_w)))
            else:
                cmd = (0.0, 0.0)
                dur = float(rng.uniform(0.3, 1.0))
            if self._rollout_ok(x, y, th, cmd[0], cmd[1], dur):
                return cmd[0], cmd[1], dur
        # nothing fits: face the centre of the arena and go
        x0, x1, y0, y1 = self._box
        bearing = math.atan2((y0 + y1) / 2 - y, (x0 + x1) / 2 - x)
        err = math.remainder(bearing - th, math.tau)
        if abs(err) > 0.3:
            return 0.0, math.copysign(1.2, err), abs(err) / 1.2
        return 0.25, 0.0, 1.0

    def command(self, t_ns: int) -> tuple[float, float]:
        p = self._world.pose_at(t_ns)
        leaving = not self._inside(p.x, p.y, slack=0.1)
        if t_ns >= self._until_ns or leaving:
            v, w, dur = self._choose(p.x, p.y, p.theta)
            self._cmd = (v, w)
            self._until_ns = t_ns + round(dur * 1e9)
        return self._cmd
