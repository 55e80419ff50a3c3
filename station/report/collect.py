"""What the report shows of a session, and its ground truth.

(The runs are :mod:`station.report.tasks`, scheduled by
:mod:`station.report.schedule`.) For each session: the ground truth (the
overhead camera; a session without frames falls back to the simulator's truth,
and says so), every odometry method of the registry, the calibrated kinematics
(fitted on a calibration session, never on the session it is applied to),
learned models when given, and the evaluation of each against the ground truth
(station.evaluation: evo's definitions). Odometry starts at the origin, so it
is compared anchored at the ground truth's first pose (``origin``: the paper's
mean position error, drift) and after the best rigid fit (``se2``: the ATE). A
session with LiDAR scans also gets occupancy-grid maps from every pose source,
scored against the ground truth's map (``station.report.maps``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.session import open_session
from shared.trajectory import Trajectory
from station.evaluation import Evaluation, evaluate
from station.groundtruth.command import load_intrinsics
from station.groundtruth.outputs import camera_fit_report
from station.groundtruth.pipeline import GroundTruth, Options, run_random_access
from station.groundtruth.sources import SessionFrames
from station.odometry.source import OdometryError
from station.report.maps import MapSection
from station.report.slam_section import SlamSection


@dataclass
class MethodResult:
    name: str
    description: str
    trajectory: Trajectory
    origin: Evaluation
    se2: Evaluation
    params: dict[str, Any]


@dataclass
class SessionResult:
    folder: Path
    session_id: str
    label: str
    gt: Trajectory
    gt_source: str
    gt_quality: dict[str, Any]
    groundtruth: GroundTruth | None
    methods: list[MethodResult] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)  # method -> why
    warnings: list[str] = field(default_factory=list)  # "method: what", from the methods
    maps: MapSection | None = None  # None: no LiDAR scans (or none inside the trajectories)
    slam: SlamSection | None = None  # SLAM from each odometry input (None: not run)
    html: str = ""  # its part of report.html (station.report.html.session_html)


Truth = tuple[Trajectory, str, dict[str, Any], GroundTruth | None]  # see ground_truth


def ground_truth(folder: Path, camera: Path | None) -> Truth:
    """The trajectory, where it came from, its quality figures, the camera pipeline's result."""
    reader = open_session(folder)
    if reader.manifest.counts.frames > 0:
        src = SessionFrames(reader)
        gt = run_random_access(src, src.survey(), load_intrinsics(camera), Options())
        tr = gt.track
        keep = np.flatnonzero(~np.isnan(tr.x))
        traj = Trajectory(tr.t_ns[keep], tr.x[keep], tr.y[keep], tr.theta[keep])
        cal = gt.segments[0].calibration
        quality = {
            "coverage": tr.coverage(),
            "held_out_rmse_mm": cal.cv.rmse * 1e3,
            "held_out_residual_mm": {str(k): v * 1e3 for k, v in cal.cv.held_out.items()},
            "flagged_markers": cal.flagged,
            "camera_height_m": cal.mapping.camera_height,
            "camera_position_m": [float(v) for v in cal.mapping.camera.center],
            "intrinsics": cal.intrinsics.source,
            "camera_fit": camera_fit_report(cal),
            "warnings": gt.warnings,
        }
        return traj, "overhead camera", quality, gt
    truth = reader.sim_truth()
    if truth is None:
        raise OdometryError(f"{folder}: no camera frames and no simulation truth: no ground truth")
    traj = Trajectory(truth.t_ns, truth.x, truth.y, truth.theta)
    return traj, "simulation truth (the session has no camera frames)", {}, None


def evaluate_both(gt: Trajectory, est: Trajectory) -> tuple[Evaluation, Evaluation]:
    return evaluate(gt, est, align="origin"), evaluate(gt, est, align="se2")


def params_dict(p: Any) -> dict[str, Any]:
    if dataclasses.is_dataclass(p) and not isinstance(p, type):
        return dataclasses.asdict(p)
    return {}


def summary_row(r: MethodResult) -> dict[str, Any]:
    o, s = r.origin, r.se2
    return {
        "method": r.name,
        "mean_position_error_m": o.ate.mean,
        "ate_rmse_m": s.ate.rmse,
        "ate_mean_m": s.ate.mean,
        "ate_median_m": s.ate.median,
        "ate_max_m": s.ate.max,
        "final_drift_percent": o.drift_percent,
        "heading_rmse_deg": math.degrees(o.heading.rmse),
        "rpe_translation_rmse_m": float(np.sqrt(np.mean(np.square(s.rpe.translation))))
        if len(s.rpe.translation)
        else None,
        "rpe_delta_m": s.rpe_delta,
    }
