"""Ground-truth accuracy and throughput, ours against the paper's method (prints figures).

On a simulated session (default 150 s at 10 Hz, the robot driving up to 0.5 m/s
over the arena), against the simulator's true pose:
- ours with camera intrinsics from `station calibrate-camera` (run on ChArUco
  images of the simulated camera), and ours with intrinsics estimated from the
  floor markers only;
- the paper's method (warp each whole frame with the TPS, detect there, no
  height correction), from the same floor-marker observations.
Throughput: frames per second over the session's 1080p JPEG frames, decode
included, each method on 1 and on 2 processes, in the same run.

    python bench/groundtruth.py [--seconds 150]
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
ENV = {**os.environ, "PYTHONPATH": str(REPO)}

from shared.groundtruth.calibration import calibrate, observe_floor  # noqa: E402
from shared.groundtruth.pose import PoseEstimator  # noqa: E402
from shared.session import SessionReader  # noqa: E402
from station.groundtruth.command import load_intrinsics  # noqa: E402
from station.groundtruth.paper_method import PaperMethod  # noqa: E402
from station.groundtruth.pipeline import Options, run_random_access  # noqa: E402
from station.groundtruth.sources import SessionFrames  # noqa: E402

_state: dict[str, object] = {}


def _init(session: str, kind: str, corners: dict[int, np.ndarray], cal: object) -> None:
    cv2.setNumThreads(1)
    src = SessionFrames(Path(session))
    survey = src.survey()
    _state["src"] = src
    _state["est"] = (
        PaperMethod(corners, survey) if kind == "paper" else PoseEstimator(cal.mapping, survey)
    )  # type: ignore[attr-defined]
    _state["kind"] = kind


def _work(start: int, stop: int) -> list[tuple[float, float, float] | None]:
    src: SessionFrames = _state["src"]  # type: ignore[assignment]
    est = _state["est"]
    out: list[tuple[float, float, float] | None] = []
    for i in range(start, stop):
        gray = src.gray(i)
        if _state["kind"] == "paper":
            out.append(est.estimate(gray))  # type: ignore[attr-defined]
        else:
            m = est.estimate(gray)  # type: ignore[attr-defined]
            out.append(None if m is None else (m.x, m.y, m.theta))
    return out


def timed_run(
    session: Path, kind: str, corners: dict[int, np.ndarray], cal: object, n: int, procs: int
) -> tuple[float, list[tuple[float, float, float] | None]]:
    """Frames/s of the per-frame stage (workers started and warmed up first)."""
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        procs, mp_context=ctx, initializer=_init, initargs=(str(session), kind, corners, cal)
    ) as pool:
        list(pool.map(_work, [0] * procs, [1] * procs))  # warm up every worker
        edges = np.linspace(0, n, procs + 1).round().astype(int)
        t0 = time.perf_counter()
        parts = list(pool.map(_work, edges[:-1], edges[1:]))
        wall = time.perf_counter() - t0
    return n / wall, [p for part in parts for p in part]


def errors(est: list[tuple[float, float, float] | None], truth: object) -> dict[str, float]:
    ok = [i for i, e in enumerate(est) if e is not None and not math.isnan(e[0])]
    tx, ty, tth = truth.x, truth.y, truth.theta  # type: ignore[attr-defined]
    d = np.array([math.hypot(est[i][0] - tx[i], est[i][1] - ty[i]) for i in ok]) * 1e3  # type: ignore[index]
    h = np.degrees([abs(math.remainder(est[i][2] - tth[i], math.tau)) for i in ok])  # type: ignore[index]
    return {
        "med": float(np.median(d)),
        "p95": float(np.percentile(d, 95)),
        "hmed": float(np.median(h)),
        "hp95": float(np.percentile(h, 95)),
        "det": len(ok) / len(est),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=150.0)
    ap.add_argument("--seed", type=int, default=21)
    args = ap.parse_args()
    console = Console(width=160)
    work = Path(tempfile.mkdtemp(prefix="bench-gt-"))
    session = work / "session"
    console.print(f"simulating {args.seconds:.0f} s with the camera ...")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "robot.cli",
            "simulate",
            "--duration",
            str(args.seconds),
            "--seed",
            str(args.seed),
            "--out",
            str(session),
            "-q",
        ],
        env=ENV,
        check=True,
    )
    subprocess.run(
        [
            sys.executable,
            "-m",
            "robot.cli",
            "simulate-charuco",
            "--out",
            str(work / "charuco"),
            "--count",
            "20",
        ],
        env=ENV,
        check=True,
        stdout=subprocess.DEVNULL,
    )
    subprocess.run(
        [
            sys.executable,
            "-m",
            "station.cli",
            "calibrate-camera",
            str(work / "charuco"),
            "-o",
            str(work / "camera.json"),
        ],
        env=ENV,
        check=True,
        stdout=subprocess.DEVNULL,
    )
    truth = SessionReader(session).sim_truth()
    assert truth is not None
    src = SessionFrames(session)
    survey = src.survey()
    n = len(src.times_ns)
    v = np.abs(truth.v)
    console.print(
        f"{n} frames; robot speed median {np.median(v):.2f} m/s, max {v.max():.2f} m/s; "
        f"x {truth.x.min():.2f}..{truth.x.max():.2f} m, "
        f"y {truth.y.min():.2f}..{truth.y.max():.2f} m"
    )

    rows = []
    for name, camera in (
        ("ours, calibrated intrinsics", work / "camera.json"),
        ("ours, estimated intrinsics", None),
    ):
        gt = run_random_access(src, survey, load_intrinsics(camera), Options(workers=2))
        tr = gt.track
        est = [
            None if s == "missing" else (tr.x[i], tr.y[i], tr.theta[i])
            for i, s in enumerate(tr.status)
        ]
        e = errors(est, truth)
        e["det"] = tr.coverage()["detected"]
        rows.append((name, e))
    obs = observe_floor(
        (g for i in range(0, n, max(1, n // 60)) if (g := src.gray(i)) is not None), survey
    )
    cal = calibrate(obs, survey, load_intrinsics(work / "camera.json"))
    corners = obs.median()
    fps: dict[tuple[str, int], float] = {}
    paper_est: list[tuple[float, float, float] | None] = []
    for kind in ("ours", "paper"):
        for procs in (1, 2):
            f, est_k = timed_run(session, kind, corners, cal, n, procs)
            fps[(kind, procs)] = f
            if kind == "paper":
                paper_est = est_k
    rows.append(("paper's method (warp, no height correction)", errors(paper_est, truth)))

    t = Table(title="ground truth against the simulator's true pose")
    for col in (
        "method",
        "position median mm",
        "position p95 mm",
        "heading median deg",
        "heading p95 deg",
        "frames detected",
    ):
        t.add_column(col, justify="right")
    for name, e in rows:
        t.add_row(
            name,
            f"{e['med']:.2f}",
            f"{e['p95']:.2f}",
            f"{e['hmed']:.3f}",
            f"{e['hp95']:.3f}",
            f"{e['det']:.2%}",
        )
    t.add_row("goal (ours)", "<= 2", "<= 5", "", "<= 0.3", ">= 99 %")
    console.print(t)
    t2 = Table(title="throughput on the 1080p JPEG frames (decode included)")
    for col in ("method", "1 process fps", "2 processes fps"):
        t2.add_column(col, justify="right")
    t2.add_row("ours", f"{fps[('ours', 1)]:.0f}", f"{fps[('ours', 2)]:.0f}")
    t2.add_row("paper's method", f"{fps[('paper', 1)]:.1f}", f"{fps[('paper', 2)]:.1f}")
    t2.add_row(
        "ratio",
        f"{fps[('ours', 1)] / fps[('paper', 1)]:.1f}x",
        f"{fps[('ours', 2)] / fps[('paper', 2)]:.1f}x",
    )
    console.print(t2)
    console.print("goals: >= 5x the paper's method, >= 200 frames/s on this 2-core machine")
    console.print(f"(data left in {work})")


if __name__ == "__main__":
    main()
