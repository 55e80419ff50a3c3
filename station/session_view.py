"""Readable summaries of the robot's sessions (``station session list`` and ``info``)."""

from __future__ import annotations

from rich.table import Table

from shared.protocol import SessionSummary
from shared.session import Manifest


def _started(wall: str) -> str:
    """``2026-12-16T21:04:05.123Z`` -> ``2026-12-16 21:04``: the minute is enough to find it."""
    return wall.replace("T", " ")[:16] if wall else "-"


def session_table(rows: list[SessionSummary]) -> Table:
    t = Table(title="sessions on the robot")
    t.add_column("id", no_wrap=True)  # never cut: it is what the other commands take
    for col in ("label", "state"):
        t.add_column(col)
    for col in ("records", "MB", "min"):
        t.add_column(col, justify="right")
    t.add_column("started (UTC)", no_wrap=True)
    for r in rows:
        t.add_row(
            r.id,
            r.label,
            r.state,
            str(r.records),
            f"{r.bytes / 1e6:.1f}",
            f"{r.duration_s / 60:.1f}",
            _started(r.wall_clock_start),
        )
    return t


def manifest_table(m: Manifest) -> Table:
    """The manifest's facts a person asks about; ``--json`` gives all of it."""
    counts = m.counts
    t = Table(title=f"session {m.id}", show_header=False)
    t.add_column("what", style="bold")
    t.add_column("value")
    duration = f"{(m.stop_ns - m.start_ns) / 1e9:.1f} s" if m.stop_ns else "(recording)"
    rows = [
        ("label", m.label or "-"),
        ("state", m.state + (f" ({m.stop_reason})" if m.stop_reason else "")),
        ("started", f"{m.wall_clock_start or '-'} (robot's wall clock)"),
        ("duration", duration),
        ("rate", f"{m.rate_hz:g} Hz"),
        ("records", f"{counts.records} ({counts.late_ticks} late)"),
        ("camera frames", str(counts.frames)),
        ("LiDAR scans", str(counts.lidar_scans)),
        ("size", f"{counts.bytes / 1e6:.1f} MB"),
        ("simulated", "yes" if m.simulated else "no"),
        ("software", m.software_version or "-"),
    ]
    devices = m.config.get("devices", {})
    if devices:
        rows.append(
            ("devices", ", ".join(f"{k}: {v.get('backend', '?')}" for k, v in devices.items()))
        )
    if m.survey:
        rows.append(("survey", f"{len(m.survey.get('floor_markers', []))} floor markers"))
    rec = m.recovery
    if rec is not None:
        rows.append(("recovered", f"kept {rec.records_kept} records, cut {rec.bytes_cut} bytes"))
    for k, v in rows:
        t.add_row(k, v)
    return t
