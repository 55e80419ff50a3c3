"""``station groundtruth``: run the pipeline on a session, a video or an image folder."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

from shared.groundtruth.mapping import Intrinsics
from shared.survey import Survey, load_survey
from shared.survey_check import check_survey
from station.groundtruth import outputs
from station.groundtruth.pipeline import GroundTruth, Options, run_random_access, run_video
from station.groundtruth.sources import ImageFolderFrames, SessionFrames, SourceError, VideoFrames
from station.groundtruth.track import TrackOptions


def load_intrinsics(path: Path | None) -> Intrinsics | None:
    if path is None:
        return None
    from station.camera_calibration import load_camera

    cam = load_camera(path)
    return Intrinsics(cam.K, cam.dist, cam.width, cam.height, f"calibrated: {path}", cam.std)


def _check_survey(survey: Survey, force: bool) -> list[str]:
    """The checks of `station survey check`: errors stop the run unless ``force``."""
    errors = [p for p in check_survey(survey) if p.severity == "error"]
    if not errors:
        return []
    first = f"{errors[0].where}: {errors[0].message}"
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    if not force:
        raise SourceError(
            f"{survey.source}: {first}{more}; fix the survey (`station survey check "
            f"{survey.source}` lists every problem) or pass --force"
        )
    return [f"--force: running on a survey with errors: {survey.source}: {first}{more}"]


def _progress(console: Console) -> Progress:
    return Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        "frames",
        TimeRemainingColumn(),
        console=console,
        transient=True,
    )


def add_parser(sub: Any) -> None:
    g = sub.add_parser("groundtruth", help="ground truth from the overhead camera")
    g.add_argument("session", nargs="?", type=Path, metavar="SESSION_DIR", help="a session folder")
    g.add_argument("--video", type=Path, help="a video file or a folder of images instead")
    g.add_argument("--survey", type=Path, help="arena survey (default: the session's own)")
    g.add_argument("--timestamps", type=Path, help="CSV of frame times (t_ns, t_s or t)")
    g.add_argument("--fps", type=float, default=0.0, help="frame rate of an image folder")
    g.add_argument("--camera", type=Path, help="camera intrinsics from station calibrate-camera")
    g.add_argument("-o", "--out", type=Path, help="output folder (session) or CSV file (video)")
    g.add_argument("--max-gap", type=float, default=0.5, help="longest gap filled, s (default 0.5)")
    g.add_argument(
        "--workers", type=int, default=2, help="processes for the per-frame work (default 2)"
    )
    g.add_argument("--json", action="store_true", help="print the calibration report as JSON")
    g.add_argument(
        "--force",
        action="store_true",
        help="run even on a survey that `station survey check` rejects (with a warning)",
    )
    g.set_defaults(func=cmd_groundtruth)


def cmd_groundtruth(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    opts = Options(workers=max(1, args.workers), track=TrackOptions(max_gap_s=args.max_gap))
    intrinsics = load_intrinsics(args.camera)
    gt: GroundTruth
    record_seq = None
    if args.video is not None:
        if args.survey is None:
            raise SourceError("--video needs --survey FILE")
        if args.out is None:
            raise SourceError("--video needs -o OUT.csv")
        survey = load_survey(args.survey)
        src: Any = (
            ImageFolderFrames(args.video, args.timestamps, args.fps)
            if args.video.is_dir()
            else VideoFrames(args.video, args.timestamps, args.fps)
        )
        csv_path = args.out
        stem = csv_path.with_suffix("")
        paths = (
            csv_path,
            stem.with_suffix(".tum"),
            Path(f"{stem}.calibration.json"),
            Path(f"{stem}.calibration.png"),
        )
    else:
        if args.session is None:
            raise SourceError("give a SESSION_DIR, or --video FILE --survey FILE")
        src = SessionFrames(args.session)
        survey = load_survey(args.survey) if args.survey else src.survey()
        record_seq = src.record_seq
        out = args.out or args.session / "groundtruth"
        out.mkdir(parents=True, exist_ok=True)
        paths = (
            out / "groundtruth.csv",
            out / "groundtruth.tum",
            out / "calibration.json",
            out / "calibration.png",
        )
    survey_warnings = _check_survey(survey, args.force)
    paths[0].parent.mkdir(parents=True, exist_ok=True)
    with _progress(console) as bar:
        task = bar.add_task("ground truth", total=len(src.times_ns))

        def advance(k: int) -> None:
            bar.update(task, advance=k)

        if isinstance(src, VideoFrames):
            gt = run_video(src, survey, intrinsics, opts, advance)
        else:
            gt = run_random_access(src, survey, intrinsics, opts, advance)
    gt.warnings[:0] = survey_warnings
    outputs.write_csv(gt, paths[0], record_seq)
    tr = gt.track
    outputs.write_tum(tr.t_ns, tr.x, tr.y, tr.theta, paths[1])
    rep = outputs.write_report(gt, survey, paths[2])
    outputs.plot_arena(gt, survey, paths[3], f"ground truth: {src.name}")
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0
    cov = rep["coverage"]
    c0 = rep["calibrations"][0]
    console.print(
        f"ground truth for {gt.frames} frames: {cov['detected']:.1%} detected, "
        f"{cov['interpolated']:.1%} interpolated, {cov['missing']:.1%} missing; "
        f"{rep['rejected_detections']} outliers rejected",
        highlight=False,
    )
    console.print(
        f"calibration: held-out RMSE {c0['held_out_rmse_mm']:.2f} mm over "
        f"{len(c0['held_out_residual_mm'])} floor markers; camera at x {c0['camera']['x']:.3f}, "
        f"y {c0['camera']['y']:.3f}, height {c0['camera']['height']:.3f} m "
        f"({c0['camera']['intrinsics']})",
        highlight=False,
    )
    fit = c0["camera_fit"]
    console.print(
        f"camera: {fit['mode']}; height {fit['height_m']:.3f} ± {fit['height_sigma_m']:.3f} m; "
        f"height correction within {fit['possible_error_mm']:.1f} mm (2 sigma) at the edge",
        highlight=False,
    )
    for w in gt.warnings:
        console.print(f"[yellow]warning:[/] {w}")
    for p in paths:
        console.print(f"wrote {p}", highlight=False)
    return 0
