"""Board microseconds -> host monotonic nanoseconds, fitted continuously.

In the spirit of Klipper's ``clocksync.py``: the host never trusts the
board's clock rate (a crystal is off by tens to hundreds of ppm, and drifts
with temperature), it estimates offset and rate from what it observes.
Klipper pings the MCU and keeps the round trips with the least delay; the
encoder board only streams, so each packet gives one pair (board time,
host receive time) whose receive time is late by a variable USB and
scheduling latency that is never negative. The pairs with the smallest
latency therefore lie on a line below all the others: the *minimum-latency
envelope*. We fit a line to a window of recent pairs by least squares (that
gets the rate), refit on the points near the envelope (the lowest residuals) so the rate is
not skewed by how the latency spread happens to fall, and finally shift the
line down onto the lowest pair, since no packet can arrive before it was
stamped. What remains is the fixed minimum transport latency (a
fraction of a millisecond on USB), which no one-way method can observe.

The window is short (seconds), so a changing drift is followed; the fit is
recomputed every few packets, not every packet, to keep the reader cheap.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class ClockSync:
    def __init__(self, window: int = 2000, refit_every: int = 25, envelope_quantile: float = 0.1):
        self._pairs: deque[tuple[int, int]] = deque(maxlen=window)
        self._refit_every = refit_every
        self._q = envelope_quantile
        self._since_fit = 0
        # host_ns = base_host + slope_ns_per_us * (board_us - base_board) + intercept
        self._base_board = 0
        self._base_host = 0
        self._slope = 1000.0
        self._intercept = 0.0
        self.fits = 0

    def reset(self) -> None:
        """Forget everything (a new board, or the board rebooted: its clock restarted)."""
        self._pairs.clear()
        self._since_fit = 0
        self._slope = 1000.0
        self._intercept = 0.0
        self.fits = 0

    @property
    def ready(self) -> bool:
        return self.fits > 0

    @property
    def drift_ppm(self) -> float:
        """How fast the board's clock runs against the host's (positive: board slow)."""
        return (self._slope / 1000.0 - 1.0) * 1e6

    def add(self, board_us: int, host_ns: int) -> None:
        """One observation: a packet stamped board_us (unwrapped) received at host_ns."""
        if not self._pairs:
            self._base_board, self._base_host = board_us, host_ns
            self._slope, self._intercept = 1000.0, 0.0
        self._pairs.append((board_us, host_ns))
        self._since_fit += 1
        if self._since_fit >= self._refit_every or (self.fits == 0 and len(self._pairs) >= 2):
            self._fit()

    def _fit(self) -> None:
        self._since_fit = 0
        if len(self._pairs) < 2:
            return
        a = np.array(self._pairs, dtype=np.int64)
        x = (a[:, 0] - self._base_board).astype(np.float64)  # us
        y = (a[:, 1] - self._base_host).astype(np.float64)  # ns
        if x[-1] - x[0] <= 0:
            return
        slope, intercept = np.polyfit(x, y, 1)
        if not (900.0 < slope < 1100.0):  # > 10 % off: not a clock, keep the nominal rate
            slope = 1000.0
            intercept = float(np.mean(y - slope * x))
        resid = y - (slope * x + intercept)
        near = resid <= np.quantile(resid, self._q)
        if near.sum() >= 4 and np.ptp(x[near]) > 0:
            slope2, intercept2 = np.polyfit(x[near], y[near], 1)
            if 900.0 < slope2 < 1100.0:
                slope, intercept = slope2, intercept2
        # sit on the envelope: no packet may arrive before it was stamped
        intercept += float(np.min(y - (slope * x + intercept)))
        self._slope, self._intercept = float(slope), float(intercept)
        self.fits += 1

    def to_host_ns(self, board_us: int) -> int:
        """The host monotonic time at which the board's clock read board_us."""
        return int(self._base_host + self._slope * (board_us - self._base_board) + self._intercept)


class Unwrapper:
    """Extends a counter that wraps modulo 2**bits to a monotonic integer."""

    def __init__(self, bits: int) -> None:
        self._mod = 1 << bits
        self._last: int | None = None
        self._high = 0

    def reset(self) -> None:
        self._last = None
        self._high = 0

    def __call__(self, value: int) -> int:
        if self._last is not None and value < self._last and self._last - value > self._mod // 2:
            self._high += self._mod
        self._last = value
        return self._high + value
