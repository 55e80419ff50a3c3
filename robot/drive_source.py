"""Where autonomous drive commands come from: a scripted pattern or the sim operator."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from robot.config import Config
from robot.rig import Rig
from shared.drive_patterns import PATTERNS, SegmentPlayer, load_script
from shared.errors import InputError

#: t_ns -> (linear, angular), or None when a script has ended.
DriveSource = Callable[[int], tuple[float, float] | None]

DRIVE_CHOICES = (*PATTERNS, "random")


def make_drive_source(
    cfg: Config, rig: Rig, start_ns: int, *, pattern: str | None, script: Path | None
) -> DriveSource | None:
    """Build the drive source; a built-in pattern moves the simulated robot to where it fits."""
    if script is not None:
        player = SegmentPlayer(load_script(script), loop=False)
        return lambda t: player.command((t - start_ns) / 1e9)
    if pattern is None:
        return None
    if pattern == "random":
        from robot.devices.sim.operator import RandomWalkOperator

        if rig.world is None:
            raise InputError("--drive random needs the simulated rig")
        op = RandomWalkOperator(
            rig.world,
            rig.survey.arena,
            seed=cfg.sim.seed,
            max_linear=cfg.drive.max_linear,
            max_angular=cfg.drive.max_angular,
        )
        return op.command
    segments, start_pose = PATTERNS[pattern]
    if rig.world is not None:
        rig.world.reset_pose(*start_pose)
    player = SegmentPlayer(segments, loop=True)
    return lambda t: player.command((t - start_ns) / 1e9)
