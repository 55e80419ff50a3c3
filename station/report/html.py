"""``report.html`` (self-contained: figures embedded) and ``results.json``."""

from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path
from typing import Any

from shared.atomic import write_atomic
from station.report import plots
from station.report.collect import SessionResult, summary_row
from station.report.maps import MAX_SCANS, MapScore, MapSection
from station.report.slam_section import SlamSection
from station.report.timings import timing


def _img(png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode()
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _fmt(v: Any, scale: float = 1.0, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v * scale:.{digits}f}"


def _table(s: SessionResult) -> str:
    rows = []
    best = min(s.methods, key=lambda m: m.se2.ate.rmse, default=None)
    for r in s.methods:
        row = summary_row(r)
        mark = " <b>(best ATE)</b>" if r is best else ""
        rows.append(
            "<tr><td>{}{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td>"
            "<td>{}</td><td>{}</td></tr>".format(
                html.escape(r.name),
                mark,
                _fmt(row["mean_position_error_m"], 100, 2),
                _fmt(row["ate_rmse_m"], 100, 2),
                _fmt(row["ate_median_m"], 100, 2),
                _fmt(row["ate_max_m"], 100, 2),
                _fmt(row["final_drift_percent"], 1, 2),
                _fmt(row["heading_rmse_deg"], 1, 2),
                _fmt(row["rpe_translation_rmse_m"], 100, 2),
                html.escape(r.description),
            )
        )
    head = (
        "<tr><th>method</th><th>mean position error (cm, anchored)</th><th>ATE RMSE (cm)</th>"
        "<th>ATE median (cm)</th><th>ATE max (cm)</th><th>final drift (% of distance)</th>"
        "<th>heading RMSE (deg, anchored)</th><th>RPE per 0.5 m, RMSE (cm)</th>"
        "<th>how</th></tr>"
    )
    return f"<table>{head}{''.join(rows)}</table>"


def _camera_mode(q: dict[str, Any]) -> str:
    """Which information pinned the camera, and what that costs (the ground truth's mode)."""
    fit = q.get("camera_fit")
    if not fit:
        return ""
    return (
        f" Camera: {html.escape(fit['mode'])}; the height correction may be off by up to "
        f"{fit['possible_error_mm']:.1f} mm (2 sigma)."
    )


def _quality(s: SessionResult) -> str:
    q = s.gt_quality
    if not q:
        return f"<p>Ground truth: {html.escape(s.gt_source)}.</p>"
    cov = q["coverage"]
    res = ", ".join(f"{k}: {v:.2f}" for k, v in q["held_out_residual_mm"].items())
    warn = "".join(f"<li>{html.escape(w)}</li>" for w in q["warnings"])
    return (
        f"<p>Ground truth: {html.escape(s.gt_source)}. Coverage: {cov['detected']:.1%} detected, "
        f"{cov['interpolated']:.1%} interpolated, {cov['missing']:.1%} missing. Calibration: "
        f"held-out RMSE {q['held_out_rmse_mm']:.2f} mm; camera height "
        f"{q['camera_height_m']:.3f} m; intrinsics {html.escape(q['intrinsics'])}; flagged markers "
        f"{q['flagged_markers'] or 'none'}.{_camera_mode(q)}</p><p class=small>Held-out residual "
        "per floor marker "
        f"(mm): {res}</p>" + (f"<ul>{warn}</ul>" if warn else "")
    )


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v * 100:.1f}"


def _map_row(m: MapScore, note: str = "") -> str:
    if m.clipped:
        note = "drifted beyond the map's edge: the walls there are cut off"
    return (
        f"<tr><td>{html.escape(m.name)}</td><td>{_pct(m.in_reference)}</td>"
        f"<td>{_pct(m.reference_in)}</td><td>{m.occupied_cells}</td>"
        f"<td>{html.escape(note)}</td></tr>"
    )


