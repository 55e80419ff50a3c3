"""Which camera capture time a tick expects, kept locked to the camera's delivery delay.

Ticks are phase-locked to the camera (``Daemon._first_tick``): a tick at time
``tick`` expects the frame captured near ``tick - offset``, where ``offset`` is
how long before a tick its frame was captured. That offset is measured once at
the start, but a camera's delivery delay is not constant: the first frames of a
stream often come late (driver buffers, a renderer or encoder warming up, a busy
machine), and exposure changes move it later. A tick only takes a frame within
half a tick period of the expected time, so an offset that no longer holds made
every later tick miss its frame (a whole session without pictures, each record
marked late). This tracker watches how old the newest frame is at each on-time
tick and re-locks the offset when that age has been off for several ticks.
"""

from __future__ import annotations

import statistics
from collections import deque

#: Consecutive on-time ticks whose newest frame was off before the offset is re-locked.
RELOCK_TICKS = 5


class FramePhase:
    def __init__(self, offset_ns: int, period_ns: int) -> None:
        self.offset_ns = offset_ns
        self._tolerance_ns = period_ns // 4
        self._off: deque[int] = deque(maxlen=RELOCK_TICKS)
        self.relocks = 0

    def expected(self, tick_ns: int) -> int:
        """The capture time of the frame this tick should get."""
        return tick_ns - self.offset_ns

    def observe(self, tick_ns: int, newest_capture_ns: int) -> int | None:
        """The newest frame an on-time tick saw; the old offset when it was re-locked."""
        age = tick_ns - newest_capture_ns
        if abs(age - self.offset_ns) <= self._tolerance_ns:
            self._off.clear()
            return None
        self._off.append(age)
        if len(self._off) < RELOCK_TICKS:
            return None
        old, self.offset_ns = self.offset_ns, round(statistics.median(self._off))
        self._off.clear()
        self.relocks += 1
        return old
