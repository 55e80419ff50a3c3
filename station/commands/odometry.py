"""``station evaluate``, ``odometry`` and ``train``: estimates and how good they are."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from station.commands.common import Console, console


def add_parser(sub: Any) -> None:
    """``evaluate``, ``odometry`` and ``train``."""
    _add_evaluate(sub)
    _add_odometry(sub)
    _add_train(sub)


def _add_evaluate(sub: Any) -> None:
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


def _add_odometry(sub: Any) -> None:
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


def _add_train(sub: Any) -> None:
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
