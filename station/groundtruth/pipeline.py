"""The ground-truth pipeline: calibrate over the frames, watch for a bumped camera,
find the robot in every frame (on all cores), then track.

Per-frame work is independent but for the ROI search, which only needs the
previous frame: frames are split into a few contiguous blocks, one per worker
process, and each worker opens the source itself (no frames cross processes).
"""

from __future__ import annotations

import itertools
import math
import multiprocessing
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from shared.errors import InputError, UserError
from shared.groundtruth.calibration import Calibration, calibrate, observe_floor
from shared.groundtruth.detect import detect_markers, make_detector
from shared.groundtruth.mapping import Intrinsics
from shared.groundtruth.pose import PoseEstimator
from shared.survey import Survey
from station.groundtruth.detection import Detection, FrameDetector
from station.groundtruth.sources import (
    RandomAccessFrames,
    SourceSpec,
    VideoFrames,
    open_source,
)
from station.groundtruth.track import Track, TrackOptions, track

U8 = npt.NDArray[np.uint8]
#: Frames whose robot-marker corners go into the camera fit, every k-th of the session
#: (a shorter session gives every frame: its camera fit needs them more than speed).
ROBOT_CALIBRATION_FRAMES = 300
#: Below this share of frames with the robot marker, the run says which markers it saw.
LOW_DETECTION = 0.5
#: A possible height-correction error above this makes the estimated-camera note a warning.
POSSIBLE_ERROR_WARN_M = 0.002
Progress = Callable[[int], None]  # called with the number of frames just done


@dataclass(frozen=True)
class Options:
    calibration_frames: int = 60
    bump_check_s: float = 2.0  # how often to look at the floor markers for a moved camera
    bump_px: float = 1.5  # median floor-marker shift that means the camera moved
    workers: int = field(default_factory=lambda: min(2, os.cpu_count() or 1))
    track: TrackOptions = field(default_factory=TrackOptions)


@dataclass(frozen=True)
class Segment:
    """Frames [start, stop) seen with one calibration (a bumped camera starts a new one)."""

    start: int
    stop: int
    calibration: Calibration


@dataclass(frozen=True)
class GroundTruth:
    track: Track
    segments: list[Segment]
    bumps: list[dict[str, float]]  # {"frame", "t_s", "shift_px"}
    warnings: list[str]
    frames: int


def _even(indices: range, n: int) -> list[int]:
    if len(indices) <= n:
        return list(indices)
    return sorted({indices[round(k)] for k in np.linspace(0, len(indices) - 1, n)})


def _floor_shift(
    gray: U8, detector: cv2.aruco.ArucoDetector, ref: dict[int, npt.NDArray[np.float64]]
) -> float | None:
    found = detect_markers(gray, detector)
    shifts = [
        float(np.linalg.norm(found[i] - c, axis=1).mean()) for i, c in ref.items() if i in found
    ]
    return float(np.median(shifts)) if len(shifts) >= 3 else None


# -- worker side ----------------------------------------------------------------------------

_worker: tuple[RandomAccessFrames, FrameDetector] | None = None


def _init_worker(spec: SourceSpec, survey: Survey, stride: int) -> None:
    global _worker
    cv2.setNumThreads(1)  # one process per core already
    _worker = (open_source(spec), FrameDetector(survey, stride))


def _measure_block(start: int, stop: int) -> list[Detection]:
    assert _worker is not None
    source, det = _worker
    det.tracker.last = det.tracker.prev = None
    return [det.detect(i, source.gray(i)) for i in range(start, stop)]


def _blocks(start: int, stop: int, parts: int) -> list[tuple[int, int]]:
    edges = np.linspace(start, stop, parts + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in itertools.pairwise(edges) if b > a]


# -- the pipeline ---------------------------------------------------------------------------


def track_segments(
    times: npt.NDArray[np.int64],
    dets: list[Detection],
    segments: list[Segment],
    survey: Survey,
    opts: Options,
) -> Track:
    """Poses from the detected corners, each segment through its own calibration."""
    meas: list[tuple[float, float, float, float] | None] = [None] * len(dets)
    extra = np.zeros(len(dets))
    h = survey.robot_marker.height
    for seg in segments:
        cal = seg.calibration
        est = PoseEstimator(cal.mapping, survey)
        nadir = cal.mapping.camera_xy
        for i in range(seg.start, seg.stop):
            c = dets[i].corners
            if c is None:
                continue
            m = est.from_corners(c)
            meas[i] = (m.x, m.y, m.theta, m.rms_m)
            off = np.array([[m.x - nadir[0], m.y - nadir[1]]])
            extra[i] = float(cal.camera_fit.parallax_sigma(off, h)[0])
    sigma = max(s.calibration.cv.rmse for s in segments)
    half_diag = survey.robot_marker.size / math.sqrt(2.0)
    # metres per pixel at the marker, the coarsest of the segments' cameras
    pixel_m = max(
        (s.calibration.mapping.camera_height - h) / float(s.calibration.intrinsics.K[0, 0])
        for s in segments
    )
    return track(
        times,
        meas,
        sigma_corner_m=sigma,
        marker_half_diagonal_m=half_diag,
        opts=opts.track,
        sigma_extra=extra,
        pixel_m=pixel_m,
    )


