"""``station survey check`` and ``markers``: the arena's survey file and its printable markers."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from station.commands.common import console


def add_parser(sub: Any) -> None:
    """``survey check`` and ``markers``."""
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
