"""``station status``, ``doctor`` and ``estop``: the live robot, its link and its e-stop."""

from __future__ import annotations

import argparse
import json
from typing import Any

from station.commands.common import add_link_args, connect, console, rich_console, station_config


def add_parser(sub: Any) -> None:
    """``status``, ``doctor`` and ``estop``."""
    st = sub.add_parser("status", help="the robot's live telemetry")
    add_link_args(st)
    st.add_argument("--watch", action="store_true", help="keep updating (Ctrl-C to stop)")
    st.add_argument("--json", action="store_true", help="JSON (one object a line with --watch)")
    st.set_defaults(func=cmd_status)

    doc = sub.add_parser(
        "doctor", help="check keys, address, robot key, authorization; say the fix"
    )
    add_link_args(doc)
    doc.set_defaults(func=cmd_doctor)

    es = sub.add_parser("estop", help="latch the robot's e-stop (kept across restarts), or release")
    add_link_args(es)
    es.add_argument(
        "action",
        nargs="?",
        choices=("latch", "release"),
        default="latch",
        help="latch (the default) or release the e-stop",
    )
    es.set_defaults(func=cmd_estop)


def cmd_doctor(args: argparse.Namespace) -> int:
    """Check keys, address, port, robot key and authorization; the fix for what fails."""
    from rich.table import Table

    from station.doctor import run_checks

    checks = run_checks(station_config(args))
    if not console.is_terminal:  # one line a check, whole (a table would wrap them)
        for c in checks:
            fix = f" -> fix: {c.fix}" if c.fix else ""
            print(f"{c.what}: {'ok' if c.ok else 'FAIL'}: {c.detail}{fix}")
        return 0 if all(c.ok for c in checks) else 1
    t = Table(title="station doctor")
    for col in ("check", "", "detail", "fix"):
        t.add_column(col)
    for c in checks:
        t.add_row(c.what, "[green]ok[/]" if c.ok else "[red]FAIL[/]", c.detail, c.fix)
    console.print(t)
    return 0 if all(c.ok for c in checks) else 1


def cmd_status(args: argparse.Namespace) -> int:
    import msgspec
    from rich.live import Live

    from station.client import RobotTimeout
    from station.telemetry_view import telemetry_table

    with connect(args) as client:
        if args.json and not args.watch:
            print(json.dumps(client.call("status"), indent=2))
            return 0
        if not args.watch:
            console.print(telemetry_table(client.telemetry(timeout_s=client.cfg.timeout_s)))
            return 0
        with Live(console=rich_console(), auto_refresh=False) as live:
            lost = False
            while True:
                try:  # the robot sends >= 5 Hz: a second without telemetry is a lost link
                    t = client.telemetry(timeout_s=WATCH_LOST_S)
                except RobotTimeout:
                    if not lost:
                        lost = True
                        if args.json:
                            print(json.dumps({"link": "lost"}), flush=True)
                        else:
                            live.update(_link_lost(client.cfg.robot), refresh=True)
                    client.reset_telemetry()  # reconnect afresh (robotd may have restarted)
                    continue
                lost = False
                if args.json:
                    print(msgspec.json.encode(t).decode(), flush=True)
                else:
                    live.update(telemetry_table(t, title=f"robot {client.cfg.robot}"), refresh=True)


#: ``status --watch`` says "link lost" after this long without telemetry.
WATCH_LOST_S = 1.0


def _link_lost(robot: str) -> Any:
    from rich.text import Text

    return Text(f"robot {robot}: LINK LOST (no telemetry for 1 s); reconnecting…", style="bold red")


def cmd_estop(args: argparse.Namespace) -> int:
    """Latch the e-stop (it survives a robotd restart), or release it."""
    with connect(args) as client:
        if args.action == "release":
            client.call("release")
            print("e-stop released: the robot may drive again")
        else:
            client.call("estop")
            print("E-STOP latched (kept across robotd restarts): `station estop release` to drive")
    return 0
