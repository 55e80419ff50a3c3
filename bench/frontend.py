"""How much of the front end's error is the reference's: a self-consistency check (prints).

The corrected poses of the CARMEN logs are a SLAM result, good to a few
centimetres, so the consecutive-scan error against them mixes the matcher's
error with theirs. A check that needs no reference: match scan k to k+2
directly and compare with the two consecutive matches composed (k to k+1 to
k+2). With three independent errors of the same spread the closure's spread
is sqrt(3) times one match's, so ``closure / sqrt(3)`` estimates the
matcher's own error per match (an upper bound: k to k+2 is twice as far
apart and sees less overlap); what the error against the reference has
beyond that is the reference's:
``reference ~ sqrt(against_ref^2 - own^2)`` (medians of 2-D error norms
scale with the spread, for the same error shape).

Only triplets whose three matches passed the fit check unflagged count (the
failures are counted by ``bench/slam.py``; here the question is the noise).

    python bench/frontend.py [--logs aces,seattle] [--stride 1]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.progress import track  # noqa: E402
from rich.table import Table  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
CARMEN = REPO.parent / "shared" / "data" / "carmen"

from station.lidar.carmen import read_carmen, scan_times_ns  # noqa: E402
from station.lidar.frontend import Reference, robust_match  # noqa: E402
from station.lidar.icp import IcpResult, Target, icp, se2_matrix, se2_params  # noqa: E402
from station.lidar.odometry import icp_odometry, relative  # noqa: E402
from station.lidar.scans import FloatArray  # noqa: E402

Pose = tuple[float, float, float]


def _compose(a: Pose, b: Pose) -> Pose:
    return se2_params(se2_matrix(*a) @ se2_matrix(*b))


def _match(pts: FloatArray, target: Target, init: Pose) -> IcpResult:
    return icp(pts, target, init, method="point_to_line", max_dist=(1.0, 0.3), trim=0.9)


def consistency(path: Path, stride: int) -> dict[str, float]:
    scans = read_carmen(path).scans
    t = scan_times_ns(scans)
    ref: list[Pose] = [s.pose for s in scans if s.pose is not None]
    if len(ref) != len(scans):
        raise SystemExit(f"{path}: a scan without a corrected pose")
    lo = icp_odometry(scans, t, mode="scan_to_scan", robust=True)
    tr = lo.trajectory
    est = list(zip(tr.x, tr.y, tr.theta, strict=True))
    steps = [relative(est[k - 1], est[k]) for k in range(1, len(est))]
    vs_ref_t, vs_ref_r = [], []
    for k, s in enumerate(steps):
        d = relative(relative(ref[k], ref[k + 1]), s)
        if not lo.flagged[k]:
            vs_ref_t.append(math.hypot(d[0], d[1]))
            vs_ref_r.append(abs(math.degrees(d[2])))
    pts = [s.points() for s in scans]
    close_t, close_r = [], []
    for k in track(range(0, len(steps) - 1, stride), description=path.name, transient=True):
        if lo.flagged[k] or lo.flagged[k + 1] or len(pts[k]) < 20 or len(pts[k + 2]) < 20:
            continue
        via = _compose(steps[k], steps[k + 1])
        rm = robust_match(pts[k + 2], Reference(Target(pts[k]), pts[k]), via, _match)
        if not rm.ok or rm.ambiguous:
            continue
        d = relative(via, rm.pose)
        close_t.append(math.hypot(d[0], d[1]))
        close_r.append(abs(math.degrees(d[2])))
    own_t = float(np.median(close_t)) / math.sqrt(3)
    own_r = float(np.median(close_r)) / math.sqrt(3)
    med_t, med_r = float(np.median(vs_ref_t)), float(np.median(vs_ref_r))
    return {
        "triplets": len(close_t),
        "vs_ref_cm": 100 * med_t,
        "vs_ref_deg": med_r,
        "closure_cm": 100 * float(np.median(close_t)),
        "closure_deg": float(np.median(close_r)),
        "own_cm": 100 * own_t,
        "own_deg": own_r,
        "ref_cm": 100 * math.sqrt(max(med_t**2 - own_t**2, 0.0)),
        "ref_deg": math.sqrt(max(med_r**2 - own_r**2, 0.0)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--logs", default="", help="comma-separated log names (default: all)")
    ap.add_argument("--stride", type=int, default=1, help="every n-th triplet")
    args = ap.parse_args()
    wanted = [CARMEN / f"{n}-corrected.log.gz" for n in args.logs.split(",") if n]
    logs = wanted or sorted(CARMEN.glob("*.log.gz"))
    missing = [p for p in logs if not p.is_file()] or ([] if logs else [CARMEN])
    if missing:
        print(f"no log {missing[0]} (see {CARMEN / 'README.md'})")
        return 2
    table = Table(title="Front end: error against the reference vs its own (median, verified)")
    cols = ("log", "triplets", "vs reference", "k->k+2 closure", "own per match", "reference's")
    for c in cols:
        table.add_column(c, justify="right")
    console = Console(width=140)
    for p in logs:
        r = consistency(p, max(args.stride, 1))
        row = [p.name.split("-corrected")[0], str(r["triplets"])]
        for key in ("vs_ref", "closure", "own", "ref"):
            row.append(f"{r[key + '_cm']:.2f} cm / {r[key + '_deg']:.2f} deg")
        table.add_row(*row)
        console.print(" ".join(row))
    console.print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
