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

It then shows where the first run's CPU time went, per kind of task (the
tasks' own CPU times, from timings.json).

    python bench/process.py [--minutes 60] [--sessions 6] [--workers 2] [--methods A,B]
        [--runs serial,pool,dask]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import psutil
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from station.report.timings import TIMINGS, comparable_outputs  # noqa: E402

ENV = {**os.environ, "PYTHONPATH": str(REPO)}
#: the cluster's workers without their statistical profiler (every thread's stack every
#: 10 ms) and without the malloc trim threshold their nanny sets (64 KiB: glibc gives
#: freed memory back at once, and the next numpy temporary faults it in again); the
#: run "dask-defaults" keeps both, for the comparison
DASK_WORKERS = {
    "distributed.worker.profile.enabled": False,
    "distributed.nanny.pre-spawn-environ": {
        "OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1,
    },
}  # fmt: skip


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
    load = os.getloadavg()[0]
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
    tasks = json.loads((out / TIMINGS).read_text())["tasks"]
    return wall, peaks, cpu, tasks, (load, os.getloadavg()[0])


def kind(what: str) -> str:
    """A task's kind: "slam-rbpf from imu" -> "slam-rbpf (the experiment)"."""
    return f"{what.split(' from ')[0]} (the experiment)" if " from " in what else what


def where_the_time_goes(tasks: list[dict[str, Any]]) -> Table:
    by: dict[str, list[float]] = {}
    for t in tasks:
        by.setdefault(kind(t["what"]), []).append(t["cpu_s"])
    total = sum(sum(v) for v in by.values())
    table = Table(title="where the serial run's CPU time goes (timings.json), per kind of task")
    for col in ("task", "tasks", "CPU (s)", "share", "longest (s)"):
        table.add_column(col)
    for name, v in sorted(by.items(), key=lambda kv: -sum(kv[1])):
        table.add_row(name, str(len(v)), f"{sum(v):.1f}", f"{sum(v) / total:.0%}", f"{max(v):.1f}")
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="simulated minutes in all")
    ap.add_argument("--sessions", type=int, default=6)
    ap.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--keep", type=Path, help="simulate into (and reuse) this folder")
    ap.add_argument(
        "--methods",
        help="only these (station process --methods); the issue's time had "
        "rotary,optical,imu,rotary+gyro,optical+gyro,ekf,calibrated,icp,generalized",
    )
    ap.add_argument(
        "--runs",
        default="serial,pool,dask",
        help="which of serial,pool,dask,dask-defaults (default: the first three; "
        "dask-defaults: a cluster with Dask's own worker settings, for the comparison)",
    )
    ap.add_argument(
        "--slam-experiment", action="store_true", help="station process --slam-experiment too"
    )
    args = ap.parse_args()
    methods = ["--methods", args.methods] if args.methods else []
    if args.slam_experiment:
        methods.append("--slam-experiment")
    which = args.runs.split(",")
    import dask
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
        folders = {}
        if "serial" in which:
            name = "serial (--workers 1)"
            runs[name] = process(sessions, Path(tmp) / "serial", ["--workers", "1", *methods], [])
            folders[name] = "serial"
        if "pool" in which:
            name = f"local pool (--workers {args.workers})"
            runs[name] = process(
                sessions, Path(tmp) / "pool", ["--workers", str(args.workers), *methods], []
            )
            folders[name] = "pool"
        for run, config, name in (
            ("dask", DASK_WORKERS, "Dask LocalCluster (2 workers)"),
            ("dask-defaults", {}, "Dask LocalCluster, its defaults"),
        ):
            if run not in which:
                continue
            with dask.config.set(config), LocalCluster(
                n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address=None,
            ) as cluster:  # fmt: skip
                workers = [w.pid for w in psutil.Process().children(recursive=True)]
                runs[name] = process(
                    sessions, Path(tmp) / run,
                    ["--scheduler", cluster.scheduler_address, *methods], workers,
                )  # fmt: skip
                folders[name] = run
        first = next(iter(folders.values()))
        base = comparable_outputs(Path(tmp) / first)
        differ = {}
        for name, f in folders.items():
            files = comparable_outputs(Path(tmp) / f)
            differ[name] = sorted(
                k for k in files.keys() | base.keys() if files.get(k) != base.get(k)
            )
        same = {name: not d for name, d in differ.items()}
    ref = next(iter(runs.values()))[0]
    what = "every method" if not args.methods else args.methods
    table = Table(
        title=f"station process, {what}, {args.minutes:g} min in {args.sessions} sessions"
    )
    cols = (
        "run", "wall (s)", "speed-up", "CPU, all processes (s)", "tasks' CPU, own, in process (s)",
        "longest task (s)", "peak memory per process (MB)", f"= {first}", "load before, after",
    )  # fmt: skip
    for col in cols:
        table.add_column(col)
    for name, (wall, peaks, cpu, tasks, load) in runs.items():
        mem = ", ".join(f"{mb:.0f}" for _n, mb in sorted(peaks.values(), key=lambda v: -v[1]))
        task_cpu = [t["cpu_s"] for t in tasks]
        in_process = sum(t["process_cpu_s"] for t in tasks)
        table.add_row(
            name, f"{wall:.1f}", f"{ref / wall:.2f}x", f"{cpu:.1f}",
            f"{sum(task_cpu):.1f}, {in_process:.1f}",
            f"{max(task_cpu):.1f}", mem, str(same[name]), f"{load[0]:.1f}, {load[1]:.1f}",
        )  # fmt: skip
    console.print(table)
    for name, files in differ.items():
        if files:
            console.print(f"{name}: differs from {first} in {', '.join(files[:8])}")
    console.print(where_the_time_goes(next(iter(runs.values()))[3]))
    console.print(
        f"goal: under 60 s for an hour with every method on this machine "
        f"({len(os.sched_getaffinity(0))} cores, load {os.getloadavg()[0]:.1f} now)"
    )


if __name__ == "__main__":
    main()
