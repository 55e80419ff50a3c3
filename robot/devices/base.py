"""One small typed interface per device kind.

In the spirit of python-can's ``BusABC``: the sampler, the arbiter and the
daemon talk only to these Protocols; simulated devices (``robot.devices.sim``)
and real drivers implement them side by side, and only the backend table
(``robot.devices.backends``, used by ``robot.rig`` and ``robotd check``)
says which class serves which config. ``Inspectable`` is what ``robotd
check`` reads of a real device; ``Probe`` is the interface of a kind beyond
the five.

Every sample carries its capture time on the monotonic clock, in nanoseconds.
Streams (encoders, IMU, LiDAR) are read by draining: ``read()`` returns what
was captured since the previous call, oldest first.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

HealthState = Literal["ok", "degraded", "lost"]


@dataclass(frozen=True)
class Health:
    state: HealthState = "ok"
    reason: str = ""

    def __str__(self) -> str:
        return self.state if not self.reason else f"{self.state}: {self.reason}"


@dataclass(frozen=True)
class EncoderBatch:
    """Samples of all encoder channels: t_ns (n,), counts (n, channels)."""

    t_ns: npt.NDArray[np.int64]
    counts: npt.NDArray[np.int64]


@dataclass(frozen=True)
class ImuBatch:
    """t_ns (n,), gyro (n, 3) rad/s, accel (n, 3) m/s^2, robot frame (x forward, z up)."""

    t_ns: npt.NDArray[np.int64]
    gyro: npt.NDArray[np.float64]
    accel: npt.NDArray[np.float64]


@dataclass(frozen=True)
class Frame:
    t_ns: int  # capture time (middle of the exposure)
    seq: int
    width: int
    height: int
    jpeg: bytes


@dataclass(frozen=True)
class Scan:
    """One LiDAR revolution; beam i measured at t_start + i/(n-1) (t_end - t_start)."""

    t_start_ns: int
    t_end_ns: int
    angles: npt.NDArray[np.float64]  # rad, counter-clockwise from robot x
    ranges: npt.NDArray[np.float64]  # m, 0 = no return


@dataclass
class DeviceStats:
    samples: int = 0
    errors: int = 0
    extra: dict[str, int] = field(default_factory=dict)


class Device(Protocol):
    name: str

    def health(self) -> Health: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class CheckHints:
    """What ``robotd check`` suggests for a device that is absent, denied or silent."""

    absent: str = "is it plugged in?"
    group: str = ""  # the group that grants access to its port, bus or node
    silent: str = ""  # open but sending nothing


@runtime_checkable
class Inspectable(Protocol):
    """What ``robotd check`` reads of a real device, beside ``Device``."""

    where: str  # its port or address, for tables and messages
    stats: DeviceStats
    hints: CheckHints

    @property
    def found(self) -> bool:
        """Whether it has ever been opened."""
        ...

    def rate_hz(self) -> float:
        """What it delivers a second now (0 for a device that delivers nothing)."""
        ...


@runtime_checkable
class Drainable(Protocol):
    """A stream: ``read()`` returns what was captured since the previous call."""

    def read(self) -> object: ...


class Encoders(Device, Protocol):
    channels: tuple[str, ...]

    def read(self) -> EncoderBatch: ...


class Imu(Device, Protocol):
    def read(self) -> ImuBatch: ...


class Camera(Device, Protocol):
    period_ns: int

    def latest(self) -> Frame | None:
        """The newest frame captured so far; None before the first and while the camera is
        lost (a frame's ``seq`` only ever rises, so a repeated one is not a new frame)."""
        ...


class Lidar(Device, Protocol):
    def read(self) -> list[Scan]:
        """Whole revolutions completed since the previous call."""
        ...


@dataclass(frozen=True)
class SampleBatch:
    """Readings of a device kind of its own: t_ns (n,), values (n, len(fields))."""

    t_ns: npt.NDArray[np.int64]
    values: npt.NDArray[np.float64]


class Probe(Device, Protocol):
    """A device kind beyond the five (added by one file and one line of the backend table):
    fixed-width readings, drained like the other streams, kept raw in each record."""

    fields: tuple[str, ...]

    def read(self) -> SampleBatch: ...


class Motors(Device, Protocol):
    def set_tracks(self, left: float, right: float) -> None:
        """Track speed set-points in m/s (positive: forward)."""
        ...

    def neutral(self) -> None:
        """Stop driving now (every exit path calls this)."""
        ...
