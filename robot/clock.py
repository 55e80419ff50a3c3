"""Clocks: the monotonic clock for the daemon, a virtual one for offline simulation.

Everything that stamps a sample asks a Clock, so the same sampler, recorder and
simulated devices run on real time (``robotd run``) or as fast as the machine
allows (``robotd simulate``).
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now_ns(self) -> int: ...


class MonotonicClock:
    def now_ns(self) -> int:
        return time.monotonic_ns()


class VirtualClock:
    """A clock that only moves when told to."""

    def __init__(self, start_ns: int = 0) -> None:
        self._now = start_ns

    def now_ns(self) -> int:
        return self._now

    def set(self, t_ns: int) -> None:
        if t_ns < self._now:
            raise ValueError("a virtual clock never goes backwards")
        self._now = t_ns
