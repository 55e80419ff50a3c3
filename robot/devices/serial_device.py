"""A device on a serial port (the encoder board, the RPLIDAR): the runtime's open and release."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

import serial

from robot.devices.runtime import DeviceRuntime
from robot.devices.serial_errors import describe_serial_error

SerialFactory = Callable[..., Any]


class SerialDevice(DeviceRuntime[Any]):
    """Opens ``port`` at ``baudrate`` with a short read timeout, so ``serve`` sees a close soon."""

    open_errors = (serial.SerialException, OSError, ValueError)
    # pyserial raises TypeError from in_waiting on some closed-port races
    serve_errors = (serial.SerialException, OSError, TypeError)

    def __init__(
        self,
        port: str,
        baudrate: int,
        *,
        serial_factory: SerialFactory = serial.Serial,
        **runtime: Any,
    ) -> None:
        super().__init__(port, **runtime)
        self.port = port
        self.baudrate = baudrate
        self._serial_factory = serial_factory

    def open(self) -> Any:
        return self._serial_factory(self.port, self.baudrate, timeout=0.05)

    def release(self, handle: Any) -> None:
        with contextlib.suppress(Exception):
            handle.close()

    def describe(self, e: BaseException) -> str:
        return describe_serial_error(e)
