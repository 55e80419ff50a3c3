"""What the control server and telemetry may see and ask of the daemon.

``DaemonControl`` is the daemon's outward face: a typed, immutable snapshot
of its state (``DaemonSnapshot``) and one method per thing an operator can
ask (drive, stop, e-stop, sessions, a preview, a scan). ``robot.server`` and
``robot.telemetry`` depend on this module only, never on ``robot.daemon``'s
fields, so the daemon may change inside without them (and without an import
cycle); a test can stand in for the daemon with any object of this shape.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from robot.config import Config
from robot.preview import Preview
from shared.protocol import PoseTelemetry
from shared.records import DriveState, LidarScan


@dataclass(frozen=True)
class DriveSnapshot:
    state: DriveState  # the arbiter's, as it set the motors last
    t_ns: int  # when the snapshot was taken (the daemon's monotonic clock)
    last_command_ns: int | None  # when the last accepted drive command arrived


@dataclass(frozen=True)
class SessionSnapshot:
    """The session being recorded."""

    id: str
    label: str
    start_ns: int
    records: int
    late_ticks: int


@dataclass(frozen=True)
class SensorSnapshot:
    health: str  # "ok", or "degraded: why", "lost: why"
    rate_hz: float  # achieved over the last second


@dataclass(frozen=True)
class DaemonSnapshot:
    t_ns: int
    drive: DriveSnapshot
    session: SessionSnapshot | None  # None while idle
    last_error: str  # why the last recording stopped on its own ("" if it did not)
    durability_error: str  # while set, records are written but not yet made durable
    sensors: dict[str, SensorSnapshot]
    disk_free_mb: float  # on the sessions' file system
    pose: PoseTelemetry | None = None  # the live pose, if the camera gives one
    pose_warnings: tuple[str, ...] = field(default=())


class DaemonControl(Protocol):
    @property
    def cfg(self) -> Config: ...

    @property
    def sessions_dir(self) -> Path: ...

    def snapshot(self) -> DaemonSnapshot: ...

    def drive_snapshot(self) -> DriveSnapshot: ...

    def recording_id(self) -> str | None:
        """The id of the session being recorded, if any."""
        ...

    def drive(self, linear: float, angular: float) -> DriveSnapshot:
        """Apply a drive command (raises EStopped / DeadmanStopped)."""
        ...

    def stop_drive(self) -> DriveSnapshot:
        """Ramp down to standstill (and start a new command sequence after a deadman)."""
        ...

    def latch_estop(self) -> DriveSnapshot: ...

    def release_estop(self) -> DriveSnapshot: ...

    def start_session(self, label: str) -> str: ...

    async def stop_session(self, reason: str = "requested") -> str | None: ...

    def preview(self, max_width: int) -> Preview | None:
        """The camera's newest frame, downscaled (blocking: call it off the loop)."""
        ...

    def latest_scan(self) -> LidarScan | None: ...

    def set_fault(self, why: str) -> None:
        """The daemon cannot do its job (the control link cannot be served)."""
        ...
