"""Graph SLAM's loop closures judged against a log's corrected poses (prints, asserts nothing).

Per CARMEN log: the front end's wrong keyframe steps (off by more than 20 cm
or 3 deg against the corrected poses; how many of them it flagged), the
closures the graph accepted that are true and false (a closure is true when
its measured pose lies within 30 cm and 3 deg of the corrected relative
pose), the true closures that fitted both ways and were still refused, and
the graph's ATE. Then every false accepted closure with its error: the
figures that tell whether a log fails on its closures or on its edges.

    python bench/closures.py [--logs aces,orebro] [--cache DIR]

``--cache`` keeps each log's front end there between runs (same files as
bench/slam.py's children write).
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
from rich.table import Table  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))
CARMEN = REPO.parent / "shared" / "data" / "carmen"
TRUE_M, TRUE_DEG = 0.3, 3.0  # a closure this close to the corrected relative pose is true
WRONG_M, WRONG_DEG = 0.2, 3.0  # a front-end keyframe step this far off is wrong

from shared.trajectory import Trajectory  # noqa: E402
from station.evaluation import align_se2  # noqa: E402
from station.lidar.deskew import deskew_along  # noqa: E402
from station.lidar.odometry import relative  # noqa: E402
from station.slam.graph import graph_slam  # noqa: E402

Pose = tuple[float, float, float]


def _pose(a: np.ndarray) -> Pose:
    return (float(a[0]), float(a[1]), float(a[2]))


def _off(a: Pose, b: Pose) -> tuple[float, float]:
    d = relative(a, b)
    return math.hypot(d[0], d[1]), abs(math.degrees(d[2]))


def audit(log: Path, cache: Path | None) -> tuple[dict[str, object], list[str]]:
    from slam import _front, _load  # bench/slam.py: the same scans, reference and front end

    scans, t, ref = _load(log)
    fe, _ = _front(scans, t, None if cache is None else cache / f"{log.name}.{len(scans)}.npz")
    tr, flagged, _ = fe
    fp = np.column_stack((tr.x, tr.y, tr.theta))
    g = graph_slam([s.points() for s in deskew_along(scans, tr)], fp, flagged)
    keys = g.keyframes
    r = [_pose(ref[k]) for k in keys]
    f = [_pose(fp[k]) for k in keys]
    wrong = flagged_wrong = 0
    for n in range(1, len(keys)):
        m, deg = _off(relative(r[n - 1], r[n]), relative(f[n - 1], f[n]))
        if m > WRONG_M or deg > WRONG_DEG:
            wrong += 1
            flagged_wrong += any(flagged[keys[n - 1] : keys[n]])
    good = bad = refused = 0
    lines = []
    for c in g.closures:
        m, deg = _off(c.measured, relative(r[c.i], r[c.j]))
        true = m <= TRUE_M and deg <= TRUE_DEG
        if c.accepted:
            good += true
            bad += not true
            if not true:
                lines.append(f"  false {c.i}-{c.j}: {m:.2f} m {deg:.1f} deg off, fit {c.ratio:.2f}")
        elif true and c.back != 1.0:  # back is measured only on a match that fitted
            refused += 1
    k = np.array(keys)
    gt = Trajectory(t[k], ref[k, 0], ref[k, 1], np.unwrap(ref[k, 2]))
    est = Trajectory(t[k], g.poses[:, 0], g.poses[:, 1], np.unwrap(g.poses[:, 2]))
    al = align_se2(gt, est).apply(est)
    row: dict[str, object] = {
        "log": log.name.split("-corrected")[0],
        "keyframes": len(keys),
        "wrong": f"{wrong} ({flagged_wrong})",
        "closures": f"{good} / {bad}",
        "refused": refused,
        "ate": float(np.sqrt(np.mean((al.x - gt.x) ** 2 + (al.y - gt.y) ** 2))),
    }
    return row, lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--logs", default="", help="comma-separated log names (default: all)")
    ap.add_argument("--cache", type=Path, help="keep the front ends here between runs")
    args = ap.parse_args()
    names = [n for n in args.logs.split(",") if n]
    logs = sorted(
        p for p in CARMEN.glob("*.log.gz") if not names or p.name.split("-corrected")[0] in names
    )
    if not logs:
        print(f"no logs in {CARMEN} (see its README)")
        return 1
    if args.cache is not None:
        args.cache.mkdir(parents=True, exist_ok=True)
    console = Console(width=120)
    table = Table(title="graph closures against the corrected poses (keyframes)")
    for c in ("log", "keyframes", "wrong steps (flagged)", "accepted true / false", "refused true"):
        table.add_column(c, justify="right")
    table.add_column("ATE m (keyframes)", justify="right")
    for log in logs:
        with console.status(f"{log.name} ..."):
            row, lines = audit(log, args.cache)
        console.print(f"{row['log']}: accepted true / false {row['closures']}")
        for line in lines:
            console.print(line)
        table.add_row(
            *(str(row[c]) for c in ("log", "keyframes", "wrong", "closures", "refused")),
            f"{row['ate']:.3f}",
        )
    console.print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
