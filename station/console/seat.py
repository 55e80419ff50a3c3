"""Who drives, and when the station must stop relaying: pure logic on timestamps.

``Seat``: one page at a time drives; the others watch. A page takes the seat
only when it is free, the driver hands it over (to a page that asked, or to
nobody), and a driver that goes away frees it.

``Relay``: the station does not keep the robot moving on its own. It relays
each drive message of the driver's page as it comes (the page sends at a
fixed rate while a key, stick or the touch pad is held), so when the page
stops sending, the robot's own 0.5 s deadman stops it. On top of that, if
the page's stream of drive messages stops for more than ``GAP_S`` while the
last one was a motion, the station sends one ``stop`` and nothing more: the
robot then stops sooner than the deadman, and is still never kept alive by
a page that went quiet.
"""

from __future__ import annotations

from dataclasses import dataclass

#: A page sends drive messages at 20 Hz; a gap this long means it stopped.
GAP_S = 0.15


@dataclass
class Seat:
    driver: str | None = None
    asked_by: str | None = None  # a watcher that asked the driver for the seat

    def take(self, page: str) -> bool:
        if self.driver is None or self.driver == page:
            self.driver, self.asked_by = page, None
            return True
        return False

    def ask(self, page: str) -> bool:
        """A watcher asks for the seat; True if the driver should be told."""
        if self.driver is None or self.driver == page:
            return False
        self.asked_by = page
        return True

    def hand_over(self, page: str, to: str | None) -> bool:
        """The driver gives the seat to ``to`` (None frees it); others cannot."""
        if self.driver != page or to == page:
            return False
        self.driver, self.asked_by = to, None
        return True

    def leave(self, page: str) -> bool:
        """A page went away; True if it was the driver (the robot must be stopped)."""
        if self.asked_by == page:
            self.asked_by = None
        if self.driver == page:
            self.driver = None
            return True
        return False


@dataclass
class Relay:
    """The driver's drive stream, and whether a closing ``stop`` is owed."""

    last_t: float | None = None
    moving: bool = False

    def command(self, linear: float, angular: float, now: float) -> None:
        self.last_t = now
        self.moving = linear != 0.0 or angular != 0.0

    def stopped(self) -> None:
        """A stop was sent (by the page, the station or an e-stop)."""
        self.moving = False

    def owes_stop(self, now: float) -> bool:
        """True once when the stream of motions went quiet for longer than GAP_S."""
        if self.moving and self.last_t is not None and now - self.last_t > GAP_S:
            self.moving = False
            return True
        return False
