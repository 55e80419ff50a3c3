"""Calibrate the image-to-floor map from many frames of a session.

The floor markers do not move, so their corners are detected in many frames
and the median taken: it averages out sensor noise and JPEG artefacts, and a
marker the robot hides in some frames is seen in the others.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from shared.groundtruth.detect import detect_markers, make_detector
from shared.groundtruth.mapping import (
    CrossValidation,
    FloorMapping,
    Groups,
    Intrinsics,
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

    def median(self) -> dict[int, F64]:
        return {i: np.median(c, axis=0) for i, c in self.corners.items()}


def observe_floor(frames: Iterable[npt.NDArray[np.uint8]], survey: Survey) -> FloorObservations:
    detector = make_detector(survey.dictionary)
    floor_ids = {m.id for m in survey.floor_markers}
    seen: dict[int, list[F64]] = {}
    n = 0
    size = (0, 0)
    for gray in frames:
        n += 1
        size = (gray.shape[1], gray.shape[0])
        for i, c in detect_markers(gray, detector).items():
            if i in floor_ids:
                seen.setdefault(i, []).append(c)
    return FloorObservations({i: np.stack(v) for i, v in seen.items()}, n, size)


@dataclass(frozen=True)
class Calibration:
    mapping: FloorMapping
    cv: CrossValidation
    intrinsics: Intrinsics
    flagged: list[int]  # markers left out because their held-out residual was too large
    unseen: list[int]  # surveyed markers never detected
    observations: FloorObservations

    @property
    def used(self) -> list[int]:
        return sorted(self.cv.held_out)


class CalibrationError(ValueError):
    pass


def calibrate(
    obs: FloorObservations, survey: Survey, intrinsics: Intrinsics | None = None
) -> Calibration:
    med = obs.median()
    groups: Groups = {}
    for m in survey.floor_markers:
        if m.id in med:
            groups[m.id] = (med[m.id], m.corners)
    unseen = sorted(m.id for m in survey.floor_markers if m.id not in med)
    if len(groups) < 5:
        raise CalibrationError(
            f"only {len(groups)} of {len(survey.floor_markers)} floor markers were seen in "
            f"{obs.frames} frames; at least 5 are needed (unseen: {unseen})"
        )
    flagged, cv, intr = find_bad_markers(groups, intrinsics, obs.image_size)
    mapping = fit_mapping(groups, sorted(cv.held_out), intr, cv.smoothing)
    return Calibration(mapping, cv, intr, flagged, unseen, obs)
