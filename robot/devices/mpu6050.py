"""MPU-6050 IMU over I2C (smbus2), polled at a fixed rate in a thread.

Why timed polling and not the FIFO: at 100-500 Hz one 14-byte burst per
sample is well within a 400 kHz bus, and each sample gets the host time of
its own read (the middle of the transfer), with no FIFO frame counting to
get wrong after an overflow. Gyro and accelerometer ranges and the digital
low-pass filter come from the config; the low-pass filter should be at or
below half the rate. The chip is assumed mounted x forward, z up (the
robot frame of ``robot.devices.base``).

After I2C errors (a loose wire, a brown-out resetting the chip) the driver
reports ``lost``, and the device runtime reopens the bus (backing off on the
injected clock) and the driver configures the chip again: a reset
MPU-6050 wakes up asleep, so without re-initialisation it would return
zeros forever.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from robot.config import ImuConfig
from robot.devices.base import CheckHints, Health, ImuBatch
from robot.devices.i2c import BusFactory, I2cBus, describe_error, open_bus
from robot.devices.runtime import DeviceRuntime

if TYPE_CHECKING:
    from robot.devices.backends import BuildContext

GRAVITY = 9.80665

SMPLRT_DIV = 0x19
CONFIG = 0x1A
GYRO_CONFIG = 0x1B
ACCEL_CONFIG = 0x1C
ACCEL_XOUT_H = 0x3B
PWR_MGMT_1 = 0x6B
WHO_AM_I = 0x75
WHO_AM_I_VALUE = 0x68

GYRO_FS = {250: 0, 500: 1, 1000: 2, 2000: 3}
ACCEL_FS = {2: 0, 4: 1, 8: 2, 16: 3}
DLPF = {260: 0, 184: 1, 94: 2, 44: 3, 21: 4, 10: 5, 5: 6}


class ImuError(RuntimeError):
    pass


def _s16(hi: int, lo: int) -> int:
    v = (hi << 8) | lo
    return v - 0x10000 if v & 0x8000 else v


class Mpu6050(DeviceRuntime[I2cBus]):
    name = "imu"
    hints = CheckHints(
        "check the MPU-6050's wiring (SDA, SCL, 3V3, GND) and its AD0 pin (0x68 or 0x69)", "i2c"
    )
    open_errors = (OSError, ImuError)
    stat_keys = ("reinits",)

    def __init__(
        self,
        bus: int = 1,
        address: int = 0x68,
        *,
        rate_hz: float = 200.0,
        gyro_range_dps: int = 500,
        accel_range_g: int = 4,
        dlpf_hz: int = 94,
        calibrate_s: float = 0.0,
        bus_factory: BusFactory = open_bus,
        now_ns: Callable[[], int] = time.monotonic_ns,
        start: bool = True,
        lost_after_errors: int = 3,
        reconnect_s: float = 0.5,
        stale_s: float = 1.0,
    ) -> None:
        super().__init__(
            f"i2c-{bus} 0x{address:02x}", now_ns=now_ns, reconnect_s=reconnect_s, stale_s=stale_s
        )
        self.bus_number = bus
        self.address = address
        self.sample_hz = rate_hz
        self.gyro_range_dps = gyro_range_dps
        self.accel_range_g = accel_range_g
        self.dlpf_hz = dlpf_hz
        self.calibrate_s = calibrate_s
        self._factory = bus_factory
        self._lost_after = lost_after_errors
        self.gyro_scale = math.radians(1.0) * gyro_range_dps / 32768.0  # rad/s per LSB
        self.accel_scale = GRAVITY * accel_range_g / 32768.0  # m/s^2 per LSB
        self.gyro_bias = np.zeros(3)
        self._bus: I2cBus | None = None
        self._calibrated = calibrate_s <= 0
        self._calibrating = False
        self._consecutive_errors = 0
        self._problem = ""
        self._t: list[int] = []
        self._rows: list[list[float]] = []
        if start:
            self.start()

    @classmethod
    def from_config(cls, cfg: ImuConfig, ctx: BuildContext | None = None, **kw: Any) -> Mpu6050:
        if ctx is not None:
            kw.setdefault("now_ns", ctx.clock.now_ns)
        return cls(
            cfg.bus,
            cfg.address,
            rate_hz=cfg.rate_hz,
            gyro_range_dps=cfg.gyro_range_dps,
            accel_range_g=cfg.accel_range_g,
            dlpf_hz=cfg.dlpf_hz,
            calibrate_s=cfg.calibrate_s,
            **kw,
        )

    # -- chip access ---------------------------------------------------------------------------

    def open(self) -> I2cBus:
        """Open the bus, check WHO_AM_I, wake the chip and configure it (raises on failure)."""
        self._close_bus()
        bus = self._factory(self.bus_number)
        self._bus = bus
        try:
            who = bus.read_byte_data(self.address, WHO_AM_I)
            if who & 0x7E != WHO_AM_I_VALUE & 0x7E:
                raise ImuError(
                    f"the chip at 0x{self.address:02x} on i2c-{self.bus_number} answers "
                    f"WHO_AM_I 0x{who:02x}, not an MPU-6050 (0x68)"
                )
            a = self.address
            bus.write_byte_data(a, PWR_MGMT_1, 0x01)  # awake, clock from the X gyro's PLL
            bus.write_byte_data(a, SMPLRT_DIV, max(0, round(1000.0 / self.sample_hz) - 1))
            bus.write_byte_data(a, CONFIG, DLPF[self.dlpf_hz])
            bus.write_byte_data(a, GYRO_CONFIG, GYRO_FS[self.gyro_range_dps] << 3)
            bus.write_byte_data(a, ACCEL_CONFIG, ACCEL_FS[self.accel_range_g] << 3)
        except BaseException:
            self._close_bus()
            raise
        return bus

    def sample(self) -> tuple[int, np.ndarray, np.ndarray]:
        """One 14-byte burst: (host time of the read, gyro rad/s minus bias, accel m/s^2)."""
        assert self._bus is not None
        t0 = self.now_ns()
        b = self._bus.read_i2c_block_data(self.address, ACCEL_XOUT_H, 14)
        t1 = self.now_ns()
        raw = [_s16(b[i], b[i + 1]) for i in range(0, 14, 2)]
        accel = np.array(raw[0:3], dtype=np.float64) * self.accel_scale
        gyro = np.array(raw[4:7], dtype=np.float64) * self.gyro_scale - self.gyro_bias
        return (t0 + t1) // 2, gyro, accel

    def calibrate(self, n: int, max_spread: float = 0.05) -> np.ndarray:
        """Standstill gyro bias: the mean of n samples; refuses if the robot was moving.

        ``max_spread`` (rad/s) bounds the standard deviation of each axis: a
        robot that was turned during calibration would bake its motion into
        every later reading.
        """
        self.gyro_bias = np.zeros(3)
        # paced at the sample rate: read back to back, n reads would span a fraction of
        # the intended time (400 reads take 0.2 s on a 400 kHz bus) and repeat samples
        period_ns = round(1e9 / self.sample_hz)
        next_t = self.now_ns()
        rows = []
        for _ in range(n):
            rows.append(self.sample()[1])
            next_t += period_ns
            if self.sleep_until(next_t):
                raise ImuError("closed during the gyro calibration")
        g = np.array(rows)
        spread = g.std(axis=0)
        if np.any(spread > max_spread):
            raise ImuError(
                f"not at standstill during gyro calibration (spread {spread.max():.3f} rad/s)"
            )
        self.gyro_bias = g.mean(axis=0)
        return self.gyro_bias

    # -- the Imu interface --------------------------------------------------------------------

    def read(self) -> ImuBatch:
        with self._lock:
            t, rows = self._t, self._rows
            self._t, self._rows = [], []
        a = np.array(rows, dtype=np.float64).reshape(len(rows), 6)
        return ImuBatch(t_ns=np.array(t, dtype=np.int64), gyro=a[:, :3], accel=a[:, 3:])

    def connected_health(self, now_ns: int) -> Health | None:
        with self._lock:
            if self._consecutive_errors:
                return Health("degraded", self._problem)
            if self._calibrating:
                return Health()  # no samples while it measures the bias: not a stale stream
        return None

    # -- the runtime's hooks ------------------------------------------------------------------

    def describe(self, e: BaseException) -> str:
        if isinstance(e, ImuError):
            return str(e)
        return describe_error(e, self.bus_number, self.address, "MPU-6050")

    def on_connect(self, handle: I2cBus) -> None:
        with self._lock:
            self._consecutive_errors = 0
            self.stats.extra["reinits"] += 1

    def serve(self, handle: I2cBus) -> str:
        self._calibrate_once()
        period_ns = round(1e9 / self.sample_hz)
        next_t = self.now_ns()
        while not self.stopping:
            try:
                t, g, a = self.sample()
            except OSError as e:
                with self._lock:
                    self.stats.errors += 1
                    self._consecutive_errors += 1
                    self._problem = self.describe(e)
                    if self._consecutive_errors >= self._lost_after:
                        raise  # a brown-out resets the chip asleep: reopen and configure it
            else:
                with self._lock:
                    self._t.append(t)
                    self._rows.append([*g.tolist(), *a.tolist()])
                    self.stats.samples += 1
                    self._consecutive_errors = 0
                    self.received(t)
            next_t += period_ns
            if next_t <= self.now_ns():
                next_t = self.now_ns()  # fell behind: do not burst to catch up
            elif self.sleep_until(next_t):
                break
        return "closed"

    def _calibrate_once(self) -> None:
        """The standstill bias, once per driver (a reconnect keeps it); retried while moving."""
        while not self._calibrated and not self.stopping:
            with self._lock:
                self._calibrating = True
            try:
                self.calibrate(max(10, round(self.calibrate_s * self.sample_hz)))
                self._calibrated = True
            except ImuError as e:  # moved during calibration: try again
                with self._lock:
                    self._problem = str(e)
                    self._consecutive_errors = 1
            finally:
                with self._lock:
                    self._calibrating = False

    def release(self, handle: I2cBus) -> None:
        self._close_bus()

    def _close_bus(self) -> None:
        if self._bus is not None:
            with contextlib.suppress(OSError):
                self._bus.close()
            self._bus = None
