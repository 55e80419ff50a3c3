"""What the station's commands share: the console, the robot link's flags and the connection."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from station.config import StationConfig


class _LazyConsole:
    """rich's Console, made on first use (importing rich costs a tenth of ``station --help``).

    The command modules import this one stand-in by name, so it keeps the real
    Console it made and hands every attribute on to it.
    """

    _real: Any = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.real(), name)

    def real(self) -> Any:
        if self._real is None:
            from rich.console import Console

            self._real = Console()
        return self._real


console: Any = _LazyConsole()


def rich_console() -> Any:
    """The real Console, for rich objects that take one (``Live`` needs the real thing)."""
    return console.real()


def Console(**kw: Any) -> Any:
    from rich.console import Console as RichConsole

    return RichConsole(**kw)


def print_json(value: Any) -> None:
    import msgspec

    print(json.dumps(msgspec.to_builtins(value), indent=2))


# -- connection ---------------------------------------------------------------------------


def add_link_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config", type=Path, help="station config (default ~/.config/odomlab/station.toml)"
    )
    p.add_argument("--robot", help="the robot's address (default: the config's, else 127.0.0.1)")
    p.add_argument(
        "--control-port", type=int, help="the robot's request port (default: config, else 7711)"
    )
    p.add_argument(
        "--telemetry-port", type=int, help="the robot's telemetry port (default: config, else 7712)"
    )
    p.add_argument(
        "--key-port",
        type=int,
        help="robotd's plain-text key port, for station keys pin (default: config, else 7713)",
    )
    p.add_argument("--robot-key", help="the robot's public key file (pinned)")
    add_keys_dir(p)
    p.add_argument(
        "--timeout", type=float, dest="timeout_s", help="seconds to wait for a reply (default 5)"
    )
    p.add_argument(
        "--insecure", action="store_true", help="no encryption (robot must run --insecure)"
    )


def add_keys_dir(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--keys-dir",
        help="folder of station.key / station.key_secret (default ~/.config/odomlab)",
    )


def station_config(args: argparse.Namespace) -> StationConfig:
    from station.config import load_station_config

    keys = (
        "robot",
        "control_port",
        "telemetry_port",
        "key_port",
        "robot_key",
        "keys_dir",
        "timeout_s",
    )
    overrides = {k: getattr(args, k, None) for k in keys}
    if getattr(args, "data_dir", None) is not None:
        overrides["data_dir"] = str(args.data_dir)
    return load_station_config(getattr(args, "config", None), overrides)


def connect(args: argparse.Namespace) -> Any:
    from station.client import RobotClient

    if args.insecure:
        print("station: WARNING: --insecure: the link is not encrypted", file=sys.stderr)
    return RobotClient(station_config(args), insecure=args.insecure)
