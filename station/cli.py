"""``station``: the laptop side's command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared import __version__

if TYPE_CHECKING:
    from shared.log_index import LogDamage
    from station.config import StationConfig


class _LazyConsole:
    """rich's Console, made on first use (importing rich costs a tenth of ``station --help``)."""

    def __getattr__(self, name: str) -> Any:
        from rich.console import Console

        real = Console()
        globals()["console"] = real
        return getattr(real, name)


console: Any = _LazyConsole()


def rich_console() -> Any:
    """The real Console, for rich objects that take one (``Live`` needs the real thing)."""
    console.file  # noqa: B018 (any attribute of the stand-in puts the real one in its place)
    return globals()["console"]


def Console(**kw: Any) -> Any:
    from rich.console import Console as RichConsole

    return RichConsole(**kw)


def _print_json(value: Any) -> None:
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


# -- commands -------------------------------------------------------------------------------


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
            _print_json(result)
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
        _print_json(result)
    else:
        print(f"deleted session {sid} on the robot")
    return 0


def cmd_pull(args: argparse.Namespace) -> int:
    """Download sessions; the JSON list is printed even when a later session fails."""
    from rich.progress import (
        BarColumn,
        DownloadColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
        TransferSpeedColumn,
    )

    from shared.session import validate_session_id
    from station import pull

    if bool(args.ids) == bool(args.all):
        raise ValueError("pull: give session ids or --all (not both)")
    chunk_kib = args.chunk_kib if args.chunk_kib is not None else pull.DEFAULT_CHUNK_BYTES >> 10
    window = args.window if args.window is not None else pull.DEFAULT_WINDOW
    if not 1 <= chunk_kib <= pull.MAX_CHUNK_BYTES >> 10 or not 1 <= window <= 256:
        raise ValueError(
            f"pull: --chunk-kib must be 1..{pull.MAX_CHUNK_BYTES >> 10}, --window 1..256"
        )
    err = Console(stderr=True)
    results: list[pull.PullResult] = []
    with connect(args) as client:
        dest = args.dest if args.dest is not None else client.cfg.data_path
        refused: list[str] = []
        if args.all:
            ids, refused = pull.pullable_sessions(client)
        else:  # ids, unique prefixes or labels, each then checked as the robot checks it
            from station.session_ids import resolve_all

            for word in args.ids:  # a path in it is no id, prefix or label: refused unasked
                if any(c in word for c in "/\\\0") or word in (".", ".."):
                    validate_session_id(word)
            listed = client.call("session_list")
            ids = [validate_session_id(i) for i in resolve_all(listed, list(args.ids))]
        for line in refused:
            print(f"station: pull: {line}: skipped", file=sys.stderr)
        if not ids and not args.json:
            err.print("pull: no closed sessions on the robot")
        bar = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            DownloadColumn(),
            TransferSpeedColumn(),
            TimeRemainingColumn(),
            console=err,
            disable=not err.is_terminal,
        )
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
                    if r.skipped and not args.json:
                        print(f"skipped {sid}: already pulled and unchanged in {r.path}")
                    elif not args.json:
                        resumed = f", resumed at {r.resumed_from / 1e6:.1f} MB" * bool(
                            r.resumed_from
                        )
                        gone = ", deleted on the robot" * r.deleted_remote
                        mbps = r.sent_bytes / 1e6 / max(r.transfer_s, 1e-9)
                        print(
                            f"pulled {sid}: {r.bytes / 1e6:.1f} MB at {mbps:.0f} MB/s "
                            f"into {r.path}{resumed}{gone}"
                        )
        except OSError as e:  # the station's disk (full, read-only): what arrived is kept
            if isinstance(e, FileNotFoundError | TimeoutError):  # main's own messages
                raise
            print(f"station: pull: {e} (pull again to resume)", file=sys.stderr)
            return 2
        finally:
            if args.json:
                print(pull.results_json(results))
    return 1 if refused else 0


def cmd_verify(args: argparse.Namespace) -> int:
    """A pulled session against the digest the robot sent: exit 0 same, 1 different."""
    from station.verify import verify_session

    bad = 0
    for folder in args.sessions:
        v = verify_session(folder)
        print(v.line(), file=sys.stdout if v.ok else sys.stderr)
        bad += not v.ok
    return 1 if bad else 0


