"""Every real driver on the one device runtime, against its emulator: vanish and return,
reboot, close during open; and the runtime's back-off on the injected clock."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import serial

from robot.devices.camera_emulator import CameraEmulator
from robot.devices.encoder_board.driver import EncoderBoard
from robot.devices.encoder_board.emulator import BoardEmulator
from robot.devices.mpu6050 import Mpu6050
from robot.devices.rplidar.driver import Rplidar
from robot.devices.rplidar.emulator import RplidarEmulator
from robot.devices.runtime import DeviceRuntime
from robot.devices.v4l2 import V4l2Camera
from tests import i2c_emulator as E
from tests.conftest import wait_for


class Gate:
    """An opener that waits to be let through: a port or bus that takes its time to open (a USB
    adapter still enumerating), so that ``close`` lands while the runtime is in ``open``."""

    def __init__(self, opener: Callable[..., Any]) -> None:
        self.opener = opener
        self.entered = threading.Event()
        self.go = threading.Event()
        self.handles: list[Any] = []

    def __call__(self, *args: Any, **kw: Any) -> Any:
        self.entered.set()
        assert self.go.wait(20)
        h = self.opener(*args, **kw)
        self.handles.append(h)
        return h


def close_during_open(dev: DeviceRuntime[Any], gate: Gate) -> None:
    """close() while the thread is inside open(): once the open returns, the handle is given
    back unused, the thread ends, and no connection is ever counted."""
    assert gate.entered.wait(10)
    closer = threading.Thread(target=dev.close)
    closer.start()
    time.sleep(0.1)
    assert closer.is_alive()  # close waits for the open in progress, not past it
    gate.go.set()
    closer.join(10)
    assert not closer.is_alive() and not dev._thread.is_alive()
    assert len(gate.handles) == 1
    assert dev.stats.extra["connects"] == 0 and not dev.found
    assert dev.health().state == "lost"
    dev.close()  # idempotent


def lost_as_vanished(dev: DeviceRuntime[Any], word: str = "vanished") -> None:
    assert wait_for(lambda: dev.health().state == "lost")
    h = dev.health()
    assert word in h.reason and dev.where in h.reason, h


# -- the encoder board ------------------------------------------------------------------------


@pytest.fixture
def board_emu(tmp_path: Path) -> Iterator[BoardEmulator]:
    e = BoardEmulator(tmp_path / "ttyENC")
    yield e
    e.close()


def test_encoder_board_vanishes_returns_and_reboots(board_emu: BoardEmulator) -> None:
    emu = board_emu
    dev = EncoderBoard(emu.path, reconnect_s=0.05, stale_s=60.0)
    counts: list[int] = []

    def until(n: int) -> bool:
        return wait_for(lambda: counts.extend(dev.read().counts[:, 0].tolist()) or len(counts) >= n)

    try:
        assert wait_for(lambda: dev.stats.extra["connects"] == 1)
        emu.write(
            b"\x00" + emu.hello_frame() + b"".join(emu.sample_frame((i,) * 4) for i in range(10))
        )
        assert until(10)
        emu.vanish()
        lost_as_vanished(dev)
        assert dev.read().t_ns.size == 0
        emu.reappear()
        assert wait_for(lambda: dev.stats.extra["connects"] == 2)
        emu.write(b"\x00" + b"".join(emu.sample_frame((i,) * 4) for i in range(10, 15)))
        assert until(15)
        # a reboot: sequence and clock from zero, counts from zero; the stream stays continuous
        emu.seq = 0
        emu.offset_us = -emu.board_us() + 1000
        emu.write(emu.hello_frame() + b"".join(emu.sample_frame((i,) * 4) for i in (1, 2)))
        assert until(17)
        assert counts == list(range(17)) and dev.stats.extra["reboots"] == 1
    finally:
        dev.close()


def test_encoder_board_closed_during_open(board_emu: BoardEmulator) -> None:
    gate = Gate(serial.Serial)
    close_during_open(EncoderBoard(board_emu.path, serial_factory=gate), gate)
    assert not gate.handles[0].is_open


# -- the RPLIDAR ------------------------------------------------------------------------------


@pytest.fixture
def lidar_emu(tmp_path: Path) -> Iterator[RplidarEmulator]:
    e = RplidarEmulator(tmp_path / "ttyLIDAR").start()
    yield e
    e.close()


def lidar(emu: RplidarEmulator, **kw: Any) -> Rplidar:
    opts: dict[str, Any] = dict(
        rate_hz=emu.rate_hz, spinup_s=0.0, reconnect_s=0.05, retry_s=0.1, restart_s=0.3
    )
    return Rplidar(emu.path, **{**opts, **kw})


def test_rplidar_vanishes_returns_and_reboots(lidar_emu: RplidarEmulator) -> None:
    dev = lidar(lidar_emu)
    scans: list[Any] = []

    def until(n: int) -> bool:
        return wait_for(lambda: scans.extend(dev.read()) or len(scans) >= n)

    try:
        assert until(2)
        lidar_emu.vanish()
        lost_as_vanished(dev)
        lidar_emu.reappear()
        assert wait_for(lambda: dev.stats.extra["connects"] == 2)
        n = len(scans)
        assert until(n + 2)
        lidar_emu.reboot()  # a brown-out: idle again on the same port; the scan is restarted
        assert wait_for(lambda: dev.stats.extra["scan_restarts"] == 1)
        n = len(scans)
        assert until(n + 2)
        assert dev.stats.extra["connects"] == 2 and dev.stats.extra["scan_starts"] == 3
        assert all(b.t_start_ns > a.t_end_ns for a, b in itertools.pairwise(scans))
    finally:
        dev.close()


def test_rplidar_closed_during_open(lidar_emu: RplidarEmulator) -> None:
    gate = Gate(serial.Serial)
    close_during_open(lidar(lidar_emu, serial_factory=gate), gate)
    assert not gate.handles[0].is_open
    assert not lidar_emu.scanning  # the unit was never started


# -- the camera -------------------------------------------------------------------------------


def test_camera_vanishes_returns_and_reboots() -> None:
    with CameraEmulator(width=320, height=240, latency_ms=20.0) as emu:
        cam = V4l2Camera(
            emu.url, width=320, height=240, latency_ms=20.0, reconnect_s=0.05,
            stale_s=0.3, read_timeout_s=0.6,
        )  # fmt: skip
        try:
            assert wait_for(lambda: cam.latest() is not None)
            before = cam.latest()
            assert before is not None
            emu.vanish()
            lost_as_vanished(cam, "disconnected")
            assert cam.latest() is None
            emu.reappear()
            assert wait_for(lambda: cam.stats.extra["connects"] == 2)
            assert wait_for(lambda: (f := cam.latest()) is not None and f.seq > before.seq)
            # the camera hangs and restarts: silent on an open stream, given up, reopened
            emu.stall()
            assert wait_for(lambda: cam.stats.extra["disconnects"] == 2)
            emu.resume()
            assert wait_for(lambda: cam.stats.extra["connects"] == 3)
            mid = cam.latest()
            assert wait_for(lambda: (f := cam.latest()) is not None and f is not mid)
        finally:
            cam.close()


def test_camera_closed_during_open() -> None:
    """A stalled stream: FFmpeg's open blocks waiting for the first frame when close comes."""
    with CameraEmulator(width=320, height=240) as emu:
        emu.stall()
        cam = V4l2Camera(emu.url, width=320, height=240, open_timeout_s=1.0, read_timeout_s=0.5)
        time.sleep(0.3)  # inside open: the TCP probe passed, OpenCV is waiting
        t0 = time.monotonic()
        cam.close()
        assert not cam._thread.is_alive() and time.monotonic() - t0 < 3.5
        assert cam.stats.extra["connects"] == 0 and cam.latest() is None
        cam.close()


