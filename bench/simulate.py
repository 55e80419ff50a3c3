"""Offline simulation speed, this tree against a baseline tree (prints figures, asserts nothing).

Runs ``robotd simulate --no-camera --drive random`` (LiDAR on) for --seconds of
simulated time with this tree's code and with the baseline's (a git revision of
this repository, exported to a temporary folder, or another checkout),
alternately, --repeats times each, and prints per tree the best wall time and
the best CPU time of the process (user + system: what the machine's other load
does not inflate as much), as multiples of real time; the goal is >= 200x. It
then compares the two sessions: the simulator's truth, every IMU sample and
every LiDAR range (the same code gives differences of exactly 0).

    python bench/simulate.py [--baseline-ref main | --baseline DIR] [--seconds 600] [--repeats 3]
"""

from __future__ import annotations

import argparse
import io
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shared.session import SessionReader  # noqa: E402


def run(tree: Path, seconds: float, out: Path) -> tuple[float, float]:
    """One simulation with ``tree``'s code: (wall s, CPU s)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    args = ["simulate", "--duration", str(seconds), "--drive", "random", "--no-camera"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "robot.cli", *args, "--seed", "3", "--out", str(out), "-q"],
        env=env,
        stdout=subprocess.DEVNULL,
        cwd=tree,
    )
    _pid, status, usage = os.wait4(proc.pid, 0)
    if status != 0:
        raise SystemExit(f"robotd simulate ({tree}) exited with status {status}")
    return time.perf_counter() - t0, usage.ru_utime + usage.ru_stime


def differences(a: Path, b: Path) -> tuple[float, float, float, int, int]:
    """Largest differences of the truth (m, rad), ranges (m), IMU samples; scans compared;
    records that differ in any field."""
    ra, rb = SessionReader(a), SessionReader(b)
    ta, tb = ra.sim_truth(), rb.sim_truth()
    assert ta is not None and tb is not None
    truth = max(float(np.abs(getattr(ta, k) - getattr(tb, k)).max()) for k in ("x", "y", "theta"))
    worst, imu, n, unequal = 0.0, 0.0, 0, 0
    for x, y in zip(ra, rb, strict=True):
        unequal += x != y
        if x.raw_imu is not None and y.raw_imu is not None:
            for pa, pb in zip(x.raw_imu.as_arrays()[1:], y.raw_imu.as_arrays()[1:], strict=True):
                imu = max(imu, float(np.abs(pa - pb).max(initial=0.0)))
        for sa, sb in zip(x.lidar, y.lidar, strict=True):
            worst = max(worst, float(np.abs(sa.as_arrays()[1] - sb.as_arrays()[1]).max()))
            n += 1
    return truth, worst, imu, n, unequal


def export(ref: str, into: Path) -> Path:
    """The tree of git revision ``ref`` of this repository, written into ``into``."""
    tar = subprocess.run(["git", "archive", ref], cwd=REPO, capture_output=True, check=True)
    with tarfile.open(fileobj=io.BytesIO(tar.stdout)) as t:
        t.extractall(into, filter="data")
    return into


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    base = ap.add_mutually_exclusive_group()
    base.add_argument("--baseline", type=Path, help="a checkout to compare with")
    base.add_argument(
        "--baseline-ref", default="main", help="a git revision to compare with (default: main)"
    )
    ap.add_argument("--seconds", type=float, default=600.0, help="simulated time per run")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-sim-") as tmp:
        if args.baseline is not None:
            baseline, name = args.baseline.resolve(), str(args.baseline)
        else:
            baseline, name = export(args.baseline_ref, Path(tmp) / "base"), args.baseline_ref
        compare(REPO, baseline, name, args.seconds, args.repeats, Path(tmp))


def compare(
    tree: Path, baseline: Path, base_name: str, seconds: float, repeats: int, tmp: Path
) -> None:
    trees = {"this tree": tree, f"baseline ({base_name})": baseline}
    best: dict[str, tuple[float, float]] = {k: (np.inf, np.inf) for k in trees}
    outs = {}
    for i in range(repeats):  # alternately, so that both see the same load
        for j, (name, code) in enumerate(trees.items()):
            outs[name] = tmp / f"run-{j}-{i}"
            wall, cpu = run(code, seconds, outs[name])
            best[name] = (min(best[name][0], wall), min(best[name][1], cpu))
    this, base = outs.values()
    truth, ranges, imu, scans, unequal = differences(this, base)
    title = f"robotd simulate --no-camera --drive random, {seconds:.0f} s, LiDAR on"
    table = Table(title=title)
    for col in ("code", "best wall (s)", "x real time", "best CPU (s)", "x real time (CPU)"):
        table.add_column(col)
    for name, (wall, cpu) in best.items():
        table.add_row(
            name, f"{wall:.2f}", f"{seconds / wall:.0f}", f"{cpu:.2f}", f"{seconds / cpu:.0f}"
        )
    console = Console(width=120)
    console.print(table)
    cpu_this, cpu_base = best["this tree"][1], list(best.values())[1][1]
    same = "identical" if truth == ranges == imu == unequal == 0 else "NOT identical"
    console.print(
        f"speed-up in CPU time: {cpu_base / cpu_this:.2f}x (goal: >= 200x real time); sessions "
        f"{same}: truth differs by at most {truth:.2e}, LiDAR ranges by {ranges:.2e} m over "
        f"{scans} scans, IMU samples by {imu:.2e}; {unequal} records differ in any field"
    )


if __name__ == "__main__":
    main()
