"""One entry point for both SLAM methods: front end, back end, one pose per scan.

The front end is ICP odometry with the robust matcher
(:mod:`station.lidar.frontend`); its guesses come from an odometry
trajectory when one is given (any registered method, sampled at the scans),
else constant velocity. ``graph`` optimises its keyframes with loop closures
(:mod:`station.slam.graph`); ``rbpf`` runs the particle filter on the front
end's steps as its odometry (:mod:`station.slam.rbpf`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from shared.errors import InputError
from shared.trajectory import Trajectory
from station.lidar.deskew import deskew_along
from station.lidar.icp import se2_matrix, se2_params
from station.lidar.odometry import icp_odometry, relative
from station.lidar.scans import FloatArray, Scan2D, poses_at

Pose = tuple[float, float, float]
METHODS = ("graph", "rbpf")
Progress = Callable[[int, int], None]
#: a progress callback every run reports to (the command's bar), when set
PROGRESS: Progress | None = None


@dataclass
class SlamResult:
    method: str
    trajectory: Trajectory  # one pose per scan, at the scan times
    scans: list[Scan2D]  # the scans as mapped (de-skewed along the result for a session)
    front: Trajectory  # the front end's poses
    flagged: int  # front-end matches whose fit check failed
    searched: int  # front-end matches that needed the search
    seconds: float
    closures: list[dict[str, object]] = field(default_factory=list)
    keyframes: list[int] = field(default_factory=list)
    key_poses: FloatArray | None = None  # graph: the optimised keyframe poses
    front_flags: list[bool] = field(default_factory=list)  # per match: its fit check failed
    neff: list[float] = field(default_factory=list)
    resamples: int = 0
    map_bytes: int = 0  # rbpf: the particles' map tiles, each shared tile counted once

    def summary(self) -> dict[str, object]:
        n = len(self.trajectory)
        acc = [c for c in self.closures if c["accepted"]]
        return {
            "method": self.method,
            "scans": n,
            "keyframes": len(self.keyframes),
            "front_end": {"flagged": self.flagged, "searched": self.searched},
            "loop_closures": {
                "accepted": len(acc),
                "rejected": len(self.closures) - len(acc),
                "list": self.closures,
            },
            "neff": self.neff,
            "resamples": self.resamples,
            "map_bytes": self.map_bytes,
            "seconds": self.seconds,
            "ms_per_scan": 1000 * self.seconds / max(n, 1),
            "scans_per_s": n / self.seconds if self.seconds > 0 else None,
        }


def front_end(
    scans: list[Scan2D], t_ns: np.ndarray, odometry: Trajectory | None
) -> tuple[Trajectory, list[bool], int]:
    """The robust ICP chain; guesses from ``odometry`` when given."""
    guess = None
    raw = np.array([s.t_ns for s in scans], dtype=np.int64)
    # the matcher asks for the odometry at the scans' own stamps: where they repeat (a
    # log with 10 s stamps) they cannot say which scan is meant, and the guess is dropped
    if odometry is not None and np.all(np.diff(raw) > 0):
        od = _held(odometry, np.asarray(t_ns, dtype=np.int64))
        at = {
            int(r): (float(x), float(y), float(th))
            for r, x, y, th in zip(raw, od.x, od.y, od.theta, strict=True)
        }

        def guess(t: int) -> Pose:
            return at[int(t)]

    # scan to scan: on the keyframed logs a local map smears a wrong match over the next
    # ten (measured on Orebro: 3 % of pairs off by > 20 cm scan to scan, 25 % to the map)
    lo = icp_odometry(scans, t_ns, odom=guess, mode="scan_to_scan", robust=True)
    return lo.trajectory, lo.flagged, lo.searched


def _held(traj: Trajectory, t_ns: np.ndarray) -> Trajectory:
    """``traj`` at ``t_ns``, held at its first and last pose outside its span."""
    p = poses_at(traj, t_ns)
    ok = np.flatnonzero(np.isfinite(p).all(axis=1))
    if len(ok) == 0:
        raise InputError("the odometry does not overlap the scans in time")
    idx = np.clip(np.searchsorted(ok, np.arange(len(p))), 0, len(ok) - 1)
    p = p[ok[idx]]
    return Trajectory(t_ns, p[:, 0], p[:, 1], p[:, 2])


def _per_scan(front: FloatArray, keys: list[int], opt: FloatArray) -> FloatArray:
    """Every scan's pose: its keyframe's optimised pose, then the front end's step from it."""
    out = np.empty_like(front)
    kf = 0
    for k in range(len(front)):
        while kf + 1 < len(keys) and keys[kf + 1] <= k:
            kf += 1
        m = se2_matrix(*opt[kf]) @ se2_matrix(*relative(tuple(front[keys[kf]]), tuple(front[k])))
        out[k] = se2_params(m)
    return out


def run_slam(
    scans: list[Scan2D],
    t_ns: np.ndarray,
    method: str = "graph",
    *,
    odometry: Trajectory | None = None,
    particles: int = 30,
    seed: int = 0,
    progress: Progress | None = None,
    front: tuple[Trajectory, list[bool], int] | None = None,
) -> SlamResult:
    """SLAM over ``scans``; ``front`` is a front end's result already computed (the bench)."""
    if method not in METHODS:
        raise InputError(f"unknown SLAM method {method!r} (one of {', '.join(METHODS)})")
    if len(scans) < 2:
        raise InputError(f"SLAM needs at least 2 scans, has {len(scans)}")
    t_ns = np.asarray(t_ns, dtype=np.int64)
    progress = progress or PROGRESS
    t0 = time.perf_counter()
    unchecked = method == "rbpf" and odometry is not None and front is None
    if unchecked and odometry is not None:
        # as GMapping in the paper: the filter's own scan matching on the odometry given,
        # no ICP front end in between (that is the LiDAR-only input, odometry none)
        front = (_held(odometry, t_ns), [False] * (len(scans) - 1), 0)
    front_traj, flagged, searched = front or front_end(scans, t_ns, odometry)
    front = None
    fp = np.column_stack((front_traj.x, front_traj.y, front_traj.theta))
    mapped = deskew_along(scans, front_traj)
    points = [s.points() for s in mapped]
    res = SlamResult(method, front_traj, mapped, front_traj, sum(flagged), searched, 0.0)
    res.front_flags = flagged
    if method == "graph":
        from station.slam.graph import graph_slam

        g = graph_slam(points, fp, flagged, progress=progress)
        poses = _per_scan(fp, g.keyframes, g.poses)
        res.keyframes = g.keyframes
        res.key_poses = g.poses
        res.closures = [
            {
                "i": g.keyframes[c.i],
                "j": g.keyframes[c.j],
                "share": round(c.share, 3),
                "ratio": round(c.ratio, 3),
                "accepted": c.accepted,
            }
            for c in g.closures
        ]
    else:
        from station.slam.rbpf import rbpf_slam

        r = rbpf_slam(
            mapped,
            fp,
            particles=particles,
            seed=seed,
            t_ns=t_ns,
            progress=progress,
            flagged=None if unchecked else flagged,
        )
        poses = r.poses
        res.neff = [round(v, 2) for v in r.neff]
        res.resamples = r.resamples
        res.map_bytes = r.map_bytes
        res.keyframes = r.updates
    res.trajectory = Trajectory(t_ns, poses[:, 0], poses[:, 1], np.unwrap(poses[:, 2]))
    res.scans = deskew_along(scans, res.trajectory)
    res.seconds = time.perf_counter() - t0
    return res
