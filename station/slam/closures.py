"""Loop closures: where to look, how to match, when to believe a match.

Where: an old keyframe is a candidate when it lies within a radius of the
new keyframe's estimate that grows with the path driven since the last
accepted closure (the drift accumulated since the map was last pinned) and
with the path between the two, capped; several candidates, nearest first,
spaced apart so that together they cover the window.

How: the new keyframe and the few before it, fused (a local submap in its
frame), are matched onto an older submap (a candidate keyframe and its
neighbours, in the candidate's frame) by ICP from the estimated relative
pose; when that fails the fit check, by the front end's correlative search
(:meth:`station.lidar.frontend.Reference.grid`: every heading, translations
within its window round the candidate) whose best poses ICP refines.

When: a match must pass the fit check with a stricter ratio than the front
end's, on both sides (the local submap on the old one, and the old one on
the local submap), and then agree with the graph: either with the current
estimate (the graph already knows this place) or with another closure found
shortly before (pairwise consistency, as Olson's: two wrong closures rarely
agree on the same correction, two right ones always do). A match that
moves the graph must also fit with both sides widened to ten keyframes
(:func:`wide_ratio`): a look-alike place fits over three keyframes, the path
that led into it does not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from station.lidar.frontend import Fit, Reference
from station.lidar.icp import IcpResult, Target, icp, se2_matrix, se2_params, transform
from station.lidar.odometry import relative, voxel_means
from station.lidar.scans import FloatArray

Pose = tuple[float, float, float]

LOOP_RATIO = 0.85  # a closure's fit ratio must reach this (the front end's is 0.8)
LOOP_SHARE = 0.3  # ... and this share of its points must lie on the submap's walls
LOOP_OVERLAP = 0.3  # ... of the share the old submap could have seen
BACK_RATIO = 0.6  # the old submap on the local one (it reaches beyond what the new scans saw)
STRONG = (0.9, 0.6, 0.9)  # ratio, share and reverse ratio of a closure believed on its own
AGREE_M = 0.3  # a closure this close to the estimate agrees with the graph
AGREE_DEG = 3.0
PAIR_M = 0.3  # two closures agree when their loop is this small, plus PAIR_PER_M per metre
PAIR_DEG = 3.0
PAIR_PER_M = 0.02
#: ... and its heading within PAIR_DEG plus this per metre of the loop's span. It was 0.01 rad
#: (0.57 deg) per metre, 76 deg at Belgioioso's 128 m span, where a false closure paired with a
#: true one whose loop was 34.5 deg off (1.02 m -> 0.277 m with 0.05); the true pairs measured
#: on Acapulco, ACES and Belgioioso are within 3.3 deg at spans of 1-131 m
PAIR_DEG_PER_M = 0.05
#: a closure believed on its own (STRONG) moves the graph at most this far (m), or this share
#: of the path between its ends: a flagged step's heading sigma lets the drift window reach
#: tens of metres, and on Infinite Corridor two lone look-alikes moved it 13 m (17-33 m of
#: path); true lone ones moved it 1.8-17 m over 3.6-740 m (Belgioioso, Orebro, the corridor)
LONE_M = 3.0
LONE_PER_M = 0.2
SEARCH_VOXEL = 0.1  # m: the local submap's cell for the correlative search


@dataclass
class LoopClosure:
    i: int  # older keyframe
    j: int  # newer keyframe
    measured: Pose  # j in i's frame
    share: float
    ratio: float
    accepted: bool = True
    planted: bool = False  # put in by a caller (a test), not found by matching
    back: float = 1.0  # the reverse fit ratio (old submap on the local one)


@dataclass(frozen=True)
class ClosureParams:
    search_m: float = 3.0  # the window's radius right after a closure
    sigmas: float = 3.0  # ... growing by this many drift sigmas (see drift_sigmas)
    max_search_m: float = 20.0
    min_gap: int = 20  # candidates lie at least this many keyframes back
    submap: int = 5  # keyframes either side of the candidate in its submap
    local: int = 2  # keyframes before the new one fused into its local submap
    candidates: int = 5  # old submaps tried per keyframe
    spacing: float = 4.0  # m between the candidates' estimates
    pending: int = 30  # keyframes a closure waits for another to agree with it
    wide: int = 10  # keyframes either side for a closure's wide check (see wide_ratio)


def path_lengths(est: FloatArray) -> FloatArray:
    """The distance driven up to each keyframe along the estimates."""
    steps = np.hypot(*np.diff(est[:, :2], axis=0).T) if len(est) > 1 else np.zeros(0)
    return np.concatenate(([0.0], np.cumsum(steps)))


def drift_sigmas(est: FloatArray, var: FloatArray, n: int, anchor: int) -> FloatArray:
    """Per older keyframe m, sigmas of keyframe n's pose relative to it: (m, rad).

    The odometry edges' variances summed along the chain from m (or from the
    last closure, when later: the graph is pinned there) to n, each edge's heading
    variance also times its squared lever (its distance to n): how far n may have
    drifted from where the graph puts it.
    """
    lever2 = np.sum((est[: n + 1, :2] - est[n, :2]) ** 2, axis=1)
    per_edge = np.column_stack((var[: n + 1, 0] + var[: n + 1, 1] * lever2, var[: n + 1, 1]))
    per_edge[0] = 0.0
    after = np.cumsum(per_edge[::-1], axis=0)[::-1]  # after[k]: edges k .. n (k - 1 to n)
    start = np.maximum(np.arange(n + 1), max(anchor, 0)) + 1
    tail = np.where((start <= n)[:, None], after[np.minimum(start, n)], 0.0)
    return np.asarray(np.sqrt(tail))


def candidates(est: FloatArray, sig: FloatArray, n: int, p: ClosureParams) -> list[int]:
    """Older keyframes whose estimate lies within the drift window of keyframe n's."""
    last = n - p.min_gap
    if last < 0:
        return []
    old = est[: last + 1]
    d = np.hypot(old[:, 0] - est[n, 0], old[:, 1] - est[n, 1])
    radius = np.minimum(p.search_m + p.sigmas * sig[: last + 1, 0], p.max_search_m)
    near = np.flatnonzero(d <= radius)
    picked: list[int] = []
    for m in near[np.argsort(d[near])]:
        if all(math.dist(old[m, :2], old[k, :2]) >= p.spacing for k in picked):
            picked.append(int(m))
            if len(picked) == p.candidates:
                break
    return picked


