"""``station``: the laptop side's command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import msgspec
from rich.console import Console
from rich.live import Live
from rich.table import Table

from shared.keys import KeyFileError
from shared.recordlog import LogFormatError
from station.config import StationConfig, StationConfigError, load_station_config

console = Console()


def _print_json(value: Any) -> None:
    print(json.dumps(msgspec.to_builtins(value), indent=2))


# -- connection ---------------------------------------------------------------------------


def add_link_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config", type=Path, help="station config (default ~/.config/odomlab/station.toml)"
    )
    p.add_argument("--robot", help="the robot's address")
    p.add_argument("--control-port", type=int)
    p.add_argument("--telemetry-port", type=int)
    p.add_argument("--robot-key", help="the robot's public key file (pinned)")
    p.add_argument("--keys-dir", help="folder of station.key / station.key_secret")
    p.add_argument("--timeout", type=float, dest="timeout_s", help="seconds to wait for a reply")
    p.add_argument(
        "--insecure", action="store_true", help="no encryption (robot must run --insecure)"
    )


def station_config(args: argparse.Namespace) -> StationConfig:
    keys = ("robot", "control_port", "telemetry_port", "robot_key", "keys_dir", "timeout_s")
    overrides = {k: getattr(args, k, None) for k in keys}
    if getattr(args, "data_dir", None) is not None:
        overrides["data_dir"] = str(args.data_dir)
    return load_station_config(getattr(args, "config", None), overrides)


def connect(args: argparse.Namespace) -> Any:
    from station.client import RobotClient

    if args.insecure:
        print("station: WARNING: --insecure: the link is not encrypted", file=sys.stderr)
    return RobotClient(station_config(args), insecure=args.insecure)


# -- commands -------------------------------------------------------------------------------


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
    return 0


def cmd_keys(args: argparse.Namespace) -> int:
    from shared.keys import init_keys, load_public

    cfg = station_config(args)
    if args.keys_command == "init":
        public, secret = init_keys(cfg.keys_path, "station", force=args.force)
        print(f"station key pair: {public} (public), {secret} (secret)")
        print(f"on the robot, authorize it with: robotd keys authorize {public}")
        print(f"and pin the robot's key here: copy its robot.key to {cfg.robot_key_path}")
    else:
        print(load_public(cfg.keys_path / "station.key").decode())
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    from station.telemetry_view import telemetry_table

    with connect(args) as client:
        if args.json and not args.watch:
            print(json.dumps(client.call("status"), indent=2))
            return 0
        if not args.watch:
            console.print(telemetry_table(client.telemetry(timeout_s=client.cfg.timeout_s)))
            return 0
        with Live(console=console, auto_refresh=False) as live:
            while True:
                t = client.telemetry(timeout_s=client.cfg.timeout_s)
                if args.json:
                    print(msgspec.json.encode(t).decode(), flush=True)
                else:
                    live.update(telemetry_table(t, title=f"robot {client.cfg.robot}"), refresh=True)


def _session_table(rows: list[dict[str, Any]]) -> Table:
    t = Table(title="sessions on the robot")
    for col in ("id", "label", "state", "records", "MB", "duration s", "started"):
        t.add_column(col)
    for r in rows:
        t.add_row(
            r["id"],
            r["label"],
            r["state"],
            str(r["records"]),
            f"{r['bytes'] / 1e6:.1f}",
            f"{r['duration_s']:.1f}",
            r["wall_clock_start"],
        )
    return t


def cmd_session(args: argparse.Namespace) -> int:
    with connect(args) as client:
        sub = args.session_command
        if sub == "start":
            result = client.call("session_start", label=args.label)
        elif sub == "stop":
            result = client.call("session_stop")
        elif sub == "list":
            result = client.call("session_list")
            if not args.json:
                console.print(_session_table(result))
                return 0
        else:
            result = client.call("session_info", id=args.id)
        if args.json or sub == "info":
            _print_json(result)
        else:
            print(f"{sub}: session {result['id']} ({result['state']}, {result['records']} records)")
    return 0


# -- parser -------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="station", description="odomlab station (laptop side)")
    sub = p.add_subparsers(dest="command", required=True)

    ins = sub.add_parser("inspect", help="summarise a session folder")
    ins.add_argument("session", type=Path, metavar="SESSION_DIR")
    ins.add_argument("--json", action="store_true", help="print one JSON object")
    ins.set_defaults(func=cmd_inspect)

    keys = sub.add_parser("keys", help="the station's CurveZMQ keys")
    ksub = keys.add_subparsers(dest="keys_command", required=True)
    for name, text in (("init", "make the station's key pair"), ("show", "print the public key")):
        k = ksub.add_parser(name, help=text)
        add_link_args(k)
        if name == "init":
            k.add_argument("--force", action="store_true", help="replace an existing key pair")
    keys.set_defaults(func=cmd_keys)

    st = sub.add_parser("status", help="the robot's live telemetry")
    add_link_args(st)
    st.add_argument("--watch", action="store_true", help="keep updating (Ctrl-C to stop)")
    st.add_argument("--json", action="store_true", help="JSON (one object a line with --watch)")
    st.set_defaults(func=cmd_status)

    ses = sub.add_parser("session", help="start, stop, list and inspect sessions on the robot")
    ssub = ses.add_subparsers(dest="session_command", required=True)
    for name, text in (
        ("start", "start recording"),
        ("stop", "stop recording"),
        ("list", "list the robot's sessions"),
        ("info", "one session's manifest"),
    ):
        s = ssub.add_parser(name, help=text)
        add_link_args(s)
        s.add_argument("--json", action="store_true")
        if name == "start":
            s.add_argument("--label", default="", help="a label for the session")
        if name == "info":
            s.add_argument("id", metavar="ID")
    ses.set_defaults(func=cmd_session)
    return p


def main(argv: list[str] | None = None) -> int:
    from station.client import RobotError, RobotTimeout

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except RobotError as e:
        print(f"station: robot says: {e}", file=sys.stderr)
        return 1
    except RobotTimeout as e:
        print(f"station: {e}", file=sys.stderr)
        return 3
    except (FileNotFoundError, ValueError, LogFormatError, StationConfigError, KeyFileError) as e:
        print(f"station: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
