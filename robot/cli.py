"""``robotd``: the robot daemon's command line."""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
from pathlib import Path
from typing import Any

from robot.config import Config, ConfigError, load_config
from robot.drive_source import DRIVE_CHOICES
from shared import __version__
from shared.errors import exit_code_for

DEFAULT_CONFIG = Path("/etc/robotd/robotd.toml")


def _config(args: argparse.Namespace) -> Config:
    path: Path | None = args.config
    if path is None and not args.sim:
        if not DEFAULT_CONFIG.exists():
            raise ConfigError(f"{DEFAULT_CONFIG}: no config file (pass --config FILE, or --sim)")
        path = DEFAULT_CONFIG
    overrides: dict[str, Any] = {}
    if getattr(args, "state_dir", None):
        overrides["state_dir"] = str(args.state_dir)
    if getattr(args, "seed", None) is not None:
        overrides["sim"] = {"seed": args.seed}
    if getattr(args, "rate", None) is not None:
        overrides["session"] = {"rate_hz": args.rate}
    server = {}
    for flag, key in (
        ("bind", "bind"),
        ("control_port", "control_port"),
        ("telemetry_port", "telemetry_port"),
        ("key_port", "key_port"),
    ):
        if getattr(args, flag, None) is not None:
            server[key] = getattr(args, flag)
    if server:
        overrides["server"] = server
    return load_config(path, overrides=overrides)


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="robot config file (TOML)")
    p.add_argument("--sim", action="store_true", help="the built-in simulated rig (no file needed)")
    p.add_argument("--seed", type=int, help="simulation seed (overrides sim.seed)")


def _add_drive_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    # --pattern / --script as in `station drive`; --drive / --drive-script kept as aliases
    g.add_argument(
        "--pattern",
        "--drive",
        dest="drive",
        choices=DRIVE_CHOICES,
        metavar="NAME",
        help=f"drive a built-in pattern: {', '.join(DRIVE_CHOICES)} (simulate's default: random)",
    )
    g.add_argument(
        "--script",
        "--drive-script",
        dest="drive_script",
        type=Path,
        metavar="FILE",
        help="drive a script of segments (TOML)",
    )


