"""``station``: the laptop side's command line.

The entry point only: each command group's parser and run functions live in
``station.commands`` (or the package of what it runs), and the commands'
arguments are built only for the command being run, so ``station --help``
starts fast.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared import __version__
from station.commands import camera, drive, inspect, keys, live, odometry, pull, session, survey
from station.commands.common import add_link_args

if TYPE_CHECKING:
    from shared.log_index import LogDamage


class _Subcommands:
    """Subcommands built only for the command being run, so ``station`` starts fast.

    Every command is listed (its name and help, for ``station --help``), but
    only the one named on the command line gets its arguments, and only its
    module is imported: building every parser imported matplotlib, scipy and
    OpenCV and took seconds.
    """

    def __init__(self, real: Any, only: str | None) -> None:
        self.real, self.only = real, only

    def wants(self, name: str) -> bool:
        if name != self.only:
            self.real.add_parser(name, help=_LAZY_HELP.get(name))
        return name == self.only

    def add_parser(self, name: str, **kw: Any) -> argparse.ArgumentParser:
        if name == self.only:
            parser: argparse.ArgumentParser = self.real.add_parser(name, **kw)
            return parser
        self.real.add_parser(name, help=kw.get("help"))
        return argparse.ArgumentParser(add_help=False)  # takes the arguments, then is dropped

    def lazy(self, name: str, module: str, function: str) -> None:
        """Register ``name`` by ``module.function(sub)``, imported only when ``name`` runs."""
        if self.wants(name):
            import importlib

            getattr(importlib.import_module(module), function)(self)


#: help of the commands whose parser is built in another module (imported only to run them)
_LAZY_HELP = {
    "groundtruth": "ground truth from the overhead camera",
    "process": "ground truth, every odometry method, evaluation, report",
    "dataset": "sessions as a Parquet data set (records, raw streams, scans, every method's poses)",
    "evaluate": "compare an odometry estimate with the ground truth (TUM files): ATE, RPE, drift",
    "train": "train the paper's odometry networks (PyTorch) on sessions with ground truth",
    "import": "read external data sets (CARMEN LiDAR logs, ROS bags)",
    "map": "occupancy-grid map from LiDAR scans and poses (map_server PGM + YAML, PNG)",
    "bridge": "a Foxglove WebSocket server: the robot's telemetry live, Teleop drives it",
    "slam": "SLAM from LiDAR scans: pose-graph with loop closures, or a particle filter",
    "console": "the operator's console in a browser: map, camera, LiDAR, drive, sessions",
}


def _command_of(argv: list[str] | None) -> str | None:
    """The command named on the command line (the first word that is not an option)."""
    words = sys.argv[1:] if argv is None else argv
    return next((w for w in words if not w.startswith("-")), None)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``only``, that command's arguments alone (the others just listed)."""
    p = argparse.ArgumentParser(prog="station", description="odomlab station (laptop side)")
    p.add_argument("--version", action="version", version=f"station (odomlab) {__version__}")
    sub: Any = _Subcommands(p.add_subparsers(dest="command", required=True), only)
    # the order here is the order of ``station --help``
    inspect.add_parser(sub)
    keys.add_parser(sub)
    live.add_parser(sub)
    session.add_parser(sub)
    sub.lazy("groundtruth", "station.groundtruth.command", "add_parser")
    sub.lazy("process", "station.report.command", "add_parser")
    sub.lazy("dataset", "station.dataset.command", "add_parser")
    pull.add_parser(sub)
    survey.add_parser(sub)
    camera.add_parser(sub)
    drive.add_parser(sub)
    odometry.add_parser(sub)
    sub.lazy("import", "station.lidar.command", "add_import_parser")
    sub.lazy("map", "station.lidar.map_command", "add_map_parser")

    if sub.wants("bridge"):
        from station.bridge.command import add_bridge_parser

        add_bridge_parser(sub, add_link_args)

    from station.interop.command import add_export_parser

    add_export_parser(sub)
    sub.lazy("console", "station.console.command", "add_parser")
    sub.lazy("slam", "station.slam.command", "add_slam_parser")
    return p


def _warn_damaged(folder: Path, damage: LogDamage) -> None:
    print(f"station: warning: {folder}: damaged log: {damage.summary()}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    args = build_parser(_command_of(argv)).parse_args(argv)
    from shared.errors import exit_code_for
    from shared.session import report_damage_with
    from station.client import RobotError, RobotTimeout

    report_damage_with(_warn_damaged)
    try:
        return int(args.func(args))
    except RobotError as e:
        print(f"station: robot says: {e}", file=sys.stderr)
        return 1
    except RobotTimeout as e:
        print(f"station: {e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        return 130
    except Exception as e:  # a user error is one line and 2; anything else a bug (a traceback)
        return exit_code_for("station", e)
    finally:
        report_damage_with(None)


if __name__ == "__main__":
    sys.exit(main())
