"""Offline simulation: a whole session on a virtual clock, as fast as the machine allows.

It runs the same rig, arbiter, sampler and recorder as the daemon; only the
clock differs. Drive commands are sent at ``COMMAND_HZ``, as the station sends them.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from robot.arbiter import DriveArbiter
from robot.clock import VirtualClock
from robot.config import Config
from robot.drive_source import DriveSource, make_drive_source
from robot.pipeline import Pipeline, build_pipeline
from robot.recorder import DiskFull
from robot.rig import build_rig
from shared.defaults import COMMAND_PERIOD_NS
from shared.records import Record
from shared.session import Manifest

if TYPE_CHECKING:
    from rich.progress import Progress

START_NS = 1_000_000_000


def simulate(
    cfg: Config,
    *,
    duration_s: float,
    out: Path,
    label: str = "simulated",
    pattern: str | None = "random",
    script: Path | None = None,
    camera: bool = True,
    progress: bool = True,
) -> Manifest:
    clock = VirtualClock(START_NS)
    rig = build_rig(cfg, clock, camera=camera)
    drive = make_drive_source(cfg, rig, START_NS, pattern=pattern, script=script)
    pipe = build_pipeline(cfg, rig, START_NS)
    period_ns = round(1e9 / cfg.session.rate_hz)
    recorder = pipe.new_recorder(out, label=label, start_ns=START_NS)
    n = round(duration_s * cfg.session.rate_hz)
    next_cmd = START_NS
    bar = _progress_bar(progress)
    try:
        with bar:
            task = bar.add_task("sim", total=n)
            for k in range(n):
                tick = START_NS + (k + 1) * period_ns  # the first frame needs one period
                next_cmd = _drive_until(tick, clock, pipe.arbiter, drive, next_cmd)
                clock.set(tick)
                try:
                    recorder.append(_record_at(pipe, k, tick))
                except DiskFull:
                    break  # the recorder has closed the session cleanly
                if k % 50 == 0:
                    bar.update(task, completed=k + 1)
            bar.update(task, completed=n)
        recorder.close("duration", clock.now_ns())  # no-op after a disk-full close
    finally:
        if not recorder.closed:
            recorder.close("error", clock.now_ns())
        rig.close()
    return recorder.manifest


class _Quiet:
    """No bar (``-q``), and no import of rich for it (1.5 % of a 600 s simulation's CPU)."""

    def __enter__(self) -> _Quiet:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def add_task(self, *_args: Any, **_kw: Any) -> Any:
        return 0

    def update(self, *_args: Any, **_kw: Any) -> None:
        return None


def _progress_bar(progress: bool) -> Progress | _Quiet:
    if not progress:
        return _Quiet()
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("simulating"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} records"),
        TimeRemainingColumn(),
    )


def _drive_until(
    tick: int, clock: VirtualClock, arbiter: DriveArbiter, drive: DriveSource | None, next_cmd: int
) -> int:
    """The control loop up to ``tick``: commands at COMMAND_HZ, the arbiter at its own rate.
    Returns when the next command is due."""
    while True:
        t = min(next_cmd, arbiter.next_deadline(clock.now_ns()))
        if t > tick:
            return next_cmd
        clock.set(t)
        if t == next_cmd:
            cmd = drive(t) if drive is not None else None
            if cmd is not None:
                arbiter.command(cmd[0], cmd[1], t)
            next_cmd += COMMAND_PERIOD_NS
        else:
            arbiter.update(t)


def _record_at(pipe: Pipeline, k: int, tick: int) -> Record:
    """Record ``k``, at ``tick`` (the virtual clock is there): never late, by construction."""
    camera = pipe.rig.camera
    pipe.sampler.poll()
    frame = camera.latest() if camera is not None else None
    t_rec = frame.t_ns if frame is not None else tick
    return pipe.sampler.build(
        seq=k, t_ns=t_rec, tick_ns=tick, wake_ns=tick, frame=frame, late=False
    )
