"""ICP scan matching: point-to-point (seed 001, eq. 6) and point-to-line, with fitness figures.

A match finds the rigid motion ``T = (x, y, theta)`` that maps the *source*
points onto the *target* points (``target ~ R source + t``). For scan-to-scan
odometry the source is the new scan and the target the previous one, so
``T`` is the new scan's pose in the previous scan's frame.

Each iteration pairs every source point with its nearest target point
(``scipy.spatial.cKDTree``: a tree build is ~0.1 ms for a 360-beam scan,
far cheaper than a hand-written search), rejects pairs farther than
``max_dist`` and then keeps only the ``trim`` share of the closest remaining
pairs (trimmed ICP: a moved chair or a newly seen doorway should not pull
the solution), and solves for the motion:

- point-to-point: the closed-form SVD (Kabsch) solution of eq. 6 with
  ``w_ij = 1`` for the chosen pairs and 0 otherwise;
- point-to-line: one Gauss-Newton step on the distance of each point to its
  pair's local line (the target's normal from a PCA of its neighbours).
  Walls are lines, so this does not suffer point-to-point's bias from two
  scans never sampling a wall at the same places.

``max_dist`` may be a sequence of decreasing gates: a wide gate first pulls
a poor initial guess in (iterated until a step is under 1 mm / 1 mrad), a
narrow one then stops far-off pairs from biasing the final answer (iterated
to ``tol``). The default ``tol`` of 0.1 mm / 0.1 mrad is a tenth of the
simulated scans' matching error: near convergence the nearest-neighbour
pairs keep switching and steps of ~0.1 mm go on for many iterations that
change nothing (measured: 16 iterations at 1e-7, 9.5 at 1e-4, same error).

Every result carries a fitness (inlier RMSE, inlier share) and a degeneracy
figure: the smallest over the largest eigenvalue of the point-to-line
information matrix ``J^T J`` (rotation scaled by the scan's radius). In a
long featureless corridor every normal points across it, the along-corridor
direction has no information, the ratio goes to ~0 and ``degenerate`` is
set: such a match must be reported, not trusted.

Accuracy on the real ACES log (consecutive scans ~1 m and ~10 deg apart,
against the corrected poses; ``tests/test_lidar.py``): 3.0 cm / 0.27 deg
median, 10.9 cm / 0.96 deg p95. Alternatives measured on the same 439 pairs
(median translation): k = 3 or 8 normals 2.9 / 3.3 cm, scan-order normals
3.0, a third gate at 0.1 m 3.0, no trimming 3.2, Huber / Cauchy kernels
3.0 / 2.9, Censi's PL-ICP 3.2, a 2-D GICP 3.1-3.4, forward/backward
averaging 3.6; small_gicp (GICP on the scan stacked in 3 layers) 3.1,
KISS-ICP 3.2-4.3. None reaches the 2 cm goal because the reference does not
resolve it: checked against the map of their own other scans, the
corrected poses' consecutive relative poses move by 2.0 cm median. The p95
comes from corridors: the worst 5 % of pairs are all degenerate along them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from station.lidar.scans import FloatArray

Pose = tuple[float, float, float]

METHODS = ("point_to_point", "point_to_line")
DEGENERACY_THRESHOLD = 0.02  # below this eigenvalue ratio a match is flagged degenerate
COARSE_TOL = 1e-3  # m and rad: convergence of every gate but the last
#: ... and its iterations at most: a wide gate that has not settled by then oscillates
#: between pairings (measured on the keyframed logs: starts away from the answer took
#: 29 iterations on average, up to 50 a gate; 10, and 20 for the last gate in odometry,
#: leave the pair errors as they were at 1.6x the speed)
COARSE_MAX_ITER = 10
#: m: a nearest-neighbour query looks this far beyond the gate, so that a point with no
#: target point within the gate stays known to have none while it moves less than this
PAIR_MARGIN = 0.05
PAIR_K = 6  # ... and finds this many nearest: the last bounds the others' distances


@dataclass(frozen=True)
class IcpResult:
    x: float
    y: float
    theta: float
    rmse: float  # RMS distance of the inlier pairs (point-to-point) or to lines, m
    inlier_share: float  # kept pairs / source points
    iterations: int
    converged: bool
    degeneracy: float  # lambda_min / lambda_max of the information matrix, 0..1
    weak_direction: tuple[float, float, float]  # its eigenvector (x, y, theta * radius)

    @property
    def degenerate(self) -> bool:
        return self.degeneracy < DEGENERACY_THRESHOLD

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.theta)

    @property
    def matrix(self) -> FloatArray:
        return se2_matrix(self.x, self.y, self.theta)


def se2_matrix(x: float, y: float, theta: float) -> FloatArray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def se2_params(m: FloatArray) -> tuple[float, float, float]:
    return float(m[0, 2]), float(m[1, 2]), math.atan2(m[1, 0], m[0, 0])


def _compose(dx: float, dy: float, dth: float, x: float, y: float, th: float) -> Pose:
    """``se2_params(se2_matrix(dx, dy, dth) @ se2_matrix(x, y, th))`` in floats (no arrays)."""
    c, s = math.cos(dth), math.sin(dth)
    c2, s2 = math.cos(th), math.sin(th)
    return c * x - s * y + dx, s * x + c * y + dy, math.atan2(s * c2 + c * s2, c * c2 - s * s2)


def transform(points: FloatArray, x: float, y: float, theta: float) -> FloatArray:
    c, s = math.cos(theta), math.sin(theta)
    return np.asarray(points @ np.array([[c, s], [-s, c]]) + (x, y), dtype=np.float64)


class Target:
    """A target point set with its KD-tree and normals, built once and reused.

    Scan-to-map matching and the bench match many sources against one target;
    building the tree and the normals once makes that cheap. ``reuse_pairs``
    keeps each source's last pairs between queries (:meth:`nearest`).
    """

    def __init__(self, points: FloatArray, normal_k: int = 5, *, reuse_pairs: bool = False) -> None:
        self.reuse_pairs = reuse_pairs
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        if len(self.points) < 3:
            raise ValueError(f"ICP target needs at least 3 points, has {len(self.points)}")
        self.tree = cKDTree(self.points)
        k = min(normal_k, len(self.points))
        _, idx = self.tree.query(self.points, k=k)
        self.normals = _pca_normals(self.points[idx])
        self._pairings: dict[int, _Pairing] = {}

    def nearest(self, moved: FloatArray, gate: float) -> tuple[FloatArray, np.ndarray]:
        """``tree.query(moved, distance_upper_bound=gate)`` for a source that moves a little.

        With ``reuse_pairs``, each source size keeps what its last queries found
        (:class:`_Pairing`): ICP's iterations, the second de-skew pass and the
        fit of the result all query nearly the same points. Any points are
        answered exactly either way; it pays where a target takes a few long
        matches from close starts (scan-to-map odometry: 9 iterations a match,
        -14 % CPU over the simulated hour), not where it takes many short ones from far apart
        (the keyframed logs' searches: +40 %), so it is off by default.
        """
        if not self.reuse_pairs:
            d, i = self.tree.query(moved, distance_upper_bound=gate)
            return d, i
        pairing = self._pairings.get(len(moved))
        if pairing is None:
            pairing = self._pairings[len(moved)] = _Pairing(self.tree, self.points, len(moved))
        return pairing.nearest(moved, gate)


class _Pairing:
    """Nearest target points of a moving source, exact, re-queried only where they could change.

    ICP moves its source by millimetres an iteration, so a point's nearest
    target point is mostly one of the few nearest when it was last queried:
    with the ``PAIR_K``-th nearest at ``dk`` then, a point since moved by
    ``delta`` is at least ``dk - delta`` from any but the ``PAIR_K - 1``
    nearest. Where the nearest of those (distances computed anew) is closer
    than that, it is the nearest; where none is within the gate and ``dk -
    delta`` is not either, there is none. Only the points left undecided are
    queried again. The answers are the KD-tree's own (ties aside) at a
    fraction of its cost: the queries were 44 % of an hour's scan matching.
    """

    def __init__(self, tree: cKDTree, points: FloatArray, n: int) -> None:
        self.tree = tree
        # a sentinel row for the tree's "none found" index (len(points)), far from all
        self.points = np.vstack((points, (np.inf, np.inf)))
        self.base = np.zeros((n, 2))  # where each point was when last queried
        self.cand = np.full((n, PAIR_K - 1), len(points), dtype=np.intp)  # its nearest then
        self.cx = np.full((n, PAIR_K - 1), np.inf)  # ... their coordinates
        self.cy = np.full((n, PAIR_K - 1), np.inf)
        self.dk = np.full(n, -np.inf)  # ... the PAIR_K-th distance, at most the bound (-inf: none)

    def _query(self, moved: FloatArray, which: np.ndarray | slice, gate: float) -> None:
        bound = gate + PAIR_MARGIN
        d, i = self.tree.query(moved[which], k=PAIR_K, distance_upper_bound=bound)
        self.base[which] = moved[which]
        c = i[:, :-1]
        q = self.points[c]
        self.cand[which] = c
        self.cx[which] = q[:, :, 0]
        self.cy[which] = q[:, :, 1]
        self.dk[which] = np.minimum(d[:, -1], bound)

    def nearest(self, moved: FloatArray, gate: float) -> tuple[FloatArray, np.ndarray]:
        """``tree.query(moved, distance_upper_bound=gate)``: distances (inf: none) and indices.

        (The index of a point with none is not the tree's ``len(points)``: read it only
        where the distance is finite.)
        """
        dist, j, sure = self._among(moved, self.cx, self.cy, self.base, self.dk, gate)
        idx = self.cand[np.arange(len(moved)), j]
        if not sure.all():
            open_ = np.flatnonzero(~sure)
            if len(open_) * 2 > len(moved):  # mostly undecided: one query of all is cheaper
                self._query(moved, slice(None), gate)
                dist, j, _ = self._among(moved, self.cx, self.cy, self.base, self.dk, gate)
                idx = self.cand[np.arange(len(moved)), j]
            else:
                self._query(moved, open_, gate)
                m = moved[open_]
                d, j, _ = self._among(m, self.cx[open_], self.cy[open_], m, self.dk[open_], gate)
                dist[open_], idx[open_] = d, self.cand[open_, j]
        # the tree pairs a point closer than the gate (strictly): so does this
        dist[dist >= gate] = np.inf
        return dist, idx

    @staticmethod
    def _among(
        moved: FloatArray,
        cx: FloatArray,
        cy: FloatArray,
        base: FloatArray,
        dk: FloatArray,
        gate: float,
    ) -> tuple[FloatArray, np.ndarray, np.ndarray]:
        """The nearest of each point's candidates (distance, column) and whether it is sure."""
        ex = cx - moved[:, 0:1]
        ey = cy - moved[:, 1:2]
        e = ex * ex + ey * ey
        j = e.argmin(axis=1)
        best = np.sqrt(e.min(axis=1))
        diff = moved - base
        reach = dk - np.sqrt(diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1])
        sure = (best < reach) | ((best >= gate) & (reach >= gate))
        return best, j, sure