def cmd_drive(args: argparse.Namespace) -> int:
    """Scripted driving with --pattern/--script, else keyboard teleop (station.teleop)."""
    from station.drive_run import Terminated, check_speed_scale, load_segments, run_segments

    scale = check_speed_scale(args.speed_scale)
    try:
        if args.pattern is not None or args.script is not None:
            title, segments = load_segments(args.pattern, args.script)  # bad name/file: exit 2
            with connect(args) as client:
                return run_segments(
                    client,
                    title,
                    segments,
                    speed_scale=scale,
                    record_label=args.record,
                    console=rich_console(),
                )
        from station.teleop import TeleopError, run_teleop

        if args.repeat_delay is not None and not 0 < args.repeat_delay <= 5:
            raise ValueError(f"--repeat-delay must be > 0 and <= 5 s, got {args.repeat_delay}")
        if not sys.stdin.isatty():
            raise TeleopError("keyboard teleop needs a terminal (or use --pattern / --script)")
        with connect(args) as client:
            return run_teleop(
                client,
                console=rich_console(),
                speed_scale=scale,
                first_hold_s=args.repeat_delay,
                record_label=args.record,
            )
    except Terminated as e:  # a signal in the instant before the run's own handling began
        return 128 + e.signum


def cmd_survey(args: argparse.Namespace) -> int:
    """Check a survey file: exit 1 when it has errors (warnings alone pass)."""
    from rich.table import Table

    from shared.survey import load_survey
    from shared.survey_check import check_survey

    if args.file.is_dir():
        raise ValueError(f"{args.file}: is a folder, not a survey file")
    survey = load_survey(args.file)  # a file that does not parse: one line, exit 2
    problems = check_survey(survey)
    errors = sum(p.severity == "error" for p in problems)
    if args.json:
        print(
            json.dumps(
                {
                    "file": str(args.file),
                    "ok": errors == 0,
                    "floor_markers": len(survey.floor_markers),
                    "robot_marker": survey.robot_marker.id,
                    "problems": [p.to_json() for p in problems],
                },
                indent=2,
            )
        )
    elif not problems:
        print(
            f"{args.file}: survey OK: {len(survey.floor_markers)} floor markers, "
            f"robot marker id {survey.robot_marker.id}"
        )
    else:
        warnings = len(problems) - errors
        # the file on a line of its own: a table title wraps a long path mid-name
        print(f"{args.file}: {errors} errors, {warnings} warnings")
        t = Table()
        for col in ("severity", "marker", "problem"):
            t.add_column(col)
        for p in problems:
            style = "red" if p.severity == "error" else "yellow"
            t.add_row(p.severity, p.where, p.message, style=style)
        console.print(t)
    return 1 if errors else 0


def cmd_markers(args: argparse.Namespace) -> int:
    """Printable pages of the survey's markers at true scale."""
    from shared.survey import load_survey
    from station.marker_sheets import write_marker_sheets

    if args.file.is_dir():
        raise ValueError(f"{args.file}: is a folder, not a survey file")
    survey = load_survey(args.file)
    paths = write_marker_sheets(survey, args.out, fmt=args.format, dpi=args.dpi, paper=args.paper)
    n = 1 + len(survey.floor_markers)
    what = f"{len(paths)} pages" if args.format == "png" else str(paths[0])
    print(f"wrote {n} markers ({survey.dictionary}) on {args.paper} into {args.out}: {what}")
    print("print at 100 % (no 'fit to page') and check the 5 cm scale bar with a ruler")
    return 0


