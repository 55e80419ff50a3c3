"""The units of work of ``station process``: functions of picklable arguments, plain results.

The same function runs in the process itself (``--workers 1``), in a local
process pool, or on a Dask worker (``--scheduler``); the driver
(:mod:`station.report.schedule`) submits each as soon as its inputs exist and
assembles the results in the registry's order, so nothing depends on which
task finished first. A task reads its session from the folder (the workers
must see the same paths: one machine, or a shared file system) and the
costly results travel back as plain data.

A method task runs the methods that share a result (``Method.shares``:
``icp`` and ``generalized`` share the scan matching), the others one each.
A worker keeps the sessions it loaded last (:func:`session_input`), so the
tasks of one session on the same worker decode its log once.
"""

from __future__ import annotations

import threading
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from shared.session import RECORDS, read_manifest
from shared.trajectory import Trajectory, write_tum
from station.evaluation import EvaluationError
from station.odometry import calibrated as calib
from station.odometry.methods import METHODS
from station.odometry.registry import fitted_method
from station.odometry.source import OdometryError, OdometryInput, load_session
from station.odometry.tracks import OdometryWarning
from station.report.collect import MethodResult, SessionResult, Truth, evaluate_both, params_dict
from station.report.html import session_html
from station.report.maps import MapSection, session_maps
from station.report.slam_section import SlamRun, build_section, run_input

#: sessions a worker keeps loaded: the one it works on and the next
KEEP_LOADED = 2
_loaded: OrderedDict[tuple[str, int, int], OdometryInput] = OrderedDict()
# one lock for the memo and the warning capture: catch_warnings swaps process-wide state,
# so two tasks on the threads of one Dask worker must not run methods at the same time
_lock = threading.RLock()


class Label(NamedTuple):
    """How the report names an outcome."""

    name: str
    description: str
    tum: str  # its TUM file's name


@dataclass
class Outcome:
    """One method's (or model's) run: a trajectory, or why there is none."""

    name: str
    trajectory: Trajectory | None = None
    params: Any = None
    skipped: str | None = None
    warnings: list[str] = field(default_factory=list)


def session_input(folder: Path) -> OdometryInput:
    """The session's streams, loaded once per worker while its log is unchanged."""
    log = folder / RECORDS
    st = log.stat()
    key = (str(folder.resolve()), st.st_mtime_ns, st.st_size)
    with _lock:
        if key in _loaded:
            _loaded.move_to_end(key)
            return _loaded[key]
        data = load_session(folder)
        _loaded[key] = data
        while len(_loaded) > KEEP_LOADED:
            _loaded.popitem(last=False)
        return data


def method_groups(names: list[str]) -> list[list[str]]:
    """``names`` cut into tasks: those sharing a result together, in registry order."""
    groups: dict[str, list[str]] = {}
    for name in names:
        groups.setdefault(METHODS[name].shares or f"own:{name}", []).append(name)
    return list(groups.values())


def run_methods(
    folder: Path, names: list[str], calibration: calib.Calibration | None
) -> list[Outcome]:
    """Run each of ``names`` on the session; a method that cannot run says why."""
    data = session_input(folder)
    outcomes = []
    with _lock:
        for name in names:
            out = Outcome(name)
            try:
                if METHODS[name].fit is not None:
                    if calibration is None:
                        out.skipped = "no calibration session (give two or more sessions)"
                        outcomes.append(out)
                        continue
                    out.params = calibration.params
                else:
                    out.params = METHODS[name].params_for(data)
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always", OdometryWarning)
                    out.trajectory = METHODS[name].run(data, out.params)
                out.warnings = [
                    f"{name}: {w.message}"
                    for w in caught
                    if issubclass(w.category, OdometryWarning)
                ]
            except OdometryError as e:
                out.skipped = str(e)
            outcomes.append(out)
    return outcomes


def run_model(folder: Path, model: Path) -> Outcome:
    """A learned model's trajectory on the session (PyTorch is imported here, on the worker)."""
    out = Outcome(model.name)
    try:
        from station.learned import load_model, predict_trajectory

        out.trajectory = predict_trajectory(load_model(model), folder)
    except ImportError as e:
        out.skipped = f"learned models need PyTorch ({e})"
    except ValueError as e:
        out.skipped = str(e)
    return out


