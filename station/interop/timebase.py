"""One clock for a bag: the session's monotonic capture times moved onto the wall clock.

The robot stamps every sample with its monotonic clock (nanoseconds since
its boot), which means nothing to a ROS tool. A bag's times are
``wall_clock_start + (t_ns - start_ns)``: the wall time read once when the
session started, plus the monotonic time elapsed since. Every topic's header
stamp and log time are that one clock, so relative times are exactly the
recorded ones; only the offset rests on the robot's wall clock (which may be
wrong on a Pi without a real-time clock: the bag is then shifted as a whole).
"""

from __future__ import annotations

from datetime import UTC, datetime

from shared.session import Manifest


class Timebase:
    def __init__(self, manifest: Manifest) -> None:
        try:
            wall = datetime.fromisoformat(manifest.wall_clock_start.replace("Z", "+00:00"))
        except ValueError:
            wall = datetime.fromtimestamp(0, UTC)  # no usable wall clock: times since boot
        if wall.tzinfo is None:
            wall = wall.replace(tzinfo=UTC)
        self.wall_start_ns = int(wall.timestamp()) * 1_000_000_000 + wall.microsecond * 1000
        self.start_ns = manifest.start_ns

    def __call__(self, t_ns: int) -> int:
        return self.wall_start_ns + (int(t_ns) - self.start_ns)
