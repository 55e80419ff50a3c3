"""Benchmark the daemon's lockstep sampler on the simulated rig (prints figures, asserts nothing).

For each session rate it runs the real ``robotd run --sim`` process with the
1080p camera for --seconds, then reads the session back and reports achieved
rate, late ticks, tick jitter, per-sensor skew, the daemon's CPU share and
peak memory. Baselines in the same run:
- tick jitter and late ticks: a bare asyncio loop sleeping to the same
  absolute deadlines for as long (what the event loop alone gives on this
  machine, with no work at all); its "late share" is the share of its
  wake-ups later than half a period, the daemon's lateness threshold;
- CPU and memory: the same daemon idle (no session) for the same time;
- simulation speed: real time (1x), the goal being >= 200x.

    python bench/sampler.py [--seconds 60]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}


def run_daemon(args: list[str], seconds: float) -> tuple[float, float, float]:
    """Run robotd; returns (wall s, CPU s, peak RSS MB) of that process alone."""
    t0 = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-m", "robot.cli", "run", *args, "--duration", str(seconds)],
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    _pid, status, usage = os.wait4(proc.pid, 0)
    wall = time.monotonic() - t0
    if status != 0:
        raise SystemExit(f"robotd exited with status {status}")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024


async def _bare_loop(rate: float, seconds: float) -> list[float]:
    period = round(1e9 / rate)
    t0 = time.monotonic_ns() + period
    out = []
    for k in range(round(seconds * rate)):
        deadline = t0 + k * period
        delay = (deadline - time.monotonic_ns()) / 1e9
        if delay > 0:
            await asyncio.sleep(delay)
        out.append((time.monotonic_ns() - deadline) / 1e6)
    return out


def inspect(folder: Path) -> dict[str, object]:
    r = subprocess.run(
        [sys.executable, "-m", "station.cli", "inspect", str(folder), "--json"],
        env=ENV,
        capture_output=True,
        text=True,
        check=True,
    )
    info: dict[str, object] = json.loads(r.stdout)
    return info


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument(
        "--sim-seconds", type=float, default=600.0, help="simulated time for the speed run"
    )
    args = ap.parse_args()
    console = Console(width=200)
    work = Path(tempfile.mkdtemp(prefix="bench-sampler-"))

    idle_wall, idle_cpu, idle_rss = run_daemon(
        ["--sim", "--state-dir", str(work / "idle")], args.seconds
    )
    table = Table(title=f"robotd on the simulated rig, 1080p camera, {args.seconds:.0f} s per row")
    for col in (
        "run",
        "rate Hz",
        "late ticks",
        "bare-loop late share",
        "jitter p50/p99 ms",
        "bare-loop jitter p50/p99 ms",
        "skew p99 ms (enc/imu)",
        "CPU share",
        "peak RSS MB",
    ):
        table.add_column(col, justify="right")
    table.add_row(
        "idle daemon (baseline)",
        "-",
        "-",
        "-",
        "-",
        "-",
        "-",
        f"{idle_cpu / idle_wall:.1%}",
        f"{idle_rss:.0f}",
    )
    for rate in (10, 30):
        cfg = work / f"rate{rate}.toml"
        cfg.write_text(f"[session]\nrate_hz = {rate}\n")
        state = work / f"r{rate}"
        wall, cpu, rss = run_daemon(
            [
                "--config",
                str(cfg),
                "--state-dir",
                str(state),
                "--record",
                f"bench{rate}",
                "--drive",
                "random",
            ],
            args.seconds,
        )
        folder = next((state / "sessions").iterdir())
        info = inspect(folder)
        bare = asyncio.run(_bare_loop(rate, args.seconds))
        j = info["tick_jitter_ms"]
        s = info["skew_ms"]
        assert isinstance(j, dict) and isinstance(s, dict)
        late = int(info["late_ticks"])  # type: ignore[call-overload]
        n = int(info["records"])  # type: ignore[call-overload]
        table.add_row(
            f"session {rate} Hz",
            f"{info['rate_hz']:.2f}",
            f"{late} / {n} ({late / max(n, 1):.2%})",
            f"{np.mean(np.asarray(bare) > 500.0 / rate):.2%}",
            f"{j['median']:.2f} / {j['p99']:.2f}",
            f"{np.median(bare):.2f} / {np.percentile(bare, 99):.2f}",
            f"{s['encoders']['p99']:.2f} / {s['imu']['p99']:.2f}",
            f"{cpu / wall:.1%}",
            f"{rss:.0f}",
        )
    console.print(table)

    out = work / "sim"
    t0 = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "robot.cli",
            "simulate",
            "--duration",
            str(args.sim_seconds),
            "--no-camera",
            "--out",
            str(out),
            "-q",
        ],
        env=ENV,
        check=True,
        stdout=subprocess.DEVNULL,
    )
    wall = time.perf_counter() - t0
    console.print(
        f"robotd simulate --no-camera: {args.sim_seconds:.0f} s simulated in {wall:.2f} s wall "
        f"= {args.sim_seconds / wall:.0f}x real time (baseline: real time, 1x; goal >= 200x)"
    )
    console.print(f"(sessions left in {work})")


if __name__ == "__main__":
    main()
