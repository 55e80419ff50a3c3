"""Calibrate the image-to-floor map from many frames of a session.

The floor markers do not move, so their corners are detected in many frames
and the median taken: it averages out sensor noise and JPEG artefacts, and a
marker the robot hides in some frames is seen in the others.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from shared.errors import UserError
from shared.groundtruth.camera_check import CameraCheck, check_camera
from shared.groundtruth.camera_fit import CameraFit, fit_camera
from shared.groundtruth.detect import detect_markers, make_detector
from shared.groundtruth.mapping import (
    CrossValidation,
    FloorMapping,
    Groups,
    Intrinsics,
    cross_validate,
    find_bad_markers,
    fit_mapping,
)
from shared.survey import Survey

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class FloorObservations:
    """Per floor marker, its corners in every frame it was seen in: id -> (n, 4, 2)."""

    corners: dict[int, F64]
    frames: int
    image_size: tuple[int, int]
    #: markers the survey does not list: id -> frames it was seen in (a wrong robot id shows)
    other_ids: dict[int, int] = field(default_factory=dict)

    def median(self) -> dict[int, F64]:
        return {i: np.median(c, axis=0) for i, c in self.corners.items()}


def observe_floor(frames: Iterable[npt.NDArray[np.uint8]], survey: Survey) -> FloorObservations:
    detector = make_detector(survey.dictionary)
    floor_ids = {m.id for m in survey.floor_markers}
    seen: dict[int, list[F64]] = {}
    other: dict[int, int] = {}
    n = 0
    size = (0, 0)
    for gray in frames:
        n += 1
        size = (gray.shape[1], gray.shape[0])
        for i, c in detect_markers(gray, detector).items():
            if i in floor_ids:
                seen.setdefault(i, []).append(c)
            elif i != survey.robot_marker.id:
                other[i] = other.get(i, 0) + 1
    return FloorObservations({i: np.stack(v) for i, v in seen.items()}, n, size, other)


@dataclass(frozen=True)
class Calibration:
    mapping: FloorMapping
    cv: CrossValidation
    intrinsics: Intrinsics
    flagged: list[int]  # markers left out because their held-out residual was too large
    unseen: list[int]  # surveyed markers never detected
    observations: FloorObservations
    camera_fit: CameraFit
    #: 2 sigma of the robot's height correction at the worst floor marker corner, m
    possible_error_m: float
    #: a camera file checked against the arena (None: no file given)
    camera_check: CameraCheck | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def used(self) -> list[int]:
        return sorted(self.cv.held_out)


class CalibrationError(UserError, ValueError):
    pass


def calibrate(
    obs: FloorObservations,
    survey: Survey,
    intrinsics: Intrinsics | None = None,
    robot_px: F64 | None = None,
) -> Calibration:
    """The floor map, with the camera fitted to everything known (``camera_fit``).

    ``robot_px`` (n, 4, 2): the robot marker's corners in n frames, which pin
    the camera's height when its intrinsics are estimated. Markers at a height
    (on a box, a wall) help the camera fit but are not on the floor, so the
    floor map's spline leaves them out.
    """
    med = obs.median()
    groups: Groups = {}
    raised: Groups = {}
    heights: dict[int, float] = {}
    for m in survey.floor_markers:
        if m.id in med:
            (raised if m.height else groups)[m.id] = (med[m.id], m.corners)
            heights[m.id] = m.height
    floor_ids = [m.id for m in survey.floor_markers if not m.height]
    unseen = sorted(m.id for m in survey.floor_markers if m.id not in med)
    if len(groups) < 5:
        raise CalibrationError(
            f"only {len(groups)} of {len(floor_ids)} floor markers were seen in "
            f"{obs.frames} frames; at least 5 are needed (unseen: {unseen})"
        )
    flagged, cv, intr = find_bad_markers(groups, intrinsics, obs.image_size)
    used = {**{i: g for i, g in groups.items() if i not in flagged}, **raised}
    ids = sorted(used)
    img = np.concatenate([used[i][0] for i in ids])
    obj = np.concatenate([np.c_[used[i][1], np.full(4, heights[i])] for i in ids])
    robot = np.zeros((0, 4, 2)) if robot_px is None else robot_px
    fit = fit_camera(
        obj,
        img,
        robot,
        survey,
        intr,
        fixed=intrinsics is not None,
        use_markers_at_height=bool(raised),
    )
    check = None
    warnings = []
    if intrinsics is not None:
        # the file against what the arena says of the same camera
        free = fit_camera(
            obj, img, robot, survey, intr, fixed=False, use_markers_at_height=bool(raised)
        )
        check = check_camera(intrinsics, fit, free, survey.robot_marker.size)
        if not check.agrees:
            fit = fit_camera(
                obj,
                img,
                robot,
                survey,
                intr,
                fixed=False,
                use_markers_at_height=bool(raised),
                prior=check.prior(),
            )
            src = f"{intrinsics.source}, refitted to the arena"
            fit = replace(fit, mode=src, intrinsics=replace(fit.intrinsics, source=src))
            warnings.append(
                f"camera file {check.describe(intrinsics.source)}; refitted with the file as a "
                f"prior (its errors x{check.inflate:.1f}): recalibrate (`station "
                "calibrate-camera`) or check that the file is this camera's, at this zoom"
            )
    if intrinsics is None or (check is not None and not check.agrees):
        intr = fit.intrinsics
        cv = cross_validate({i: g for i, g in groups.items() if i not in flagged}, intr)
    mapping = fit_mapping(groups, sorted(cv.held_out), intr, cv.smoothing)
    offsets = mapping.model_points - mapping.camera_xy
    worst = 2.0 * float(np.max(fit.parallax_sigma(offsets, survey.robot_marker.height)))
    return Calibration(mapping, cv, intr, flagged, unseen, obs, fit, worst, check, warnings)