def _pca_normals(nb: FloatArray) -> FloatArray:
    """Unit normals of n neighbourhoods (n x k x 2): the minor axis of each one's scatter.

    The 2 x 2 eigenproblem in closed form: the major axis of ``[[a, b], [b, c]]``
    is at ``atan2(2 b, a - c) / 2``. Same answer as ``np.linalg.eigh`` on the
    stacked matrices, several times faster, and it is paid once per scan.
    """
    d = nb - nb.mean(axis=1, keepdims=True)
    a = np.einsum("nk,nk->n", d[:, :, 0], d[:, :, 0])
    b = np.einsum("nk,nk->n", d[:, :, 0], d[:, :, 1])
    c = np.einsum("nk,nk->n", d[:, :, 1], d[:, :, 1])
    phi = 0.5 * np.arctan2(2.0 * b, a - c)
    return np.column_stack((-np.sin(phi), np.cos(phi)))


def _kabsch(p: FloatArray, q: FloatArray) -> tuple[float, float, float]:
    pc, qc = p.mean(axis=0), q.mean(axis=0)
    h = (p - pc).T @ (q - qc)
    u, _, vt = np.linalg.svd(h)
    r = vt.T @ u.T
    if np.linalg.det(r) < 0:  # a reflection: flip the weakest axis
        vt[1] *= -1
        r = vt.T @ u.T
    t = qc - r @ pc
    return float(t[0]), float(t[1]), math.atan2(r[1, 0], r[0, 0])


