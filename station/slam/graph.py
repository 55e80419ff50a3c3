"""Graph SLAM: a pose graph over the front end's keyframes, loop closures, GTSAM.

Nodes are keyframes: a scan where the robot has moved ``key_m`` or turned
``key_deg`` since the last one (a keyframed public log keeps every scan).
Odometry edges are the front end's relative poses between consecutive
keyframes, with a covariance that grows with the step and is inflated where
the front end flagged a match it could not verify (its fit check failed).

Loop closures: each new keyframe is matched against a submap (the points of
an older keyframe and its neighbours, placed with their current estimates)
whose keyframe lies within ``search_m`` of the new one's estimate, from the
estimated relative pose, by the front end's robust matcher (guess, zero,
several headings, a correlative search over a window). A closure is kept only
when the fit check passes with a stricter ratio (``LOOP_RATIO``). Closures
enter with a Cauchy kernel: one that disagrees with the rest costs little.
After the last keyframe the graph is optimised in batch (Levenberg-Marquardt),
every closure whose residual is still large (``REJECT_M``, ``REJECT_DEG``)
is rejected and the graph optimised again without it, so a false closure
that passed the fit check (a repeated corridor) cannot bend the map.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np

from station.lidar.frontend import Reference, robust_match
from station.lidar.icp import IcpResult, Target, icp, se2_matrix, se2_params, transform
from station.lidar.odometry import relative, voxel_means
from station.lidar.scans import FloatArray

Pose = tuple[float, float, float]

LOOP_RATIO = 0.85  # a closure's fit ratio must reach this (the front end's is 0.8)
LOOP_SHARE = 0.5  # ... and this share of its points must lie on the submap's walls
REJECT_M = 0.3  # a closure still off by this much after optimisation is rejected
REJECT_DEG = 5.0
CAUCHY_K = 1.0  # the kernel's scale, in standard deviations


@dataclass
class LoopClosure:
    i: int  # older keyframe
    j: int  # newer keyframe
    measured: Pose  # j in i's frame
    share: float
    ratio: float
    accepted: bool = True
    planted: bool = False  # put in by a caller (a test), not found by matching


@dataclass
class GraphResult:
    keyframes: list[int]  # scan index of each keyframe
    poses: FloatArray  # optimised keyframe poses (n x 3)
    closures: list[LoopClosure] = field(default_factory=list)
    candidates: int = 0  # loop-closure matches tried


def select_keyframes(poses: FloatArray, key_m: float, key_deg: float) -> list[int]:
    """Scan indices where the front end's pose has moved enough since the last keyframe."""
    keys = [0]
    for k in range(1, len(poses)):
        d = relative(tuple(poses[keys[-1]]), tuple(poses[k]))
        if math.hypot(d[0], d[1]) >= key_m or abs(d[2]) >= math.radians(key_deg):
            keys.append(k)
    if keys[-1] != len(poses) - 1:
        keys.append(len(poses) - 1)
    return keys


def _noise(step: Pose, inflate: float) -> gtsam.noiseModel.Base:
    dist = math.hypot(step[0], step[1])
    sxy = (0.02 + 0.05 * dist) * inflate
    sth = (math.radians(0.5) + 0.02 * abs(step[2])) * inflate
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sxy, sxy, sth]))


def _loop_noise() -> gtsam.noiseModel.Base:
    base = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, math.radians(1.0)]))
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(CAUCHY_K), base)


class PoseGraph:
    """Keyframe poses, odometry edges and loop closures; optimised with GTSAM."""

    def __init__(self, first: Pose = (0.0, 0.0, 0.0)) -> None:
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        prior = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-4]))
        self.graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*first), prior))
        self.values.insert(0, gtsam.Pose2(*first))
        self.n = 1
        self.loops: list[tuple[LoopClosure, int]] = []  # closure, its factor's index
        # the estimates as an array, kept in step: the closure search reads them at every
        # keyframe, and reading n poses out of GTSAM each time is O(n^2) over a log
        self._est = np.zeros((64, 3))
        self._est[0] = first

    def add_odometry(self, step: Pose, inflate: float = 1.0) -> None:
        k = self.n
        self.graph.add(
            gtsam.BetweenFactorPose2(k - 1, k, gtsam.Pose2(*step), _noise(step, inflate))
        )
        new = self.values.atPose2(k - 1).compose(gtsam.Pose2(*step))
        self.values.insert(k, new)
        if k == len(self._est):
            self._est = np.vstack((self._est, np.zeros_like(self._est)))
        self._est[k] = (new.x(), new.y(), new.theta())
        self.n += 1

    def add_loop(self, c: LoopClosure) -> None:
        self.loops.append((c, int(self.graph.size())))
        self.graph.add(gtsam.BetweenFactorPose2(c.i, c.j, gtsam.Pose2(*c.measured), _loop_noise()))

    def optimise(self, iterations: int = 50) -> None:
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(iterations)
        self.values = gtsam.LevenbergMarquardtOptimizer(self.graph, self.values, params).optimize()
        self._est[: self.n] = [self.pose(k) for k in range(self.n)]

    def pose(self, k: int) -> Pose:
        p = self.values.atPose2(k)
        return (p.x(), p.y(), p.theta())

    def poses(self) -> FloatArray:
        """The current estimates (a view: valid until the next change)."""
        return self._est[: self.n]

    def reject_outliers(self) -> int:
        """Drop accepted closures the optimum still disagrees with; how many were dropped."""
        dropped = 0
        for c, idx in self.loops:
            if not c.accepted:
                continue
            d = relative(c.measured, relative(self.pose(c.i), self.pose(c.j)))
            if math.hypot(d[0], d[1]) > REJECT_M or abs(math.degrees(d[2])) > REJECT_DEG:
                c.accepted = False
                self.graph.remove(idx)
                dropped += 1
        return dropped