def cmd_calibrate_camera(args: argparse.Namespace) -> int:
    """Intrinsics from ChArUco images; the table shows what each image contributed."""
    from rich.table import Table

    from station.camera_calibration import (
        DEFAULT_BOARD,
        calibrate,
        collect_images,
        parse_board,
        write_camera,
    )

    spec = parse_board(args.board) if args.board else DEFAULT_BOARD
    if not args.out.parent.is_dir():  # before the slow part
        raise ValueError(f"{args.out}: the folder {args.out.parent} does not exist")
    paths = collect_images(args.images)
    cal = calibrate(paths, spec, tangential=args.tangential, k3=args.k3)
    write_camera(args.out, cal)
    if args.json:
        print(json.dumps(cal.to_json(), indent=2))
        return 0
    t = Table(title=f"ChArUco images (board {spec.describe()})")
    for col in ("image", "corners", "rms px", "note"):
        t.add_column(col)
    for r in cal.images:
        rms = f"{r.rms_px:.3f}" if r.rms_px is not None else "-"
        style = "" if r.used and not r.note else "yellow"
        t.add_row(Path(r.file).name, str(r.corners), rms, r.note, style=style)
    console.print(t)
    K, d, sd = cal.K, cal.dist, cal.std
    print(f"fx {K[0, 0]:.2f} ± {sd['fx']:.2f} px, fy {K[1, 1]:.2f} ± {sd['fy']:.2f} px")
    print(
        f"principal point ({K[0, 2]:.2f} ± {sd['cx']:.2f}, {K[1, 2]:.2f} ± {sd['cy']:.2f}) px "
        f"(image centre ({(cal.width - 1) / 2:g}, {(cal.height - 1) / 2:g}))"
    )
    names = ("k1", "k2", "p1", "p2", "k3")  # OpenCV's order; std has only the fitted ones
    print("distortion " + ", ".join(f"{n} {d[k]:+.5f}" for k, n in enumerate(names) if n in sd))
    print(
        f"RMS reprojection error {cal.rms_px:.3f} px over {cal.images_used} of "
        f"{len(cal.images)} images, {cal.corners_used} corners"
    )
    err = Console(stderr=True)
    for w in cal.warnings:
        err.print(f"[yellow]warning:[/yellow] {w}", highlight=False, markup=True)
    print(f"wrote {args.out}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    """An estimate against the ground truth (TUM files): ATE, RPE, drift, heading error."""
    from shared.trajectory import read_tum
    from station.evaluation import evaluate, evaluation_table
    from station.odometry.source import load_reference

    gt = load_reference(args.gt)  # a malformed line: "file:line: ...", exit 2
    est = read_tum(args.est)
    ev = evaluate(
        gt,
        est,
        align=args.align,
        max_diff_s=args.max_diff,
        rpe_delta=args.rpe_delta,
        rpe_unit=args.rpe_unit,
    )
    if args.json:
        print(json.dumps(ev.to_json(), indent=2))
        return 0
    console.print(evaluation_table(ev, title=f"{args.est} against {args.gt}"))
    err = Console(stderr=True)
    for w in ev.warnings:
        err.print(f"[yellow]warning:[/yellow] {w}", highlight=False, markup=True)
    return 0


def cmd_odometry(args: argparse.Namespace) -> int:
    """A session's odometry by one method (TUM with -o, else a summary); --list the methods."""
    from station.odometry.command import run

    return run(args)


def cmd_train(args: argparse.Namespace) -> int:
    """Train the paper's odometry networks (PyTorch) on sessions with ground truth."""
    from station.learned.command import run_train

    return run_train(args)


# -- parser -------------------------------------------------------------------------------


class _Subcommands:
    """Subcommands built only for the command being run, so ``station`` starts fast.

    Every command is listed (its name and help, for ``station --help``), but
    only the one named on the command line gets its arguments, and only its
    module is imported: building every parser imported matplotlib, scipy and
    OpenCV and took seconds.
    """

    def __init__(self, real: Any, only: str | None) -> None:
        self.real, self.only = real, only

    def wants(self, name: str) -> bool:
        if name != self.only:
            self.real.add_parser(name, help=_LAZY_HELP.get(name))
        return name == self.only

    def add_parser(self, name: str, **kw: Any) -> argparse.ArgumentParser:
        if name == self.only:
            parser: argparse.ArgumentParser = self.real.add_parser(name, **kw)
            return parser
        self.real.add_parser(name, help=kw.get("help"))
        return argparse.ArgumentParser(add_help=False)  # takes the arguments, then is dropped

    def lazy(self, name: str, module: str, function: str) -> None:
        """Register ``name`` by ``module.function(sub)``, imported only when ``name`` runs."""
        if self.wants(name):
            import importlib

            getattr(importlib.import_module(module), function)(self)


#: help of the commands whose parser is built in another module (imported only to run them)
_LAZY_HELP = {
    "groundtruth": "ground truth from the overhead camera",
    "process": "ground truth, every odometry method, evaluation, report",
    "dataset": "sessions as a Parquet data set (records, raw streams, scans, every method's poses)",
    "evaluate": "compare an odometry estimate with the ground truth (TUM files): ATE, RPE, drift",
    "train": "train the paper's odometry networks (PyTorch) on sessions with ground truth",
    "import": "read external data sets (CARMEN LiDAR logs, ROS bags)",
    "map": "occupancy-grid map from LiDAR scans and poses (map_server PGM + YAML, PNG)",
    "bridge": "a Foxglove WebSocket server: the robot's telemetry live, Teleop drives it",
    "slam": "SLAM from LiDAR scans: pose-graph with loop closures, or a particle filter",
    "console": "the operator's console in a browser: map, camera, LiDAR, drive, sessions",
}


def _command_of(argv: list[str] | None) -> str | None:
    """The command named on the command line (the first word that is not an option)."""
    words = sys.argv[1:] if argv is None else argv
    return next((w for w in words if not w.startswith("-")), None)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``only``, that command's arguments alone (the others just listed)."""
    p = argparse.ArgumentParser(prog="station", description="odomlab station (laptop side)")
    p.add_argument("--version", action="version", version=f"station (odomlab) {__version__}")
    sub: Any = _Subcommands(p.add_subparsers(dest="command", required=True), only)

    ins = sub.add_parser("inspect", help="summarise a session folder")
    ins.add_argument("session", type=Path, metavar="SESSION_DIR", help="a session folder")
    ins.add_argument("--json", action="store_true", help="print one JSON object")
    ins.set_defaults(func=cmd_inspect)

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

    sub.lazy("groundtruth", "station.groundtruth.command", "add_parser")
    sub.lazy("process", "station.report.command", "add_parser")

    sub.lazy("dataset", "station.dataset.command", "add_parser")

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

    sv = sub.add_parser("survey", help="arena survey files")
    svsub = sv.add_subparsers(dest="survey_command", required=True)
    svc = svsub.add_parser("check", help="find duplicate ids, overlaps, bad corners")
    svc.add_argument("file", type=Path, metavar="FILE", help="the survey (TOML)")
    svc.add_argument("--json", action="store_true", help="print one JSON object")
    sv.set_defaults(func=cmd_survey)

    mk = sub.add_parser("markers", help="printable marker pages at true scale (PNG or PDF)")
    mk.add_argument("file", type=Path, metavar="FILE", help="the survey (TOML)")
    mk.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder for the pages")
    mk.add_argument("--dpi", type=float, default=300, help="PNG resolution (default 300)")
    mk.add_argument(
        "--format",
        choices=("png", "pdf"),
        default="png",
        help="one PNG a page, or a PDF (default png)",
    )
    mk.add_argument("--paper", choices=("a4", "letter"), default="a4", help="(default a4)")
    mk.set_defaults(func=cmd_markers)

    cc = sub.add_parser(
        "calibrate-camera", help="camera intrinsics from ChArUco board images (writes JSON)"
    )
    cc.add_argument(
        "images", nargs="+", type=Path, metavar="IMAGES_OR_DIR", help="images, or folders of them"
    )
    cc.add_argument(
        "--board",
        metavar="SQUARES_X,SQUARES_Y,SQUARE_M,MARKER_M,DICT[,FIRST_ID]",
        help="the board (default 7,5,0.04,0.03,DICT_4X4_50,15; FIRST_ID defaults to 0 when given)",
    )
    cc.add_argument("-o", "--out", type=Path, required=True, help="the camera file to write")
    cc.add_argument("--tangential", action="store_true", help="also fit p1, p2")
    cc.add_argument("--k3", action="store_true", help="also fit k3")
    cc.add_argument("--json", action="store_true", help="print the result as JSON")
    cc.set_defaults(func=cmd_calibrate_camera)

    dr = sub.add_parser(
        "drive",
        help="drive the robot: keyboard teleop, or a built-in pattern / a script",
        description="Without --pattern/--script: keyboard teleop (the key map is shown on "
        "screen; hold a key to drive, release it to stop; e = e-stop, g = release, "
        "r = record on/off, Esc or Ctrl-C = quit).",
    )
    add_link_args(dr)
    how = dr.add_mutually_exclusive_group()
    how.add_argument(
        "--pattern", metavar="NAME", help="a built-in pattern: square, figure8, umbmark_cw, ..."
    )
    how.add_argument("--script", type=Path, metavar="FILE", help="a TOML file of [[segments]]")
    dr.add_argument(
        "--speed-scale",
        type=float,
        default=1.0,
        metavar="F",
        help="speed factor; patterns/scripts keep their path (durations / F); teleop's start "
        "speed (default 1)",
    )
    dr.add_argument("--record", metavar="LABEL", help="record a session for the whole run")
    dr.add_argument(
        "--repeat-delay",
        type=float,
        metavar="S",
        help="teleop: how long a first key press counts as held before its auto-repeat "
        "(default 0.6 s; raise it if your terminal's initial repeat delay is longer)",
    )
    dr.set_defaults(func=cmd_drive)

    if sub.wants("evaluate"):  # its module imports numpy: only when it runs
        from station import evaluation as evl

        ev = sub.add_parser(
            "evaluate",
            help="compare an odometry estimate with the ground truth (TUM files): ATE, RPE, drift",
            description="Poses are paired by nearest timestamp within --max-diff, the estimate is "
            "aligned once (--align), and every metric is computed on the aligned pairs. The "
            "evaluation is planar: z and any roll/pitch in the files are ignored.",
        )
        ev.add_argument(
            "gt",
            type=Path,
            metavar="GT_FILE",
            help="the ground truth (TUM), or a CARMEN log (its corrected poses at its scan times, "
            "as station odometry LOG writes them)",
        )
        ev.add_argument("est", type=Path, metavar="EST_FILE", help="the estimate (TUM)")
        ev.add_argument(
            "--align",
            choices=evl.ALIGNMENTS,
            default="se2",
            help="none; origin (first matched poses made equal); se2 (least-squares rotation "
            "+ translation, the ATE's usual alignment; default)",
        )
        ev.add_argument(
            "--max-diff",
            type=float,
            default=evl.DEFAULT_MAX_DIFF_S,
            metavar="S",
            help="largest time difference of a matched pair "
            f"(default {evl.DEFAULT_MAX_DIFF_S:g} s)",
        )
        ev.add_argument(
            "--rpe-delta",
            type=float,
            default=evl.DEFAULT_RPE_DELTA,
            metavar="D",
            help=f"RPE pair spacing (default {evl.DEFAULT_RPE_DELTA:g}, in --rpe-unit)",
        )
        ev.add_argument(
            "--rpe-unit",
            choices=evl.RPE_UNITS,
            default=evl.DEFAULT_RPE_UNIT,
            help="m: metres driven along the ground truth (evo's --delta_unit m); s: seconds "
            "(default m)",
        )
        ev.add_argument("--json", action="store_true", help="print one JSON object")
        ev.set_defaults(func=cmd_evaluate)

    od = sub.add_parser(
        "odometry",
        help="odometry from a session's (or a CARMEN log's) sensors by one method (TUM "
        "trajectory or summary)",
        description="Each method gives one pose per record (per scan for a CARMEN log), at "
        "the record times, starting at the origin. Parameters default to the session's robot "
        "config; override them with --params FILE (flat TOML: name = value). --list shows the "
        "methods; --list --method NAME its parameters.",
    )
    od.add_argument(
        "source",
        nargs="?",
        type=Path,
        metavar="SOURCE",
        help="a session folder, or a CARMEN log (.log, .log.gz: its scans; the reference is "
        "its corrected poses)",
    )
    od.add_argument("--method", metavar="NAME", help="the odometry method (see --list)")
    od.add_argument("--list", action="store_true", help="list the methods and exit")
    od.add_argument("-o", "--out", type=Path, metavar="FILE.tum", help="write the trajectory")
    od.add_argument("--params", type=Path, metavar="FILE", help="parameter overrides (TOML)")
    od.add_argument(
        "--calibration-session",
        type=Path,
        metavar="DIR",
        help="calibrated: fit to this session (its simulation truth, or --calibration-gt)",
    )
    od.add_argument(
        "--calibration-gt", type=Path, metavar="FILE.tum", help="the calibration's ground truth"
    )
    od.add_argument(
        "--save-calibration",
        type=Path,
        metavar="FILE.toml",
        help="save the fitted parameters (a --params file for later runs)",
    )
    od.set_defaults(func=cmd_odometry)

    if sub.wants("train"):  # its module imports numpy: only when it runs
        from station.learned.command import add_train_arguments

        tr = sub.add_parser(
            "train",
            help="train the paper's odometry networks (PyTorch) on sessions with ground truth",
            description="The core paper's network (fully connected 32-32-16-3, ReLU, 10 % "
            "dropout) per sensor set, trained with teacher forcing on the ground-truth poses. "
            "Writes a model file (weights, input names, scalers, sensor set, variant, training "
            "config) for station.learned.load_model / predict_trajectory.",
        )
        add_train_arguments(tr)
        tr.set_defaults(func=cmd_train)

    sub.lazy("import", "station.lidar.command", "add_import_parser")
    sub.lazy("map", "station.lidar.map_command", "add_map_parser")

    if sub.wants("bridge"):
        from station.bridge.command import add_bridge_parser

        add_bridge_parser(sub, add_link_args)

    from station.interop.command import add_export_parser

    add_export_parser(sub)
    sub.lazy("console", "station.console.command", "add_parser")
    sub.lazy("slam", "station.slam.command", "add_slam_parser")
    return p


def _warn_damaged(folder: Path, damage: LogDamage) -> None:
    print(f"station: warning: {folder}: damaged log: {damage.summary()}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    args = build_parser(_command_of(argv)).parse_args(argv)
    from shared.keys import KeyFileError
    from shared.recordlog import LogFormatError
    from shared.session import report_damage_with
    from station.client import RobotError, RobotTimeout
    from station.config import StationConfigError

    report_damage_with(_warn_damaged)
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
    finally:
        report_damage_with(None)


if __name__ == "__main__":
    sys.exit(main())
