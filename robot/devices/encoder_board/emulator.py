"""An encoder board in software: a pty whose other end speaks the board's real bytes.

For tests and for trying ``robotd`` without hardware: real pyserial opens
the pty's slave path (or a symlink to it, like the udev name
``/dev/odomlab-encoders``), exactly as it would open ``/dev/ttyACM0``.
``vanish()`` and ``reappear()`` model a pulled and replugged USB cable: the
pty disappears (reads on it fail) and a new one appears behind the same
symlink. The board's clock runs at its own rate (``drift_ppm``) from its own
origin (``offset_us``), as a real crystal does.

Run ``python -m robot.devices.encoder_board.emulator --link /tmp/ttyENC`` to
stream until interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import threading
import time
import tty
from collections.abc import Callable
from pathlib import Path

from robot.devices.encoder_board import protocol as P

Motion = Callable[[int], tuple[int, int, int, int]]


def steady_motion(i: int) -> tuple[int, int, int, int]:
    """Both tracks forward: rotary counts rise by 2 and optical by 1 per sample."""
    return (2 * i, 2 * i, i, i)


class BoardEmulator:
    def __init__(
        self,
        link: Path | None = None,
        *,
        rate_hz: float = 200.0,
        drift_ppm: float = 0.0,
        offset_us: int = 0,
        firmware: str = "emulator-1",
        motion: Motion = steady_motion,
    ) -> None:
        self.link = link
        self.rate_hz = rate_hz
        self.drift_ppm = drift_ppm
        self.offset_us = offset_us
        self.firmware = firmware
        self.motion = motion
        self.seq = 0
        self.samples = 0
        self._t0 = time.monotonic_ns()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.master = -1
        self.slave = -1
        self.slave_name = ""
        self.reappear()

    @property
    def path(self) -> str:
        return str(self.link) if self.link is not None else self.slave_name

    def board_us(self, host_ns: int | None = None) -> int:
        """The board's clock at host time host_ns (now by default)."""
        h = time.monotonic_ns() if host_ns is None else host_ns
        return int((h - self._t0) / 1000 * (1 + self.drift_ppm * 1e-6)) + self.offset_us

    def reappear(self) -> None:
        """A (new) pty appears, behind the same symlink if there is one."""
        with self._lock:
            self.master, self.slave = os.openpty()
            tty.setraw(self.slave)
            os.set_blocking(self.master, False)
            self.slave_name = os.ttyname(self.slave)
            if self.link is not None:
                tmp = self.link.with_name(self.link.name + ".new")
                tmp.unlink(missing_ok=True)
                tmp.symlink_to(self.slave_name)
                tmp.replace(self.link)

    def vanish(self) -> None:
        """The cable is pulled: the port goes away and reads on it fail."""
        with self._lock:
            if self.link is not None:
                self.link.unlink(missing_ok=True)
            for fd in (self.master, self.slave):
                if fd >= 0:
                    os.close(fd)
            self.master = self.slave = -1

    def write(self, data: bytes) -> None:
        """Raw bytes onto the wire; dropped while nobody reads (as USB CDC does)."""
        with self._lock:
            if self.master < 0:
                return
            with contextlib.suppress(BlockingIOError, OSError):
                os.write(self.master, data)

    def next_seq(self) -> int:
        s = self.seq
        self.seq = (self.seq + 1) & 0xFFFF
        return s

    def sample_frame(self, counts: tuple[int, int, int, int], t_us: int | None = None) -> bytes:
        t = self.board_us() if t_us is None else t_us
        return P.encode_sample(self.next_seq(), t, counts)

    def hello_frame(self, t_us: int | None = None) -> bytes:
        t = self.board_us() if t_us is None else t_us
        return P.encode_hello(self.next_seq(), t, self.firmware, round(self.rate_hz))

    # -- streaming in real time -----------------------------------------------------------

    def start(self) -> BoardEmulator:
        self._stop.clear()
        self._thread = threading.Thread(target=self._stream, name="board-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)

    def close(self) -> None:
        self.stop()
        self.vanish()

    def _stream(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        last_hello = -1.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now - last_hello >= 1.0:
                self.write(self.hello_frame())
                last_hello = now
            self.write(self.sample_frame(self.motion(self.samples)))
            self.samples += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()


def main() -> None:
    ap = argparse.ArgumentParser(description="stream an emulated encoder board on a pty")
    ap.add_argument("--link", type=Path, help="symlink to the pty (a stable port name)")
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--drift-ppm", type=float, default=0.0)
    a = ap.parse_args()
    emu = BoardEmulator(a.link, rate_hz=a.rate, drift_ppm=a.drift_ppm).start()
    print(f"encoder board emulator on {emu.path}", flush=True)
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        pass
    finally:
        emu.close()


if __name__ == "__main__":
    main()
