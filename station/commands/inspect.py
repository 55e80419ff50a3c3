"""``station inspect``: summarise a session folder on this machine."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from station.commands.common import console


def add_parser(sub: Any) -> None:
    """``inspect``."""
    ins = sub.add_parser("inspect", help="summarise a session folder")
    ins.add_argument("session", type=Path, metavar="SESSION_DIR", help="a session folder")
    ins.add_argument("--json", action="store_true", help="print one JSON object")
    ins.set_defaults(func=cmd_inspect)


#: ``station inspect``'s exit codes for a damaged session (2 stays "bad input").
EXIT_RECORDS_MISSING = 4
EXIT_DAMAGED = 5


def _damage_exit(info: dict[str, Any]) -> int:
    damage = info["damage"]
    if damage is None:
        return 0
    return EXIT_RECORDS_MISSING if damage["missing"] else EXIT_DAMAGED


def cmd_inspect(args: argparse.Namespace) -> int:
    from rich.table import Table

    from station.inspect_session import inspect_session

    info = inspect_session(args.session)
    if args.json:
        print(json.dumps(info, indent=2))
        return _damage_exit(info)
    t = Table(title=f"session {info['id']} ({info['label']})", show_header=False)
    t.add_column("what", style="bold")
    t.add_column("value")
    t.add_row("state", f"{info['state']} ({info['stop_reason']})")
    t.add_row("records", f"{info['records']} readable (manifest {info['manifest_records']})")
    if (d := info["damage"]) is not None:
        ranges = ", ".join(f"{a}-{b}" for a, b in d["damaged_ranges"][:5])
        more = len(d["damaged_ranges"]) - 5
        t.add_row("missing", str(d["missing"]), style="red" if d["missing"] else "")
        t.add_row(
            "damaged bytes",
            f"{d['damaged_bytes']} in {len(d['damaged_ranges'])} ranges"
            + (f": {ranges}" if ranges else "")
            + (f" and {more} more" if more > 0 else ""),
        )
        t.add_row("duplicates dropped", str(d["duplicates_dropped"]))
        if d["reordered"]:
            t.add_row("out of order", f"{d['reordered']} (read in seq order)")
        if d["undecodable_frames"]:
            t.add_row("not records", f"{d['undecodable_frames']} frames")
    t.add_row("duration", f"{info['duration_s']:.1f} s")
    t.add_row("rate", f"{info['rate_hz']:.2f} Hz (configured {info['configured_rate_hz']:g} Hz)")
    t.add_row("late ticks", str(info["late_ticks"]))
    if info["tick_jitter_ms"]:
        j = info["tick_jitter_ms"]
        t.add_row("tick jitter", f"median {j['median']:.2f} ms, p99 {j['p99']:.2f} ms")
    for sensor, s in info["skew_ms"].items():
        t.add_row(f"skew {sensor}", f"median {s['median']:.2f} ms, p99 {s['p99']:.2f} ms")
    if info["lidar_age_ms"]:
        a = info["lidar_age_ms"]
        t.add_row("lidar scans", f"{info['lidar_scans']} (age median {a['median']:.0f} ms)")
    frames = info["present"]["camera"]
    t.add_row("frames", f"{frames} (mean {info['frame_bytes_mean'] / 1e3:.0f} kB)")
    rec = info["recovery"]
    t.add_row(
        "recovered",
        f"yes: kept {rec['records_kept']} records, cut {rec['bytes_cut']} bytes" if rec else "no",
    )
    if info["unhealthy_records"]:
        t.add_row("unhealthy", ", ".join(f"{k}: {v}" for k, v in info["unhealthy_records"].items()))
    t.add_row("simulation truth", "yes" if info["sim_truth"] else "no")
    console.print(t)
    return _damage_exit(info)