def _maps(s: SessionResult) -> str:
    """The map section: how to read it, the scores, and every map."""
    m: MapSection | None = s.maps
    if m is None:
        return ""
    cm = m.resolution_m * m.tolerance_cells * 100
    head = (
        "<tr><th>map from</th><th>its walls matching the reference's (%)</th>"
        "<th>the reference's walls in it (%)</th><th>occupied cells</th><th>note</th></tr>"
    )
    rows = [_map_row(m.reference, f"ground-truth poses ({m.reference_source})")]
    rows += [_map_row(x) for x in m.methods]
    images = [_img(x.png.read_bytes(), f"map: {x.name}") for x in (m.reference, *m.methods)]
    return (
        "<h3>Occupancy-grid maps from the LiDAR scans</h3>"
        f"<p class=small>Every map draws the same {m.scans} of the session's {m.scans_total} "
        f"scans (inside every trajectory's time span; at most {MAX_SCANS}, evenly spaced) "
        f"into {m.resolution_m * 100:g} cm "
        "cells, seen from one pose source's poses (a method's trajectory anchored at the ground "
        "truth's first pose, as in the figures above); a cell is occupied above p = 0.65. Each "
        "map is scored against the reference map, drawn from the ground-truth poses "
        "(station.lidar.grid.map_agreement): the share of its occupied cells within "
        f"{m.tolerance_cells} cell ({cm:g} cm) of an occupied reference cell (are its walls "
        "real?), and the share of the reference's occupied cells within as much of its own "
        "(are the real walls there?). Poses that drift turn and double the walls; both figures "
        f"drop. Built, scored and drawn in {timing(f'{m.seconds:.1f}')} s.</p>"
        f"<table>{head}{''.join(rows)}</table>"
        f"<div class=grid>{''.join(images)}</div>"
    )


def _cm(v: float | None) -> str:
    return "-" if v is None else f"{v * 100:.1f}"


def _slam(s: SessionResult) -> str:
    """The third paper's experiment: SLAM from each odometry input, table and maps."""
    sec: SlamSection | None = s.slam
    if sec is None:
        return ""
    head = (
        "<tr><th>odometry input</th><th>SLAM</th><th>ATE RMSE (cm)</th>"
        "<th>the odometry alone: ATE RMSE (cm)</th><th>its walls matching the reference's (%)</th>"
        "<th>the reference's walls in it (%)</th><th>CPU s</th><th>note</th></tr>"
    )
    rows = []
    for r in sec.rows:
        cpu = "-" if r.cpu_s is None else timing(f"{r.cpu_s:.1f}")
        note = r.skipped or ("" if r.cpu_s is not None else "the method of the table above")
        rows.append(
            f"<tr><td>{html.escape(r.input_label)}</td><td>{html.escape(r.method)}</td>"
            f"<td>{_cm(r.ate_m)}</td><td>{_cm(r.odometry_ate_m)}</td>"
            f"<td>{_pct(r.map.in_reference if r.map else None)}</td>"
            f"<td>{_pct(r.map.reference_in if r.map else None)}</td><td>{cpu}</td>"
            f"<td>{html.escape(note)}</td></tr>"
        )
    m = sec.maps
    shown = [] if m is None else m.methods
    images = [_img(x.png.read_bytes(), f"SLAM map: {x.name}") for x in shown]
    scans = "" if m is None else f" Every map draws the same {m.scans} scans."
    return (
        "<h3>SLAM from each odometry input (the third paper's experiment)</h3>"
        "<p class=small>As the Generalized Odometry paper runs GMapping from LiDAR-only, "
        "encoder, IMU and generalized odometry: each SLAM method (slam-rbpf, the paper's "
        "particle filter, whose proposal is the odometry's step refined by its own scan "
        "matching; slam-graph, the pose graph with loop closures, whose ICP front end takes "
        "its guesses from the odometry) fed by each odometry input, ours included "
        "(encoder+gyro, the EKF). Each trajectory is scored against the ground truth (ATE "
        "after the best SE(2) fit, beside the odometry's own), each map against the map from "
        f"the ground-truth poses, as above.{scans} CPU s: the SLAM run's CPU time on one core "
        "(its odometry's not counted).</p>"
        f"<table>{head}{''.join(rows)}</table>"
        f"<div class=grid>{''.join(images)}</div>"
    )


