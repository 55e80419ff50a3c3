"""``station``: the laptop side's command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from shared.recordlog import LogFormatError


def cmd_inspect(args: argparse.Namespace) -> int:
    from station.inspect_session import inspect_session

    info = inspect_session(args.session)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    t = Table(title=f"session {info['id']} ({info['label']})", show_header=False)
    t.add_column("what", style="bold")
    t.add_column("value")
    t.add_row("state", f"{info['state']} ({info['stop_reason']})")
    t.add_row("records", str(info["records"]))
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
    t.add_row(
        "frames", f"{info['present']['camera']} (mean {info['frame_bytes_mean'] / 1e3:.0f} kB)"
    )
    rec = info["recovery"]
    t.add_row(
        "recovered",
        f"yes: kept {rec['records_kept']} records, cut {rec['bytes_cut']} bytes" if rec else "no",
    )
    if info["unhealthy_records"]:
        t.add_row("unhealthy", ", ".join(f"{k}: {v}" for k, v in info["unhealthy_records"].items()))
    t.add_row("simulation truth", "yes" if info["sim_truth"] else "no")
    Console().print(t)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="station", description="odomlab station (laptop side)")
    sub = p.add_subparsers(dest="command", required=True)
    ins = sub.add_parser("inspect", help="summarise a session folder")
    ins.add_argument("session", type=Path, metavar="SESSION_DIR")
    ins.add_argument("--json", action="store_true", help="print one JSON object")
    ins.set_defaults(func=cmd_inspect)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (FileNotFoundError, ValueError, LogFormatError) as e:
        print(f"station: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