def submap(
    points: list[FloatArray], keys: list[int], est: FloatArray, centre: int, lo: int, hi: int
) -> FloatArray:
    """Keyframes lo..hi fused in keyframe ``centre``'s frame (3 cm cells)."""
    inv = np.linalg.inv(se2_matrix(*est[centre]))
    parts = [
        transform(points[keys[m]], *se2_params(inv @ se2_matrix(*est[m])))
        for m in range(lo, hi + 1)
    ]
    return voxel_means(np.vstack(parts), 0.03)


def _icp(src: FloatArray, tgt: Target, init: Pose) -> IcpResult:
    return icp(src, tgt, init, method="point_to_line", max_dist=(1.0, 0.3), trim=0.9)


def _passes(f: Fit) -> bool:
    return f.overlap >= LOOP_OVERLAP and f.ratio >= LOOP_RATIO and f.share >= LOOP_SHARE


def match(
    points: list[FloatArray],
    keys: list[int],
    est: FloatArray,
    n: int,
    m: int,
    p: ClosureParams,
    *,
    search: bool,
) -> LoopClosure | None:
    """Keyframe n's local submap matched onto candidate m's submap; None if too few points.

    ``search``: run the correlative search when ICP from the estimate fails.
    """
    local = submap(points, keys, est, n, max(0, n - p.local), n)
    old = submap(points, keys, est, m, max(0, m - p.submap), min(n - p.min_gap, m + p.submap))
    if len(local) < 20 or len(old) < 20:
        return None
    ref = Reference(Target(old), old)
    guess = relative(tuple(est[m]), tuple(est[n]))
    tried: list[tuple[IcpResult, Fit]] = []

    def run(init: Pose) -> bool:
        r = _icp(local, ref.target, init)
        tried.append((r, ref.fit(transform(local, r.x, r.y, r.theta))))
        return _passes(tried[-1][1])

    if not run(guess) and search:
        # the window round the candidate: its grid covers SEARCH_M (frontend) about the
        # start, so start between the estimate and the candidate itself
        g = math.hypot(guess[0], guess[1])
        s = min(1.0, 1.5 / g) if g > 0 else 0.0
        start = (guess[0] * s, guess[1] * s, guess[2])
        for init in ref.grid.best(voxel_means(local, SEARCH_VOXEL), start, keep=4):
            if run(init):
                break
    r, f = max(tried, key=lambda t: t[1].share)
    c = LoopClosure(m, n, (r.x, r.y, r.theta), f.share, f.ratio, accepted=False)
    if _passes(f):
        # the other side: the old submap moved into n's frame, on the local submap
        back = Reference(Target(local), local)
        inv = se2_params(np.asarray(np.linalg.inv(se2_matrix(*c.measured)), dtype=np.float64))
        c.back = back.fit(transform(old, *inv)).ratio
        c.accepted = c.back >= BACK_RATIO
    return c