def raise_fd_limit() -> None:
    """Soft file-descriptor limit up to the hard one (systemd's unit sets LimitNOFILE)."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != hard:
        with contextlib.suppress(ValueError, OSError):
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))


def cmd_run(args: argparse.Namespace) -> int:
    from robot.clock import MonotonicClock
    from robot.daemon import Daemon
    from robot.drive_source import make_drive_source
    from robot.rig import build_rig

    cfg = _config(args)
    raise_fd_limit()
    rig = build_rig(cfg, MonotonicClock())
    daemon = Daemon(cfg, rig)
    drive = make_drive_source(
        cfg, rig, daemon.clock.now_ns(), pattern=args.drive, script=args.drive_script
    )
    extra = []
    if not args.no_server:
        from robot.server import ControlServer

        if args.insecure:
            print(
                "robotd: WARNING: --insecure: the control link is neither encrypted nor "
                "authenticated; anyone on the network can drive this robot",
                file=sys.stderr,
            )
        extra.append(ControlServer(daemon, insecure=args.insecure).serve)
        srv = cfg.server
        if not args.insecure and srv.key_port:
            from robot.key_server import KeyServer
            from robot.server import robot_keys

            public, _secret = robot_keys(cfg)
            extra.append(KeyServer(public, srv.bind, srv.key_port, srv.max_peers).serve)
    import asyncio  # here: `robotd simulate` (many runs a test) need not pay for it

    return asyncio.run(
        daemon.run(record_label=args.record, duration_s=args.duration, drive=drive, extra=extra)
    )


def cmd_keys(args: argparse.Namespace) -> int:
    from shared.atomic import write_atomic
    from shared.keys import (
        KeyFileError,
        fingerprint,
        holds_secret,
        init_keys,
        load_public,
        public_key_file,
    )

    cfg = _config(args)
    if args.keys_command == "init":
        public, secret = init_keys(cfg.keys_dir, "robot", force=args.force)
        print(f"robot key pair: {public} (public), {secret} (secret)")
        print(f"give {public} to each station (the station pins it: robot_key in its config)")
        print("authorize a station with: robotd keys authorize STATION.key")
    elif args.keys_command == "authorize":
        key = load_public(args.key)  # refuses anything that is not a key file
        if holds_secret(args.key):
            raise KeyFileError(
                f"{args.key}: holds a SECRET key; authorize the station's public .key file "
                "(the secret never leaves the station)"
            )
        name = args.name or args.key.name
        name = name if name.endswith(".key") else f"{name}.key"
        if Path(name).name != name or name.startswith(".") or "\x00" in name:
            raise KeyFileError(f"--name {name!r}: must be a plain file name (no folders, no dot)")
        cfg.authorized_keys_dir.mkdir(parents=True, exist_ok=True)
        dest = cfg.authorized_keys_dir / name
        write_atomic(dest, public_key_file(key))
        print(f"authorized {key.decode()} ({fingerprint(key)}) as {dest}")
    else:
        key = load_public(cfg.keys_dir / "robot.key")
        print(key.decode())
        print(fingerprint(key), file=sys.stderr)  # what station keys pin shows
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from robot.simulate import simulate
    from shared.session import SessionReader

    args.sim = args.config is None
    cfg = _config(args)
    pattern = args.drive if args.drive or args.drive_script else "random"
    m = simulate(
        cfg,
        duration_s=args.duration,
        out=args.out,
        label=args.label,
        pattern=pattern,
        script=args.drive_script,
        camera=not args.no_camera,
        progress=not args.quiet,
    )
    SessionReader(args.out)  # reads back what was written
    c = m.counts
    print(
        f"wrote {args.out}: {c.records} records, {c.frames} frames, {c.lidar_scans} LiDAR scans, "
        f"{c.bytes / 1e6:.1f} MB"
    )
    if m.stop_reason == "disk_full":
        print(
            f"robotd: disk full: the session was closed early at {c.records} records",
            file=sys.stderr,
        )
        return 3
    return 0


def cmd_simulate_charuco(args: argparse.Namespace) -> int:
    """ChArUco images from the simulated camera, for ``station calibrate-camera``."""
    from robot.devices.sim.camera_model import CameraModel
    from robot.devices.sim.charuco import write_charuco_images
    from shared.charuco_board import DEFAULT_BOARD

    if args.count < 1:
        raise ConfigError("simulate-charuco: --count must be at least 1")
    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"{args.out}: exists and is not a folder")
    args.sim = args.config is None
    cfg = _config(args)
    cam = cfg.sim.camera
    dev = cfg.devices.camera
    model = CameraModel.from_config(cam, dev.width, dev.height)
    paths = write_charuco_images(
        model,
        args.out,
        count=args.count,
        seed=cfg.sim.seed,
        supersample=cam.supersample,
        noise_sigma=cam.noise_sigma,
        jpeg_quality=dev.jpeg_quality,
    )
    print(
        f"wrote {len(paths)} ChArUco images ({dev.width}x{dev.height}) into {args.out}; "
        f"board {DEFAULT_BOARD.describe()} (the station's default)"
    )
    print(
        f"the simulated camera: fx = fy = {cam.focal_px:g} px, principal point "
        f"({(dev.width - 1) / 2:g}, {(dev.height - 1) / 2:g}), k1 = {cam.k1:g}, k2 = {cam.k2:g}"
    )
    print(f"calibrate with: station calibrate-camera {args.out} -o camera.json")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    """Open every configured device, read for a while, print what is found and what to fix."""
    from robot.devices.check import check_devices, format_table

    cfg = _config(args)
    rows = check_devices(cfg, seconds=args.seconds)
    print(format_table(rows))
    bad = [r for r in rows if not r.healthy]
    if bad:
        print(f"robotd check: {len(bad)} device(s) not healthy: {', '.join(r.device for r in bad)}")
        return 1
    print("robotd check: all devices healthy")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="robotd", description="odomlab robot daemon")
    p.add_argument("-v", "--verbose", action="store_true")
    p.add_argument("--version", action="version", version=f"robotd (odomlab) {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run the daemon")
    _add_config_args(run)
    run.add_argument("--state-dir", type=Path, help="where sessions live (overrides state_dir)")
    run.add_argument("--record", metavar="LABEL", help="start recording a session at once")
    run.add_argument("--duration", type=float, help="stop after this many seconds")
    _add_drive_args(run)
    run.add_argument(
        "--no-server", action="store_true", help="no control link (headless recording)"
    )
    run.add_argument(
        "--insecure",
        action="store_true",
        help="control link without encryption or authentication (prints a warning)",
    )
    run.add_argument("--bind", help="address for the control link (overrides server.bind)")
    run.add_argument("--control-port", type=int, help="overrides server.control_port")
    run.add_argument("--telemetry-port", type=int, help="overrides server.telemetry_port")
    run.add_argument("--key-port", type=int, help="overrides server.key_port (0: off)")
    run.set_defaults(func=cmd_run)

    keys = sub.add_parser("keys", help="the robot's CurveZMQ keys")
    keys_sub = keys.add_subparsers(dest="keys_command", required=True)
    for name, text in (
        ("init", "make the robot's key pair"),
        ("show", "print the public key"),
        ("authorize", "authorize a station's public key"),
    ):
        k = keys_sub.add_parser(name, help=text)
        _add_config_args(k)
        k.add_argument("--state-dir", type=Path, help="overrides state_dir")
        if name == "init":
            k.add_argument("--force", action="store_true", help="replace an existing key pair")
        if name == "authorize":
            k.add_argument("key", type=Path, metavar="STATION.key")
            k.add_argument("--name", help="file name in the authorized-keys folder")
    keys.set_defaults(func=cmd_keys)

    sim = sub.add_parser("simulate", help="write a simulated session on a virtual clock")
    sim.add_argument("--config", type=Path, help="robot config file (default: built-in sim)")
    sim.add_argument("--duration", type=float, required=True, help="seconds of simulated time")
    sim.add_argument("--rate", type=float, help="session rate in Hz (default: the config's)")
    _add_drive_args(sim)
    sim.add_argument("--no-camera", action="store_true", help="leave out the camera (fast)")
    sim.add_argument("--seed", type=int, help="simulation seed")
    sim.add_argument("--label", default="simulated")
    sim.add_argument("--out", type=Path, required=True, help="the session folder to create")
    sim.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    sim.set_defaults(func=cmd_simulate)

    ch = sub.add_parser(
        "simulate-charuco",
        help="ChArUco board images from the simulated camera (for station calibrate-camera)",
    )
    ch.add_argument("--config", type=Path, help="robot config file (default: built-in sim)")
    ch.add_argument("--out", type=Path, required=True, help="folder for the JPEG images")
    ch.add_argument("--count", type=int, default=20, help="number of images (default 20)")
    ch.add_argument("--seed", type=int, help="simulation seed (overrides sim.seed)")
    ch.set_defaults(func=cmd_simulate_charuco)

    chk = sub.add_parser("check", help="open every configured device and report what to fix")
    _add_config_args(chk)
    chk.add_argument("--seconds", type=float, default=3.0, help="how long to read (default 3)")
    chk.set_defaults(func=cmd_check)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="robotd: %(levelname)s: %(message)s",
    )
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        return 130
    except Exception as e:  # a user error is one line and 2; anything else a bug (a traceback)
        return exit_code_for("robotd", e)


if __name__ == "__main__":
    sys.exit(main())
