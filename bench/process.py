"""station process at scale: serial, local pool, two-worker Dask cluster (prints, asserts nothing).

Simulates --minutes of records with the LiDAR on (no camera: the ground truth
is the simulator's), cut into --sessions sessions (the first is the
calibration session of the calibrated kinematics), then runs ``station
process`` with every method three times in one run:

- ``--workers 1``: every task in the one process (the baseline);
- ``--workers N``: the local process pool (default N: the cores);
- ``--scheduler``: a ``LocalCluster`` of two worker processes, one thread each.

For each: wall time (the command's, start-up included), the speed-up over the
serial run, the peak resident memory of each process of the run (the
command and its workers, polled), and whether every output file equals the
serial run's (results.json, the TUM files, the maps, the report: all but the
timings, which are not results; station.report.timings). Goal: one hour with
every method under 60 s on two cores.

    python bench/process.py [--minutes 60] [--sessions 6] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from station.report.timings import comparable_outputs  # noqa: E402

ENV = {**os.environ, "PYTHONPATH": str(REPO)}


def simulate(out: Path, seconds: float, seed: int) -> None:
    subprocess.run(
        [sys.executable, "-m", "robot.cli", "simulate", "--duration", f"{seconds:g}",
         "--no-camera", "--seed", str(seed), "--out", str(out), "-q"],
        env=ENV, check=True, stdout=subprocess.DEVNULL,
    )  # fmt: skip


class PeakMemory:
    """Polls a process tree: the peak resident memory (MB) and the CPU time (s) per process.

    (Polled every 0.2 s, so a process's last fifth of a second of CPU may be missed.)
    """

    def __init__(self, root: int, also: list[int] | None = None) -> None:
        self.roots = [root, *(also or [])]
        self.peak: dict[int, tuple[str, float]] = {}
        self.cpu: dict[int, float] = {}
        self.cpu_before: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.2):
            for r in self.roots:
                try:
                    procs = [psutil.Process(r), *psutil.Process(r).children(recursive=True)]
                except psutil.NoSuchProcess:
                    continue
                for p in procs:
                    try:
                        mb = p.memory_info().rss / 2**20
                        name = " ".join(p.cmdline()[1:4])[:48]
                        t = p.cpu_times()
                    except psutil.Error:
                        continue
                    self.cpu_before.setdefault(
                        p.pid, t.user + t.system if p.pid in self.roots[1:] else 0.0
                    )
                    self.cpu[p.pid] = t.user + t.system - self.cpu_before[p.pid]
                    old = self.peak.get(p.pid, (name, 0.0))
                    self.peak[p.pid] = (old[0], max(old[1], mb))

    def stop(self) -> tuple[dict[int, tuple[str, float]], float]:
        self._stop.set()
        self._thread.join()
        return self.peak, sum(self.cpu.values())


def process(sessions: list[Path], out: Path, extra: list[str], watch: list[int]) -> tuple:
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "station.cli", "process", *map(str, sessions), "-o", str(out),
         *extra],
        env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    mem = PeakMemory(proc.pid, watch)
    _out, err = proc.communicate()
    wall = time.perf_counter() - t0
    peaks, cpu = mem.stop()
    if proc.returncode != 0:
        raise SystemExit(f"station process {' '.join(extra)} failed:\n{err}")
    return wall, peaks, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="simulated minutes in all")
    ap.add_argument("--sessions", type=int, default=6)
    ap.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--keep", type=Path, help="simulate into (and reuse) this folder")
    args = ap.parse_args()
    from distributed import LocalCluster

    console = Console(width=130)
    with tempfile.TemporaryDirectory(prefix="bench-process-") as tmp:
        root = args.keep or Path(tmp)
        each = args.minutes * 60 / args.sessions
        sessions = [root / f"s{i}" for i in range(args.sessions)]
        t0 = time.perf_counter()
        for i, s in enumerate(sessions):
            if not (s / "manifest.json").exists():
                simulate(s, each, seed=i + 1)
        console.print(
            f"{args.sessions} sessions of {each:.0f} s (LiDAR on, no camera) ready in "
            f"{time.perf_counter() - t0:.0f} s"
        )
        runs: dict[str, tuple] = {}
        runs["serial (--workers 1)"] = process(
            sessions, Path(tmp) / "serial", ["--workers", "1"], []
        )
        runs[f"local pool (--workers {args.workers})"] = process(
            sessions, Path(tmp) / "pool", ["--workers", str(args.workers)], []
        )
        with LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
            dashboard_address=None,
        ) as cluster:  # fmt: skip
            workers = [w.pid for w in psutil.Process().children(recursive=True)]
            runs["Dask LocalCluster (2 workers)"] = process(
                sessions, Path(tmp) / "dask", ["--scheduler", cluster.scheduler_address], workers
            )
        base = comparable_outputs(Path(tmp) / "serial")
        same = {
            name: comparable_outputs(Path(tmp) / folder) == base
            for name, folder in zip(runs, ("serial", "pool", "dask"), strict=True)
        }
    serial = runs["serial (--workers 1)"][0]
    table = Table(
        title=f"station process, every method, {args.minutes:.0f} min in {args.sessions} sessions"
    )
    cols = ("run", "wall (s)", "speed-up", "CPU, all processes (s)", "peak memory per process (MB)")
    for col in (*cols, "= serial"):
        table.add_column(col)
    for name, (wall, peaks, cpu) in runs.items():
        mem = ", ".join(f"{mb:.0f}" for _n, mb in sorted(peaks.values(), key=lambda v: -v[1]))
        row = (name, f"{wall:.1f}", f"{serial / wall:.2f}x", f"{cpu:.1f}", mem, str(same[name]))
        table.add_row(*row)
    console.print(table)
    console.print(
        f"goal: under 60 s for an hour with every method on this machine "
        f"({len(os.sched_getaffinity(0))} cores, load {os.getloadavg()[0]:.1f} now)"
    )


if __name__ == "__main__":
    main()
