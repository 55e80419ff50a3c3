"""``robotd``: the robot daemon's command line."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from pathlib import Path
from typing import Any

from robot.config import Config, ConfigError, load_config
from robot.drive_source import DRIVE_CHOICES
from robot.recorder import SessionError
from shared.drive_patterns import ScriptError
from shared.survey import SurveyError

DEFAULT_CONFIG = Path("/etc/robotd/robotd.toml")


def _config(args: argparse.Namespace) -> Config:
    path: Path | None = args.config
    if path is None and not args.sim:
        if not DEFAULT_CONFIG.exists():
            raise ConfigError(f"{DEFAULT_CONFIG}: no config file (pass --config FILE, or --sim)")
        path = DEFAULT_CONFIG
    overrides: dict[str, Any] = {}
    if getattr(args, "state_dir", None):
        overrides["state_dir"] = str(args.state_dir)
    if getattr(args, "seed", None) is not None:
        overrides["sim"] = {"seed": args.seed}
    if getattr(args, "rate", None) is not None:
        overrides["session"] = {"rate_hz": args.rate}
    return load_config(path, overrides=overrides)


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="robot config file (TOML)")
    p.add_argument("--sim", action="store_true", help="the built-in simulated rig (no file needed)")
    p.add_argument("--seed", type=int, help="simulation seed (overrides sim.seed)")


def _add_drive_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--drive", choices=DRIVE_CHOICES, help="drive a built-in pattern")
    g.add_argument("--drive-script", type=Path, help="drive a script of segments (TOML)")


def cmd_run(args: argparse.Namespace) -> int:
    from robot.clock import MonotonicClock
    from robot.daemon import Daemon
    from robot.drive_source import make_drive_source
    from robot.rig import build_rig

    cfg = _config(args)
    rig = build_rig(cfg, MonotonicClock())
    daemon = Daemon(cfg, rig)
    drive = make_drive_source(
        cfg, rig, daemon.clock.now_ns(), pattern=args.drive, script=args.drive_script
    )
    return asyncio.run(daemon.run(record_label=args.record, duration_s=args.duration, drive=drive))


def cmd_simulate(args: argparse.Namespace) -> int:
    from robot.simulate import simulate
    from shared.session import SessionReader

    args.sim = args.config is None
    cfg = _config(args)
    pattern = args.drive if args.drive or args.drive_script else "random"
    m = simulate(
        cfg,
        duration_s=args.duration,
        out=args.out,
        label=args.label,
        pattern=pattern,
        script=args.drive_script,
        camera=not args.no_camera,
        progress=not args.quiet,
    )
    SessionReader(args.out)  # reads back what was written
    c = m.counts
    print(
        f"wrote {args.out}: {c.records} records, {c.frames} frames, {c.lidar_scans} LiDAR scans, "
        f"{c.bytes / 1e6:.1f} MB"
    )
    if m.stop_reason == "disk_full":
        print(
            f"robotd: disk full: the session was closed early at {c.records} records",
            file=sys.stderr,
        )
        return 3
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="robotd", description="odomlab robot daemon")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run the daemon")
    _add_config_args(run)
    run.add_argument("--state-dir", type=Path, help="where sessions live (overrides state_dir)")
    run.add_argument("--record", metavar="LABEL", help="start recording a session at once")
    run.add_argument("--duration", type=float, help="stop after this many seconds")
    _add_drive_args(run)
    run.set_defaults(func=cmd_run)

    sim = sub.add_parser("simulate", help="write a simulated session on a virtual clock")
    sim.add_argument("--config", type=Path, help="robot config file (default: built-in sim)")
    sim.add_argument("--duration", type=float, required=True, help="seconds of simulated time")
    sim.add_argument("--rate", type=float, help="session rate in Hz (default: the config's)")
    _add_drive_args(sim)
    sim.add_argument("--no-camera", action="store_true", help="leave out the camera (fast)")
    sim.add_argument("--seed", type=int, help="simulation seed")
    sim.add_argument("--label", default="simulated")
    sim.add_argument("--out", type=Path, required=True, help="the session folder to create")
    sim.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    sim.set_defaults(func=cmd_simulate)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="robotd: %(levelname)s: %(message)s",
    )
    try:
        return int(args.func(args))
    except (ConfigError, SurveyError, ScriptError, SessionError) as e:
        print(f"robotd: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
