"""``station bridge [--host 127.0.0.1] [--port 8765]``: the robot live in Foxglove."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path
from typing import Any

LAYOUT = Path(__file__).with_name("foxglove-layout.json")


def add_bridge_parser(sub: Any, add_link_args: Any) -> None:
    p = sub.add_parser(
        "bridge",
        help="a Foxglove WebSocket server: the robot's telemetry live, Teleop drives it",
        description="Open Foxglove, connect to ws://HOST:PORT (Foxglove WebSocket) and import "
        f"the layout {LAYOUT.name} shipped with odomlab (its path is printed at start). The "
        "Teleop panel drives the robot through the same fixed-rate sender and deadman as "
        "station drive. See docs/ros.md.",
    )
    add_link_args(p)
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to serve on (default 127.0.0.1: this machine only; 0.0.0.0 for the LAN)",
    )
    p.add_argument(
        "--port", type=int, default=8765, help="WebSocket port (default 8765; 0: any free one)"
    )
    p.set_defaults(func=cmd_bridge)


def cmd_bridge(args: argparse.Namespace) -> int:
    from station.bridge.server import Bridge
    from station.commands.common import connect

    with connect(args) as client:
        bridge = Bridge(client, args.host, args.port)

        def stop(_sig: int, _frame: object) -> None:
            bridge.stop_event.set()

        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)
        print(f"foxglove bridge on ws://{args.host}:{bridge.port} (layout: {LAYOUT})", flush=True)
        bridge.run()
    print("bridge stopped", file=sys.stderr)
    return 0
