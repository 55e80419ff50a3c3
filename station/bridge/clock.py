"""The robot's capture times on one clock, live: its monotonic ns moved onto the wall clock.

A bag's stamps are ``wall_clock_start + (t_ns - start_ns)`` (see
:mod:`station.interop.timebase`): the robot's monotonic times plus one
offset. Live there is no session manifest to take that offset from (and the
robot serves no wall clock, which on a Pi without a real-time clock may be
wrong anyway), so the bridge measures one against the station's wall clock
when it starts, as NTP's clients do: the robot's time (``status``'s
``t_ns``) read between two readings of the station's clock is taken at their
midpoint, over the fastest of a few round trips. That offset is then off by
at most half that round trip (milliseconds on a LAN) and stays fixed for the
run, so the differences between stamps are exactly the robot's.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

TRIES = 5


@dataclass(frozen=True)
class RobotClock:
    offset_ns: int  # station wall clock (ns since 1970) minus the robot's monotonic clock
    round_trip_ns: int  # of the exchange the offset comes from: twice its error at most

    def __call__(self, robot_ns: int) -> int:
        return int(robot_ns) + self.offset_ns


def measure(robot_now_ns: Callable[[], int], tries: int = TRIES) -> RobotClock:
    """The offset from the fastest of ``tries`` round trips of ``robot_now_ns``."""
    best: RobotClock | None = None
    for _ in range(tries):
        before = time.time_ns()
        robot = robot_now_ns()
        after = time.time_ns()
        rtt = after - before
        if best is None or rtt < best.round_trip_ns:
            best = RobotClock((before + after) // 2 - int(robot), rtt)
    assert best is not None, "tries must be > 0"
    return best
