"""Telemetry as a rich table, for ``station status`` and ``station drive``."""

from __future__ import annotations

from rich.table import Table
from rich.text import Text

from shared.protocol import Telemetry


def telemetry_table(t: Telemetry, title: str = "robot") -> Table:
    table = Table(title=title, show_header=False, expand=False)
    table.add_column("what", style="bold")
    table.add_column("value")
    s = t.session
    if s.state == "recording":
        rec = Text(f"RECORDING {s.id} ({s.label})", style="bold red")
        table.add_row("session", rec)
        table.add_row("records", f"{s.records} ({s.late_ticks} late), {s.duration_s:.1f} s")
    else:
        table.add_row("session", "idle")
    d = t.drive
    table.add_row("speed", f"{d.linear:+.2f} m/s  {d.angular:+.2f} rad/s")
    table.add_row("commanded", f"{d.cmd_linear:+.2f} m/s  {d.cmd_angular:+.2f} rad/s")
    table.add_row("tracks", f"left {d.left:+.2f}  right {d.right:+.2f} m/s")
    state = []
    if d.estop:
        state.append("[bold red]E-STOP[/]")
    if d.deadman:
        state.append("[yellow]deadman stop[/]")
    table.add_row("drive", " ".join(state) if state else "ok")
    for name, sensor in t.sensors.items():
        style = "green" if sensor.health == "ok" else "red"
        table.add_row(name, Text(f"{sensor.health}, {sensor.rate_hz:.1f} Hz", style=style))
    table.add_row("disk free", f"{t.disk_free_mb / 1000:.1f} GB")
    if t.pose is not None:
        p = t.pose
        age = f", {p.age_s:.2f} s old" if p.age_s is not None else ""
        table.add_row(
            "pose", f"x {p.x:.3f} m  y {p.y:.3f} m  θ {p.theta:+.3f} rad ({p.source}{age})"
        )
    for w in t.warnings:
        table.add_row("warning", Text(w, style="yellow"))
    return table