CSS = """body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}
table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:3px 6px}
th{background:#eee}img{max-width:100%}.small{font-size:12px;color:#555}
.grid{display:grid;grid-template-columns:1fr 1fr;gap:8px}"""


def session_html(s: SessionResult) -> str:
    """The session's part of the report, figures drawn (in the task that finishes it)."""
    parts = [f"<h2>{html.escape(s.session_id)} ({html.escape(s.label)})</h2>"]
    parts.append(_quality(s))
    parts.append(_table(s))
    if s.skipped:
        parts.append(
            "<ul>"
            + "".join(
                f"<li>{html.escape(k)}: not run: {html.escape(v)}</li>"
                for k, v in s.skipped.items()
            )
            + "</ul>"
        )
    if s.warnings:
        parts.append(
            "<ul>" + "".join(f"<li>warning: {html.escape(w)}</li>" for w in s.warnings) + "</ul>"
        )
    parts.append(_img(plots.error_bars_figure(s), "mean position error per method"))
    parts.append(_img(plots.all_methods_figure(s), "all methods"))
    parts.append(_img(plots.error_over_figure(s), "error over time and distance"))
    parts.append(_img(plots.pose_over_time_figure(s), "x, y, heading and heading error"))
    parts.append(_img(plots.rpe_figure(s), "relative pose error distributions"))
    parts.append("<div class=grid>")
    for k, r in enumerate(s.methods):
        parts.append(
            _img(plots.trajectory_figure(s, r, plots.COLORS[k % len(plots.COLORS)]), r.name)
        )
    parts.append("</div>")
    parts.append(_maps(s))
    parts.append(_slam(s))
    parts.append(
        "<details><summary>parameters</summary><pre>"
        + html.escape(json.dumps({r.name: r.params for r in s.methods}, indent=1, default=str))
        + "</pre></details>"
    )
    return "\n".join(parts)


def write_report(sessions: list[SessionResult], out: Path, extra: dict[str, Any]) -> Path:
    parts = [
        f"<!doctype html><meta charset=utf-8><title>odomlab report</title><style>{CSS}</style>",
        "<h1>odomlab: odometry against ground truth</h1>",
    ]
    parts.append(
        "<p class=small>Sessions: "
        + ", ".join(html.escape(s.session_id) for s in sessions)
        + ". Metrics: station.evaluation (evo's definitions). Anchored: the estimate "
        "started at the ground truth's first pose; ATE: after the best SE(2) fit.</p>"
    )
    for note in extra.get("notes", []):
        parts.append(f"<p>{html.escape(note)}</p>")
    parts += [s.html for s in sessions]  # drawn by each session's last task
    path = out / "report.html"
    write_atomic(path, "\n".join(parts).encode())
    return path


def write_results(sessions: list[SessionResult], out: Path, extra: dict[str, Any]) -> Path:
    doc = {
        **extra,
        "sessions": [
            {
                "id": s.session_id,
                "folder": str(s.folder),
                "label": s.label,
                "ground_truth": {"source": s.gt_source, **s.gt_quality},
                "methods": {
                    r.name: {
                        **summary_row(r),
                        "origin": r.origin.to_json(),
                        "se2": r.se2.to_json(),
                        "description": r.description,
                    }
                    for r in s.methods
                },
                "skipped": s.skipped,
                "warnings": s.warnings,
                "maps": s.maps.to_json(out) if s.maps is not None else None,
                "slam_experiment": s.slam.to_json(out) if s.slam is not None else None,
            }
            for s in sessions
        ],
    }
    path = out / "results.json"
    write_atomic(path, (json.dumps(doc, indent=2, default=str) + "\n").encode())
    return path