def _line_step(p: FloatArray, q: FloatArray, n: FloatArray) -> tuple[float, float, float]:
    # residual n.(p + dtheta * perp(p) + t - q), linearized in (tx, ty, dtheta); filled
    # in place and solved without numpy's per-call checks: this runs ~20 times a scan, on
    # a few hundred points, where the small calls' overheads cost as much as the sums
    j = np.empty((len(p), 3))
    j[:, :2] = n
    j[:, 2] = n[:, 1] * p[:, 0] - n[:, 0] * p[:, 1]
    r = np.einsum("ij,ij->i", n, q - p)
    h = j.T @ j
    # Levenberg damping: in a corridor (or on one wall) h is near-singular and an
    # undamped step jumps metres along the unconstrained direction
    (a, b, c), (_, d, e), (_, _, f) = h.tolist()
    damp = 1e-4 * (a + d + f) / 3 + 1e-12
    g0, g1, g2 = (j.T @ r).tolist()
    dx, dy, dth = _solve3(a + damp, b, c, d + damp, e, f + damp, g0, g1, g2)
    # the linearization's rotation is about the origin: the caller applies it exactly
    return dx, dy, dth


def _solve3(
    a: float, b: float, c: float, d: float, e: float, f: float, g0: float, g1: float, g2: float
) -> tuple[float, float, float]:
    """``[[a, b, c], [b, d, e], [c, e, f]] x = g`` by cofactors (symmetric, damped: never
    singular), in floats: ``np.linalg.solve``'s checks cost more than the sums of a 3 x 3."""
    ca, cb, cc = d * f - e * e, c * e - b * f, b * e - c * d
    cd, ce, cf = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * ca + b * cb + c * cc
    return (
        (ca * g0 + cb * g1 + cc * g2) / det,
        (cb * g0 + cd * g1 + ce * g2) / det,
        (cc * g0 + ce * g1 + cf * g2) / det,
    )


