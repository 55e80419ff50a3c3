"""The daemon's snapshot as a ``shared.protocol.Telemetry`` message."""

from __future__ import annotations

import msgspec

from robot.facade import DaemonSnapshot, DriveSnapshot
from shared.protocol import (
    PROTOCOL_VERSION,
    DriveTelemetry,
    SensorTelemetry,
    SessionTelemetry,
    Telemetry,
)

LOW_DISK_MB = 500.0


def drive_telemetry(d: DriveSnapshot) -> DriveTelemetry:
    s = d.state
    age = (d.t_ns - d.last_command_ns) / 1e9 if d.last_command_ns is not None else None
    return DriveTelemetry(
        cmd_linear=s.cmd_linear,
        cmd_angular=s.cmd_angular,
        linear=s.linear,
        angular=s.angular,
        left=s.left,
        right=s.right,
        estop=s.estop,
        deadman=s.deadman,
        motors_set_ns=s.t_ns,
        last_command_age_s=age,
    )


def session_telemetry(snap: DaemonSnapshot) -> SessionTelemetry:
    s = snap.session
    if s is None:
        return SessionTelemetry(state="idle", last_error=snap.last_error)
    return SessionTelemetry(
        state="recording",
        id=s.id,
        label=s.label,
        records=s.records,
        late_ticks=s.late_ticks,
        duration_s=(snap.t_ns - s.start_ns) / 1e9,
        last_error=snap.last_error,
    )


def _warnings(snap: DaemonSnapshot, drive: DriveTelemetry, session: SessionTelemetry) -> list[str]:
    warnings = []
    if drive.estop:
        warnings.append("e-stop latched: release it to drive")
    if drive.deadman:
        warnings.append("deadman stopped the robot (no drive command for too long)")
    if snap.disk_free_mb < LOW_DISK_MB:
        warnings.append(f"disk low: {snap.disk_free_mb:.0f} MB free")
    for name, s in snap.sensors.items():
        if s.health != "ok":
            warnings.append(f"{name}: {s.health}")
    warnings.extend(snap.pose_warnings)
    if snap.durability_error:
        warnings.append(f"durability step failing (retrying): {snap.durability_error}")
    if session.last_error:
        warnings.append(f"recording stopped: {session.last_error}")
    return warnings


def build_telemetry(snap: DaemonSnapshot, seq: int) -> Telemetry:
    drive = drive_telemetry(snap.drive)
    session = session_telemetry(snap)
    pose = snap.pose
    if pose is not None:  # the driver must see how stale the pose is, not just where
        pose = msgspec.structs.replace(pose, age_s=(snap.t_ns - pose.t_ns) / 1e9)
    return Telemetry(
        v=PROTOCOL_VERSION,
        seq=seq,
        t_ns=snap.t_ns,
        session=session,
        drive=drive,
        sensors={
            n: SensorTelemetry(health=s.health, rate_hz=s.rate_hz) for n, s in snap.sensors.items()
        },
        disk_free_mb=snap.disk_free_mb,
        pose=pose,
        warnings=_warnings(snap, drive, session),
    )
