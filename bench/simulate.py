"""Offline simulation speed, this tree against a baseline tree (prints figures, asserts nothing).

Runs ``robotd simulate --no-camera --drive random`` (LiDAR on) for --seconds of
simulated time with this tree's code and with the baseline's (another
checkout, e.g. ``git worktree add /tmp/base main``), alternately, --repeats
times each, and prints per tree the best wall time and the best CPU time of
the process (user + system: what the machine's other load does not inflate as
much), as multiples of real time; the goal is >= 200x. It then compares the
two sessions: the simulator's truth and every LiDAR range must agree to float
noise.

    python bench/simulate.py --baseline /tmp/base [--seconds 600] [--repeats 3]
"""

from __future__ import annotations

import argparse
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


def differences(a: Path, b: Path) -> tuple[float, float, float, int]:
    """Largest differences of the truth (m, rad), ranges (m), IMU samples; scans compared."""
    ra, rb = SessionReader(a), SessionReader(b)
    ta, tb = ra.sim_truth(), rb.sim_truth()
    assert ta is not None and tb is not None
    truth = max(float(np.abs(getattr(ta, k) - getattr(tb, k)).max()) for k in ("x", "y", "theta"))
    worst, imu, n = 0.0, 0.0, 0
    for x, y in zip(ra, rb, strict=True):
        if x.raw_imu is not None and y.raw_imu is not None:
            for pa, pb in zip(x.raw_imu.as_arrays()[1:], y.raw_imu.as_arrays()[1:], strict=True):
                imu = max(imu, float(np.abs(pa - pb).max(initial=0.0)))
        for sa, sb in zip(x.lidar, y.lidar, strict=True):
            worst = max(worst, float(np.abs(sa.as_arrays()[1] - sb.as_arrays()[1]).max()))
            n += 1
    return truth, worst, imu, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, required=True, help="a checkout to compare with")
    ap.add_argument("--seconds", type=float, default=600.0, help="simulated time per run")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    trees = {"this tree": REPO, "baseline": args.baseline.resolve()}
    best: dict[str, tuple[float, float]] = {k: (np.inf, np.inf) for k in trees}
    with tempfile.TemporaryDirectory(prefix="bench-sim-") as tmp:
        for i in range(args.repeats):
            for name, tree in trees.items():
                out = Path(tmp) / f"{name.replace(' ', '_')}-{i}"
                wall, cpu = run(tree, args.seconds, out)
                best[name] = (min(best[name][0], wall), min(best[name][1], cpu))
        truth, ranges, imu, scans = differences(Path(tmp) / "this_tree-0", Path(tmp) / "baseline-0")
    title = f"robotd simulate --no-camera --drive random, {args.seconds:.0f} s, LiDAR on"
    table = Table(title=title)
    for col in ("code", "best wall (s)", "x real time", "best CPU (s)", "x real time (CPU)"):
        table.add_column(col)
    for name, (wall, cpu) in best.items():
        speed = (f"{args.seconds / wall:.0f}", f"{args.seconds / cpu:.0f}")
        table.add_row(name, f"{wall:.2f}", speed[0], f"{cpu:.2f}", speed[1])
    console = Console(width=120)
    console.print(table)
    ratio = best["baseline"][1] / best["this tree"][1]
    console.print(
        f"speed-up in CPU time: {ratio:.2f}x (goal: >= 200x real time); results: truth differs "
        f"by at most {truth:.2e}, LiDAR ranges by {ranges:.2e} m over {scans} scans, IMU samples "
        f"by {imu:.2e}"
    )


if __name__ == "__main__":
    main()
