"""``station calibrate-camera``: camera intrinsics from ChArUco board images."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from station.commands.common import Console, console


def add_parser(sub: Any) -> None:
    """``calibrate-camera``."""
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
