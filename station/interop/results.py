"""What ``station process`` left for a session: the ground truth and each method's poses.

``station process SESSION -o DIR`` writes ``DIR/results.json`` and, per
session, ``DIR/<session folder>/groundtruth.tum`` and one TUM file per
method. The exporters take those files as they are, so a bag shows exactly
the trajectories the report scored.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from shared.errors import InputError, MissingFileError
from shared.trajectory import Trajectory, read_tum


@dataclass(frozen=True)
class MethodPoses:
    name: str  # as the report names it ("rotary+gyro")
    slug: str  # as files and topics name it ("rotary_gyro")
    trajectory: Trajectory
    ate_m: float
    #: the report's ``origin`` alignment: where the method's odom frame sits in map
    odom_in_map: tuple[float, float, float]


@dataclass(frozen=True)
class ProcessResults:
    groundtruth: Trajectory
    gt_source: str
    methods: list[MethodPoses] = field(default_factory=list)
    camera_position: tuple[float, float, float] | None = None

    def best(self) -> MethodPoses | None:
        return min(self.methods, key=lambda m: m.ate_m, default=None)

    def method(self, name: str) -> MethodPoses:
        for m in self.methods:
            if name in (m.name, m.slug):
                return m
        names = ", ".join(m.name for m in self.methods) or "none"
        raise InputError(f"no results for method {name!r} (processed: {names})")


def slug(name: str) -> str:
    """A method's name as a file stem and a ROS topic name part."""
    return name.replace("learned: ", "learned_").replace("+", "_").replace("-", "_")


def load_results(results_dir: Path, session: Path) -> ProcessResults:
    """The results of ``session`` in a ``station process -o results_dir`` folder."""
    doc_path = results_dir / "results.json"
    try:
        doc = json.loads(doc_path.read_text())
    except FileNotFoundError:
        raise MissingFileError(f"{doc_path}: no results (run station process first)") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{doc_path}: not valid JSON: {e}") from None
    entry = _entry(doc, session, doc_path)
    folder = results_dir / Path(entry["folder"]).name
    gt = read_tum(folder / "groundtruth.tum")
    methods = []
    for name, m in entry.get("methods", {}).items():
        tum = folder / f"{slug(name)}.tum"
        if not tum.is_file():
            continue
        a = m.get("origin", {}).get("alignment", {})
        odom = (
            float(a.get("tx", 0.0)),
            float(a.get("ty", 0.0)),
            math.radians(a.get("theta_deg", 0)),
        )
        methods.append(MethodPoses(name, slug(name), read_tum(tum), float(m["ate_rmse_m"]), odom))
    cam = entry.get("ground_truth", {}).get("camera_position_m")
    return ProcessResults(
        gt, entry.get("ground_truth", {}).get("source", ""), methods, tuple(cam) if cam else None
    )


def _entry(doc: dict[str, Any], session: Path, where: Path) -> dict[str, Any]:
    sessions = doc.get("sessions") if isinstance(doc, dict) else None
    if not isinstance(sessions, list):
        raise InputError(f"{where}: sessions: missing (not a station process results file)")
    for s in sessions:
        if Path(s.get("folder", "")).name == session.name:
            return dict(s)
    raise InputError(f"{where}: no results for the session {session.name}")
