"""Run everything on the sessions and collect the numbers the report shows.

For each session: the ground truth (the overhead camera; a session without
frames falls back to the simulator's truth, and says so), every odometry
method of the registry, the calibrated kinematics (fitted on a calibration
session, never on the session it is applied to), learned models when given,
and the evaluation of each against the ground truth (station.evaluation:
evo's definitions). Odometry starts at the origin, so it is compared anchored
at the ground truth's first pose (``origin``: the paper's mean position
error, drift) and after the best rigid fit (``se2``: the ATE). A session with
LiDAR scans also gets occupancy-grid maps from every pose source, scored
against the ground truth's map (``station.report.maps``).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.session import SessionReader
from shared.trajectory import Trajectory, write_tum
from station.evaluation import Evaluation, EvaluationError, evaluate
from station.groundtruth.command import load_intrinsics
from station.groundtruth.outputs import camera_fit_report
from station.groundtruth.pipeline import GroundTruth, Options, run_random_access
from station.groundtruth.sources import SessionFrames
from station.odometry import calibrated as calib
from station.odometry.methods import METHODS
from station.odometry.source import OdometryError, OdometryInput, load_session
from station.odometry.tracks import OdometryWarning
from station.report.maps import MapSection, session_maps

Step = Callable[[str], None]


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


def ground_truth(
    folder: Path, camera: Path | None
) -> tuple[Trajectory, str, dict[str, Any], GroundTruth | None]:
    reader = SessionReader(folder)
    if reader.manifest.counts.frames > 0:
        src = SessionFrames(folder)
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


def _evaluate(gt: Trajectory, est: Trajectory) -> tuple[Evaluation, Evaluation]:
    return evaluate(gt, est, align="origin"), evaluate(gt, est, align="se2")


def _params_dict(p: Any) -> dict[str, Any]:
    if dataclasses.is_dataclass(p) and not isinstance(p, type):
        return dataclasses.asdict(p)
    return {}


def process_session(
    folder: Path,
    *,
    camera: Path | None,
    calibration: calib.Calibration | None,
    models: list[Path],
    out: Path,
    step: Step,
    methods: Sequence[str] | None = None,
) -> SessionResult:
    """Ground truth, then each of ``methods`` (default: every registered one) and model."""
    step(f"{folder.name}: ground truth")
    gt, gt_source, quality, gtr = ground_truth(folder, camera)
    reader = SessionReader(folder)
    res = SessionResult(
        folder, reader.manifest.id, reader.manifest.label, gt, gt_source, quality, gtr
    )
    out.mkdir(parents=True, exist_ok=True)
    write_tum(gt, out / "groundtruth.tum")
    data: OdometryInput = load_session(folder)
    for name in methods if methods is not None else list(METHODS):
        method = METHODS[name]
        step(f"{folder.name}: {name}")
        try:
            if name == "calibrated":
                if calibration is None:
                    res.skipped[name] = "no calibration session (give two or more sessions)"
                    continue
                params = calibration.params
            else:
                params = method.params_for(data)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", OdometryWarning)
                traj = method.run(data, params)
            for w in caught:
                if issubclass(w.category, OdometryWarning):
                    res.warnings.append(f"{name}: {w.message}")
            o, s = _evaluate(gt, traj)
        except (OdometryError, EvaluationError) as e:
            res.skipped[name] = str(e)
            continue
        write_tum(traj, out / f"{name.replace('+', '_')}.tum")
        res.methods.append(MethodResult(name, method.description, traj, o, s, _params_dict(params)))
    for model in models:
        step(f"{folder.name}: model {model.name}")
        try:
            from station.learned import load_model, predict_trajectory

            m = load_model(model)
            traj = predict_trajectory(m, folder)
            o, s = _evaluate(gt, traj)
        except ImportError as e:
            res.skipped[model.name] = f"learned models need PyTorch ({e})"
            continue
        except (ValueError, EvaluationError) as e:
            res.skipped[model.name] = str(e)
            continue
        name = f"learned: {model.stem}"
        write_tum(traj, out / f"learned_{model.stem}.tum")
        res.methods.append(MethodResult(name, f"network from {model}", traj, o, s, {}))
    step(f"{folder.name}: maps")
    res.maps = build_maps(res, data, out / "maps")
    return res


def build_maps(res: SessionResult, data: OdometryInput, out: Path) -> MapSection | None:
    """The maps of every method's poses (anchored, as in the figures) and the reference's."""
    if not data.scans:
        return None
    sources = [(r.name, r.origin.transform.apply(r.trajectory)) for r in res.methods]
    return session_maps(data.scans, data.scan_t_ns, res.gt, res.gt_source, sources, out)


def fit_calibration(folder: Path, camera: Path | None, step: Step) -> calib.Calibration:
    step(f"{folder.name}: calibration of the kinematics")
    gt, gt_source, _q, _g = ground_truth(folder, camera)
    data = load_session(folder)
    nominal = METHODS["calibrated"].params_for(data)
    return calib.fit(data, gt, nominal, f"{folder} ({gt_source})")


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
