"""SLAM figures on every real CARMEN log (prints them, asserts nothing).

For each log in ``../shared/data/carmen/`` and each of: the robust front end
alone (``front``), graph SLAM (``graph``), the particle filter (``rbpf``,
30 particles, on whole logs or the first ``--rbpf-scans``) and
KISS-ICP as the front-end baseline (scans stacked in three layers, z = -0.5,
0, 0.5 m, so its 3-D registration is constrained; no guess, as ours):

- consecutive-scan error against the corrected poses: translation median and
  p95 (cm), rotation median (deg), share of pairs off by more than 20 cm (for the
  front end also among the pairs it did not flag);
- ATE (RMSE after an SE(2) fit) against the corrected poses;
- map agreement both ways with the map from the corrected poses (5 cm cells,
  occupied cells within one cell);
- scans per second on one core, and the peak resident memory of the run.

Each (log, method) runs in a child process pinned to one core, so its time
and peak memory are its own. Goals (issue 14): front end median <= 2 cm and
<= 0.5 deg with < 1 % of pairs off by > 20 cm; graph ATE <= 10 cm indoors
(<= 50 cm on the campus) with map agreement >= 95 % both ways; rbpf ATE
<= 30 cm; graph >= 20 scans/s, rbpf >= 5 scans/s.

    python bench/slam.py [--logs aces,seattle] [--methods front,graph,rbpf,kiss]
                         [--rbpf-scans N] [--rbpf-seeds 0,1,2] [--jobs N] [--front-cache DIR]
                         [--sim-minutes M | --sim-session DIR] [--no-logs]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
CARMEN = REPO.parent / "shared" / "data" / "carmen"
METHODS = ("graph", "rbpf", "kiss")  # graph's child also gives the front end's row

from shared.trajectory import Trajectory  # noqa: E402
from station.evaluation import align_se2  # noqa: E402
from station.lidar.carmen import read_carmen, scan_times_ns  # noqa: E402
from station.lidar.grid import OccupancyGrid, map_agreement  # noqa: E402
from station.lidar.odometry import relative  # noqa: E402
from station.lidar.scans import Scan2D  # noqa: E402


def kiss_poses(scans: list[Scan2D]) -> np.ndarray:
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    cfg = KISSConfig()
    cfg.data.deskew = False
    cfg.data.max_range = 50.0
    cfg.mapping.voxel_size = 0.25
    k = KissICP(cfg)
    out = []
    for s in scans:
        p = s.points()
        f = np.vstack([np.column_stack((p, np.full(len(p), z))) for z in (-0.5, 0.0, 0.5)])
        k.register_frame(f, np.zeros(len(f)))
        m = k.last_pose
        out.append((m[0, 3], m[1, 3], math.atan2(m[1, 0], m[0, 0])))
    return np.array(out)


def _front(
    scans: list[Scan2D], t: np.ndarray, cache: Path | None
) -> tuple[tuple[Trajectory, list[bool], int], float]:
    """The front end's result and its CPU time, from ``cache`` when an earlier child left it.

    The graph's child runs the front end first and leaves it there; the rbpf's
    child of the same log (and scans) reuses it, and counts its CPU time as its own.
    """
    from station.slam.run import front_end

    if cache is not None and cache.exists():
        z = np.load(cache)
        tr = Trajectory(z["t"], z["x"], z["y"], z["th"])
        return (tr, [bool(v) for v in z["flagged"]], int(z["searched"])), float(z["cpu"])
    t0 = time.process_time()
    fe = front_end(scans, t, None)
    cpu = time.process_time() - t0
    if cache is not None:
        tr = fe[0]
        tmp = cache.with_suffix(".part.npz")
        np.savez(
            tmp, t=tr.t_ns, x=tr.x, y=tr.y, th=tr.theta, flagged=fe[1], searched=fe[2], cpu=cpu
        )
        tmp.replace(cache)
    return fe, cpu


def one(
    log_path: Path, method: str, rbpf_scans: int, cache_dir: Path | None = None
) -> list[dict[str, object]]:
    """Rows for ``method`` on one log; ``graph`` also gives the front end's row (it runs it).

    ``rbpf@N`` is the particle filter drawing from seed N (``rbpf`` is seed 0).
    """
    from station.slam.run import run_slam

    method, _, seed = method.partition("@")

    scans, t, ref = _load(log_path)
    if method == "rbpf" and rbpf_scans > 0:
        scans, t, ref = scans[:rbpf_scans], t[:rbpf_scans], ref[:rbpf_scans]
    runs: list[tuple[str, np.ndarray, float, dict[str, object]]] = []
    cache = None if cache_dir is None else cache_dir / f"{log_path.name}.{len(scans)}.npz"
    t0 = time.process_time()
    if method == "kiss":
        est = kiss_poses(scans)
        runs.append(("kiss", est, time.process_time() - t0, {}))
    else:
        fe, t_front = _front(scans, t, cache)
        t0 = time.process_time() - t_front  # the front end's CPU time counts for the method
        tr = fe[0]
        fest = np.column_stack((tr.x, tr.y, tr.theta))
        if method in ("front", "graph"):
            runs.append(("front", fest, t_front, {"flagged": sum(fe[1]), "flags": fe[1]}))
        if method != "front":
            r = run_slam(scans, t, method, particles=30, front=fe, seed=int(seed or 0))
            est = np.column_stack((r.trajectory.x, r.trajectory.y, r.trajectory.theta))
            lc = r.summary()["loop_closures"]
            assert isinstance(lc, dict)
            extra: dict[str, object] = {"accepted": lc["accepted"], "rejected": lc["rejected"]}
            if method == "rbpf":
                extra |= {"neff_min": min(r.neff, default=0), "resamples": r.resamples}
                extra["map_mb"] = r.map_bytes / 1e6
            runs.append(
                (f"{method}@{seed}" if seed else method, est, time.process_time() - t0, extra)
            )
    return [_row(log_path, scans, t, ref, m, est, secs, extra) for m, est, secs, extra in runs]


def _load(path: Path) -> tuple[list[Scan2D], np.ndarray, np.ndarray]:
    """Scans, their times and the reference poses: a log's corrected poses, a session's truth."""
    if path.is_dir():  # a simulated session: the simulation's truth at the scans' times
        from shared.session import SessionReader
        from station.lidar.scans import poses_at, session_scans

        scans = session_scans(path)
        truth = SessionReader(path).sim_truth()
        assert truth is not None, path
        t = np.array([s.t_ns for s in scans], dtype=np.int64)
        ref = poses_at(Trajectory(truth.t_ns, truth.x, truth.y, truth.theta), t)
        keep = np.flatnonzero(np.isfinite(ref).all(axis=1))
        return [scans[int(i)] for i in keep], t[keep], ref[keep]
    scans = read_carmen(path).scans
    return scans, scan_times_ns(scans), np.array([s.pose for s in scans])


def sim_session(folder: Path, minutes: float) -> Path:
    """A simulated session of laps round the map-made floor (station.slam.floor), no camera.

    The simulator's track slip is off: the laps are driven open loop and would
    otherwise wander through the walls; the LiDAR (360 beams, 1 cm noise) is as usual.
    """
    from station.slam.floor import CORNERS, lap_script, write_floor

    world = write_floor(folder)
    x, y = CORNERS[0]
    cfg = folder / "floor.toml"
    cfg.write_text(
        '[devices.camera]\nbackend = "none"\n'
        f'[sim.lidar]\nworld_map = "{world}"\n'
        "[sim.robot]\nicr_base = 1.0\nicr_per_rad_s = 0.0\nlongitudinal_slip = 0.0\n"
        f"slip_noise = 0.0\nstart_pose = [{x}, {y}, 0.0]\n"
    )
    script = folder / "laps.toml"
    script.write_text(lap_script(minutes * 60))
    out = folder / f"sim-floor-{minutes:g}min"
    cmd = [sys.executable, "-m", "robot.cli", "simulate", "--duration", f"{minutes * 60:g}"]
    cmd += ["--no-camera", "--config", str(cfg), "--drive-script", str(script), "--out", str(out)]
    subprocess.run([*cmd, "-q"], check=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    return out


def _row(
    log_path: Path,
    scans: list[Scan2D],
    t: np.ndarray,
    ref: np.ndarray,
    method: str,
    est: np.ndarray,
    secs: float,
    extra: dict[str, object],
) -> dict[str, object]:
    et, er = [], []
    for k in range(1, len(ref)):
        d = relative(
            relative(tuple(ref[k - 1]), tuple(ref[k])), relative(tuple(est[k - 1]), tuple(est[k]))
        )
        et.append(math.hypot(d[0], d[1]))
        er.append(abs(math.degrees(d[2])))
    gt = Trajectory(t, ref[:, 0], ref[:, 1], np.unwrap(ref[:, 2]))
    e = Trajectory(t, est[:, 0], est[:, 1], np.unwrap(est[:, 2]))
    flags = extra.pop("flags", None)  # the front end's: its share off among the unflagged too
    if isinstance(flags, list) and len(flags) == len(et):
        keep = ~np.array(flags, dtype=bool)
        extra["off20_unflagged"] = float(np.mean(np.array(et)[keep] > 0.2)) if keep.any() else 0.0
    al = align_se2(gt, e).apply(e)
    ate = float(np.sqrt(np.mean((al.x - gt.x) ** 2 + (al.y - gt.y) ** 2)))
    ref_grid = OccupancyGrid.from_scans(scans, [(float(a), float(b), float(c)) for a, b, c in ref])
    poses = [(float(a), float(b), float(c)) for a, b, c in zip(al.x, al.y, al.theta, strict=True)]
    est_grid = OccupancyGrid.from_scans(scans, poses, extent=ref_grid.extent)
    a_in_b, b_in_a = map_agreement(est_grid, ref_grid)
    return {
        "log": log_path.name.split("-corrected")[0].removesuffix(".log.gz"),
        "method": method,
        "scans": len(scans),
        "med_cm": 100 * float(np.median(et)),
        "p95_cm": 100 * float(np.percentile(et, 95)),
        "med_deg": float(np.median(er)),
        "off20": float(np.mean(np.array(et) > 0.2)),
        "ate_m": ate,
        "map_est_in_ref": a_in_b,
        "map_ref_in_est": b_in_a,
        "scans_per_s": len(scans) / secs if secs > 0 else float("nan"),
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        **extra,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--logs", default="", help="comma-separated log names (default: all)")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--rbpf-scans", type=int, default=0, help="rbpf on the first N (0: all)")
    ap.add_argument(
        "--rbpf-seeds",
        default="0",
        help="comma-separated seeds of the particle filter, a row each (its ATE depends on them)",
    )
    ap.add_argument("--cache", type=Path, help=argparse.SUPPRESS)
    ap.add_argument(
        "--sim-minutes", type=float, default=20.0, help="the simulated session's length (0: none)"
    )
    ap.add_argument("--no-logs", action="store_true", help="only the simulated session")
    ap.add_argument(
        "--sim-session",
        type=Path,
        help="a simulated floor session made earlier (not simulated again)",
    )
    ap.add_argument("--one", nargs=2, metavar=("LOG", "METHOD"), help=argparse.SUPPRESS)
    ap.add_argument("--json", type=Path, help="also write the rows here")
    ap.add_argument("--jobs", type=int, default=1, help="children at once (each on one core)")
    ap.add_argument(
        "--front-cache",
        type=Path,
        help="keep the real logs' front-end results (and their CPU time, counted as before) "
        "here and reuse them in later runs (rbpf alone then skips recomputing it)",
    )
    args = ap.parse_args()
    if args.one:
        if hasattr(os, "sched_setaffinity"):
            cores = sorted(os.sched_getaffinity(0))
            os.sched_setaffinity(0, {cores[int(os.environ.get("BENCH_CORE", "0")) % len(cores)]})
        print(json.dumps(one(Path(args.one[0]), args.one[1], args.rbpf_scans, args.cache)))
        return 0
    if not CARMEN.is_dir():
        print(f"no logs: {CARMEN} is missing (see its README)")
        return 1
    names = [n for n in args.logs.split(",") if n]
    logs = sorted(
        p for p in CARMEN.glob("*.log.gz") if not names or p.name.split("-corrected")[0] in names
    )
    if args.no_logs:
        logs = []
    methods = [m for m in args.methods.split(",") if m]
    if "rbpf" in methods:  # one child per seed: rbpf@N; rbpf alone is seed 0
        seeds = [int(s) for s in args.rbpf_seeds.split(",") if s]
        methods = [m for m in methods if m != "rbpf"] + [
            f"rbpf@{s}" if s else "rbpf" for s in seeds
        ]
    console = Console(width=160)
    rows: list[dict[str, object]] = []
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    # rbpf last: its child reuses the front end the graph's child left in the cache
    todo = [(log, m) for m in sorted(methods, key=lambda m: m.startswith("rbpf")) for log in logs]
    cache_dir = Path(tempfile.mkdtemp(prefix="slam-bench-"))
    if args.front_cache:
        args.front_cache.mkdir(parents=True, exist_ok=True)
    if args.sim_minutes > 0 or args.sim_session:
        if args.sim_session:
            sim = args.sim_session
        else:
            console.print(f"simulating {args.sim_minutes:g} min of laps round a map-made floor ...")
            sim = sim_session(cache_dir, args.sim_minutes)
        todo = (
            [(sim, m) for m in methods if not m.startswith("rbpf")]
            + todo
            + [(sim, m) for m in methods if m.startswith("rbpf")]
        )
    running: list[tuple[Path, str, subprocess.Popen[bytes], Path]] = []
    started = 0
    # scans/s is CPU time (process_time), so children sharing the machine do not skew it;
    # the first child to finish frees its slot (a long log does not hold the others up)
    while todo or running:
        while todo and len(running) < max(args.jobs, 1):
            log, m = todo.pop(0)
            cmd = [sys.executable, __file__, "--one", str(log), m]
            fronts = args.front_cache if args.front_cache and log.is_file() else cache_dir
            cmd += ["--rbpf-scans", str(args.rbpf_scans), "--cache", str(fronts)]
            core = {"BENCH_CORE": str(started)}
            out_path = cache_dir / f"out-{started}.txt"
            with out_path.open("wb") as out_f:  # a file, not a pipe: nothing blocks a child
                proc = subprocess.Popen(cmd, stdout=out_f, stderr=subprocess.STDOUT, env=env | core)
            running.append((log, m, proc, out_path))
            started += 1
        done = [r for r in running if r[2].poll() is not None]
        if not done:
            time.sleep(0.5)
            continue
        for log, m, proc, out_path in done:
            running.remove((log, m, proc, out_path))
            text = out_path.read_text(errors="replace").strip().splitlines()
            if proc.returncode != 0 or not text:
                console.print(f"[red]{log.name} {m} failed:[/red] {text[-1:]}")
                continue
            for row in json.loads(text[-1]):
                rows.append(row)
                _line(console, row)
            if args.json:  # as the rows come: a run cut short keeps what it has
                args.json.write_text(json.dumps(rows, indent=1))
    order = {m: k for k, m in enumerate(("front", *METHODS))}
    rows.sort(
        key=lambda r: (
            str(r["log"]),
            order.get(str(r["method"]).split("@")[0], 99),
            str(r["method"]),
        )
    )
    shutil.rmtree(cache_dir, ignore_errors=True)
    _table(console, rows, args.rbpf_scans)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


def _line(console: Console, row: dict[str, Any]) -> None:
    m = row["method"]
    console.print(
        f"{row['log']:18} {m:7} {row['scans']:5} scans  med {row['med_cm']:6.2f} cm "
        f"{row['med_deg']:.2f} deg  off20 {100 * row['off20']:5.1f} %  "
        f"ATE {row['ate_m']:.3f} m  "
        f"map {100 * row['map_est_in_ref']:.0f}/{100 * row['map_ref_in_est']:.0f} %  "
        f"{row['scans_per_s']:.1f} scans/s  {row['peak_mb']:.0f} MB"
    )


def _table(console: Console, rows: list[dict[str, Any]], rbpf_scans: int) -> None:
    table = Table(
        title="SLAM on the real CARMEN logs (CPU time on one core; rbpf on "
        + (f"the first {rbpf_scans} scans)" if rbpf_scans else "whole logs)")
    )
    for c in (
        "log",
        "method",
        "scans",
        "median cm / deg",
        "p95 cm",
        "off > 20 cm",
        "unflagged off",
        "ATE m",
        "map est>ref / ref>est",
        "scans/s",
        "peak MB",
        "loops acc/rej",
    ):
        table.add_column(c, justify="right")
    for row in rows:
        loops = f"{row['accepted']}/{row['rejected']}" if "accepted" in row else ""
        table.add_row(
            str(row["log"]),
            str(row["method"]),
            str(row["scans"]),
            f"{row['med_cm']:.2f} / {row['med_deg']:.2f}",
            f"{row['p95_cm']:.1f}",
            f"{100 * float(row['off20']):.1f} %",
            f"{100 * float(row['off20_unflagged']):.1f} %" if "off20_unflagged" in row else "",
            f"{row['ate_m']:.3f}",
            f"{100 * float(row['map_est_in_ref']):.1f} / "
            f"{100 * float(row['map_ref_in_est']):.1f} %",
            f"{row['scans_per_s']:.1f}",
            f"{row['peak_mb']:.0f}",
            loops,
        )
    console.print(table)


if __name__ == "__main__":
    sys.exit(main())
