"""The recording pipeline built once for the daemon and the offline simulation alike.

A rig's devices feed one drive arbiter and one sampler; the sampler's records
go to a ``SessionRecorder`` created with the config's limits. ``robotd run``
and ``robotd simulate`` differ only in their clock and in who drives the
ticks, so both build their pipeline here and cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from robot.arbiter import DriveArbiter
from robot.config import Config, config_to_dict
from robot.recorder import RecorderLimits, SessionRecorder
from robot.rig import Rig
from robot.sampler import Sampler


def recorder_limits(cfg: Config) -> RecorderLimits:
    s = cfg.session
    return RecorderLimits(
        durable_interval_ns=round(s.durable_interval_s * 1e9),
        min_free_mb=s.min_free_mb,
        stop_free_mb=s.stop_free_mb,
    )


@dataclass(frozen=True)
class Pipeline:
    """Rig -> arbiter and sampler -> recorder, for one config."""

    cfg: Config
    rig: Rig
    arbiter: DriveArbiter
    sampler: Sampler

    def new_recorder(
        self, folder: Path, *, label: str, start_ns: int, auto_sync: bool = True
    ) -> SessionRecorder:
        """A new session in ``folder``; ground truth only while a simulated world is seen."""
        rig = self.rig
        simulated = rig.world is not None
        return SessionRecorder.create(
            folder,
            label=label,
            start_ns=start_ns,
            rate_hz=self.cfg.session.rate_hz,
            limits=recorder_limits(self.cfg),
            config=config_to_dict(self.cfg),
            survey=rig.survey.raw,
            simulated=simulated,
            truth=rig.truth if simulated else None,
            auto_sync=auto_sync,
        )


def build_pipeline(cfg: Config, rig: Rig, now_ns: int) -> Pipeline:
    arbiter = DriveArbiter(
        cfg.drive, rig.motors, now_ns, max_track_speed=cfg.devices.motors.max_track_speed
    )
    sampler = Sampler(
        encoders=rig.encoders,
        imu=rig.imu,
        camera=rig.camera,
        lidar=rig.lidar,
        drive_state=arbiter.state,
        extras=rig.extras,
    )
    return Pipeline(cfg, rig, arbiter, sampler)
