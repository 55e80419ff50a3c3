"""The device runtime: one reconnecting reader thread and one health rule for every real driver.

In the template-method style of python-can's ``BusABC``: the runtime owns the
thread, the stop event, the injected clock, the reconnect policy and its
back-off, the connection state, the common health ("lost: no device at ...",
"lost: ... vanished: why", "lost: no ... for 1.2 s"), the error window, the
rate meter and an idempotent ``close``. A driver implements only

- ``open()``: get a handle (a port, a bus, a capture) or raise one of ``open_errors``;
- ``serve(handle)``: use it until closed or lost; return why it stopped, or raise
  one of ``serve_errors``;
- ``release(handle)``: give it back (best effort: after a vanished port every call fails);
- optionally ``on_connect``, ``connected_health`` and ``problems`` for its own health detail.

Every wait (the back-off, a driver's pacing) is on the injected clock
(``now_ns``), polled in short real-time slices, so a test's frozen clock
freezes the retries too, and ``close`` interrupts any of them at once.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from typing import ClassVar, Generic, TypeVar

from robot.devices.base import CheckHints, DeviceStats, Health
from robot.devices.rate import RateMeter

log = logging.getLogger(__name__)

H = TypeVar("H")

#: the longest real-time slice of a wait: how often a frozen or jumping clock is looked at
_POLL_S = 0.05


class DeviceRuntime(ABC, Generic[H]):
    """A device behind a reconnecting reader thread. See the module doc for the contract."""

    name: str = "device"
    hints: CheckHints = CheckHints()
    #: what the device delivers, for health lines ("no packets from /dev/ttyACM0 for 1.2 s")
    noun: ClassVar[str] = "samples"
    #: what the error window counts ("3 stream errors in the last 2 s")
    error_noun: ClassVar[str] = "errors"
    rate_unit: ClassVar[str] = "Hz"
    #: the share of the expected rate below which the device is degraded
    min_rate_fraction: ClassVar[float] = 0.8
    open_errors: ClassVar[tuple[type[BaseException], ...]] = (OSError,)
    serve_errors: ClassVar[tuple[type[BaseException], ...]] = (OSError,)
    #: the driver's own counters in ``stats.extra`` (connects and disconnects are the runtime's)
    stat_keys: ClassVar[tuple[str, ...]] = ()

    def __init__(
        self,
        where: str,
        *,
        now_ns: Callable[[], int] = time.monotonic_ns,
        reconnect_s: float = 0.25,
        max_reconnect_s: float | None = None,
        stale_s: float = 0.5,
        error_window_s: float = 2.0,
        rate_window_s: float = 1.0,
        rate_maxlen: int = 1024,
        expected_hz: float | None = None,
        join_s: float = 2.0,
    ) -> None:
        self.where = where
        #: how the device is named before it was ever opened, and after it went
        self.absent_phrase = "no device at"
        self.gone_phrase = "vanished"
        self.expected_hz = expected_hz
        self._now = now_ns
        self._reconnect_s = reconnect_s
        # a device that keeps failing to open is retried less often, up to this
        self._max_reconnect_s = max(
            reconnect_s, 1.0 if max_reconnect_s is None else max_reconnect_s
        )
        self._stale_ns = round(stale_s * 1e9)
        self._error_window_ns = round(error_window_s * 1e9)
        self._join_s = join_s
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.stats = DeviceStats(extra={k: 0 for k in (*self.stat_keys, "connects", "disconnects")})
        self._connected = False
        self._ever_connected = False
        self._connected_ns = 0
        self._rate_since_ns = 0
        self._why = ""  # why it is not connected (the last open error, or why it was lost)
        self._last_rx_ns: int | None = None
        self._rate = RateMeter(rate_window_s, maxlen=rate_maxlen)
        self._error_times: deque[int] = deque(maxlen=1024)
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"{self.name}:{where}", daemon=True)

    # -- what a driver implements ---------------------------------------------------------------

    @abstractmethod
    def open(self) -> H:
        """Open the device (raise one of ``open_errors`` when it cannot be)."""

    @abstractmethod
    def serve(self, handle: H) -> str:
        """Read from the handle until ``stopping`` or until it is lost; return why it ended."""

    @abstractmethod
    def release(self, handle: H) -> None:
        """Close the handle (exceptions are suppressed: a vanished device fails every call)."""

    def describe(self, e: BaseException) -> str:
        """One line for an open or serve error, for health."""
        return (str(e) or type(e).__name__).strip().splitlines()[0][:120]

    def on_connect(self, handle: H) -> None:
        """Reset what a new connection must start afresh (called before ``serve``)."""

    def connected_health(self, now_ns: int) -> Health | None:
        """The driver's verdict while connected, before the staleness rule (None: no verdict)."""
        return None

    def problems(self, now_ns: int) -> list[str]:
        """The driver's own reasons to be degraded (called without the lock)."""
        return []

    # -- what the runtime gives a driver --------------------------------------------------------

    def now_ns(self) -> int:
        return self._now()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def sleep_until(self, t_ns: int) -> bool:
        """Wait until the injected clock reaches t_ns; True if the device was closed meanwhile."""
        while True:
            left = t_ns - self._now()
            if left <= 0:
                return self._stop.is_set()
            if self._stop.wait(min(left / 1e9, _POLL_S)):
                return True

    def sleep(self, seconds: float) -> bool:
        return self.sleep_until(self._now() + round(seconds * 1e9))

    def received(self, rx_ns: int, times_ns: list[int] | None = None) -> None:
        """Data came at rx_ns (not stale); the rate counts ``times_ns`` (default: rx_ns itself).
        Call with the lock held."""
        self._last_rx_ns = rx_ns
        if times_ns is None:
            self._rate.add(rx_ns)
        else:
            self._rate.extend(times_ns)

    def flag_errors(self, t_ns: int, n: int = 1, *, count: bool = True) -> None:
        """n errors at t_ns in the health window (and in ``stats.errors`` if counted).
        Call with the lock held."""
        if count:
            self.stats.errors += n
        self._error_times.extend([t_ns] * min(n, 64))

    def reset_rate(self) -> None:
        """The rate starts afresh (a restarted stream). Call with the lock held."""
        self._rate.clear()
        self._rate_since_ns = self._now()

    # -- the Device interface -------------------------------------------------------------------

    @property
    def found(self) -> bool:
        """Whether the device has ever been opened (for ``robotd check``)."""
        return self._ever_connected

    def rate_hz(self) -> float:
        with self._lock:
            return self._rate.rate(self._now())

    def health(self) -> Health:
        now = self._now()
        with self._lock:
            if not self._connected:
                why = self._why or "not connected"
                if not self._ever_connected:
                    return Health("lost", f"{self.absent_phrase} {self.where}: {why}")
                return Health("lost", f"{self.where} {self.gone_phrase}: {why}")
            connected_ns, last = self._connected_ns, self._last_rx_ns
            errors = sum(1 for t in self._error_times if now - t < self._error_window_ns)
            rate = self._rate.rate(now)
            settled = now - self._rate_since_ns > 1.5 * self._rate.window_ns
        verdict = self.connected_health(now)
        if verdict is not None:
            return verdict
        if last is None:
            if now - connected_ns > self._stale_ns:
                opened = (now - connected_ns) / 1e9
                return Health("lost", f"no {self.noun} from {self.where} in {opened:.1f} s open")
            return Health("lost", f"no {self.noun} from {self.where} yet")
        if now - last > self._stale_ns:
            return Health(
                "lost", f"no {self.noun} from {self.where} for {(now - last) / 1e9:.1f} s"
            )
        problems = self.problems(now)
        if errors:
            window = self._error_window_ns / 1e9
            problems.append(f"{errors} {self.error_noun} in the last {window:g} s")
        expected = self.expected_hz
        if expected and settled and rate < self.min_rate_fraction * expected:
            problems.append(f"{rate:.1f} {self.rate_unit} of {expected:g} expected")
        return Health("degraded", "; ".join(problems)) if problems else Health()

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        """Stop the thread (it releases the handle); safe to call twice and from any thread."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=self._join_s)

    # -- the thread ---------------------------------------------------------------------------

    def _run(self) -> None:
        delay = self._reconnect_s
        while not self._stop.is_set():
            try:
                handle = self.open()
            except self.open_errors as e:
                with self._lock:
                    self._why = self.describe(e)
                self.sleep(delay)
                delay = min(2 * delay, self._max_reconnect_s)  # back off while it stays away
                continue
            if self._stop.is_set():  # closed while opening: give it back unused
                with contextlib.suppress(Exception):
                    self.release(handle)
                return
            delay = self._reconnect_s
            self._serve(handle)
            self.sleep(delay)

    def _serve(self, handle: H) -> None:
        with self._lock:
            self._connected = True
            self._ever_connected = True
            self._connected_ns = self._rate_since_ns = self._now()
            self._last_rx_ns = None
            self._why = ""
            self._rate.clear()
            self.stats.extra["connects"] += 1
        why = "closed"
        try:
            self.on_connect(handle)
            why = self.serve(handle)
        except self.serve_errors as e:
            why = self.describe(e)
        finally:
            with contextlib.suppress(Exception):
                self.release(handle)
            with self._lock:
                self._connected = False
                self._why = why
                self.stats.extra["disconnects"] += 1
        if not self._stop.is_set():
            log.warning("%s on %s lost: %s", self.name, self.where, why)
