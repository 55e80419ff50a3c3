"""Ground-truth outputs: CSV, TUM trajectory, calibration report (JSON) and its picture."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from shared.atomic import write_atomic
from shared.groundtruth.calibration import Calibration
from shared.groundtruth.camera_check import LIMIT_D2
from shared.survey import Survey
from station.groundtruth.pipeline import GroundTruth

CSV_COLUMNS = ("t", "x", "y", "theta", "status", "detection", "sigma_xy", "sigma_theta", "t_ns")


def _num(v: float, digits: int) -> str:
    return "" if math.isnan(v) else f"{v:.{digits}f}"


def write_csv(gt: GroundTruth, path: Path, record_seq: np.ndarray | None = None) -> None:
    """t (s, from the first frame), x, y (m), theta (rad), how each row was obtained, sigmas."""
    tr = gt.track
    t0 = int(tr.t_ns[0]) if len(tr.t_ns) else 0
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cols = list(CSV_COLUMNS) + (["record_seq"] if record_seq is not None else [])
    w.writerow(cols)
    for i in range(len(tr.t_ns)):
        row = [
            f"{(tr.t_ns[i] - t0) / 1e9:.6f}",
            _num(tr.x[i], 6),
            _num(tr.y[i], 6),
            _num(tr.theta[i], 6),
            tr.status[i],
            tr.detection[i],
            _num(tr.sigma_xy[i], 6),
            _num(tr.sigma_theta[i], 6),
            str(int(tr.t_ns[i])),
        ]
        if record_seq is not None:
            row.append(str(int(record_seq[i])))
        w.writerow(row)
    write_atomic(path, buf.getvalue().encode())


def write_tum(t_ns: np.ndarray, x: np.ndarray, y: np.ndarray, theta: np.ndarray, path: Path) -> int:
    """TUM format: ``timestamp tx ty tz qx qy qz qw`` (s, m); rows without a pose are left out."""
    lines = []
    for t, px, py, th in zip(t_ns, x, y, theta, strict=True):
        if math.isnan(px):
            continue
        lines.append(
            f"{t / 1e9:.9f} {px:.6f} {py:.6f} 0 0 0 {math.sin(th / 2):.9f} {math.cos(th / 2):.9f}"
        )
    write_atomic(path, ("\n".join(lines) + "\n").encode())
    return len(lines)


def camera_fit_report(cal: Calibration) -> dict[str, Any]:
    """Which information pinned the camera, and how well: for the report and results.json."""
    fit = cal.camera_fit
    return {
        "mode": fit.mode,
        "calibrated": not cal.intrinsics.source.startswith("estimated"),
        "height_m": round(fit.height, 4),
        "height_sigma_m": round(fit.height_sigma, 4),
        "nadir_sigma_m": round(fit.center_xy_sigma, 4),
        "focal_px": round(float(fit.intrinsics.K[0, 0]), 1),
        "focal_sigma_px": round(fit.focal_sigma, 1),
        "robot_marker_frames": fit.robot_frames,
        "robot_marker_size_fitted_m": round(fit.robot_size, 5),
        "residual_rms_px": {k: round(v, 3) for k, v in fit.rms_px.items()},
        # 2 sigma of the height correction, at its worst over the floor markers' corners
        "possible_error_mm": round(cal.possible_error_m * 1e3, 2),
        "camera_file_check": None
        if (ck := cal.camera_check) is None
        else {
            "d2": round(ck.d2, 1),
            "limit": LIMIT_D2,
            "agrees": ck.agrees,
            "floor_rms_px_file_refitted": [round(v, 3) for v in ck.floor_rms_px],
            "robot_marker_size_ratio": round(ck.robot_size_ratio, 5),
        },
    }


def calibration_report(gt: GroundTruth, survey: Survey) -> dict[str, Any]:
    segs = []
    for s in gt.segments:
        c = s.calibration
        cam = c.mapping.camera.center
        segs.append(
            {
                "frames": [s.start, s.stop - 1],
                "held_out_residual_mm": {
                    str(k): round(v * 1e3, 3) for k, v in c.cv.held_out.items()
                },
                "held_out_rmse_mm": round(c.cv.rmse * 1e3, 3),
                "smoothing": c.cv.smoothing,
                "flagged_markers": c.flagged,
                "unseen_markers": c.unseen,
                "camera": {
                    "x": round(float(cam[0]), 4),
                    "y": round(float(cam[1]), 4),
                    "height": round(float(cam[2]), 4),
                    "intrinsics": c.intrinsics.source,
                    "focal_px": round(float(c.intrinsics.K[0, 0]), 2),
                },
                "camera_fit": camera_fit_report(c),
                "calibration_frames": c.observations.frames,
            }
        )
    return {
        "frames": gt.frames,
        "coverage": {k: round(v, 4) for k, v in gt.track.coverage().items()},
        "rejected_detections": sum(d == "rejected" for d in gt.track.detection),
        "robot_marker": {"id": survey.robot_marker.id, "height_m": survey.robot_marker.height},
        "calibrations": segs,
        "camera_moved": gt.bumps,
        "warnings": gt.warnings,
    }


def write_report(gt: GroundTruth, survey: Survey, path: Path) -> dict[str, Any]:
    rep = calibration_report(gt, survey)
    write_atomic(path, (json.dumps(rep, indent=2) + "\n").encode())
    return rep


def plot_arena(gt: GroundTruth, survey: Survey, path: Path, title: str) -> None:
    """The arena, the floor markers coloured by held-out residual, the camera, the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon, Rectangle

    cal = gt.segments[0].calibration
    res = cal.cv.held_out
    fig, ax = plt.subplots(figsize=(11, 6.5), dpi=110)
    a = survey.arena
    ax.add_patch(Rectangle((0, 0), a.width, a.height, fill=False, lw=2, ec="0.3"))
    vmax = max(2.0, max((v * 1e3 for v in res.values()), default=1.0))
    cmap = plt.get_cmap("viridis")
    for m in survey.floor_markers:
        color: Any
        if m.id in res:
            color = cmap(min(1.0, res[m.id] * 1e3 / vmax))
            label = f"{m.id}\n{res[m.id] * 1e3:.2f} mm"
        else:
            color = "red"
            label = f"{m.id}\n" + ("flagged" if m.id in cal.flagged else "unseen")
        ax.add_patch(Polygon(m.corners, closed=True, fc=color, ec="k", lw=0.8))
        cx, cy = m.center
        ax.text(cx, cy - m.size * 0.9, label, ha="center", va="top", fontsize=7)
    tr = gt.track
    det = np.array([s == "detected" for s in tr.status])
    ax.plot(tr.x, tr.y, "-", color="tab:blue", lw=0.8, label="ground truth path")
    ax.plot(tr.x[~det], tr.y[~det], ".", color="tab:orange", ms=3, label="interpolated")
    cam = cal.mapping.camera.center
    ax.plot(cam[0], cam[1], "r+", ms=14, mew=2, label=f"under the camera (H = {cam[2]:.3f} m)")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, vmax))
    fig.colorbar(sm, ax=ax, label="held-out residual (mm)", shrink=0.8)
    cov = tr.coverage()
    ax.set_title(
        f"{title}\ncoverage: {cov['detected']:.1%} detected, "
        f"{cov['interpolated']:.1%} interpolated, {cov['missing']:.1%} missing; "
        f"held-out RMSE {cal.cv.rmse * 1e3:.2f} mm"
    )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.set_xlim(-0.15, a.width + 0.15)
    ax.set_ylim(-0.15, a.height + 0.15)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    write_atomic(path, buf.getvalue())
