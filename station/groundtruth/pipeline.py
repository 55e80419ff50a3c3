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

from shared.groundtruth.calibration import Calibration, calibrate, observe_floor
from shared.groundtruth.detect import detect_markers, make_detector
from shared.groundtruth.mapping import Intrinsics
from shared.groundtruth.pose import PoseEstimator
from shared.survey import Survey
from station.groundtruth.sources import (
    RandomAccessFrames,
    SourceSpec,
    VideoFrames,
    open_source,
)
from station.groundtruth.track import Track, TrackOptions, track

U8 = npt.NDArray[np.uint8]
Measurement = tuple[float, float, float, float] | None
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

_worker: tuple[RandomAccessFrames, dict[int, PoseEstimator]] | None = None


def _init_worker(spec: SourceSpec, survey: Survey, calibrations: dict[int, Calibration]) -> None:
    global _worker
    cv2.setNumThreads(1)  # one process per core already
    _worker = (
        open_source(spec),
        {k: PoseEstimator(c.mapping, survey) for k, c in calibrations.items()},
    )


def _measure_block(seg: int, start: int, stop: int) -> list[Measurement]:
    assert _worker is not None
    source, estimators = _worker
    est = estimators[seg]
    est.tracker.last = None
    out: list[Measurement] = []
    for i in range(start, stop):
        gray = source.gray(i)
        m = est.estimate(gray) if gray is not None else None
        out.append(None if m is None else (m.x, m.y, m.theta, m.rms_m))
    return out


def _blocks(start: int, stop: int, parts: int) -> list[tuple[int, int]]:
    edges = np.linspace(start, stop, parts + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in itertools.pairwise(edges) if b > a]


# -- the pipeline ---------------------------------------------------------------------------


def _track(
    times: npt.NDArray[np.int64],
    meas: list[Measurement],
    cals: list[Calibration],
    survey: Survey,
    opts: Options,
) -> Track:
    sigma = max(c.cv.rmse for c in cals)
    half_diag = survey.robot_marker.size / math.sqrt(2.0)
    return track(
        times, meas, sigma_corner_m=sigma, marker_half_diagonal_m=half_diag, opts=opts.track
    )


def _calibrate_range(
    frames: Iterable[U8], survey: Survey, intrinsics: Intrinsics | None
) -> Calibration:
    return calibrate(observe_floor(frames, survey), survey, intrinsics)


def run_random_access(
    source: RandomAccessFrames,
    survey: Survey,
    intrinsics: Intrinsics | None,
    opts: Options = Options(),
    progress: Progress | None = None,
) -> GroundTruth:
    n = len(source.times_ns)
    if n == 0:
        raise ValueError(f"{source.name}: no camera frames")
    warnings: list[str] = []
    times = source.times_ns
    cal = _calibrate_range(
        (g for i in _even(range(n), opts.calibration_frames) if (g := source.gray(i)) is not None),
        survey,
        intrinsics,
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
    cals = {k: s.calibration for k, s in enumerate(segments)}
    jobs = [
        (k, a, b)
        for k, s in enumerate(segments)
        for a, b in _blocks(s.start, s.stop, max(1, opts.workers) * 4)
    ]
    results: dict[tuple[int, int], list[Measurement]] = {}
    if opts.workers <= 1:
        _init_worker(source.spec(), survey, cals)
        for k, a, b in jobs:
            results[(k, a)] = _measure_block(k, a, b)
            if progress:
                progress(b - a)
    else:
        # spawn, not fork: OpenCV's thread pool in this process does not survive a fork
        with ProcessPoolExecutor(
            opts.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(source.spec(), survey, cals),
        ) as pool:
            futures = {pool.submit(_measure_block, k, a, b): (k, a, b) for k, a, b in jobs}
            for fut, (k, a, b) in futures.items():
                results[(k, a)] = fut.result()
                if progress:
                    progress(b - a)
    meas: list[Measurement] = []
    for k, a, _b in jobs:
        meas.extend(results[(k, a)])
    return GroundTruth(
        _track(times, meas, list(cals.values()), survey, opts),
        segments,
        bumps,
        warnings + _view_warnings(cal),
        n,
    )


def run_video(
    source: VideoFrames,
    survey: Survey,
    intrinsics: Intrinsics | None,
    opts: Options = Options(),
    progress: Progress | None = None,
) -> GroundTruth:
    """A video file: one pass to calibrate, one pass to measure (in this process)."""
    n = len(source.times_ns)
    sample = set(_even(range(n), opts.calibration_frames))
    cal = _calibrate_range((g for _i, g in source.frames(sample)), survey, intrinsics)
    est = PoseEstimator(cal.mapping, survey)
    meas: list[Measurement] = []
    for _i, gray in source.frames():
        m = est.estimate(gray)
        meas.append(None if m is None else (m.x, m.y, m.theta, m.rms_m))
        if progress:
            progress(1)
    meas.extend([None] * (n - len(meas)))
    return GroundTruth(
        _track(source.times_ns, meas, [cal], survey, opts),
        [Segment(0, n, cal)],
        [],
        _view_warnings(cal),
        n,
    )


def _view_warnings(cal: Calibration) -> list[str]:
    out = []
    if cal.flagged:
        out.append(
            f"floor markers {cal.flagged} left out: their held-out residual says the "
            "survey entry (or the marker on the floor) is wrong"
        )
    if cal.unseen:
        out.append(f"floor markers {cal.unseen} were never seen")
    if cal.intrinsics.source.startswith("estimated"):
        out.append(
            "camera intrinsics estimated from the floor markers: run "
            "`station calibrate-camera` for the best parallax correction"
        )
    return out
