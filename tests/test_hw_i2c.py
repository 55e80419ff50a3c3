"""MPU-6050 and PCA9685 drivers against register-level fake I2C buses."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
import pytest

from robot.devices import mpu6050 as M
from robot.devices import pca9685 as C


class FakeBus:
    """A register file per chip address, with smbus2's method names; records every write."""

    def __init__(self, chips: dict[int, dict[int, int]]) -> None:
        self.chips = chips
        self.writes: list[tuple[int, int, list[int]]] = []
        self.fail = False  # the chip stops answering (a loose wire)
        self.closed = False

    def _chip(self, addr: int) -> dict[int, int]:
        if self.fail or addr not in self.chips:
            raise OSError(121, "Remote I/O error")
        return self.chips[addr]

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        return self._chip(i2c_addr).get(register, 0)

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        self._chip(i2c_addr)[register] = value
        self.writes.append((i2c_addr, register, [value]))

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        regs = self._chip(i2c_addr)
        return [regs.get(register + i, 0) for i in range(length)]

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: list[int]) -> None:
        regs = self._chip(i2c_addr)
        for i, v in enumerate(data):
            regs[register + i] = v
        self.writes.append((i2c_addr, register, list(data)))

    def close(self) -> None:
        self.closed = True


def factory(bus: FakeBus) -> Callable[[int], FakeBus]:
    def open_bus(n: int) -> FakeBus:
        bus.closed = False
        return bus

    return open_bus


