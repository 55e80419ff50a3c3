"""``station drive``: keyboard teleop, or a built-in pattern / a script."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from station.commands.common import add_link_args, connect, rich_console


def add_parser(sub: Any) -> None:
    """``drive``."""
    dr = sub.add_parser(
        "drive",
        help="drive the robot: keyboard teleop, or a built-in pattern / a script",
        description="Without --pattern/--script: keyboard teleop (the key map is shown on "
        "screen; hold a key to drive, release it to stop; e = e-stop, g = release, "
        "r = record on/off, Esc or Ctrl-C = quit).",
    )
    add_link_args(dr)
    how = dr.add_mutually_exclusive_group()
    how.add_argument(
        "--pattern", metavar="NAME", help="a built-in pattern: square, figure8, umbmark_cw, ..."
    )
    how.add_argument("--script", type=Path, metavar="FILE", help="a TOML file of [[segments]]")
    dr.add_argument(
        "--speed-scale",
        type=float,
        default=1.0,
        metavar="F",
        help="speed factor; patterns/scripts keep their path (durations / F); teleop's start "
        "speed (default 1)",
    )
    dr.add_argument("--record", metavar="LABEL", help="record a session for the whole run")
    dr.add_argument(
        "--repeat-delay",
        type=float,
        metavar="S",
        help="teleop: how long a first key press counts as held before its auto-repeat "
        "(default 0.6 s; raise it if your terminal's initial repeat delay is longer)",
    )
    dr.set_defaults(func=cmd_drive)


def cmd_drive(args: argparse.Namespace) -> int:
    """Scripted driving with --pattern/--script, else keyboard teleop (station.teleop)."""
    from station.drive_run import Terminated, check_speed_scale, load_segments, run_segments

    scale = check_speed_scale(args.speed_scale)
    try:
        if args.pattern is not None or args.script is not None:
            title, segments = load_segments(args.pattern, args.script)  # bad name/file: exit 2
            with connect(args) as client:
                return run_segments(
                    client,
                    title,
                    segments,
                    speed_scale=scale,
                    record_label=args.record,
                    console=rich_console(),
                )
        from station.teleop import TeleopError, run_teleop

        if args.repeat_delay is not None and not 0 < args.repeat_delay <= 5:
            raise ValueError(f"--repeat-delay must be > 0 and <= 5 s, got {args.repeat_delay}")
        if not sys.stdin.isatty():
            raise TeleopError("keyboard teleop needs a terminal (or use --pattern / --script)")
        with connect(args) as client:
            return run_teleop(
                client,
                console=rich_console(),
                speed_scale=scale,
                first_hold_s=args.repeat_delay,
                record_label=args.record,
            )
    except Terminated as e:  # a signal in the instant before the run's own handling began
        return 128 + e.signum
