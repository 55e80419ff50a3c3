"""Graph SLAM: a pose graph over the front end's keyframes, loop closures, GTSAM.

Nodes are keyframes: a scan where the robot has moved ``key_m`` or turned
``key_deg`` since the last one (a keyframed public log keeps every scan).
Odometry edges are the front end's relative poses between consecutive
keyframes, with a covariance that grows with the step, is inflated where the
front end flagged a match it could not verify, and is stretched along the
match's weak direction (:mod:`station.slam.edges`), under a Huber kernel. A
step spanning several scans is re-matched keyframe to keyframe: a chain of
short matches falls short (:func:`station.slam.edges.refine`).

Loop closures (:mod:`station.slam.closures`): at each keyframe, older
submaps within the drift accumulated since the last closure are matched by
the new keyframe's local submap; a match that fits on both sides, asks for a
correction within the drift, and agrees with the graph or with another
closure is added. Verified closures enter as plain least squares, so they can
pull metres of drift in. After the last keyframe every closure gets a Cauchy
kernel, the graph is optimised in batch (Levenberg-Marquardt), every closure
whose residual is still large (``REJECT_M``, ``REJECT_DEG``) is rejected and
the graph optimised again without it, so a false closure that passed (a
repeated corridor) cannot bend the map.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np

from station.lidar.icp import Target
from station.lidar.odometry import relative
from station.lidar.scans import FloatArray
from station.slam.closures import (
    ClosureParams,
    LoopClosure,
    Verifier,
    candidates,
    drift_sigmas,
    match,
    path_lengths,
    wide_ratio,
)
from station.slam.edges import information, odometry_covariance, odometry_noise, refine

Pose = tuple[float, float, float]

REJECT_M = 0.3  # a closure still off by this much after optimisation is rejected
REJECT_DEG = 5.0
#: a closure that moves the graph must fit this well with both sides widened (wide_ratio).
#: Measured on ACES, CSAIL and Orebro: false closures 0.41-0.66 (11 of 14), true ones
#: 0.68-0.93 (2 of 16 below); the simulated floor's all 0.88 or more
WIDE_RATIO = 0.7
CAUCHY_K = 1.0  # the kernel's scale, in standard deviations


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


def _loop_noise(robust: bool) -> gtsam.noiseModel.Base:
    base = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, math.radians(1.0)]))
    if not robust:
        return base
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
        self._var = np.zeros((64, 2))  # each odometry edge's variance: xy (trace), heading

    def add_odometry(
        self, step: Pose, inflate: float = 1.0, info: FloatArray | None = None
    ) -> None:
        k = self.n
        cov = odometry_covariance(step, inflate, info)
        self.graph.add(gtsam.BetweenFactorPose2(k - 1, k, gtsam.Pose2(*step), odometry_noise(cov)))
        if k == len(self._var):
            self._var = np.vstack((self._var, np.zeros_like(self._var)))
        self._var[k] = (cov[0, 0] + cov[1, 1], cov[2, 2])
        new = self.values.atPose2(k - 1).compose(gtsam.Pose2(*step))
        self.values.insert(k, new)
        if k == len(self._est):
            self._est = np.vstack((self._est, np.zeros_like(self._est)))
        self._est[k] = (new.x(), new.y(), new.theta())
        self.n += 1

    def add_loop(self, c: LoopClosure) -> None:
        """A closure's factor: plain least squares while the graph is built (a verified
        closure must be able to pull metres of drift in; a kernel would ignore it); the
        final pass (:meth:`robust_pass`) puts it under the kernel."""
        self.loops.append((c, int(self.graph.size())))
        self.graph.add(self._loop_factor(c, False))

    @staticmethod
    def _loop_factor(c: LoopClosure, robust: bool) -> gtsam.BetweenFactorPose2:
        return gtsam.BetweenFactorPose2(c.i, c.j, gtsam.Pose2(*c.measured), _loop_noise(robust))

    def robust_pass(self) -> None:
        """Optimise with every closure under the kernel, then without those still off."""
        for c, idx in self.loops:
            if c.accepted:
                self.graph.replace(idx, self._loop_factor(c, True))
        self.optimise()
        if self.reject_outliers():
            self.optimise()

    def optimise(self, iterations: int = 50) -> None:
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(iterations)
        self.values = gtsam.LevenbergMarquardtOptimizer(self.graph, self.values, params).optimize()
        self._est[: self.n] = [self.pose(k) for k in range(self.n)]

    def pose(self, k: int) -> Pose:
        p = self.values.atPose2(k)
        return (p.x(), p.y(), p.theta())

    def variances(self) -> FloatArray:
        """Per keyframe k, its odometry edge's (k - 1 to k) xy and heading variance."""
        return self._var[: self.n]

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
    loops: ClosureParams = field(default_factory=ClosureParams)
    weak: bool = True  # odometry edges stretched along their match's weak direction
    refine: bool = True  # keyframe steps re-matched keyframe to keyframe (edges.refine)
    cooldown: int = 3  # keyframes after an accepted closure before the next try
    retry: int = 2  # keyframes after a correlative search before the next (each costs)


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
    lp = params.loops
    g = PoseGraph(tuple(front[0]))
    closures: list[LoopClosure] = []
    verifier = Verifier(lp)
    tried = 0
    anchor = 0  # the newer end of the last accepted closure: the drift window starts there
    last_loop = last_search = -(10**9)
    searches = 0
    bad = np.concatenate(([False], np.asarray(flagged, dtype=bool)))
    for n in range(1, len(keys)):
        a, b = keys[n - 1], keys[n]
        step = relative(tuple(front[a]), tuple(front[b]))
        flag = bool(bad[a + 1 : b + 1].any())
        info = None
        if len(points[a]) >= 10 and len(points[b]) >= 10:
            t = Target(points[a])
            # a keyframe one scan on is the front end's own match (a keyframed log's):
            # re-matching it only swaps one answer for another (Edmonton 0.15 -> 0.25 m)
            if params.refine and not flag and b - a > 1:
                step = refine(points[b], t, step)
            info = information(points[b], t, step) if params.weak else None
        g.add_odometry(step, 10.0 if flag else 1.0, info)
        if n - last_loop >= params.cooldown:
            est = g.poses()
            cum = path_lengths(est)
            sig = drift_sigmas(est, g.variances(), n, anchor)
            search = n - last_search >= params.retry
            found = candidates(est, sig, n, lp)
            for k, m in enumerate(found):
                # ICP from the estimate on every candidate, the costly correlative search on
                # one of them, in turn
                turn = search and k == searches % len(found)
                c = match(points, keys, est, n, m, lp, search=turn)
                if c is None:
                    continue
                tried += 1
                closures.append(c)
                if c.accepted:  # it fits both ways: the graph or another closure must agree
                    c.accepted = False
                    # a closure that moves the graph must also fit widened (wide_ratio)
                    wide = (
                        1.0 if Verifier.fits_graph(c, est) else wide_ratio(points, keys, est, c, lp)
                    )
                    now = verifier.offer(c, est, cum, sig) if wide >= WIDE_RATIO else []
                    for v in now:
                        v.accepted = True
                        g.add_loop(v)
                    while now:  # the graph moved: closures that waited may agree now
                        g.optimise(10)
                        last_loop, anchor = n, n
                        now = verifier.recheck(g.poses())
                        for v in now:
                            v.accepted = True
                            g.add_loop(v)
                    break
            else:
                if search and found:
                    last_search, searches = n, searches + 1
        if progress is not None:
            progress(b, len(front))
    for c in planted or []:
        closures.append(c)
        g.add_loop(c)
    g.robust_pass()
    return GraphResult(keys, g.poses().copy(), closures, tried)
