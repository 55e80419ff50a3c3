"""Timing figures are reported, never results: two runs of the same input differ in them.

``results.json`` holds no timing. The timings go to ``timings.json`` beside
it, and the report marks each one it shows (:func:`timing`), so two runs'
outputs compare equal byte for byte once those are set aside
(:func:`comparable_outputs`: how bench/process.py and the tests compare the
serial run with the pool's and a Dask cluster's).
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import Any

from shared.atomic import write_atomic
from station.report.collect import SessionResult

TIMINGS = "timings.json"
_SPAN = re.compile(rb"<span class=timing>[^<]*</span>")


def timing(text: str) -> str:
    """``text`` (a timing figure) marked as such in the report."""
    return f"<span class=timing>{text}</span>"


def write_timings(sessions: list[SessionResult], tasks: list[Any], out: Path) -> Path:
    """The sessions' timing figures, and every task's (``schedule.TaskTime``) in the order
    they came back."""
    doc = {
        "tasks": [dataclasses.asdict(t) for t in tasks],
        "sessions": [
            {
                "id": s.session_id,
                "maps_s": s.maps.seconds if s.maps is not None else None,
                "slam_experiment": s.slam.timings() if s.slam is not None else None,
            }
            for s in sessions
        ],
    }
    path = out / TIMINGS
    write_atomic(path, (json.dumps(doc, indent=2) + "\n").encode())
    return path


def comparable_outputs(out: Path) -> dict[str, bytes]:
    """Every file of a ``station process`` output folder but the timings; the report's
    timing figures blanked (everything else byte for byte)."""
    files = {
        str(p.relative_to(out)): p.read_bytes()
        for p in sorted(out.rglob("*"))
        if p.is_file() and p.name != TIMINGS
    }
    if "report.html" in files:
        files["report.html"] = _SPAN.sub(b"<span class=timing></span>", files["report.html"])
    return files
