"""The simulated overhead camera: frames on a fixed 30 fps grid, rendered on demand.

A real USB camera captures continuously and delivers each frame some tens of
milliseconds later; this one has the same timing (capture grid, delivery
latency) but renders only the frames somebody asks for, so a 10 Hz session
does not pay for 30 fps.
"""

from __future__ import annotations

import threading
from typing import Protocol

from robot.clock import Clock
from robot.devices.base import Frame, Health
from robot.devices.sim.world import World


class _JpegRenderer(Protocol):
    def render_jpeg(
        self, pose: tuple[float, float, float], velocity: tuple[float, float]
    ) -> bytes: ...


class SimCamera:
    name = "camera"

    def __init__(
        self,
        world: World,
        clock: Clock,
        renderer: _JpegRenderer,
        *,
        fps: float,
        width: int,
        height: int,
        latency_ms: float = 30.0,
    ) -> None:
        self._world = world
        self._clock = clock
        self._renderer = renderer
        self.period_ns = round(1e9 / fps)
        self._latency_ns = round(latency_ms * 1e6)
        self._width = width
        self._height = height
        self._last: Frame | None = None
        self._lock = threading.Lock()
        self.rendered = 0

    def latest(self) -> Frame | None:
        """The newest frame whose delivery time has passed."""
        available = self._clock.now_ns() - self._latency_ns - self._world.start_ns
        if available < 0:
            return None
        seq = available // self.period_ns
        with self._lock:
            if self._last is not None and self._last.seq == seq:
                return self._last
            t = self._world.start_ns + seq * self.period_ns
            p = self._world.pose_at(t)
            jpeg = self._renderer.render_jpeg((p.x, p.y, p.theta), (p.v, p.w))
            self.rendered += 1
            self._last = Frame(t_ns=t, seq=seq, width=self._width, height=self._height, jpeg=jpeg)
            return self._last

    def health(self) -> Health:
        return Health()

    def close(self) -> None:
        pass