# -- the MPU-6050 -----------------------------------------------------------------------------


def mpu_bus() -> tuple[E.Mpu6050Chip, E.I2cAdapter, E.EmulatedI2c]:
    chip = E.Mpu6050Chip()
    adapter = E.I2cAdapter(1, (chip,))
    return chip, adapter, E.EmulatedI2c(adapter)


def test_mpu6050_vanishes_returns_and_reboots() -> None:
    chip, adapter, machine = mpu_bus()
    imu = Mpu6050(rate_hz=200, gyro_range_dps=1000, bus_factory=machine, reconnect_s=0.05)
    try:
        assert wait_for(lambda: imu.stats.samples >= 10)
        adapter.fail = True  # a loose wire
        lost_as_vanished(imu)
        imu.read()
        assert imu.read().t_ns.size == 0
        adapter.fail = False
        assert wait_for(lambda: imu.health().state == "ok")
        assert imu.stats.extra["connects"] == 2 and chip.gyro_range_dps == 1000
        # a brown-out resets the chip asleep at +-250 deg/s: seen as errors, configured again
        adapter.fail = True
        chip.power_on_reset()
        lost_as_vanished(imu)
        adapter.fail = False
        assert wait_for(lambda: imu.stats.extra["connects"] == 3)
        assert wait_for(lambda: imu.health().state == "ok")
        assert not chip.asleep and chip.gyro_range_dps == 1000
        assert chip.violations == []
    finally:
        imu.close()
    assert all(h.closed for h in adapter.handles)


def test_mpu6050_closed_during_open() -> None:
    _, adapter, machine = mpu_bus()
    gate = Gate(machine)
    close_during_open(Mpu6050(bus_factory=gate), gate)
    assert all(h.closed for h in adapter.handles)


def test_retries_back_off_on_the_injected_clock() -> None:
    """A frozen clock freezes the retries; each failed open doubles the wait, up to a cap."""
    now = [10**12]
    opens: list[float] = []

    def absent(bus: int) -> E.EmulatedSMBus:
        opens.append(now[0])
        raise FileNotFoundError(2, f"No such file or directory: '/dev/i2c-{bus}'")

    imu = Mpu6050(bus=7, bus_factory=absent, now_ns=lambda: now[0], reconnect_s=0.5)
    try:
        assert wait_for(lambda: len(opens) == 1)
        for wait_s in (0.5, 1.0, 1.0):  # 0.5 s, doubled, capped at 1 s
            n = len(opens)
            now[0] += round(wait_s * 1e9) - 1
            time.sleep(0.2)
            assert len(opens) == n  # not yet on the injected clock, however long in real time
            now[0] += 1
            assert wait_for(lambda n=n: len(opens) == n + 1)
        assert "no I2C bus 7" in imu.health().reason
    finally:
        imu.close()