@dataclass(frozen=True)
class GraphParams:
    key_m: float = 0.3
    key_deg: float = 15.0
    search_m: float = 4.0  # loop candidates' keyframes lie this close to the estimate
    min_gap: int = 20  # ... and at least this many keyframes back
    submap: int = 5  # keyframes either side of the candidate in its submap
    every: int = 1  # try loop closures at every n-th keyframe
    cooldown: int = 5  # keyframes after an accepted closure before the next try
    retry: int = 2  # keyframes after a failed try before the next (each try costs a search)


def graph_slam(
    points: list[FloatArray],
    front: FloatArray,
    flagged: list[bool],
    params: GraphParams = GraphParams(),
    *,
    planted: list[LoopClosure] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> GraphResult:
    """Optimise the front end's poses ``front`` (one per scan) with loop closures.

    ``points`` are the scans' points in their sensor frames; ``flagged[k]``
    says the front end could not verify scan k's match (k >= 1). ``planted``
    closures (keyframe indices) are added as found ones would be: a test's
    false closure.
    """
    keys = select_keyframes(front, params.key_m, params.key_deg)
    g = PoseGraph(tuple(front[0]))
    closures: list[LoopClosure] = []
    candidates = 0
    last_loop = last_try = -(10**9)
    bad = np.concatenate(([False], np.asarray(flagged, dtype=bool)))
    for n in range(1, len(keys)):
        a, b = keys[n - 1], keys[n]
        step = relative(tuple(front[a]), tuple(front[b]))
        g.add_odometry(step, inflate=10.0 if bad[a + 1 : b + 1].any() else 1.0)
        ready = n - last_loop >= params.cooldown and n - last_try >= params.retry
        if n % params.every == 0 and ready:
            found = _find_loop(g, n, keys, points, params)
            if found is not None:
                candidates += 1
                closures.append(found)
                last_try = n
            if found is not None and found.accepted:
                g.add_loop(found)
                g.optimise(10)
                last_loop = n
        if progress is not None:
            progress(b, len(front))
    for c in planted or []:
        closures.append(c)
        g.add_loop(c)
    g.optimise()
    if g.reject_outliers():
        g.optimise()
    return GraphResult(keys, g.poses().copy(), closures, candidates)


def _find_loop(
    g: PoseGraph, n: int, keys: list[int], points: list[FloatArray], p: GraphParams
) -> LoopClosure | None:
    """The best-fitting closure of keyframe n onto an older submap near its estimate."""
    if n <= p.min_gap:
        return None
    est = g.poses()
    here = est[n]
    old = est[: n - p.min_gap + 1]
    d = np.hypot(old[:, 0] - here[0], old[:, 1] - here[1])
    near = np.flatnonzero(d <= p.search_m)
    if len(near) == 0:
        return None
    i = int(near[np.argmin(d[near])])
    src = points[keys[n]]
    if len(src) < 20:
        return None
    lo, hi = max(0, i - p.submap), min(n - p.min_gap, i + p.submap)
    inv = np.linalg.inv(se2_matrix(*est[i]))
    parts = []
    for m in range(lo, hi + 1):
        rel = se2_params(inv @ se2_matrix(*est[m]))
        parts.append(transform(points[keys[m]], *rel))
    submap = voxel_means(np.vstack(parts), 0.03)
    if len(submap) < 20:
        return None
    ref = Reference(Target(submap), points[keys[i]])
    guess = relative(tuple(est[i]), tuple(here))

    def match(pts: FloatArray, tgt: Target, init: Pose) -> IcpResult:
        return icp(pts, tgt, init, method="point_to_line", max_dist=(1.0, 0.3), trim=0.9)

    rm = robust_match(src, ref, guess, match)
    ok = rm.fit.ratio >= LOOP_RATIO and rm.fit.share >= LOOP_SHARE and rm.ok
    return LoopClosure(i, n, rm.pose, rm.fit.share, rm.fit.ratio, accepted=ok)
