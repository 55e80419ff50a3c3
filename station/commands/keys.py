"""``station keys``: the station's CurveZMQ key pair, and pinning the robot's key."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from station.commands.common import add_keys_dir, add_link_args, station_config

if TYPE_CHECKING:
    from station.config import StationConfig


def add_parser(sub: Any) -> None:
    """``keys init|show|pin``."""
    keys = sub.add_parser("keys", help="the station's CurveZMQ keys")
    ksub = keys.add_subparsers(dest="keys_command", required=True)
    for name, text in (
        ("init", "make the station's key pair"),
        ("show", "print the public key"),
        ("pin", "fetch the robot's public key, show its fingerprint, pin it (as ssh does)"),
    ):
        k = ksub.add_parser(name, help=text)
        if name == "pin":  # the one keys command that uses the network
            add_link_args(k)
            k.add_argument("host", nargs="?", metavar="HOST", help="the robot (default: --robot)")
            k.add_argument("--yes", action="store_true", help="pin without asking")
        else:  # the others only need to know where the keys are
            k.add_argument(
                "--config",
                type=Path,
                help="station config (default ~/.config/odomlab/station.toml)",
            )
            add_keys_dir(k)
        if name in ("init", "pin"):
            k.add_argument("--force", action="store_true", help="replace an existing key")
    keys.set_defaults(func=cmd_keys)


def cmd_keys(args: argparse.Namespace) -> int:
    from shared.keys import init_keys, load_public

    cfg = station_config(args)
    if args.keys_command == "init":
        public, secret = init_keys(cfg.keys_path, "station", force=args.force)
        print(f"station key pair: {public} (public), {secret} (secret)")
        print(f"on the robot, authorize it with: robotd keys authorize {public}")
        print(f"and pin the robot's key here: copy its robot.key to {cfg.robot_key_path}")
    elif args.keys_command == "pin":
        return _pin(args, cfg)
    else:
        print(load_public(cfg.keys_path / "station.key").decode())
    return 0


def _pin(args: argparse.Namespace, cfg: StationConfig) -> int:
    """Fetch the robot's key, show its fingerprint, pin it once the operator agrees."""
    from shared.keys import fingerprint
    from station.key_pin import fetch_robot_key, pin

    host = args.host or cfg.robot
    key = fetch_robot_key(host, cfg.key_port)
    print(f"robot {host} offers the key {fingerprint(key)}")
    print("compare it with what `robotd keys show` prints on the robot")
    if not args.yes:
        if not sys.stdin.isatty():
            raise ValueError(
                "keys pin: no terminal to confirm on: check the fingerprint, add --yes"
            )
        if input("pin this key? [y/N] ").strip().lower() not in ("y", "yes"):
            print("not pinned")
            return 1
    print(pin(cfg.robot_key_path, key, force=args.force))
    return 0
