"""Scripted driving (``station drive --pattern NAME | --script FILE``), and what teleop shares.

A scripted run sends its segment's command at ``SEND_HZ`` for the segment's
duration, exactly as a person holding a key would, so the robot's deadman
still guards it: if this process dies, the commands stop and the robot stops
within 0.5 s. Every way out (the end, Ctrl-C, SIGTERM, an error) sends a stop
and closes the session the run opened.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from pathlib import Path
from types import FrameType
from typing import Any

from rich.console import Console
from rich.progress_bar import ProgressBar
from rich.table import Table

from shared.drive_patterns import Segment, SegmentPlayer, load_script, pattern
from shared.errors import InputError
from shared.protocol import DriveTelemetry, ErrorCode
from station.client import RobotClient, RobotError, RobotTimeout
from station.teleop_keys import SEND_HZ

#: --speed-scale bounds: beyond them a run is a typo, not an experiment.
MAX_SPEED_SCALE = 10.0
#: How long a final stop / session_stop may take on the way out.
CLEANUP_TIMEOUT_S = 1.0


class Terminated(Exception):
    """SIGTERM or SIGHUP arrived: unwind (stop the robot, restore the terminal), then exit."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"terminated by signal {signum}")
        self.signum = signum


class SignalGuard:
    """While armed: SIGTERM/SIGHUP raise ``Terminated``, SIGINT raises KeyboardInterrupt.

    By default SIGTERM and SIGHUP kill the process where it stands: no stop
    sent, and an interactive terminal left in raw mode. Raising instead runs
    every ``finally`` on the way out. Only the first signal raises, and none
    does once ``disarm()`` was called at the start of the clean-up, so a
    signal cannot cut short the very clean-up (the stop) that must happen;
    it is noted in ``signum`` instead, for the exit status.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)

    def __init__(self) -> None:
        self.armed = True
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def _handler(self, signum: int, _frame: FrameType | None) -> None:
        if self.signum is None:
            self.signum = signum
        if not self.armed:
            return
        self.armed = False
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise Terminated(signum)

    def disarm(self) -> None:
        self.armed = False

    def exit_code(self, code: int) -> int:
        """``code``, or 128 + the signal if one arrived (the shell's convention)."""
        return 128 + self.signum if self.signum is not None and code == 0 else code

    def __enter__(self) -> SignalGuard:
        self._old = {s: signal.signal(s, self._handler) for s in self.SIGNALS}
        return self

    def __exit__(self, *_exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def safe_call(client: RobotClient, op: str, **args: Any) -> tuple[bool, Any]:
    """One request on the way out: (True, result), or (False, the error's text); never raises."""
    try:
        return True, client.call(op, timeout_s=CLEANUP_TIMEOUT_S, **args)
    except (RobotError, RobotTimeout) as e:
        return False, str(e)


def robot_limits(client: RobotClient) -> tuple[float | None, float | None]:
    """The robot's (max_linear, max_angular), or Nones if its config does not say."""
    drive = client.config().get("drive", {})
    lin, ang = drive.get("max_linear"), drive.get("max_angular")
    return (
        float(lin) if isinstance(lin, int | float) else None,
        float(ang) if isinstance(ang, int | float) else None,
    )


def check_speed_scale(scale: float) -> float:
    if not math.isfinite(scale) or not 0 < scale <= MAX_SPEED_SCALE:
        raise InputError(f"--speed-scale must be > 0 and <= {MAX_SPEED_SCALE:g}, got {scale}")
    return scale


def load_segments(name: str | None, script: Path | None) -> tuple[str, list[Segment]]:
    """The run's title and segments; ScriptError (a ValueError) for a bad name or file."""
    if script is not None:
        return str(script), load_script(script)
    assert name is not None
    return name, pattern(name)


def scale_segments(segments: list[Segment], scale: float) -> list[Segment]:
    """The same path at ``scale`` times the speed: speeds times scale, durations divided.

    Scaling the speeds alone would change the path (a 90° turn at half the
    rate for the same time is a 45° turn); scaling both keeps every segment's
    distance and angle, so a slow run and a fast run are comparable.
    """
    return [Segment(s.linear * scale, s.angular * scale, s.duration / scale) for s in segments]


def _segment_index(segments: list[Segment], t: float) -> int:
    for i, s in enumerate(segments):
        if t < s.duration:
            return i
        t -= s.duration
    return len(segments) - 1


def _progress(
    title: str,
    segments: list[Segment],
    total: float,
    t: float,
    cmd: tuple[float, float],
    drive: DriveTelemetry | None,
    session: str | None,
) -> Table:
    i = _segment_index(segments, t)
    table = Table(title=f"driving {title}", show_header=False, expand=False)
    table.add_column("what", style="bold")
    table.add_column("value")
    table.add_row("segment", f"{i + 1}/{len(segments)}")
    table.add_row("command", f"{cmd[0]:+.2f} m/s  {cmd[1]:+.2f} rad/s")
    table.add_row("progress", ProgressBar(total=total, completed=min(t, total), width=30))
    table.add_row("time", f"{t:.1f} / {total:.1f} s")
    if drive is not None:
        table.add_row("tracks", f"left {drive.left:+.2f}  right {drive.right:+.2f} m/s")
    table.add_row("recording", session or "no")
    return table


def run_segments(
    client: RobotClient,
    title: str,
    segments: list[Segment],
    *,
    speed_scale: float = 1.0,
    record_label: str | None = None,
    console: Console,
    send_hz: float = SEND_HZ,
) -> int:
    """Drive the segments once at ``send_hz``.

    0 at the end; 128 + signal when interrupted; 3 if the final stop got no answer. An error
    (robot refuses, link times out) propagates after the stop, for ``main`` to report.
    """
    from rich.live import Live

    segments = scale_segments(segments, speed_scale)
    status = client.status()
    if status.drive.estop:
        raise RobotError(
            ErrorCode.ESTOPPED, "the robot is e-stopped: release it first (station drive, key g)"
        )
    max_lin, max_ang = robot_limits(client)
    too_fast = [
        s
        for s in segments
        if (max_lin is not None and abs(s.linear) > max_lin)
        or (max_ang is not None and abs(s.angular) > max_ang)
    ]
    if too_fast:
        print(
            f"station: warning: {len(too_fast)} segment(s) exceed the robot's limits "
            f"({max_lin} m/s, {max_ang} rad/s): it clamps them, so the path comes out short",
            file=sys.stderr,
        )
    player = SegmentPlayer(segments, loop=False)
    period = 1.0 / send_hz
    session: str | None = None
    outcome = "failed"  # until the run ends or is interrupted
    with SignalGuard() as guard:
        try:
            if record_label is not None:
                session = client.session_start(record_label).id
            drive: DriveTelemetry | None = None
            shown = -1.0
            with Live(console=console, auto_refresh=False, transient=False) as live:
                t0 = time.monotonic()
                k = 0
                while True:
                    t = time.monotonic() - t0
                    cmd = player.command(t)
                    if cmd is None:
                        break
                    drive = client.drive(cmd[0], cmd[1])
                    if t - shown >= 0.2:
                        shown = t
                        view = _progress(title, segments, player.total, t, cmd, drive, session)
                        live.update(view, refresh=True)
                    k += 1
                    next_t = t0 + k * period
                    now = time.monotonic()
                    if next_t < now:  # fell behind: keep the rate, do not burst
                        k = math.ceil((now - t0) / period)
                        next_t = t0 + k * period
                    time.sleep(max(0.0, next_t - time.monotonic()))
                end = player.total
                live.update(
                    _progress(title, segments, end, end, (0.0, 0.0), drive, session), refresh=True
                )
            if not console.is_terminal:
                console.line()  # Live leaves the last line open when it is not a terminal
            outcome = "done"
        except KeyboardInterrupt:
            outcome = "interrupted"
        except Terminated:
            outcome = "terminated"
        finally:
            # every way out: stop first (the deadman would, but 0.5 s later), then the session
            guard.disarm()
            stopped, why = safe_call(client, "stop")
            closed: tuple[bool, Any] | None = None
            if session is not None:
                closed = safe_call(client, "session_stop")
            parts = [f"{title}: {outcome}", "robot stopped" if stopped else f"stop failed ({why})"]
            if closed is not None:
                ok, info = closed
                parts.append(f"session {session} " + ("stopped" if ok else f"not stopped ({info})"))
            out = sys.stdout if outcome == "done" else sys.stderr
            print("; ".join(parts), file=out, flush=True)
    code = guard.exit_code(0)
    if not stopped and code == 0:
        code = 3  # as for a timeout: the robot's deadman, not this station, stopped it
    return code