def fit_calibration(folder: Path, truth: Trajectory, truth_source: str) -> calib.Calibration:
    """The calibrated kinematics fitted on ``folder`` against its ground truth."""
    data = session_input(folder)
    method, fit = fitted_method()
    fitted: calib.Calibration = fit(
        data, truth, method.params_for(data), f"{folder} ({truth_source})"
    )
    return fitted


def draw_maps(
    folder: Path,
    reference: Trajectory,
    reference_source: str,
    sources: list[tuple[str, Trajectory]],
    out: Path,
) -> MapSection | None:
    """The session's maps (None: it has no LiDAR scans); see station.report.maps."""
    data = session_input(folder)
    if not data.scans:
        return None
    return session_maps(data.scans, data.scan_t_ns, reference, reference_source, sources, out)


def run_slam_input(
    folder: Path, odometry: str, method: str, trajectory: Trajectory | None
) -> list[SlamRun]:
    """One SLAM method fed by one odometry input (the report's SLAM experiment)."""
    data = session_input(folder)
    with _lock:
        return run_input(data, odometry, method, trajectory)


class Timed(NamedTuple):
    value: Any
    cpu_s: float  # the task's own CPU time (its thread's)
    process_cpu_s: float  # its process's meanwhile (a Dask worker's own threads too)
    wall_s: float


def timed(fn: Callable[..., Any], /, *args: Any) -> Timed:
    """``fn(*args)`` with its CPU and wall time (timings.json: where the time goes)."""
    t0, c0, p0 = time.perf_counter(), time.thread_time(), time.process_time()
    value = fn(*args)
    cpu, process = time.thread_time() - c0, time.process_time() - p0
    return Timed(value, cpu, process, time.perf_counter() - t0)


def finish_session(
    folder: Path,
    truth: Truth,
    outcomes: list[Outcome],
    labels: dict[str, Label],
    out: Path,
    slam_runs: list[SlamRun] | None = None,
) -> SessionResult:
    """Evaluate every outcome against the ground truth, write the TUM files, draw the maps.

    ``outcomes`` are in the report's order (the methods', then the models'),
    ``labels`` name them in the report; ``slam_runs`` are the SLAM experiment's
    runs from the odometry inputs (its LiDAR-only runs are the SLAM methods' outcomes).
    """
    gt, gt_source, quality, gtr = truth
    manifest = read_manifest(folder)
    res = SessionResult(folder, manifest.id, manifest.label, gt, gt_source, quality, gtr)
    out.mkdir(parents=True, exist_ok=True)
    write_tum(gt, out / "groundtruth.tum")
    for o in outcomes:
        res.warnings.extend(o.warnings)
        if o.trajectory is None:
            res.skipped[o.name] = o.skipped or "no trajectory"
            continue
        try:
            origin, se2 = evaluate_both(gt, o.trajectory)
        except EvaluationError as e:
            res.skipped[o.name] = str(e)
            continue
        label = labels[o.name]
        write_tum(o.trajectory, out / label.tum)
        res.methods.append(
            MethodResult(
                label.name, label.description, o.trajectory, origin, se2, params_dict(o.params)
            )
        )
    sources = [(r.name, r.origin.transform.apply(r.trajectory)) for r in res.methods]
    res.maps = draw_maps(folder, gt, gt_source, sources, out / "maps")
    if slam_runs is not None:
        own = [
            SlamRun(o.name, "none", o.trajectory, o.skipped)
            for o in outcomes
            if o.name.startswith("slam-") and getattr(o.params, "odometry", None) == "none"
        ]
        alone = {r.name: r.se2.ate.rmse for r in res.methods}
        data = session_input(folder)
        res.slam = build_section(
            data.scans, data.scan_t_ns, gt, gt_source, own + slam_runs, alone, out / "slam-maps"
        )
    # the figures are drawn here, on a worker, not one session after another at the end
    res.html = session_html(res)
    return res
