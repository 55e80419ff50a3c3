"""The daemon's state as a ``shared.protocol.Telemetry`` message."""

from __future__ import annotations

import shutil
from typing import TYPE_CHECKING

import msgspec

from shared.protocol import (
    PROTOCOL_VERSION,
    DriveTelemetry,
    SensorTelemetry,
    SessionTelemetry,
    Telemetry,
)

if TYPE_CHECKING:
    from robot.daemon import Daemon

LOW_DISK_MB = 500.0


def drive_telemetry(daemon: Daemon) -> DriveTelemetry:
    s = daemon.arbiter.state()
    now = daemon.clock.now_ns()
    age = (now - daemon.last_command_ns) / 1e9 if daemon.last_command_ns is not None else None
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


def session_telemetry(daemon: Daemon) -> SessionTelemetry:
    rec = daemon.recorder
    if rec is None or not daemon.recording:
        return SessionTelemetry(state="idle", last_error=daemon.last_error)
    m = rec.manifest
    return SessionTelemetry(
        state="recording",
        id=m.id,
        label=m.label,
        records=daemon.stats.records,
        late_ticks=daemon.stats.late_ticks,
        duration_s=(daemon.clock.now_ns() - m.start_ns) / 1e9,
        last_error=daemon.last_error,
    )


def build_telemetry(daemon: Daemon, seq: int) -> Telemetry:
    sensors = {
        dev.name: SensorTelemetry(health=str(dev.health()), rate_hz=daemon.rates.get(dev.name, 0.0))
        for dev in daemon.sampler.devices
    }
    drive = drive_telemetry(daemon)
    free = shutil.disk_usage(daemon.sessions_dir).free / 1e6
    warnings = []
    if drive.estop:
        warnings.append("e-stop latched: release it to drive")
    if drive.deadman:
        warnings.append("deadman stopped the robot (no drive command for too long)")
    if free < LOW_DISK_MB:
        warnings.append(f"disk low: {free:.0f} MB free")
    for name, s in sensors.items():
        if s.health != "ok":
            warnings.append(f"{name}: {s.health}")
    pose = None
    if daemon.live_pose is not None:
        pose = daemon.live_pose.latest
        if pose is not None:  # the driver must see how stale the pose is, not just where
            pose = msgspec.structs.replace(pose, age_s=(daemon.clock.now_ns() - pose.t_ns) / 1e9)
        warnings.extend(daemon.live_pose.warnings())
    session = session_telemetry(daemon)
    if daemon.durability_error:
        warnings.append(f"durability step failing (retrying): {daemon.durability_error}")
    if session.last_error:
        warnings.append(f"recording stopped: {session.last_error}")
    return Telemetry(
        v=PROTOCOL_VERSION,
        seq=seq,
        t_ns=daemon.clock.now_ns(),
        session=session,
        drive=drive,
        sensors=sensors,
        disk_free_mb=free,
        pose=pose,
        warnings=warnings,
    )
