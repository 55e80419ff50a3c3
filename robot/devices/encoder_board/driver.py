"""Host driver for the encoder board (protocol: ``protocol.py``), over pyserial.

The device runtime (``robot.devices.runtime``) owns the port and its reader
thread: it opens it (and reopens it after the board vanishes, e.g. a USB cable
pulled and replugged); this driver splits the byte stream into frames, checks
each, maps the board's timestamp to the host clock and queues samples for
``read()``. Nothing the wire delivers raises out of the thread: garbage, CRC
errors, dropped and duplicated packets are counted and skipped. While the
board is lost no samples are produced at all (the sampler's records then carry
``lost`` in their health) - never stale values repeated with fresh times."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import serial

from robot.config import EncodersConfig
from robot.devices.base import CheckHints, EncoderBatch
from robot.devices.encoder_board.clocksync import ClockSync, Unwrapper
from robot.devices.encoder_board.protocol import (
    MSG_HELLO,
    MSG_SAMPLE,
    PROTOCOL_VERSION,
    FrameError,
    FrameSplitter,
    Packet,
    decode_frame,
)
from robot.devices.serial_device import SerialDevice, SerialFactory
from shared.records import ENCODER_CHANNELS

if TYPE_CHECKING:
    from robot.devices.backends import BuildContext

log = logging.getLogger(__name__)


class EncoderBoard(SerialDevice):
    """The ``Encoders`` interface for the encoder board on a serial port."""

    name = "encoders"
    channels = ENCODER_CHANNELS
    noun = "packets"
    hints = CheckHints(
        "is the encoder board plugged in?",
        "dialout",
        "flash firmware/encoder_board/main.py (docs/hardware.md)",
    )
    error_noun = "bad or lost packets"
    stat_keys = (
        "garbage_bytes",
        "crc_errors",
        "bad_frames",
        "dropped",
        "duplicates",
        "reboots",
    )

    def __init__(
        self,
        port: str,
        baudrate: int = 115200,
        *,
        rate_hz: float = 200.0,
        stale_s: float = 0.5,
        reconnect_s: float = 0.25,
        error_window_s: float = 2.0,
        serial_factory: SerialFactory = serial.Serial,
        now_ns: Callable[[], int] = time.monotonic_ns,
        start: bool = True,
    ) -> None:
        super().__init__(
            port,
            baudrate,
            serial_factory=serial_factory,
            now_ns=now_ns,
            reconnect_s=reconnect_s,
            stale_s=stale_s,
            error_window_s=error_window_s,
            rate_maxlen=4096,
            expected_hz=rate_hz,
        )
        self._t: list[int] = []
        self._c: list[tuple[int, int, int, int]] = []
        self.sync = ClockSync()
        self._splitter = FrameSplitter()
        self._unwrap = Unwrapper(32)
        self._last_seq: int | None = None
        self._last_board_us: int | None = None
        self._offset = np.zeros(4, dtype=np.int64)  # keeps counts continuous over a reboot
        self._last_counts = np.zeros(4, dtype=np.int64)
        self._last_t_ns = 0
        self.hello: Packet | None = None
        if start:
            self.start()

    @classmethod
    def from_config(
        cls, cfg: EncodersConfig, ctx: BuildContext | None = None, **kw: Any
    ) -> EncoderBoard:
        if ctx is not None:
            kw.setdefault("now_ns", ctx.clock.now_ns)
        return cls(cfg.port, cfg.baudrate, rate_hz=cfg.rate_hz, **kw)

    # -- the Encoders interface ---------------------------------------------------------------

    def read(self) -> EncoderBatch:
        with self._lock:
            t, c = self._t, self._c
            self._t, self._c = [], []
        counts = np.array(c, dtype=np.int64).reshape(len(c), 4)
        return EncoderBatch(t_ns=np.array(t, dtype=np.int64), counts=counts)

    def problems(self, now_ns: int) -> list[str]:
        hello = self.hello
        if hello is not None and hello.protocol != PROTOCOL_VERSION:
            return [
                f"board speaks protocol {hello.protocol}, this host {PROTOCOL_VERSION}: "
                "flash firmware/encoder_board/main.py"
            ]
        return []

    # -- the runtime's hooks ------------------------------------------------------------------

    def on_connect(self, handle: Any) -> None:
        self._splitter.resync()

    def serve(self, handle: Any) -> str:
        while not self.stopping:
            data = handle.read(max(1, handle.in_waiting))
            if data:
                self.feed(data, self.now_ns())
        return "closed"

    def feed(self, data: bytes, rx_ns: int) -> None:
        """Bytes from the port, received at rx_ns (public so tests can drive it without a port)."""
        for frame in self._splitter.feed(data):
            try:
                pkt = decode_frame(frame)
            except FrameError as e:
                self._error(e.kind, len(frame) + 1, rx_ns)
                continue
            self._packet(pkt, rx_ns)

    def _error(self, kind: str, nbytes: int, rx_ns: int) -> None:
        with self._lock:
            self.flag_errors(rx_ns)
            self.stats.extra["garbage_bytes"] += nbytes
            self.stats.extra["crc_errors" if kind == "crc" else "bad_frames"] += 1

    def _packet(self, pkt: Packet, rx_ns: int) -> None:
        if self._last_board_us is not None:
            prev = self._last_board_us & 0xFFFFFFFF
            back = prev - pkt.t_us
            seq_back = self._last_seq is not None and (pkt.seq - self._last_seq) & 0xFFFF >= 0x8000
            # the clock went back (not a wrap): the board restarted if this is its boot HELLO
            # or the jump is far beyond any late packet; a HELLO whose sequence number went
            # back is a boot HELLO too (a board that had been up for a shorter time before
            # than it has been since shows a clock that went *forward*)
            clock_back = 0 < back < 0x80000000
            if (clock_back and (pkt.type == MSG_HELLO or back > 100_000)) or (
                pkt.type == MSG_HELLO and seq_back
            ):
                self._rebooted()
        if self._last_seq is not None:
            gap = (pkt.seq - self._last_seq) & 0xFFFF
            if gap == 0 or gap >= 0x8000:  # the same packet again, or one from the past
                with self._lock:
                    self.stats.extra["duplicates"] += 1
                    self.flag_errors(rx_ns, count=False)
                return
            if gap > 1:
                with self._lock:
                    self.stats.extra["dropped"] += gap - 1
                    self.flag_errors(rx_ns, count=False)
        self._last_seq = pkt.seq
        board_us = self._unwrap(pkt.t_us)
        with self._lock:
            self.received(rx_ns)
        if pkt.type == MSG_HELLO:
            with self._lock:
                self.hello = pkt
            self.sync.add(board_us, rx_ns)
            self._last_board_us = board_us
            return
        if pkt.type != MSG_SAMPLE or pkt.counts is None:
            return
        self.sync.add(board_us, rx_ns)
        self._last_board_us = board_us
        counts = np.array(pkt.counts, dtype=np.int64) + self._offset
        self._last_counts = counts
        t_ns = self.sync.to_host_ns(board_us)
        with self._lock:
            if t_ns <= self._last_t_ns:
                t_ns = self._last_t_ns + 1  # the fit moved: keep the stream strictly increasing
            self._last_t_ns = t_ns
            self._t.append(t_ns)
            self._c.append((int(counts[0]), int(counts[1]), int(counts[2]), int(counts[3])))
            self.stats.samples += 1

    def _rebooted(self) -> None:
        """The board restarted: its counts start from zero again and its clock from boot.

        The counts are re-based on the last ones seen so the stream stays
        continuous (the pulses while it was down are lost, and health said
        so); the clock fit starts afresh.
        """
        log.warning("encoder board on %s restarted: counts re-based, clock re-synced", self.port)
        self._offset = self._last_counts.copy()
        self._unwrap.reset()
        self.sync.reset()
        self._last_seq = None
        self._last_board_us = None
        with self._lock:
            self.stats.extra["reboots"] += 1
