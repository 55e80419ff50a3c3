"""A scan matcher that knows when a match is wrong: fit check, several starts, a search.

ICP converges to the nearest minimum, and on logs with large motion between
scans and no odometry guess (the keyframed public logs: 0.5-1 m and 20-30
degrees between scans) that is often a wrong one, with a good-looking inlier
share: the wide gate pairs almost every point with *something*. What a wrong
minimum cannot easily fake is the share of points lying on the reference's
walls (within ``FIT_DIST`` of a wall line, more far away), compared with the share the
reference could have seen at all (its overlap: a point inside the reference
scan's field of view and not behind its walls). Measured on Orebro (1-3 m
between scans): 0.7-0.97 at the right pose, mostly 0.3-0.8 at wrong minima;
a corridor's wrong step along it fits as well as the right one, which only
a guess can tell apart.

:func:`robust_match` compares the cheap starts (the caller's guess, its
other starts such as constant velocity, zero motion) unless the guess's own
result is an easy accept, and searches only when none passes: ICP from
several headings around them, then a correlative search on a coarse grid
(every heading in 4-degree steps, translations within ``SEARCH_M``, scored
by the points landing on the reference's blurred walls, as in real-time
correlative scan matching) whose best few poses are refined by ICP. The
most points on walls wins (ties to the earlier start); a match whose best
fit still fails is flagged (``ok`` is False), not trusted. A match with a
weak direction (a corridor) is slid along it, and ICP settles the prior's
place along it; where a fit as good lies far along it the match is
*ambiguous* and keeps the prior's position along it (or the minimum nearest
it), with a covariance inflated along it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from station.lidar.icp import IcpResult, Target, transform
from station.lidar.scans import FloatArray

Pose = tuple[float, float, float]

FIT_DIST = 0.05  # m: a point "on the reference" lies this close to a wall line of it
FIT_PER_M = 0.005  # ... plus this per metre of range from the reference (m/m)
NEAR_DIST = 0.3  # m: ... and this close to one of its points
ACCEPT_RATIO = 0.8  # fit share / overlap share at or above this passes
MIN_OVERLAP = 0.15  # below this the reference saw too little of the scan to judge
PASS_OVERLAP = 0.5  # a pass needs this overlap: consecutive scans see mostly the same walls
SEARCH_M = 3.0  # correlative search: translations within this of the start (m)
SEARCH_CELL = 0.15  # its grid (m) and rotation step (deg)
SEARCH_STEP_DEG = 4.0
OPEN_BLOCKS = 400  # the correlative search refines at most this many coarse blocks
SHARE_TIE = 0.05  # fits this close are a tie: the earlier start wins
SEARCH_HEADINGS_DEG = (-60.0, -40.0, -20.0, 20.0, 40.0, 60.0)  # ICP starts around a start
EASY_RATIO = 0.95  # the guess alone is accepted at this fit ratio, if ICP stayed near it
CLOSE_M, CLOSE_RAD = 0.05, math.radians(2.0)  # starts (or a result and its start) this close
LINE_DEGENERACY = 0.3  # below this eigenvalue ratio a match is slid along its weak direction
LINE_STEP = 0.2  # m: the slide's offsets, every LINE_STEP up to 2.4 m either way
LINE_OFFSETS = LINE_STEP * np.concatenate((-np.arange(12.0, 0.0, -1.0), np.arange(1.0, 13.0)))
LINE_GAIN = 0.03  # a slid pose re-matched when its share beats the match's by this
AMBIGUOUS_M = 0.4  # an as-good share this far along the weak direction: ambiguous
SETTLE_GAP = 0.15  # a far offset this close to the fit's share is settled by ICP
SEARCH_SHARE = 0.6  # a passing fit below this share still tries the search
STAND_M = 0.1  # a prior step shorter than this is a robot standing still
COS_ALONG = math.cos(math.radians(30.0))  # a prior within this of the weak direction
AMBIGUOUS_SIGMA_M = 1.0  # the covariance of an ambiguous match along its weak direction


@dataclass(frozen=True)
class Fit:
    share: float  # points within FIT_DIST of the target
    overlap: float  # points the reference scan could have seen
    ratio: float  # share / overlap (0 when the overlap is too small to judge)

    @property
    def ok(self) -> bool:
        return self.overlap >= PASS_OVERLAP and self.ratio >= ACCEPT_RATIO


@dataclass(frozen=True)
class RobustMatch:
    result: IcpResult
    fit: Fit
    start: str  # which start won: guess, zero, search, correlative, slide, or a caller's
    tries: int  # ICP runs spent
    #: an as-good fit lies far along the weak direction: the prior's position along it kept
    ambiguous: bool = False
    covariance: FloatArray | None = None  # (x, y, theta), inflated along an ambiguous direction

    @property
    def ok(self) -> bool:
        return self.fit.ok

    @property
    def pose(self) -> Pose:
        return (self.result.x, self.result.y, self.result.theta)


class Reference:
    """The reference of a match: its ICP target and the view of the scan it came from.

    ``view`` is the reference scan's points in the target frame, seen from
    ``origin`` (the reference sensor's position there): its range per
    one-degree bearing bin bounds what the reference could have seen.
    """

    BINS = 360

    def __init__(self, target: Target, view: FloatArray, origin: Pose = (0.0, 0.0, 0.0)) -> None:
        self.target = target
        self.origin = origin
        local = transform(view - origin[:2], 0.0, 0.0, -origin[2]) if any(origin) else view
        b = self._bins(local)
        reach = np.zeros(self.BINS)
        np.maximum.at(reach, b, np.hypot(local[:, 0], local[:, 1]))
        self.reach = reach
        self._grid: _Blurred | None = None

    def _bins(self, p: FloatArray) -> np.ndarray:
        a = np.arctan2(p[:, 1], p[:, 0])
        return np.asarray(((a + math.pi) / (2 * math.pi) * self.BINS).astype(np.intp) % self.BINS)

    def fit(self, moved: FloatArray) -> Fit:
        """The fit of source points already moved into the target frame."""
        # a match's result: its pairs are known from the match's last iterations
        on = self._on(moved, *self.target.nearest(moved, NEAR_DIST))
        o = self.origin
        local = transform(moved - o[:2], 0.0, 0.0, -o[2]) if any(o) else moved
        r = np.hypot(local[:, 0], local[:, 1])
        seen = (r <= self.reach[self._bins(local)] + 0.2) | on
        share, overlap = float(on.mean()), float(seen.mean())
        ratio = share / overlap if overlap >= MIN_OVERLAP else 0.0
        return Fit(share, overlap, ratio)

    def _on(self, moved: FloatArray, d: FloatArray, i: np.ndarray) -> np.ndarray:
        """Which points lie on a wall of the target, given their nearest (within NEAR_DIST)."""
        # on a wall: within FIT_DIST of its line, and near one of its points (sparse
        # beams far away sample a wall 10 cm apart, so a point-to-point gate would
        # fail right poses)
        on = np.isfinite(d)
        j = i[on]
        off = np.einsum("ij,ij->i", self.target.normals[j], moved[on] - self.target.points[j])
        # far walls are sampled sparsely and their normals (from 5 neighbours metres
        # apart) are rough: the tolerance grows with the range from the reference
        rng = np.hypot(moved[on, 0] - self.origin[0], moved[on, 1] - self.origin[1])
        on[np.flatnonzero(on)[np.abs(off) > FIT_DIST + FIT_PER_M * rng]] = False
        return on

    def share(self, moved: FloatArray) -> float:
        """The share of :meth:`fit` alone (no overlap): cheap enough for a line search."""
        if not len(moved):
            return 0.0
        # slid rigidly by metres: nothing is known of these pairs, ask the tree
        d, i = self.target.tree.query(moved, distance_upper_bound=NEAR_DIST)
        return float(self._on(moved, d, i).mean())

    @property
    def grid(self) -> _Blurred:
        if self._grid is None:
            self._grid = _Blurred(self.target.points, SEARCH_CELL)
        return self._grid


class _Blurred:
    """The target's points on a coarse grid, blurred: a lookup table of "near a wall"."""

    def __init__(self, points: FloatArray, cell: float) -> None:
        from scipy.ndimage import maximum_filter

        self.cell = cell
        lo = points.min(axis=0) - SEARCH_M - 1.0
        self.lo = lo
        idx = np.floor((points - lo) / cell).astype(np.intp)
        shape = idx.max(axis=0) + int(SEARCH_M / cell) + 3
        g = np.zeros((int(shape[0]), int(shape[1])), dtype=np.float32)
        g[idx[:, 0], idx[:, 1]] = 1.0
        # a point one cell from a wall counts half: the grid's own quantisation
        self.score = np.maximum(g, 0.5 * maximum_filter(g, size=3)).astype(np.float32)
        self.upper = maximum_filter(self.score, size=3)  # a 3 x 3 block's best cell

    def _totals(self, c: np.ndarray, off: np.ndarray, grid: np.ndarray) -> np.ndarray:
        """sum over points of ``grid[c + (dx, dy)]`` for every pair of ``off`` (0 outside)."""
        h, w = grid.shape
        ix = c[:, 0][:, None] + off[None, :]  # points x offsets
        iy = c[:, 1][:, None] + off[None, :]
        okx = (ix >= 0) & (ix < h)
        oky = (iy >= 0) & (iy < w)
        vals = grid[np.clip(ix, 0, h - 1)[:, :, None], np.clip(iy, 0, w - 1)[:, None, :]]
        vals *= (okx[:, :, None] & oky[:, None, :]).astype(np.float32)
        return np.asarray(vals.sum(axis=0))

    def best(self, src: FloatArray, start: Pose, keep: int) -> list[Pose]:
        """The ``keep`` best poses (one per heading) of a search around ``start``.

        Two resolutions, as real-time correlative scan matching: every
        heading is scored on a grid of 3 x 3-cell blocks with the block's
        best cell (an upper bound of any pose in the block), then the blocks
        are opened best bound first, at most ``OPEN_BLOCKS`` of them, until no
        bound can beat the ``keep``-th best pose found. Measured on the
        Freiburg campus log: 9x faster than scoring every cell.
        """
        n = int(SEARCH_M / self.cell)
        coarse = np.arange(-n + 1, n + 2, 3)  # block centres; each covers centre -1 .. +1
        fine = np.arange(-1, 2)
        heads = start[2] + np.radians(np.arange(-180.0, 180.0, SEARCH_STEP_DEG))
        cells = []
        bounds = np.empty((len(heads), len(coarse), len(coarse)), dtype=np.float32)
        for k, th in enumerate(heads):
            p = transform(src, start[0], start[1], float(th))
            c = np.floor((p - self.lo) / self.cell).astype(np.intp)
            cells.append(c)
            bounds[k] = self._totals(c, coarse, self.upper)
        order = np.argsort(-bounds, axis=None)
        per_head: dict[int, tuple[float, Pose]] = {}
        for flat in order[:OPEN_BLOCKS]:
            k, i, j = (int(v) for v in np.unravel_index(int(flat), bounds.shape))
            top = sorted((v for v, _ in per_head.values()), reverse=True)
            if len(top) >= keep and bounds[k, i, j] <= top[keep - 1]:
                break  # no pose in the blocks left can enter the best ``keep``
            c = cells[k] + np.array([coarse[i], coarse[j]])
            t = self._totals(c, fine, self.score)
            a, b = divmod(int(np.argmax(t)), len(fine))
            v = float(t[a, b])
            if v > per_head.get(k, (-1.0, start))[0]:
                dx, dy = int(coarse[i] + fine[a]), int(coarse[j] + fine[b])
                pose = (start[0] + dx * self.cell, start[1] + dy * self.cell, float(heads[k]))
                per_head[k] = (v, pose)
        found = sorted(per_head.values(), key=lambda f: -f[0])
        return [p for _, p in found[:keep]]


def _line_profile(
    src: FloatArray, ref: Reference, r: IcpResult
) -> tuple[tuple[float, float], FloatArray, FloatArray] | None:
    """The on-wall share of ``src`` slid along the match's weak direction, or None.

    None when the weak direction is mostly a rotation (nothing to slide along).
    Returns the unit direction (target frame) and the offsets with their shares.
    """
    w = r.weak_direction
    norm = math.hypot(w[0], w[1])
    if r.degeneracy >= LINE_DEGENERACY or norm < 0.7:
        return None
    u = (w[0] / norm, w[1] / norm)
    moved = transform(src, r.x, r.y, r.theta)
    shares = np.array([ref.share(moved + np.array(u) * s) for s in LINE_OFFSETS], dtype=np.float64)
    return u, np.asarray(LINE_OFFSETS, dtype=np.float64), shares


def _covariance(r: IcpResult, n_points: int, weak: tuple[float, float] | None) -> FloatArray:
    """An (x, y, theta) covariance of the match, inflated along ``weak`` when it is ambiguous.

    From the point-to-line information (the degeneracy's eigen-decomposition,
    unscaled): sigma^2 (J^T J)^-1 with sigma the inlier RMSE (at least 1 cm, the
    range noise), floored so a near-singular direction stays finite.
    """
    sigma2 = max(r.rmse if math.isfinite(r.rmse) else 0.1, 0.01) ** 2
    # a per-point information of ~1 per unit direction, as the eigenvalue ratio says
    n = max(n_points * r.inlier_share, 3.0)
    lam = max(r.degeneracy, 1e-3)
    cov = np.diag([sigma2 / n, sigma2 / n, sigma2 / n / 4.0])  # rotation: radius ~2 m
    wx, wy, wt = r.weak_direction
    v = np.array([wx, wy, wt / 2.0])
    cov += (sigma2 / n) * (1.0 / lam - 1.0) * np.outer(v, v)
    if weak is not None:  # the slide along the corridor is unknown to about a metre
        u = np.array([weak[0], weak[1], 0.0])
        cov += AMBIGUOUS_SIGMA_M**2 * np.outer(u, u)
    return cov


def robust_match(
    src: FloatArray,
    ref: Reference,
    guess: Pose,
    match: Callable[[FloatArray, Target, Pose], IcpResult],
    *,
    search: bool = True,
    starts: Sequence[tuple[Pose, str]] = (),
    prior: Pose | Callable[[float], Pose] | None = None,
) -> RobustMatch:
    """Match ``src`` onto ``ref`` from ``guess``, trying harder only when the fit fails.

    The cheap starts (the guess, the caller's other ``starts``, zero motion)
    are all tried unless the guess's own result is an easy accept (its fit
    passes at ``EASY_RATIO`` and ICP stayed near the guess): a wrong minimum
    passes the ratio check too, and only a comparison with other starts
    shows it. The best result is then slid along its weak direction (a
    corridor's axis) and re-matched from a clearly better offset. Of the
    results, the most points on the reference's walls wins; within
    ``SHARE_TIE`` of that the earliest start (the guess first) does: in a
    corridor zero motion fits as well as the true step, and only the guess
    knows the robot moved. Where the slide finds an equally good fit far
    along the weak direction (the prior's place along it included, and
    minima there settled by ICP), the match is *ambiguous*: the guess's
    position along that direction is kept (``prior``'s, the guess's when
    None; a callable gives the prior for the match's rotation), or the
    minimum nearest it, and the covariance is inflated along it.
    """
    tried: list[tuple[IcpResult, Fit, str]] = []

    def run(init: Pose, name: str) -> Fit:
        r = match(src, ref.target, init)
        tried.append((r, ref.fit(transform(src, r.x, r.y, r.theta)), name))
        return tried[-1][1]

    def pick() -> tuple[IcpResult, Fit, str]:
        top = max(f.share for _, f, _ in tried)
        return next(t for t in tried if t[1].share >= top - SHARE_TIE)

    zero = (0.0, 0.0, 0.0)
    cheap: list[tuple[Pose, str]] = [(guess, "guess"), *starts, (zero, "zero")]
    inits: list[Pose] = []
    for init, name in cheap:
        if any(_close(init, p) for p in inits):
            continue  # ICP from a start this close ends in the same minimum
        inits.append(init)
        f = run(init, name)
        easy = f.ratio >= EASY_RATIO or tried[0][0].degeneracy >= LINE_DEGENERACY
        if len(tried) == 1 and f.ok and easy and _close(tried[0][0].pose, guess):
            break  # an easy accept: dense logs keep their speed
    if search and not _good(pick()[1]):
        # several headings around the cheap starts (ICP's basin is some tens of degrees)
        for p in inits[:2]:
            for d in SEARCH_HEADINGS_DEG:
                if _good(run((p[0], p[1], p[2] + math.radians(d)), "search")):
                    break
            if _good(pick()[1]):
                break
    if search and not _good(pick()[1]):
        # the last resort: every heading, translations on a coarse grid
        for init in ref.grid.best(src, zero, keep=4):
            if _good(run(init, "correlative")):
                break
    best, fit, name = pick()
    weak: tuple[float, float] | None = None
    prof = _line_profile(src, ref, best)
    if prof is not None:
        u, offs, shares = prof
        k = int(np.argmax(shares))
        if shares[k] > fit.share + LINE_GAIN:
            run((best.x + offs[k] * u[0], best.y + offs[k] * u[1], best.theta), "slide")
            best, fit, name = pick()
            prof = _line_profile(src, ref, best)
    if prof is not None and fit.ok:
        u, offs, shares = prof
        to = guess if prior is None else prior(best.theta) if callable(prior) else prior
        s = (to[0] - best.x) * u[0] + (to[1] - best.y) * u[1]
        # the profile slides the scan rigidly: a second minimum a metre along shows its
        # share only once ICP has settled it there (measured on ACES: 0.75 slid, 0.87
        # settled, against 0.86 at the result), and ICP from the guess slides metres
        # along a corridor (Infinite Corridor: 8.5 m). So the prior's place along the
        # corridor and the profile's best far offset are settled by ICP and compared too
        others = _far_minima(src, ref, best, fit, u, offs, shares, s, match)
        tied = np.concatenate((offs[shares >= fit.share - SHARE_TIE], [o for o, _ in others]))
        if np.any(np.abs(tied) >= AMBIGUOUS_M):
            # equally good far along the corridor: keep the prior's position along it
            weak = u
            # two walls a step apart (a profile with two peaks) are no featureless
            # corridor: the peak nearest the prior, not the valley between them
            near = np.concatenate(([0.0], tied))
            c = float(near[np.argmin(np.abs(near - s))])
            settled = [r for o, r in others if o == c]
            if settled and abs(c - s) > LINE_STEP:
                best = settled[0]  # a minimum of its own, settled by ICP
            else:
                # where the prior cannot place it (a step across the corridor says nothing
                # along it), the minimum nearest it
                s = s if abs(c - s) <= LINE_STEP and _along(to, u) else c
                best = dataclasses.replace(best, x=best.x + s * u[0], y=best.y + s * u[1])
            fit = ref.fit(transform(src, best.x, best.y, best.theta))
    cov = _covariance(best, len(src), weak)
    return RobustMatch(best, fit, name, len(tried), weak is not None, cov)


def _far_minima(
    src: FloatArray,
    ref: Reference,
    best: IcpResult,
    fit: Fit,
    u: tuple[float, float],
    offs: FloatArray,
    shares: FloatArray,
    s: float,
    match: Callable[[FloatArray, Target, Pose], IcpResult],
) -> list[tuple[float, IcpResult]]:
    """Minima far along ``u`` that fit as well as ``best``, settled by ICP: (offset, result).

    Tried from the prior's offset ``s`` and from the profile's best offset at
    least ``AMBIGUOUS_M`` away when it comes within ``SETTLE_GAP`` of the fit.
    """
    far = np.abs(offs) >= AMBIGUOUS_M
    starts = [s] if abs(s) >= AMBIGUOUS_M else []  # ICP slides metres: no bound
    if np.any(far):
        k = int(np.argmax(np.where(far, shares, -1.0)))
        promising = shares[k] >= fit.share - SETTLE_GAP
        if promising and all(abs(offs[k] - o) > LINE_STEP for o in starts):
            starts.append(float(offs[k]))
    out: list[tuple[float, IcpResult]] = []
    for o in starts:
        r = match(src, ref.target, (best.x + o * u[0], best.y + o * u[1], best.theta))
        at = (r.x - best.x) * u[0] + (r.y - best.y) * u[1]
        off_line = abs((r.x - best.x) * u[1] - (r.y - best.y) * u[0])
        turned = abs(math.remainder(r.theta - best.theta, 2 * math.pi)) > 0.1
        if abs(at) < AMBIGUOUS_M or off_line > AMBIGUOUS_M or turned:
            continue  # back in the result's basin, or off the corridor's line
        if ref.share(transform(src, r.x, r.y, r.theta)) >= fit.share - SHARE_TIE:
            out.append((float(at), r))
    return out


def _good(f: Fit) -> bool:
    """A fit that ends the search: it passes, with enough of the scan on walls.

    A pass at a low share (half the scan in view, most of that on walls) is
    how a wrong heading in a symmetric room looks, so the search goes on.
    """
    return f.ok and f.share >= SEARCH_SHARE


def _along(prior: Pose, u: tuple[float, float]) -> bool:
    """Whether ``prior`` can place a match along ``u``: it stands, or it moves along ``u``.

    A robot drives along a corridor, so its steps know the corridor's axis; a
    step across ``u`` (a turn in a doorway) says nothing about a slide along it.
    """
    d = math.hypot(prior[0], prior[1])
    return d < STAND_M or abs(prior[0] * u[0] + prior[1] * u[1]) >= COS_ALONG * d


def _close(a: Pose, b: Pose) -> bool:
    return math.hypot(a[0] - b[0], a[1] - b[1]) < CLOSE_M and abs(a[2] - b[2]) < CLOSE_RAD
