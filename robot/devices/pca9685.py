"""Two ESCs driven by a PCA9685 PWM chip over I2C (smbus2): 50 Hz, 1000-2000 us pulses.

Why the care with neutral: an ESC keeps doing what the last pulse said, and
the PCA9685 keeps sending that pulse after the Pi's program is gone. So
every exit path sends neutral: ``neutral()``/``close()`` (the rig calls
both on normal stop, the daemon on SIGTERM/SIGINT), an ``atexit`` hook for
an exception that ends the interpreter, and neutral again whenever the chip
is (re)initialised. An ESC also only arms after seeing neutral for a while
at power-up, so for ``arm_s`` after start every set-point is held at
neutral.

The chip's oscillator is only nominally 25 MHz (parts differ by several
per cent), which moves every pulse width by as much: ``oscillator_hz`` is
calibratable, e.g. from the frame rate measured with a scope or logic
analyser (``oscillator_from_measured_hz``).
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from robot.config import MotorsConfig
from robot.devices.base import CheckHints, DeviceStats, Health
from robot.devices.i2c import BusFactory, I2cBus, describe_error, open_bus

if TYPE_CHECKING:
    from robot.devices.backends import BuildContext

log = logging.getLogger(__name__)

MODE1 = 0x00
MODE2 = 0x01
LED0_ON_L = 0x06
PRE_SCALE = 0xFE
MODE1_SLEEP = 0x10
MODE1_AI = 0x20  # register auto-increment, for 4-byte channel writes
MODE1_RESTART = 0x80
MODE2_OUTDRV = 0x04  # totem-pole outputs
PWM_HZ = 50.0
MIN_US, MAX_US = 1000.0, 2000.0


def prescale_for(oscillator_hz: float, pwm_hz: float = PWM_HZ) -> int:
    """The data sheet's formula: round(osc / (4096 * f)) - 1, clamped to the chip's 3..255."""
    return max(3, min(255, round(oscillator_hz / (4096.0 * pwm_hz)) - 1))


def oscillator_from_measured_hz(measured_hz: float, prescale: int) -> float:
    """The true oscillator frequency, from the PWM frame rate measured at a known prescale."""
    return measured_hz * 4096.0 * (prescale + 1)


@dataclass(frozen=True)
class Channel:
    index: int
    trim_us: float = 0.0
    reversed: bool = False


class Pca9685Motors:
    name = "motors"
    hints = CheckHints("check the PCA9685's wiring and its address jumpers", "i2c")

    def __init__(
        self,
        bus: int = 1,
        address: int = 0x40,
        *,
        left: Channel = Channel(0),
        right: Channel = Channel(1),
        max_track_speed: float = 0.8,
        neutral_us: float = 1500.0,
        oscillator_hz: float = 25e6,
        arm_s: float = 2.0,
        bus_factory: BusFactory = open_bus,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.bus_number = bus
        self.address = address
        self.where = f"i2c-{bus} 0x{address:02x}"
        self.left, self.right = left, right
        self.max_track_speed = max_track_speed
        self.neutral_us = neutral_us
        self.oscillator_hz = oscillator_hz
        self.prescale = prescale_for(oscillator_hz)
        #: the real frame period, from the prescale actually set (not the nominal 20 ms)
        self.period_us = (self.prescale + 1) * 4096 * 1e6 / oscillator_hz
        self.arm_s = arm_s
        self._factory = bus_factory
        self._clock = monotonic
        self._bus: I2cBus | None = None
        self._reason = "not opened yet"
        self._armed_at = 0.0
        self._retry_at = 0.0
        self.found = False
        self.last_us: tuple[float, float] = (neutral_us, neutral_us)
        self.stats = DeviceStats()
        self._closed = False
        atexit.register(self._atexit)
        self._try_open()

    @classmethod
    def from_config(
        cls, cfg: MotorsConfig, ctx: BuildContext | None = None, **kw: object
    ) -> Pca9685Motors:
        return cls(
            cfg.bus,
            cfg.address,
            left=Channel(cfg.left_channel, cfg.left_trim_us, cfg.left_reversed),
            right=Channel(cfg.right_channel, cfg.right_trim_us, cfg.right_reversed),
            max_track_speed=cfg.max_track_speed,
            neutral_us=cfg.neutral_us,
            oscillator_hz=cfg.oscillator_hz,
            arm_s=cfg.arm_s,
            **kw,  # type: ignore[arg-type]
        )

    # -- chip ---------------------------------------------------------------------------------

    def _try_open(self) -> bool:
        try:
            self._bus = self._factory(self.bus_number)
            a = self.address
            b = self._bus
            b.read_byte_data(a, MODE1)  # is anybody there?
            b.write_byte_data(a, MODE1, MODE1_SLEEP | MODE1_AI)  # prescale is set asleep only
            b.write_byte_data(a, PRE_SCALE, self.prescale)
            b.write_byte_data(a, MODE2, MODE2_OUTDRV)
            b.write_byte_data(a, MODE1, MODE1_AI)  # wake
            time.sleep(0.0005)  # the oscillator needs 500 us
            b.write_byte_data(a, MODE1, MODE1_RESTART | MODE1_AI)
            self._armed_at = self._clock() + self.arm_s
            self.found = True
            self._reason = ""
            self._write(self.pulse_us(0.0, self.left), self.pulse_us(0.0, self.right))
            return True
        except OSError as e:
            self._fail(e)
            return False

    def _fail(self, e: OSError) -> None:
        self.stats.errors += 1
        self._reason = describe_error(e, self.bus_number, self.address, "PCA9685")
        log.warning("motors: %s", self._reason)
        if self._bus is not None:
            with contextlib.suppress(OSError):
                self._bus.close()
        self._bus = None
        self._retry_at = self._clock() + 1.0

    def ticks(self, pulse_us: float) -> int:
        """Pulse width in counts of the 4096-step frame."""
        return max(0, min(4095, round(pulse_us / self.period_us * 4096)))

    def _write(self, left_us: float, right_us: float) -> None:
        assert self._bus is not None
        for ch, us in ((self.left, left_us), (self.right, right_us)):
            off = self.ticks(us)
            self._bus.write_i2c_block_data(
                self.address, LED0_ON_L + 4 * ch.index, [0, 0, off & 0xFF, off >> 8]
            )
        self.last_us = (left_us, right_us)
        self.stats.samples += 1

    def pulse_us(self, speed: float, ch: Channel) -> float:
        """Track speed (m/s) -> pulse width: neutral + trim + up to +-500 us, reversed if set."""
        f = max(-1.0, min(1.0, speed / self.max_track_speed))
        if ch.reversed:
            f = -f
        return max(MIN_US, min(MAX_US, self.neutral_us + ch.trim_us + 500.0 * f))

    # -- the Motors interface -----------------------------------------------------------------

    @property
    def armed(self) -> bool:
        return self._bus is not None and self._clock() >= self._armed_at

    def set_tracks(self, left: float, right: float) -> None:
        if self._closed:
            return
        if self._bus is None and (self._clock() < self._retry_at or not self._try_open()):
            return
        if not self.armed:
            left = right = 0.0
        try:
            self._write(self.pulse_us(left, self.left), self.pulse_us(right, self.right))
        except OSError as e:
            self._fail(e)

    def neutral(self) -> None:
        if self._bus is None:
            return
        try:
            self._write(self.pulse_us(0.0, self.left), self.pulse_us(0.0, self.right))
        except OSError as e:
            self._fail(e)

    def rate_hz(self) -> float:
        return 0.0  # it delivers nothing: set-points go out when the arbiter sends them

    def health(self) -> Health:
        if self._bus is None:
            return Health("lost", self._reason)
        if not self.armed:
            return Health("degraded", "arming the ESCs (neutral)")
        return Health()

    def close(self) -> None:
        if self._closed:
            return
        self.neutral()
        self._closed = True
        if self._bus is not None:
            with contextlib.suppress(OSError):
                self._bus.close()
        atexit.unregister(self._atexit)

    def _atexit(self) -> None:
        if not self._closed:
            self.close()
