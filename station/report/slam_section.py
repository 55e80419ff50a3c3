"""The third paper's experiment: SLAM from each odometry input, against the ground truth.

Seed 002 runs GMapping from LiDAR-only, encoder, IMU and generalized
odometry and compares the maps with a ground-truth map. Here every SLAM
method asked for (``slam-rbpf``, the paper's filter, and ``slam-graph``)
runs once per odometry input of :data:`INPUTS` (the paper's four and ours:
encoder+gyro and the EKF); each trajectory is scored against the ground
truth (ATE after the SE(2) fit, as the report's table) and each map against
the ground truth's map (:func:`station.report.maps.session_maps`: the same
scans, the same lattice, both shares). The LiDAR-only runs are the
``slam-rbpf`` / ``slam-graph`` methods of the main table (their default
odometry is ``none``), taken from there rather than run twice.

An input the session cannot give (no IMU, no encoders) is a row saying why.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.trajectory import Trajectory
from station.evaluation import EvaluationError, evaluate
from station.lidar.scans import Scan2D
from station.odometry.source import OdometryError, OdometryInput
from station.odometry.tracks import OdometryWarning
from station.report.maps import MapScore, MapSection, session_maps

#: (odometry method, how the paper names the input), in the report's order
INPUTS: tuple[tuple[str, str], ...] = (
    ("none", "LiDAR only"),
    ("rotary", "encoders"),
    ("imu", "IMU"),
    ("generalized", "generalized odometry"),
    ("rotary+gyro", "encoder+gyro (ours)"),
    ("ekf", "EKF, encoders + gyro (ours)"),
)
#: registered method -> run_slam's name
SLAM_METHODS = {"slam-rbpf": "rbpf", "slam-graph": "graph"}


@dataclass
class SlamRun:
    """One SLAM method from one odometry input: its trajectory (per record), or why none."""

    method: str  # registered name, slam-rbpf / slam-graph
    odometry: str
    trajectory: Trajectory | None
    skipped: str | None = None
    cpu_s: float = 0.0  # the SLAM run's CPU time, its thread's (its odometry's not)


@dataclass(frozen=True)
class SlamRow:
    method: str
    odometry: str
    input_label: str
    ate_m: float | None
    odometry_ate_m: float | None  # the odometry alone, from the report's table
    map: MapScore | None
    cpu_s: float | None  # None: taken from the main table's run
    skipped: str | None


@dataclass(frozen=True)
class SlamSection:
    rows: list[SlamRow]
    maps: MapSection | None

    def to_json(self, relative_to: Path) -> dict[str, object]:
        return {
            "rows": [
                {
                    "method": r.method,
                    "odometry": r.odometry,
                    "input": r.input_label,
                    "ate_rmse_m": r.ate_m,
                    "odometry_ate_rmse_m": r.odometry_ate_m,
                    "map_in_reference": r.map.in_reference if r.map else None,
                    "reference_in_map": r.map.reference_in if r.map else None,
                    "skipped": r.skipped,
                }
                for r in self.rows
            ],
            "maps": self.maps.to_json(relative_to) if self.maps else None,
        }

    def timings(self) -> list[dict[str, object]]:
        """The runs' CPU seconds (station.report.timings: not results)."""
        return [
            {"method": r.method, "odometry": r.odometry, "cpu_s": r.cpu_s}
            for r in self.rows
            if r.cpu_s is not None
        ]


def slam_methods(names: list[str]) -> list[str]:
    """The SLAM methods among ``names`` (the experiment runs only when one is asked for)."""
    return [n for n in SLAM_METHODS if n in names]


def fed_inputs() -> list[str]:
    """The inputs the experiment runs itself: all but LiDAR only (the main table's runs)."""
    return [od for od, _ in INPUTS if od != "none"]


def run_input(
    data: OdometryInput, odometry: str, method: str, trajectory: Trajectory | None = None
) -> list[SlamRun]:
    """``method`` with its guesses from ``odometry`` (its ``trajectory`` when the report's
    table has it, else run here); [] for a session without scans."""
    from station.lidar.odometry import interpolate, rebase
    from station.odometry.registry import get_method
    from station.odometry.slam_methods import SlamParams, slam_result

    if not data.scans:
        return []
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OdometryWarning)  # the odometry's own table says
            odom = get_method(odometry).run(data) if trajectory is None else trajectory
            t0 = time.thread_time()
            res = slam_result(data, SLAM_METHODS[method], SlamParams(odometry=odometry), odom)
        traj = rebase(interpolate(res.trajectory, data.t_ns))
        return [SlamRun(method, odometry, traj, cpu_s=time.thread_time() - t0)]
    except OdometryError as e:
        return [SlamRun(method, odometry, None, skipped=str(e))]


def _label(method: str, odometry: str) -> str:
    return f"{method} from {dict(INPUTS)[odometry]}"


def build_section(
    scans: list[Scan2D],
    scan_t_ns: np.ndarray,
    gt: Trajectory,
    gt_source: str,
    runs: list[SlamRun],
    odometry_ate: dict[str, float],
    out: Path,
) -> SlamSection | None:
    """Score every run and draw its map; None when there is nothing to show."""
    if not runs or not scans:
        return None
    order = {od: k for k, (od, _) in enumerate(INPUTS)}
    methods = list(SLAM_METHODS)
    runs = sorted(runs, key=lambda r: (order[r.odometry], methods.index(r.method)))
    scored: list[tuple[SlamRun, float | None, str | None]] = []
    sources = []
    for r in runs:
        if r.trajectory is None:
            scored.append((r, None, r.skipped or "no trajectory"))
            continue
        try:
            origin = evaluate(gt, r.trajectory, align="origin")
            se2 = evaluate(gt, r.trajectory, align="se2")
        except EvaluationError as e:
            scored.append((r, None, str(e)))
            continue
        scored.append((r, se2.ate.rmse, None))
        sources.append((_label(r.method, r.odometry), origin.transform.apply(r.trajectory)))
    maps = session_maps(scans, scan_t_ns, gt, gt_source, sources, out) if sources else None
    by_name = {m.name: m for m in maps.methods} if maps else {}
    rows = [
        SlamRow(
            r.method,
            r.odometry,
            dict(INPUTS)[r.odometry],
            ate,
            odometry_ate.get(r.odometry),
            by_name.get(_label(r.method, r.odometry)),
            r.cpu_s if r.odometry != "none" else None,
            why,
        )
        for r, ate, why in scored
    ]
    return SlamSection(rows, maps)
