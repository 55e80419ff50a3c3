"""``station console [--listen ADDR:PORT]``: serve the operator's console and open it."""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import secrets
import signal
import sys
import webbrowser
from pathlib import Path
from typing import Any

DEFAULT_LISTEN = "127.0.0.1:8765"


def parse_listen(text: str) -> tuple[str, int]:
    """``ADDR:PORT`` (``[v6]:PORT`` too); ValueError naming --listen."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    try:
        if not sep or not host:
            raise ValueError
        ipaddress.ip_address(host)
        number = int(port)
        if not 0 <= number <= 65535:
            raise ValueError
    except ValueError:
        raise ValueError(
            f"--listen: expected ADDR:PORT with an IP address, e.g. 0.0.0.0:8765, got {text!r}"
        ) from None
    return host, number


def add_parser(sub: Any) -> None:
    from station.commands.common import add_link_args

    p = sub.add_parser(
        "console",
        help="the operator's console in a browser: map, camera, LiDAR, drive, sessions",
        description="Serves a web page that shows the robot live (arena map with the camera's "
        "pose, camera preview, LiDAR over a live map, drive, health, disk, session) and drives "
        "it (keyboard, gamepad, touch). The URL with its access token is printed at start.",
    )
    add_link_args(p)
    p.add_argument(
        "--listen",
        default=DEFAULT_LISTEN,
        metavar="ADDR:PORT",
        help=f"where to serve (default {DEFAULT_LISTEN}; 0.0.0.0:8765 for a tablet or phone)",
    )
    p.add_argument(
        "--survey", type=Path, help="arena survey (default: the robot's, else the sim's)"
    )
    p.add_argument("--no-browser", action="store_true", help="do not open a browser")
    p.set_defaults(func=cmd_console)


def cmd_console(args: argparse.Namespace) -> int:
    from station.commands.common import station_config

    host, port = parse_listen(args.listen)
    cfg = station_config(args)
    if args.insecure:
        print("station: WARNING: --insecure: the link is not encrypted", file=sys.stderr)
    return asyncio.run(_serve(args, cfg, host, port))


async def _serve(args: argparse.Namespace, cfg: object, host: str, port: int) -> int:
    from aiohttp import web

    from shared.survey import load_survey
    from station.console.hub import Hub
    from station.console.server import make_app

    survey = load_survey(args.survey) if args.survey is not None else None
    hub = Hub(cfg, survey, insecure=args.insecure)  # type: ignore[arg-type]
    try:
        await hub.start()
    except BaseException:
        await hub.close()
        raise
    token = secrets.token_urlsafe(24)
    runner = web.AppRunner(make_app(hub, token), access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, host, port)
    try:
        await site.start()
    except OSError as e:  # the port is taken, or the address is not this machine's
        await runner.cleanup()
        await hub.close()
        raise ValueError(f"--listen {host}:{port}: {e.strerror or e}") from None
    bound = runner.addresses[0][1] if runner.addresses else port
    shown = f"[{host}]" if ":" in host else host
    url = f"http://{shown}:{bound}/?token={token}"
    if not ipaddress.ip_address(host).is_loopback:
        print(
            f"station console: serving on {host} (reachable from the network; the token "
            "guards it, the page itself is not encrypted)",
            file=sys.stderr,
        )
    print(f"station console: {url}", flush=True)
    if not args.no_browser:
        webbrowser.open(url.replace("0.0.0.0", "127.0.0.1"))
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        loop.add_signal_handler(s, stop.set)
    try:
        await stop.wait()
    finally:
        await runner.cleanup()
        await hub.close()  # stops the robot if a page was driving it
    print("station console: stopped", flush=True)
    return 0
