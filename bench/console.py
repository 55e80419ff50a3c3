"""Benchmark the operator's console's cost on the robot (prints figures, asserts nothing).

One real ``robotd run --sim`` on loopback (bench/link.py's ``Robot``: fresh keys,
free ports). Phases of --seconds each, alternating "no console" and "one
console attached" (``station console`` serving one headless Chromium page, which
draws the telemetry, the preview and the LiDAR as an operator's would), for
--rounds rounds. In every phase the robot records a session (10 Hz, camera on)
and a station process sends ``drive`` commands at 20 Hz (turning on the spot,
alternating 0.20 / 0.25 rad/s so each command changes the set-point). Per phase:

- the session's late ticks (of its records), from the robot's telemetry;
- robotd's CPU (all threads, % of one core), the console process's, and the
  headless Chromium's (on this one machine it competes with robotd for the
  same cores; a real operator's browser runs on another computer);
- the drive latency: command sent to motor set-point (the reply's
  ``motors_set_ns``; one clock on one machine), p50 / p99;
- with the console: the page's pose updates and preview frames per second,
  counted by the page itself (``data-pose-updates``, ``data-frames``).

A third phase per round runs no console but a plain busy process taking the
CPU share the browser and the console took: it tells the console's own cost
from what any program competing for this machine's cores does to the robot.

    python bench/console.py [--seconds 20] [--rounds 2]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))
sys.path.insert(0, str(BENCH.parent))

from link import ENV, TICK, Robot, pct  # noqa: E402

from shared.defaults import COMMAND_PERIOD_S  # noqa: E402
from station.console.headless import launch  # noqa: E402

out = Console()
if not out.is_terminal:
    out = Console(width=160)  # a log file: the whole table on one line per phase


@dataclass
class Phase:
    console: bool
    late_ticks: int
    records: int
    robot_cpu: float  # % of one core
    console_cpu: float
    browser_cpu: float
    one_way_ms: np.ndarray
    pose_hz: float = float("nan")
    preview_hz: float = float("nan")
    label: str = ""


BURN = """
import sys, time
duty = float(sys.argv[1])
while True:
    t = time.monotonic()
    while time.monotonic() - t < 0.01 * duty:
        pass
    time.sleep(0.01 * (1 - duty))
"""


@contextlib.contextmanager
def burner(share: float) -> Iterator[None]:
    """A process busy ``share`` of one core: the browser's CPU without the console."""
    proc = subprocess.Popen([sys.executable, "-c", BURN, str(min(max(share, 0.0), 1.0))])
    try:
        yield
    finally:
        proc.kill()
        proc.wait()


def proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def browser_cpu_s() -> float:
    """CPU time of the headless Chromium's processes so far (they descend from this one)."""
    me = str(os.getpid())
    parent: dict[str, str] = {}
    names: dict[str, str] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        name, rest = stat.split(" (", 1)[1].rsplit(")", 1)
        parent[d.name] = rest.split()[1]
        names[d.name] = name
    total = 0.0
    for pid, name in names.items():
        if "chrom" not in name:
            continue
        p = pid
        while p in parent and p != me:
            p = parent[p]
        if p == me:
            with contextlib.suppress(OSError):  # it may have exited meanwhile
                total += proc_cpu_s(int(pid))
    return total


def page_counters(page: Any) -> tuple[int, int]:
    pose = page.eval_on_selector("#arena", "e => Number(e.dataset.poseUpdates || 0)")
    frames = page.eval_on_selector("#preview", "e => Number(e.dataset.frames || 0)")
    return int(pose), int(frames)