def _robot_px(dets: list[Detection], start: int, stop: int) -> npt.NDArray[np.float64]:
    got = [d.calibration_corners for d in dets[start:stop] if d.calibration_corners is not None]
    return np.stack(got) if got else np.zeros((0, 4, 2))


def _calibrate_range(
    frames: Iterable[U8],
    survey: Survey,
    intrinsics: Intrinsics | None,
    robot_px: npt.NDArray[np.float64] | None = None,
) -> Calibration:
    return calibrate(observe_floor(frames, survey), survey, intrinsics, robot_px)


def detect_all(
    source: RandomAccessFrames, survey: Survey, opts: Options, progress: Progress | None
) -> list[Detection]:
    """The robot marker's corners in every frame, on all cores."""
    n = len(source.times_ns)
    stride = max(1, n // ROBOT_CALIBRATION_FRAMES)
    jobs = _blocks(0, n, max(1, opts.workers) * 4)
    results: dict[int, list[Detection]] = {}
    if opts.workers <= 1:
        _init_worker(source.spec(), survey, stride)
        for a, b in jobs:
            results[a] = _measure_block(a, b)
            if progress:
                progress(b - a)
    else:
        # spawn, not fork: OpenCV's thread pool in this process does not survive a fork
        with ProcessPoolExecutor(
            opts.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(source.spec(), survey, stride),
        ) as pool:
            futures = {pool.submit(_measure_block, a, b): (a, b) for a, b in jobs}
            for fut, (a, b) in futures.items():
                results[a] = fut.result()
                if progress:
                    progress(b - a)
    return [d for a, _b in jobs for d in results[a]]


def run_random_access(
    source: RandomAccessFrames,
    survey: Survey,
    intrinsics: Intrinsics | None,
    opts: Options = Options(),
    progress: Progress | None = None,
) -> GroundTruth:
    n = len(source.times_ns)
    if n == 0:
        raise InputError(f"{source.name}: no camera frames")
    warnings: list[str] = []
    times = source.times_ns
    dets = detect_all(source, survey, opts, progress)
    floor_frames = _even(range(n), opts.calibration_frames)
    cal = _calibrate_range(
        (g for i in floor_frames if (g := source.gray(i)) is not None),
        survey,
        intrinsics,
        _robot_px(dets, 0, n),
    )
    # bumped camera: the floor markers moved in the image
    detector = make_detector(survey.dictionary)
    # the reference is where the markers were at the start (not the calibration's median,
    # which would mix the views before and after a bump)
    ref = observe_floor(
        (g for i in range(min(n, 5)) if (g := source.gray(i)) is not None), survey
    ).median()
    step = max(1, int(np.searchsorted(times, times[0] + opts.bump_check_s * 1e9)))
    bumps: list[dict[str, float]] = []
    starts = [0]
    for i in range(step, n, step):
        gray = source.gray(i)
        shift = None if gray is None else _floor_shift(gray, detector, ref)
        if shift is not None and shift > opts.bump_px:
            # find the first frame after the last good check that shows the shift
            j = i - step + 1
            while j < i:
                g = source.gray(j)
                s = None if g is None else _floor_shift(g, detector, ref)
                if s is not None and s > opts.bump_px:
                    break
                j += 1
            bumps.append({"frame": j, "t_s": (times[j] - times[0]) / 1e9, "shift_px": shift})
            starts.append(j)
            ref_gray = source.gray(min(n - 1, j + 1))
            if ref_gray is not None:
                ref = {k: v for k, v in detect_markers(ref_gray, detector).items() if k in ref}
    segments: list[Segment] = []
    for k, start in enumerate(starts):
        stop = starts[k + 1] if k + 1 < len(starts) else n
        if len(starts) == 1:
            segments.append(Segment(start, stop, cal))
            continue
        # the camera moved: every stretch gets a calibration of its own frames only
        try:
            c = _calibrate_range(
                (
                    g
                    for i in _even(range(start, stop), opts.calibration_frames)
                    if (g := source.gray(i)) is not None
                ),
                survey,
                intrinsics,
                _robot_px(dets, start, stop),
            )
            segments.append(Segment(start, stop, c))
        except ValueError as e:
            warnings.append(
                f"frames {start}-{stop - 1}: camera moved and could not be "
                f"recalibrated ({e}); using the first calibration"
            )
            segments.append(Segment(start, stop, cal))
    for bump in bumps:
        warnings.append(
            f"camera moved at frame {bump['frame']} (t = {bump['t_s']:.1f} s, "
            f"floor markers shifted {bump['shift_px']:.1f} px): recalibrated from there"
        )
    return GroundTruth(
        track_segments(times, dets, segments, survey, opts),
        segments,
        bumps,
        warnings + view_warnings(cal) + _frame_warnings(source, dets, survey, cal),
        n,
    )


def run_video(
    source: VideoFrames,
    survey: Survey,
    intrinsics: Intrinsics | None,
    opts: Options = Options(),
    progress: Progress | None = None,
) -> GroundTruth:
    """A video file: one pass (in this process) finds the robot and samples the floor."""
    n = len(source.times_ns)
    sample = set(_even(range(n), opts.calibration_frames))
    det = FrameDetector(survey, max(1, n // ROBOT_CALIBRATION_FRAMES))
    floor: list[U8] = []
    dets: list[Detection] = []
    for i, gray in source.frames():
        dets.append(det.detect(i, gray))
        if i in sample:
            floor.append(gray)
        if progress:
            progress(1)
    dets.extend([Detection("undecodable", None, None)] * (n - len(dets)))
    cal = _calibrate_range(floor, survey, intrinsics, _robot_px(dets, 0, n))
    seg = [Segment(0, n, cal)]
    return GroundTruth(
        track_segments(source.times_ns, dets, seg, survey, opts),
        seg,
        [],
        source.warnings + view_warnings(cal) + _frame_warnings(source, dets, survey, cal),
        n,
    )


class RobotMarkerNotFound(UserError, ValueError):
    """Not once: the survey's robot marker id (or dictionary) is wrong, or the robot was away."""


def _names(source: RandomAccessFrames | VideoFrames, idx: list[int], limit: int = 5) -> str:
    shown = ", ".join(source.frame_name(i) for i in idx[:limit])
    return shown + (f" and {len(idx) - limit} more" if len(idx) > limit else "")


def robot_marker_report(dets: list[Detection], survey: Survey, cal: Calibration) -> str | None:
    """When the robot marker was rarely found: which ids were seen instead, and how often."""
    found = sum(d.corners is not None for d in dets)
    if found >= LOW_DETECTION * max(1, len(dets)):
        return None
    obs = cal.observations
    others = sorted(obs.other_ids.items(), key=lambda kv: -kv[1])
    seen = (
        ", ".join(f"id {i} in {k} of {obs.frames}" for i, k in others[:5])
        if others
        else "no marker but the floor markers"
    )
    rid = survey.robot_marker.id
    hint = (
        f"; is robot_marker.id in {survey.source} {others[0][0]} rather than {rid}?"
        if others
        else "; check robot_marker.id and the dictionary in the survey"
    )
    return (
        f"robot marker id {rid} found in {found} of {len(dets)} frames; in the calibration "
        f"frames the detector saw {seen}{hint}"
    )


def _frame_warnings(
    source: RandomAccessFrames | VideoFrames,
    dets: list[Detection],
    survey: Survey,
    cal: Calibration,
) -> list[str]:
    out = []
    for status, what in (("undecodable", "could not be decoded"), ("blank", "are blank")):
        idx = [i for i, d in enumerate(dets) if d.status == status]
        if idx:
            out.append(
                f"{len(idx)} frames {what} (no pose for them): {_names(source, idx)}; "
                "replace or remove them"
            )
    rep = robot_marker_report(dets, survey, cal)
    if rep and not any(d.corners is not None for d in dets):
        raise RobotMarkerNotFound(rep)
    if rep:
        out.append(rep)
    return out


def view_warnings(cal: Calibration) -> list[str]:
    out = list(cal.warnings)
    if cal.flagged:
        out.append(
            f"floor markers {cal.flagged} left out: their held-out residual says the "
            "survey entry (or the marker on the floor) is wrong"
        )
    if cal.unseen:
        out.append(f"floor markers {cal.unseen} were never seen")
    fit = cal.camera_fit
    if cal.intrinsics.source.startswith("estimated"):
        worst = cal.possible_error_m
        out.append(
            f"camera estimated from {fit.mode.removeprefix('estimated from ')}: height "
            f"{fit.height:.3f} ± {fit.height_sigma:.3f} m, so the height correction may be off by "
            f"up to {worst * 1e3:.1f} mm (2 sigma) at the edge of the view"
            + (
                ": add the camera's measured height to the survey ([camera] height) or run "
                "`station calibrate-camera`"
                if worst > POSSIBLE_ERROR_WARN_M
                else ""
            )
        )
    return out
