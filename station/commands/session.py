"""``station session``: start, stop, list, inspect and delete sessions on the robot."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from station.commands.common import add_link_args, connect, console, print_json


def add_parser(sub: Any) -> None:
    """``session start|stop|list|info|delete``."""
    ses = sub.add_parser("session", help="start, stop, list and inspect sessions on the robot")
    ssub = ses.add_subparsers(dest="session_command", required=True)
    for name, text in (
        ("start", "start recording"),
        ("stop", "stop recording"),
        ("list", "list the robot's sessions"),
        ("info", "one session's summary (--json: its whole manifest)"),
        ("delete", "delete a closed session on the robot (asks first)"),
    ):
        s = ssub.add_parser(name, help=text)
        add_link_args(s)
        s.add_argument("--json", action="store_true", help="print the robot's reply as JSON")
        if name == "start":
            s.add_argument("--label", default="", help="a label for the session (default none)")
        if name in ("info", "delete"):
            s.add_argument(
                "id", metavar="ID", help="a session id, a unique prefix of one, or a label"
            )
        if name == "delete":
            s.add_argument("--yes", action="store_true", help="do not ask for confirmation")
    ses.set_defaults(func=cmd_session)


def cmd_session(args: argparse.Namespace) -> int:
    from station.session_ids import resolve_session
    from station.session_view import manifest_table, session_table

    with connect(args) as client:
        sub = args.session_command
        if sub == "start":
            result = client.call("session_start", label=args.label)
        elif sub == "stop":
            result = client.call("session_stop")
        elif sub == "list":
            result = client.call("session_list")
            if not args.json:
                console.print(session_table(result))
                return 0
        else:
            rows = client.call("session_list")
            sid = resolve_session(rows, args.id)  # an id, a unique prefix, or a label
            if sub == "delete":
                return _delete_session(client, next(r for r in rows if r["id"] == sid), args)
            result = client.call("session_info", id=sid)
            if not args.json:
                console.print(manifest_table(result))
                return 0
        if args.json:
            print_json(result)
        else:
            print(f"{sub}: session {result['id']} ({result['state']}, {result['records']} records)")
    return 0


def _delete_session(client: Any, row: dict[str, Any], args: argparse.Namespace) -> int:
    """Asks first (or takes --yes); the robot itself refuses the session it is recording."""
    sid = row["id"]
    if row["state"] == "recording":
        raise ValueError(f"session {sid} is recording: stop it first (station session stop)")
    if not args.yes:
        if not sys.stdin.isatty():
            raise ValueError(f"delete {sid}: confirm with --yes (no terminal to ask on)")
        what = (
            f"{row['label'] or 'no label'}, {row['records']} records, {row['bytes'] / 1e6:.1f} MB"
        )
        answer = input(f"delete session {sid} ({what}) on the robot? [y/N] ")
        if answer.strip().lower() not in ("y", "yes"):
            print("not deleted")
            return 1
    result = client.call("session_delete", id=sid)
    if args.json:
        print_json(result)
    else:
        print(f"deleted session {sid} on the robot")
    return 0