def phase(robot: Robot, seconds: float, console_pid: int | None, page: Any) -> Phase:
    with robot.client() as c:
        c.session_start("bench-console")
        t0 = time.monotonic()
        cpu0 = robot.cpu_s()
        ccpu0 = proc_cpu_s(console_pid) if console_pid else 0.0
        bcpu0 = browser_cpu_s()
        counters0 = page_counters(page) if page is not None else (0, 0)
        one_way: list[float] = []
        period = COMMAND_PERIOD_S
        next_t = t0
        k = 0
        while time.monotonic() - t0 < seconds:
            t_send = time.monotonic_ns()
            r = c.drive(0.0, 0.2 if k % 2 else 0.25)
            one_way.append((r.motors_set_ns - t_send) / 1e6)
            k += 1
            next_t += period
            wait = next_t - time.monotonic()
            if page is not None and wait > 0.005:
                page.wait_for_timeout(wait * 1000)  # lets Playwright's page run meanwhile
            else:
                time.sleep(max(0.0, wait))
        wall = time.monotonic() - t0
        counters1 = page_counters(page) if page is not None else (0, 0)
        cpu = (robot.cpu_s() - cpu0) / wall * 100
        ccpu = (proc_cpu_s(console_pid) - ccpu0) / wall * 100 if console_pid else 0.0
        bcpu = (browser_cpu_s() - bcpu0) / wall * 100
        session = c.status().session
        c.stop()
        c.session_stop()
    p = Phase(
        console=console_pid is not None,
        late_ticks=session.late_ticks,
        records=session.records,
        robot_cpu=cpu,
        console_cpu=ccpu,
        browser_cpu=bcpu,
        one_way_ms=np.array(one_way),
    )
    if page is not None:
        p.pose_hz = (counters1[0] - counters0[0]) / wall
        p.preview_hz = (counters1[1] - counters0[1]) / wall
    return p


def start_console(robot: Robot, root: Path) -> tuple[subprocess.Popen[str], str]:
    env = {**ENV, "ODOMLAB_STATION_CONFIG": str(robot.config)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "station.cli", "console", "--listen", "127.0.0.1:0", "--no-browser"],
        stdout=subprocess.PIPE,
        stderr=open(root / "console.log", "w"),  # noqa: SIM115 (lives as long as the process)
        text=True,
        env=env,
    )
    assert proc.stdout is not None
    m = re.search(r"(http://\S+)", proc.stdout.readline())
    if m is None:
        proc.terminate()
        raise SystemExit(f"station console did not start: {(root / 'console.log').read_text()}")
    return proc, m.group(1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each phase")
    ap.add_argument("--rounds", type=int, default=2, help="none/console pairs of phases")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="bench-console-") as tmp:
        root = Path(tmp)
        robot = Robot(root)
        proc, url = start_console(robot, root)
        phases: list[Phase] = []
        try:
            with sync_playwright() as pw:
                browser = launch(pw)
                time.sleep(2.0)  # the robot's live pose calibrates on its first frames
                for r in range(args.rounds):
                    out.print(f"round {r + 1}/{args.rounds}: no console")
                    phases.append(phase(robot, args.seconds, None, None))
                    out.print(f"round {r + 1}/{args.rounds}: one console page attached")
                    page = browser.new_page(viewport={"width": 1366, "height": 768})
                    page.goto(url)
                    page.wait_for_function("document.body.dataset.ws === 'open'")
                    page.wait_for_timeout(1000)
                    with_page = phase(robot, args.seconds, proc.pid, page)
                    phases.append(with_page)
                    page.close()
                    share = (with_page.browser_cpu + with_page.console_cpu) / 100
                    out.print(f"round {r + 1}/{args.rounds}: no console, a burner at {share:.0%}")
                    with burner(share):
                        burned = phase(robot, args.seconds, None, None)
                    burned.label = f"burner {share:.0%}"
                    phases.append(burned)
                browser.close()
        finally:
            proc.terminate()
            proc.wait(timeout=15)
            robot.stop()
    report(phases, args.seconds)


def report(phases: list[Phase], seconds: float) -> None:
    t = Table(title=f"console cost on the robot ({seconds:g} s phases, session recording)")
    for col in (
        "console",
        "records",
        "late ticks",
        "robotd CPU %",
        "console CPU %",
        "browser CPU %",
        "drive p50 ms",
        "drive p99 ms",
        "page pose /s",
        "page preview /s",
    ):
        t.add_column(col, justify="right")

    def f(v: float, d: int = 1) -> str:
        return "-" if np.isnan(v) else f"{v:.{d}f}"

    for p in phases:
        t.add_row(
            p.label or ("one page" if p.console else "none"),
            str(p.records),
            str(p.late_ticks),
            f(p.robot_cpu),
            f(p.console_cpu) if p.console else "-",
            f(p.browser_cpu) if p.console else "-",
            f(pct(p.one_way_ms, 50), 2),
            f(pct(p.one_way_ms, 99), 2),
            f(p.pose_hz),
            f(p.preview_hz),
        )
    out.print(t)


if __name__ == "__main__":
    main()