def _information(p: FloatArray, n: FloatArray) -> tuple[float, tuple[float, float, float]]:
    if len(p) < 3:
        return 0.0, (0.0, 0.0, 0.0)
    c = p.mean(axis=0)
    d = p - c
    radius = max(float(np.sqrt(np.mean(np.sum(d * d, axis=1)))), 1e-6)
    j = np.column_stack((n[:, 0], n[:, 1], (n[:, 1] * d[:, 0] - n[:, 0] * d[:, 1]) / radius))
    vals, vecs = np.linalg.eigh(j.T @ j)
    ratio = float(vals[0] / vals[2]) if vals[2] > 0 else 0.0
    w = vecs[:, 0]
    return max(ratio, 0.0), (float(w[0]), float(w[1]), float(w[2]))


def icp(
    source: FloatArray,
    target: FloatArray | Target,
    init: tuple[float, float, float] = (0.0, 0.0, 0.0),
    *,
    method: str = "point_to_point",
    max_dist: float | Sequence[float] = (1.0, 0.3),
    trim: float = 0.9,
    max_iter: int = 50,
    tol: float = 1e-4,
) -> IcpResult:
    """Align ``source`` (N x 2) to ``target``; see the module docstring for the options."""
    if method not in METHODS:
        raise ValueError(f"unknown ICP method {method!r} (one of {', '.join(METHODS)})")
    if not 0 < trim <= 1:
        raise ValueError(f"trim must be in (0, 1], got {trim}")
    tgt = target if isinstance(target, Target) else Target(target)
    src = np.asarray(source, dtype=np.float64)
    if len(src) < 3:
        raise ValueError(f"ICP source needs at least 3 points, has {len(src)}")
    gates = [float(max_dist)] if isinstance(max_dist, int | float) else [float(g) for g in max_dist]
    x, y, th = init
    iterations = 0
    converged = False
    keep = np.zeros(0, dtype=np.intp)
    idx = np.zeros(len(src), dtype=np.intp)
    dist = np.zeros(len(src))
    for g, gate in enumerate(gates):
        converged = False
        # a wide gate only has to bring the estimate into the next one's reach:
        # converging it to ``tol`` would spend iterations the last gate redoes
        last = g == len(gates) - 1
        eps = tol if last else max(tol, COARSE_TOL)
        for _ in range(max_iter if last else min(max_iter, COARSE_MAX_ITER)):
            iterations += 1
            moved = transform(src, x, y, th)
            dist, idx = tgt.nearest(moved, gate)
            keep = np.flatnonzero(np.isfinite(dist))
            if len(keep) < 3:
                x, y, th = init  # lost: report the guess, not a half-way jump
                break
            if trim < 1 and len(keep) > 3:
                cut = max(3, math.ceil(trim * len(keep)))
                keep = keep[np.argpartition(dist[keep], cut - 1)[:cut]]
            pair = idx[keep]
            p, q = moved[keep], tgt.points[pair]
            if method == "point_to_point":
                dx, dy, dth = _kabsch(p, q)
            else:
                dx, dy, dth = _line_step(p, q, tgt.normals[pair])
            # compose the increment (applied in the target frame) with the estimate
            x, y, th = _compose(dx, dy, dth, x, y, th)
            if math.hypot(dx, dy) < eps and abs(dth) < eps:
                converged = True
                break
    moved = transform(src, x, y, th)
    if len(keep) >= 3:
        p, q = moved[keep], tgt.points[idx[keep]]
        n = tgt.normals[idx[keep]]
        if method == "point_to_point":
            rmse = float(np.sqrt(np.mean(np.sum((p - q) ** 2, axis=1))))
        else:
            rmse = float(np.sqrt(np.mean(np.einsum("ij,ij->i", n, p - q) ** 2)))
        degeneracy, weak = _information(p, n)
    else:
        rmse, degeneracy, weak = math.inf, 0.0, (0.0, 0.0, 0.0)
    return IcpResult(
        x=x,
        y=y,
        theta=th,
        rmse=rmse,
        inlier_share=len(keep) / len(src),
        iterations=iterations,
        converged=converged,
        degeneracy=degeneracy,
        weak_direction=weak,
    )


def icp_search(
    source: FloatArray,
    target: FloatArray | Target,
    init: tuple[float, float, float] = (0.0, 0.0, 0.0),
    rotations_deg: Sequence[float] = (0.0, -15.0, 15.0, -30.0, 30.0, -45.0, 45.0),
    **kw: object,
) -> IcpResult:
    """ICP from several initial headings around ``init``; the best-fitting result.

    For logs with large motion between scans and no trustworthy odometry:
    ICP's basin of convergence is some tens of degrees, so a handful of
    starts covers the turns between the public logs' scans. Best = the most
    inliers, then the lowest RMSE.
    """
    tgt = target if isinstance(target, Target) else Target(target)
    best: IcpResult | None = None
    for d in rotations_deg:
        r = icp(source, tgt, (init[0], init[1], init[2] + math.radians(d)), **kw)  # type: ignore[arg-type]
        if best is None or (round(r.inlier_share, 3), -r.rmse) > (
            round(best.inlier_share, 3),
            -best.rmse,
        ):
            best = r
    assert best is not None
    return best
