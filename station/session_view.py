"""Readable summaries of the robot's sessions (``station session list`` and ``info``)."""

from __future__ import annotations

from typing import Any

from rich.table import Table


def _started(wall: str) -> str:
    """``2026-12-16T21:04:05.123Z`` -> ``2026-12-16 21:04``: the minute is enough to find it."""
    return wall.replace("T", " ")[:16] if wall else "-"


def session_table(rows: list[dict[str, Any]]) -> Table:
    t = Table(title="sessions on the robot")
    t.add_column("id", no_wrap=True)  # never cut: it is what the other commands take
    for col in ("label", "state"):
        t.add_column(col)
    for col in ("records", "MB", "min"):
        t.add_column(col, justify="right")
    t.add_column("started (UTC)", no_wrap=True)
    for r in rows:
        t.add_row(
            r["id"],
            r["label"],
            r["state"],
            str(r["records"]),
            f"{r['bytes'] / 1e6:.1f}",
            f"{r['duration_s'] / 60:.1f}",
            _started(r["wall_clock_start"]),
        )
    return t


def manifest_table(m: dict[str, Any]) -> Table:
    """The manifest's facts a person asks about; ``--json`` gives all of it."""
    counts = m.get("counts", {})
    t = Table(title=f"session {m['id']}", show_header=False)
    t.add_column("what", style="bold")
    t.add_column("value")
    start, stop = m.get("start_ns"), m.get("stop_ns")
    duration = f"{(stop - start) / 1e9:.1f} s" if start is not None and stop else "(recording)"
    rows = [
        ("label", m.get("label") or "-"),
        ("state", f"{m['state']}" + (f" ({m['stop_reason']})" if m.get("stop_reason") else "")),
        ("started", f"{m.get('wall_clock_start', '-')} (robot's wall clock)"),
        ("duration", duration),
        ("rate", f"{m.get('rate_hz', 0):g} Hz"),
        ("records", f"{counts.get('records', 0)} ({counts.get('late_ticks', 0)} late)"),
        ("camera frames", str(counts.get("frames", 0))),
        ("LiDAR scans", str(counts.get("lidar_scans", 0))),
        ("size", f"{counts.get('bytes', 0) / 1e6:.1f} MB"),
        ("simulated", "yes" if m.get("simulated") else "no"),
        ("software", str(m.get("software_version", "-"))),
    ]
    devices = m.get("config", {}).get("devices", {})
    if devices:
        rows.append(
            ("devices", ", ".join(f"{k}: {v.get('backend', '?')}" for k, v in devices.items()))
        )
    survey = m.get("survey", {})
    if survey:
        rows.append(("survey", f"{len(survey.get('floor_markers', []))} floor markers"))
    rec = m.get("recovery")
    if rec:
        rows.append(
            ("recovered", f"kept {rec['records_kept']} records, cut {rec['bytes_cut']} bytes")
        )
    for k, v in rows:
        t.add_row(k, v)
    return t
