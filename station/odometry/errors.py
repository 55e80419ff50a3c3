"""The few error figures that the odometry summary and the calibration print (station.evaluation).

Odometry starts at the origin and knows nothing of the floor's frame, so it is
compared either *anchored* (``origin``: moved so that its first pose is the
reference's first pose, what dead reckoning from a known start gives) or
*aligned* (``se2``: the best rigid fit to the whole reference, the ATE). The
association and both alignments are ``station.evaluation``'s (evo's
definitions), so these numbers are the ones ``station evaluate`` prints;
this module only picks the handful a one-screen summary needs, and handles
a reference that turns on the spot, where no rotation fits better than
another and the aligned ATE is taken anchored instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.trajectory import Trajectory, wrap_angle
from station.evaluation import EvaluationError, align_origin, align_se2, associate
from station.odometry.source import OdometryError

#: poses further apart in time than this are not the same instant (records are 100 ms apart)
MAX_DIFF_S = 0.002


@dataclass(frozen=True)
class Errors:
    ate_m: float  # RMS position error after the best rigid alignment
    final_m: float  # position error at the last common pose, anchored at the first
    final_heading_rad: float  # heading error there (wrapped), anchored
    max_m: float  # largest anchored position error
    compared: int  # poses compared


def errors(est: Trajectory, ref: Trajectory) -> Errors:
    """``est`` against the reference ``ref`` (ground truth) at their common times."""
    try:
        a = associate(ref, est, MAX_DIFF_S)
    except EvaluationError as e:
        raise OdometryError(str(e)) from None
    gt = a.gt
    anchored = align_origin(gt, a.est).apply(a.est)
    d_an = np.hypot(anchored.x - gt.x, anchored.y - gt.y)
    try:
        aligned = align_se2(gt, a.est).apply(a.est)
        d_al = np.hypot(aligned.x - gt.x, aligned.y - gt.y)
    except EvaluationError:  # nothing moved: every rotation fits as well
        d_al = d_an
    return Errors(
        ate_m=float(np.sqrt(np.mean(d_al**2))),
        final_m=float(d_an[-1]),
        final_heading_rad=float(wrap_angle(anchored.theta[-1] - gt.theta[-1])),
        max_m=float(d_an.max()),
        compared=a.matched,
    )


def anchored(est: Trajectory, ref: Trajectory) -> Trajectory:
    """``est`` moved rigidly so that its first pose is the reference's pose at that time."""
    try:
        a = associate(ref, est, MAX_DIFF_S)
    except EvaluationError as e:
        raise OdometryError(str(e)) from None
    return align_origin(a.gt, a.est).apply(est)
