"""What the I2C drivers need from smbus2, so a register-level fake can stand in for tests."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol


class I2cBus(Protocol):
    def read_byte_data(self, i2c_addr: int, register: int) -> int: ...

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None: ...

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]: ...

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: list[int]) -> None: ...

    def close(self) -> None: ...


BusFactory = Callable[[int], I2cBus]


def open_smbus(bus: int) -> I2cBus:
    import smbus2

    b: I2cBus = smbus2.SMBus(bus)
    return b


def describe_error(e: BaseException, bus: int, address: int, chip: str) -> str:
    """One line for health: the likely cause, not the errno."""
    if isinstance(e, FileNotFoundError):
        return f"no I2C bus {bus} (/dev/i2c-{bus})"
    if isinstance(e, PermissionError):
        return f"permission denied on /dev/i2c-{bus}"
    return f"no {chip} at 0x{address:02x} on i2c-{bus} ({e})"