def wait_for(pred: Callable[[], bool], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


# -- MPU-6050 -----------------------------------------------------------------------------------


def mpu_regs(accel: tuple[int, int, int], gyro: tuple[int, int, int]) -> dict[int, int]:
    regs = {M.WHO_AM_I: 0x68, M.PWR_MGMT_1: 0x40}  # powers up asleep
    for i, v in enumerate([*accel, 0, *gyro]):
        regs[M.ACCEL_XOUT_H + 2 * i] = (v >> 8) & 0xFF
        regs[M.ACCEL_XOUT_H + 2 * i + 1] = v & 0xFF
    return regs


def test_mpu6050_configures_and_scales_to_si() -> None:
    bus = FakeBus({0x68: mpu_regs((0, 0, 8192), (655, -655, 0))})
    imu = M.Mpu6050(
        rate_hz=200, gyro_range_dps=500, accel_range_g=4, dlpf_hz=44,
        bus_factory=factory(bus), start=False,
    )  # fmt: skip
    imu.open()
    w = {reg: v[0] for a, reg, v in bus.writes}
    assert w[M.PWR_MGMT_1] == 0x01  # awake
    assert w[M.SMPLRT_DIV] == 4  # 1 kHz / 5 = 200 Hz
    assert w[M.CONFIG] == 3  # DLPF 44 Hz
    assert w[M.GYRO_CONFIG] == 1 << 3  # +-500 dps
    assert w[M.ACCEL_CONFIG] == 1 << 3  # +-4 g
    _, g, a = imu.sample()
    assert a[2] == pytest.approx(M.GRAVITY * 8192 / 8192, rel=1e-6)  # 8192 LSB/g at +-4 g
    assert g[0] == pytest.approx(math.radians(10.0), rel=1e-3)  # 65.5 LSB/dps
    assert g[1] == pytest.approx(-math.radians(10.0), rel=1e-3)


def test_mpu6050_rejects_a_wrong_chip() -> None:
    regs = mpu_regs((0, 0, 0), (0, 0, 0))
    regs[M.WHO_AM_I] = 0x70
    imu = M.Mpu6050(bus_factory=factory(FakeBus({0x68: regs})), start=False)
    with pytest.raises(M.ImuError, match="WHO_AM_I 0x70"):
        imu.open()


def test_mpu6050_gyro_bias_calibration_and_refusal_when_moving() -> None:
    regs = mpu_regs((0, 0, 8192), (131, 0, -262))
    bus = FakeBus({0x68: regs})
    imu = M.Mpu6050(gyro_range_dps=500, bus_factory=factory(bus), start=False)
    imu.open()
    bias = imu.calibrate(50)
    assert bias[0] == pytest.approx(math.radians(131 / 65.5), rel=1e-3)
    assert np.allclose(imu.sample()[1], 0.0)
    moving = iter(range(10**6))

    def read_moving(addr: int, reg: int, n: int) -> list[int]:
        v = (next(moving) % 2) * 3000  # swinging by 46 dps
        regs[M.ACCEL_XOUT_H + 8], regs[M.ACCEL_XOUT_H + 9] = v >> 8, v & 0xFF
        return FakeBus.read_i2c_block_data(bus, addr, reg, n)

    bus.read_i2c_block_data = read_moving  # type: ignore[method-assign,assignment]
    with pytest.raises(M.ImuError, match="standstill"):
        imu.calibrate(50)


def test_mpu6050_streams_in_a_thread_and_recovers_from_i2c_errors() -> None:
    bus = FakeBus({0x68: mpu_regs((0, 0, 8192), (0, 0, 0))})
    imu = M.Mpu6050(rate_hz=200, bus_factory=factory(bus))
    try:
        assert wait_for(lambda: imu.stats.samples >= 20)
        assert imu.health().state == "ok"
        b = imu.read()
        assert len(b.t_ns) >= 20 and np.all(np.diff(b.t_ns) > 0)
        assert np.allclose(b.accel[:, 2], M.GRAVITY)
        bus.fail = True
        assert wait_for(lambda: imu.health().state == "lost")
        assert "no MPU-6050 at 0x68 on i2c-1" in imu.health().reason
        imu.read()
        n = imu.stats.samples
        assert imu.read().t_ns.size <= 1  # nothing new while lost
        # the chip comes back reset (asleep): the driver configures it again
        bus.chips[0x68][M.PWR_MGMT_1] = 0x40
        bus.fail = False
        assert wait_for(lambda: imu.stats.samples > n + 10)
        assert imu.health().state == "ok"
        assert bus.chips[0x68][M.PWR_MGMT_1] == 0x01
        assert imu.stats.extra["reinits"] >= 2
    finally:
        imu.close()


def test_mpu6050_absent_bus_is_lost_not_a_crash() -> None:
    def no_bus(n: int) -> FakeBus:
        raise FileNotFoundError(2, "No such file or directory")

    imu = M.Mpu6050(bus=7, bus_factory=no_bus)
    try:
        assert wait_for(lambda: "no I2C bus 7" in imu.health().reason)
        assert imu.health().state == "lost"
    finally:
        imu.close()


# -- PCA9685 ------------------------------------------------------------------------------------


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def pulse_of(bus: FakeBus, channel: int, period_us: float) -> float:
    regs = bus.chips[0x40]
    base = C.LED0_ON_L + 4 * channel
    off = regs[base + 2] | (regs[base + 3] << 8)
    assert regs[base] == 0 and regs[base + 1] == 0
    return off * period_us / 4096


def test_pca9685_prescale_and_oscillator_calibration() -> None:
    assert C.prescale_for(25e6) == 121  # the data sheet's example: 25 MHz, 50 Hz
    assert C.prescale_for(26.5e6) == 128
    # a scope shows 51.2 Hz at prescale 121: the oscillator runs fast
    osc = C.oscillator_from_measured_hz(51.2, 121)
    assert osc == pytest.approx(25.6e6, rel=1e-3)
    bus = FakeBus({0x40: {}})
    m = C.Pca9685Motors(oscillator_hz=osc, arm_s=0, bus_factory=factory(bus))
    assert m.prescale == 124
    assert 1e6 / m.period_us == pytest.approx(50.0, abs=0.3)


def test_pca9685_init_sequence_arming_and_pulses() -> None:
    bus = FakeBus({0x40: {C.MODE1: 0x11}})
    clock = FakeClock()
    m = C.Pca9685Motors(
        left=C.Channel(0, trim_us=10.0),
        right=C.Channel(3, reversed=True),
        max_track_speed=0.8,
        arm_s=2.0,
        bus_factory=factory(bus),
        monotonic=clock,
    )
    byte_writes = [(r, v[0]) for _, r, v in bus.writes if len(v) == 1]
    assert byte_writes[:2] == [(C.MODE1, 0x30), (C.PRE_SCALE, 121)]  # asleep, then prescale
    assert (C.MODE2, 0x04) in byte_writes
    assert byte_writes[-1] == (C.MODE1, 0xA0)  # restart, auto-increment
    period = m.period_us
    assert pulse_of(bus, 0, period) == pytest.approx(1510, abs=3)  # neutral + trim at once
    assert pulse_of(bus, 3, period) == pytest.approx(1500, abs=3)
    # while arming every set-point is held at neutral
    m.set_tracks(0.8, 0.8)
    assert m.health().state == "degraded"
    assert pulse_of(bus, 0, period) == pytest.approx(1510, abs=3)
    clock.t += 2.0
    m.set_tracks(0.4, 0.8)
    assert m.health().state == "ok"
    assert pulse_of(bus, 0, period) == pytest.approx(1760, abs=3)  # half forward + trim
    assert pulse_of(bus, 3, period) == pytest.approx(1000, abs=3)  # full, reversed
    m.set_tracks(5.0, -5.0)  # clamped to the 1000-2000 us range
    assert pulse_of(bus, 0, period) == pytest.approx(2000, abs=3)
    assert pulse_of(bus, 3, period) == pytest.approx(2000, abs=3)
    m.close()
    assert pulse_of(bus, 0, period) == pytest.approx(1510, abs=3)
    assert pulse_of(bus, 3, period) == pytest.approx(1500, abs=3)
    assert bus.closed


def test_pca9685_neutral_on_exception_exit_path() -> None:
    bus = FakeBus({0x40: {}})
    m = C.Pca9685Motors(arm_s=0, bus_factory=factory(bus))
    with pytest.raises(RuntimeError):
        try:
            m.set_tracks(0.8, 0.8)
            assert pulse_of(bus, 0, m.period_us) == pytest.approx(2000, abs=3)
            raise RuntimeError("the daemon crashed")
        finally:
            m.close()  # what Rig.close does on every exit path
    assert pulse_of(bus, 0, m.period_us) == pytest.approx(1500, abs=3)
    m._atexit()  # and the interpreter's exit hook is harmless afterwards


def test_pca9685_lost_and_reinitialised_after_i2c_errors() -> None:
    bus = FakeBus({0x40: {}})
    clock = FakeClock()
    m = C.Pca9685Motors(arm_s=0, bus_factory=factory(bus), monotonic=clock)
    bus.fail = True
    m.set_tracks(0.4, 0.4)
    assert m.health().state == "lost" and "no PCA9685 at 0x40" in m.health().reason
    bus.fail = False
    bus.chips[0x40].clear()  # it came back reset
    clock.t += 1.5
    m.set_tracks(0.0, 0.0)
    assert m.health().state == "ok"
    assert bus.chips[0x40][C.PRE_SCALE] == 121
    m.close()
