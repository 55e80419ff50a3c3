"""``station pull`` and ``verify``: download sessions from the robot, check them after."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from station.commands.common import Console, add_link_args, connect

if TYPE_CHECKING:
    from station.client import RobotClient
    from station.pull import PullResult


def add_parser(sub: Any) -> None:
    """``pull`` and ``verify``."""
    pl = sub.add_parser("pull", help="download sessions from the robot (resumable, verified)")
    add_link_args(pl)
    pl.add_argument(
        "ids", nargs="*", metavar="ID", help="session ids (or unique prefixes, or labels)"
    )
    pl.add_argument("--all", action="store_true", help="every closed or recovered session")
    pl.add_argument("--dest", type=Path, help="data folder (default: the config's data_dir)")
    pl.add_argument(
        "--delete-remote",
        action="store_true",
        help="delete each session on the robot once its local copy is verified and unpacked",
    )
    pl.add_argument("--json", action="store_true", help="print a JSON list of the results")
    pl.add_argument(
        "--force", action="store_true", help="fetch sessions already pulled and unchanged again"
    )
    pl.add_argument("--chunk-kib", type=int, help="chunk size in KiB (default 1024)")
    pl.add_argument("--window", type=int, help="chunk requests in flight (default 8)")
    pl.set_defaults(func=cmd_pull)

    vf = sub.add_parser("verify", help="check pulled sessions against the robot's digest")
    vf.add_argument(
        "sessions", nargs="+", type=Path, metavar="SESSION_DIR", help="pulled session folders"
    )
    vf.set_defaults(func=cmd_verify)


def cmd_pull(args: argparse.Namespace) -> int:
    """Download sessions; the JSON list is printed even when a later session fails."""
    from station import pull

    chunk_kib, window = _chunk_and_window(args)
    err = Console(stderr=True)
    results: list[pull.PullResult] = []
    with connect(args) as client:
        dest = args.dest if args.dest is not None else client.cfg.data_path
        ids, refused = _session_ids(client, args)
        for line in refused:
            print(f"station: pull: {line}: skipped", file=sys.stderr)
        if not ids and not args.json:
            err.print("pull: no closed sessions on the robot")
        bar = _progress_bar(err)
        try:
            with bar:
                for sid in ids:
                    task = bar.add_task(sid, total=None)

                    def show(done: int, total: int, task: Any = task) -> None:
                        bar.update(task, completed=done, total=total)

                    r = pull.pull_session(
                        client,
                        sid,
                        dest,
                        chunk_bytes=chunk_kib << 10,
                        window=window,
                        delete_remote=args.delete_remote,
                        progress=show,
                        force=args.force,
                    )
                    results.append(r)
                    if not args.json:
                        print(_pulled_line(r))
        except OSError as e:  # the station's disk (full, read-only): what arrived is kept
            if isinstance(e, FileNotFoundError | TimeoutError):  # main's own messages
                raise
            print(f"station: pull: {e} (pull again to resume)", file=sys.stderr)
            return 2
        finally:
            if args.json:
                print(pull.results_json(results))
    return 1 if refused else 0


def _chunk_and_window(args: argparse.Namespace) -> tuple[int, int]:
    """--chunk-kib and --window, their defaults filled in, checked before connecting."""
    from station import pull

    if bool(args.ids) == bool(args.all):
        raise ValueError("pull: give session ids or --all (not both)")
    chunk_kib = args.chunk_kib if args.chunk_kib is not None else pull.DEFAULT_CHUNK_BYTES >> 10
    window = args.window if args.window is not None else pull.DEFAULT_WINDOW
    if not 1 <= chunk_kib <= pull.MAX_CHUNK_BYTES >> 10 or not 1 <= window <= 256:
        raise ValueError(
            f"pull: --chunk-kib must be 1..{pull.MAX_CHUNK_BYTES >> 10}, --window 1..256"
        )
    return chunk_kib, window


def _session_ids(client: RobotClient, args: argparse.Namespace) -> tuple[list[str], list[str]]:
    """The ids to pull, and the robot's listed sessions refused (only with --all)."""
    from shared.session import validate_session_id
    from station import pull

    if args.all:
        return pull.pullable_sessions(client)
    # ids, unique prefixes or labels, each then checked as the robot checks it
    from station.session_ids import resolve_all

    for word in args.ids:  # a path in it is no id, prefix or label: refused unasked
        if any(c in word for c in "/\\\0") or word in (".", ".."):
            validate_session_id(word)
    listed = client.call("session_list")
    return [validate_session_id(i) for i in resolve_all(listed, list(args.ids))], []


def _progress_bar(err: Any) -> Any:
    """One bar per session on stderr (none when stderr is not a terminal)."""
    from rich.progress import (
        BarColumn,
        DownloadColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
        TransferSpeedColumn,
    )

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        DownloadColumn(),
        TransferSpeedColumn(),
        TimeRemainingColumn(),
        console=err,
        disable=not err.is_terminal,
    )


def _pulled_line(r: PullResult) -> str:
    """What one session's pull did, in a line."""
    if r.skipped:
        return f"skipped {r.id}: already pulled and unchanged in {r.path}"
    resumed = f", resumed at {r.resumed_from / 1e6:.1f} MB" * bool(r.resumed_from)
    gone = ", deleted on the robot" * r.deleted_remote
    mbps = r.sent_bytes / 1e6 / max(r.transfer_s, 1e-9)
    return f"pulled {r.id}: {r.bytes / 1e6:.1f} MB at {mbps:.0f} MB/s into {r.path}{resumed}{gone}"


def cmd_verify(args: argparse.Namespace) -> int:
    """A pulled session against the digest the robot sent: exit 0 same, 1 different."""
    from station.verify import verify_session

    bad = 0
    for folder in args.sessions:
        v = verify_session(folder)
        print(v.line(), file=sys.stdout if v.ok else sys.stderr)
        bad += not v.ok
    return 1 if bad else 0