def wide_ratio(
    points: list[FloatArray], keys: list[int], est: FloatArray, c: LoopClosure, p: ClosureParams
) -> float:
    """The fit ratio of closure c with both sides widened to ``p.wide`` keyframes.

    A place that repeats (a four-way junction, a row of pillars) fits a wrong
    closure over the three keyframes matched; the path that led there,
    put where the closure says, lands across the old map's walls.
    """
    local = submap(points, keys, est, c.j, max(0, c.j - p.wide), c.j)
    hi = min(c.j - p.min_gap, c.i + p.wide)
    old = submap(points, keys, est, c.i, max(0, c.i - p.wide), hi)
    if len(local) < 20 or len(old) < 20:
        return 0.0
    return Reference(Target(old), old).fit(transform(local, *c.measured)).ratio


def _strong(c: LoopClosure) -> bool:
    return c.ratio >= STRONG[0] and c.share >= STRONG[1] and c.back >= STRONG[2]


class Verifier:
    """Closures that passed the fit check wait here until the graph or another agrees."""

    def __init__(self, p: ClosureParams) -> None:
        self.p = p
        self.waiting: list[LoopClosure] = []

    def offer(
        self, c: LoopClosure, est: FloatArray, cum: FloatArray, sig: FloatArray
    ) -> list[LoopClosure]:
        """The closures to add now (c, and the waiting one it agrees with), or none.

        A closure that moves n further than the drift allows (``sig``) is refused
        outright: in a corridor of repeated pillars a wrong one fits as well as a
        right one, and only the odometry knows better.
        """
        self.waiting = [w for w in self.waiting if c.j - w.j <= self.p.pending]
        d = relative(c.measured, relative(tuple(est[c.i]), tuple(est[c.j])))
        turn = abs(d[2]) > math.radians(AGREE_DEG) + self.p.sigmas * sig[c.i, 1]
        if math.hypot(d[0], d[1]) > self.p.search_m + self.p.sigmas * sig[c.i, 0] or turn:
            return []
        lone = max(LONE_M, LONE_PER_M * abs(cum[c.j] - cum[c.i]))
        if self.fits_graph(c, est) or (_strong(c) and math.hypot(d[0], d[1]) <= lone):
            return [c]
        for w in reversed(self.waiting):
            # two closures onto overlapping old submaps are one view of one place: a
            # look-alike fits both (Belgioioso: two 1.1 m off, three keyframes apart)
            if abs(w.i - c.i) > 2 * self.p.submap and self._agree(w, c, est, cum):
                self.waiting.remove(w)
                return [w, c]
        self.waiting.append(c)
        return []

    def recheck(self, est: FloatArray) -> list[LoopClosure]:
        """Waiting closures the graph agrees with now (after another closure moved it)."""
        now = [w for w in self.waiting if self.fits_graph(w, est)]
        self.waiting = [w for w in self.waiting if w not in now]
        return now

    @staticmethod
    def fits_graph(c: LoopClosure, est: FloatArray) -> bool:
        d = relative(c.measured, relative(tuple(est[c.i]), tuple(est[c.j])))
        return math.hypot(d[0], d[1]) <= AGREE_M and abs(math.degrees(d[2])) <= AGREE_DEG

    @staticmethod
    def _agree(a: LoopClosure, b: LoopClosure, est: FloatArray, cum: FloatArray) -> bool:
        """a's and b's closures and the estimates between their ends make a small loop."""
        ii = relative(tuple(est[a.i]), tuple(est[b.i]))
        jj = relative(tuple(est[a.j]), tuple(est[b.j]))
        loop = (
            np.linalg.inv(se2_matrix(*ii))
            @ se2_matrix(*a.measured)
            @ se2_matrix(*jj)
            @ np.linalg.inv(se2_matrix(*b.measured))
        )
        x, y, th = se2_params(loop)
        span = abs(cum[b.j] - cum[a.j]) + abs(cum[b.i] - cum[a.i])
        near = math.hypot(x, y) <= PAIR_M + PAIR_PER_M * span
        return near and abs(math.degrees(th)) <= PAIR_DEG + PAIR_DEG_PER_M * span
