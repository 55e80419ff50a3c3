"""``station train``: train the paper's odometry networks on sessions with ground truth.

Imports nothing heavy at module level: ``station``'s parser calls
:func:`add_train_arguments` for every command, and PyTorch (an optional
extra) is only imported when ``train`` actually runs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from shared.errors import MissingFileError
from station.learned.data import SENSOR_SETS, SIM, VARIANTS, LearnedError

_DEFAULTS = {"epochs": 60, "batch_size": 1024, "lr": 3e-3, "seed": 0, "threads": 2}


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "sessions",
        nargs="+",
        type=Path,
        metavar="SESSION_DIR",
        help="training sessions, or data sets from station dataset (their sessions)",
    )
    p.add_argument(
        "--sensors",
        required=True,
        choices=(*SENSOR_SETS, "all"),
        help="the sensor set; all = the paper's five, one model file each",
    )
    p.add_argument(
        "--variant",
        choices=VARIANTS,
        default="paper",
        help="paper: world-frame motion, heading input (as published); body: motion in the "
        "robot's frame, rotated by the heading, no heading input (default paper)",
    )
    p.add_argument(
        "--gt",
        action="append",
        metavar="sim|TUM_OR_CSV",
        help="ground truth: sim (the simulation truth, default), or a TUM/CSV file on the "
        "records' clock; once for all sessions (a relative path is looked up in each "
        "session folder first, e.g. groundtruth/groundtruth.csv) or once per session",
    )
    p.add_argument(
        "--epochs", type=int, default=_DEFAULTS["epochs"], metavar="N", help="(default 60)"
    )
    p.add_argument(
        "--batch-size",
        type=int,
        default=_DEFAULTS["batch_size"],
        metavar="N",
        help="(default 1024)",
    )
    p.add_argument(
        "--lr", type=float, default=_DEFAULTS["lr"], help="Adam's initial rate (default 0.003)"
    )
    p.add_argument(
        "--seed", type=int, default=_DEFAULTS["seed"], help="weights and batches (default 0)"
    )
    p.add_argument(
        "--threads", type=int, default=_DEFAULTS["threads"], help="torch threads (default 2)"
    )
    p.add_argument(
        "-o",
        "--out",
        type=Path,
        required=True,
        metavar="MODEL.pt",
        help="the model file; with --sensors all, MODEL.<set>.pt for each set",
    )


def resolve_gt(sessions: list[Path], gts: list[str] | None) -> list[str | Path]:
    """One ground-truth source per session from the ``--gt`` values (see the option's help)."""
    values = gts or [SIM]
    if len(values) not in (1, len(sessions)):
        raise LearnedError(
            f"--gt given {len(values)} times for {len(sessions)} sessions (give it once, "
            "or once per session)"
        )
    if len(values) == 1:
        values = values * len(sessions)
    out: list[str | Path] = []
    for folder, v in zip(sessions, values, strict=True):
        if v == SIM:
            out.append(SIM)
            continue
        p = Path(v)
        inside = folder / p
        if not p.is_absolute() and inside.exists():
            out.append(inside)
        elif p.exists():
            out.append(p)
        else:
            raise MissingFileError(f"{v}: no such ground-truth file (nor {inside})")
    files = [g for g in out if isinstance(g, Path)]
    if len(set(files)) < len(files):
        raise LearnedError(
            "the same ground-truth file for several sessions: give --gt once per session, "
            "or a path relative to each session folder"
        )
    return out


def model_paths(out: Path, sensor_sets: list[str]) -> list[Path]:
    if len(sensor_sets) == 1:
        return [out]
    return [out.with_name(f"{out.stem}.{s}{out.suffix or '.pt'}") for s in sensor_sets]


def run_train(args: argparse.Namespace) -> int:
    try:
        import torch  # noqa: F401  (only to give a clear message when it is missing)
    except ImportError:
        print(
            "station: train needs PyTorch: pip install 'odomlab[learned]' (torch==2.13.0)",
            file=sys.stderr,
        )
        return 2
    from station.learned.data import load_session_data
    from station.learned.model import save_model
    from station.learned.training import TrainConfig, train

    sensor_sets = list(SENSOR_SETS) if args.sensors == "all" else [args.sensors]
    try:
        cfg = TrainConfig(
            epochs=args.epochs,
            batch_size=args.batch_size,
            lr=args.lr,
            seed=args.seed,
            threads=args.threads,
        )
    except ValueError as e:
        raise LearnedError(str(e)) from None
    for s in args.sessions:
        if not s.is_dir():
            raise MissingFileError(f"{s}: no such session folder")
    paths = model_paths(args.out, sensor_sets)
    for p in paths:
        if not p.parent.is_dir():
            raise MissingFileError(f"{p.parent}: no such folder for the model file")
    t0 = time.perf_counter()
    from station.learned.parquet import ParquetRecords, is_dataset

    sets = [s for s in args.sessions if is_dataset(s)]
    folders = [s for s in args.sessions if not is_dataset(s)]
    if sets and args.gt:
        raise LearnedError(f"{sets[0]}: a data set carries its own ground truth: no --gt")
    gts = resolve_gt(folders, args.gt) if folders else []
    data = [load_session_data(s, g) for s, g in zip(folders, gts, strict=True)]
    for d in sets:
        data.extend(ParquetRecords(d).sessions)
    read_s = time.perf_counter() - t0
    records = sum(len(d) for d in data)
    print(f"read {len(data)} session(s), {records} records, in {read_s:.1f} s")
    total = 0.0
    for sensors, path in zip(sensor_sets, paths, strict=True):
        model = train(data, sensors, args.variant, cfg)
        c = model.config
        save_model(model, path)
        total += c["train_seconds"]
        print(
            f"{model.name}: {c['samples']} samples, {cfg.epochs} epochs, "
            f"trained in {c['train_seconds']:.1f} s (loss {c['final_loss']:.4f}) -> {path}"
        )
    if len(sensor_sets) > 1:
        print(f"trained {len(sensor_sets)} networks in {total:.1f} s (training only)")
    return 0
