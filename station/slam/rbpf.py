"""Rao-Blackwellized particle filter SLAM in the manner of GMapping (seed 002's SLAM).

Each particle carries a pose, its path and its own map (a copy-on-write
:class:`~station.slam.tiles.TileMap`). At every map update (the robot moved
``update_m`` or turned ``update_deg`` since the last one, or ``update_s``
passed, as GMapping's linearUpdate / angularUpdate / temporalUpdate):

1. the step: the odometry's (the front end's, which comes from the chosen
   odometry method), checked against the leading particle's map: a hill
   climb from it and from constant velocity, and from the best poses of a
   grid search within 2.5 m and 20 degrees; a searched pose replaces it
   only when it scores clearly better (the front end's wrong steps in
   corridors are a metre or two long, beyond the hill climb's basin). The
   search runs only where a front-end match since the last update failed
   its fit check, or on odometry nothing checked;
2. proposal: each particle draws its step around that one (GMapping's
   motion noise) and refines it by scan matching against its *own* map: a
   hill climb over (x, y, theta) on the scan's likelihood, all candidate
   poses of a step scored at once (numpy), with steps halving;
3. weight: the scan's likelihood at the matched pose (each end point scored
   by the map's likelihood field there: on a wall, next to one, in unknown
   space, in space seen free), tempered, times the particle's previous weight;
4. resampling (low variance) only when the effective number of particles
   ``1 / sum(w^2)`` falls below half of them; children share their parent's
   map tiles until they write;
5. each particle's map integrates the scan at its pose.

The result is the path of the particle with the highest weight at the end.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from station.lidar.grid import L_FREE, L_MAX, L_MIN, L_OCC
from station.lidar.icp import se2_matrix, se2_params
from station.lidar.odometry import relative
from station.lidar.scans import FloatArray, Scan2D
from station.slam.tiles import TileMap

Pose = tuple[float, float, float]
RES = 0.05
MATCH_POINTS = 60  # end points the likelihood is scored on (every n-th beam)
MAX_RANGE = 15.0  # m: beams longer than this neither map nor match (GMapping's maxUrange)
MARGIN_M = 0.5  # around a scan's dense patch
LL_NEAR, LL_UNKNOWN, LL_FREE = -0.7, -2.0, -3.5  # log-likelihood of an end point (on a wall: 0)
SEARCH_M = 2.5  # the step's search: translations within this of the odometry's (m)
SEARCH_CELL = 4  # ... on a grid of this many cells (20 cm)
SEARCH_DEG = 20.0  # ... headings within this (deg) in SEARCH_STEP_DEG steps
SEARCH_STEP_DEG = 2.0
# a searched pose replaces the odometry's when its mean log-likelihood per point is
# better by STEP_TIE + STEP_PER_M per metre between them: corridors and rows of doors
# repeat every metre or two, and a map slightly off prefers a repeat by a few hundredths
STEP_TIE = 0.1
STEP_PER_M = 0.1


@dataclass
class Particle:
    pose: Pose
    map: TileMap
    path: list[Pose] = field(default_factory=list)  # pose at every scan
    logw: float = 0.0
    local: _Local | None = field(default=None, repr=False)  # its map near this scan


@dataclass
class RbpfResult:
    poses: FloatArray
    neff: list[float]
    resamples: int
    updates: list[int]  # scans at which the filter updated
    map_bytes: int


def _compose(a: Pose, b: Pose) -> Pose:
    return se2_params(se2_matrix(*a) @ se2_matrix(*b))


class _Local:
    """A particle's map around one scan, dense: the likelihood field and the update.

    The patch covers the scan's end points at the guess plus ``MARGIN_M``;
    matching moves the pose by centimetres, so the update at the matched pose
    lands in it too (a beam leaving it is cut at its edge).
    """

    def __init__(self, tm: TileMap, guess: Pose, pts: FloatArray, margin: float = MARGIN_M) -> None:
        c, s = math.cos(guess[2]), math.sin(guess[2])
        wx = guess[0] + c * pts[:, 0] - s * pts[:, 1]
        wy = guess[1] + s * pts[:, 0] + c * pts[:, 1]
        m = int(margin / RES)
        self.x0 = math.floor(min(wx.min(), guess[0]) / RES) - m
        self.y0 = math.floor(min(wy.min(), guess[1]) / RES) - m
        self.w = math.floor(max(wx.max(), guess[0]) / RES) + m - self.x0
        self.h = math.floor(max(wy.max(), guess[1]) / RES) + m - self.y0
        self.tm = tm
        self.lo = tm.patch(self.x0, self.y0, self.w, self.h)
        occ = self.lo > 0
        near = occ.copy()  # 3 x 3 maximum by shifted slices (separable)
        near[1:] |= occ[:-1]
        near[:-1] |= occ[1:]
        row = near.copy()
        near[:, 1:] |= row[:, :-1]
        near[:, :-1] |= row[:, 1:]
        # an end point in space the map has seen free contradicts it; one in unknown
        # space (a new room) only fails to confirm it
        f = np.where(self.lo < 0, np.float32(LL_FREE), np.float32(LL_UNKNOWN))
        f[near] = LL_NEAR
        f[occ] = 0.0
        self.logf = f

    def cells(self, x: FloatArray, y: FloatArray) -> tuple[np.ndarray, np.ndarray]:
        # minimum / maximum in place: np.clip's wrapper costs more than the work here
        ix = np.floor(x * (1 / RES)).astype(np.intp)
        iy = np.floor(y * (1 / RES)).astype(np.intp)
        ix -= self.x0
        iy -= self.y0
        np.minimum(np.maximum(ix, 0, out=ix), self.w - 1, out=ix)
        np.minimum(np.maximum(iy, 0, out=iy), self.h - 1, out=iy)
        return ix, iy

    def score(self, poses: FloatArray, pts: FloatArray) -> FloatArray:
        """Log-likelihood of ``pts`` (sensor frame) at each of ``poses`` (k x 3)."""
        c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
        ix, iy = self.cells(
            poses[:, 0:1] + c * pts[:, 0] - s * pts[:, 1],
            poses[:, 1:2] + s * pts[:, 0] + c * pts[:, 1],
        )
        return np.asarray(self.logf.ravel()[iy * self.w + ix].sum(axis=1), dtype=np.float64)

    def integrate(self, pose: Pose, pts: FloatArray, rays: FloatArray | None = None) -> None:
        """The scan at ``pose`` into the map: cells along beams free, end cells occupied.

        ``rays`` are the beams' sample points in the sensor frame (:func:`beam_samples`),
        the same for every particle, so computed once per scan.
        """
        if rays is None:
            rays = beam_samples(pts)
        c, s = math.cos(pose[2]), math.sin(pose[2])
        fx, fy = self.cells(
            pose[0] + c * rays[0] - s * rays[1], pose[1] + s * rays[0] + c * rays[1]
        )
        ox, oy = self.cells(
            pose[0] + c * pts[:, 0] - s * pts[:, 1], pose[1] + s * pts[:, 0] + c * pts[:, 1]
        )
        # one byte per cell (free 1, end 2; an end cell is not also cleared by its own
        # scan): a float delta over the whole patch cost three times as much
        code = np.zeros(self.h * self.w, dtype=np.int8)
        code[fy * self.w + fx] = 1
        code[oy * self.w + ox] = 2
        idx = np.flatnonzero(code != 0)  # (nonzero on bool is several times faster than int8)
        lo = self.lo.reshape(-1)
        lo[idx] = np.clip(lo[idx] + _DELTA[code[idx]], L_MIN, L_MAX)
        self.tm.write_cells(self.x0, self.y0, self.lo, idx)


_DELTA = np.array([0.0, L_FREE, L_OCC], dtype=np.float32)


def beam_samples(pts: FloatArray) -> FloatArray:
    """Points every cell along each beam from the sensor (0 included, the end excluded), 2 x n."""
    n = np.maximum((np.hypot(pts[:, 0], pts[:, 1]) / RES).astype(np.intp), 1)
    f = np.repeat(n, n)
    f = (np.arange(len(f)) - np.repeat(np.cumsum(n) - n, n)) / f  # 0..1 along each beam
    b = np.repeat(np.arange(len(pts)), n)
    return np.vstack((f * pts[b, 0], f * pts[b, 1]))


_STEPS = np.array([(dx, dy, dt) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dt in (-1, 0, 1)])


def _hill_climb(fld: _Local, start: Pose, pts: FloatArray) -> tuple[Pose, float]:
    best = np.array(start, dtype=np.float64)
    best_s = float(fld.score(best[None], pts)[0])
    step = np.array([0.1, 0.1, math.radians(2.0)])
    for _ in range(5):  # step sizes 10 cm / 2 deg down to 0.6 cm / 0.125 deg
        for _ in range(6):
            cand = best + _STEPS * step
            sc = fld.score(cand, pts)
            k = int(np.argmax(sc))
            if sc[k] <= best_s + 1e-9:
                break
            best, best_s = cand[k], float(sc[k])
        step = step / 2
    return (float(best[0]), float(best[1]), float(best[2])), best_s


def _search(fld: _Local, guess: Pose, pts: FloatArray) -> list[Pose]:
    """Starts for the hill climb from a grid search of poses around ``guess``.

    Headings within ``SEARCH_DEG`` in ``SEARCH_STEP_DEG`` steps, translations within
    ``SEARCH_M`` on a grid of ``SEARCH_CELL`` cells, each pose scored on the
    field's maximum over the grid's block (an upper bound of the poses the
    hill climb can reach from it, as real-time correlative scan matching's
    coarse level). The best poses apart from each other are kept.
    """
    from scipy.ndimage import maximum_filter

    upper = maximum_filter(fld.logf, size=SEARCH_CELL + 1)
    n = int(SEARCH_M / (SEARCH_CELL * RES))
    off = np.arange(-n, n + 1) * SEARCH_CELL
    heads = guess[2] + np.radians(np.arange(-SEARCH_DEG, SEARCH_DEG + 1e-9, SEARCH_STEP_DEG))
    c, s = np.cos(heads)[:, None], np.sin(heads)[:, None]
    ix = np.floor((guess[0] + c * pts[:, 0] - s * pts[:, 1]) / RES).astype(np.intp) - fld.x0
    iy = np.floor((guess[1] + s * pts[:, 0] + c * pts[:, 1]) / RES).astype(np.intp) - fld.y0
    gx = np.clip(ix[:, :, None] + off, 0, fld.w - 1)  # headings x points x offsets
    gy = np.clip(iy[:, :, None] + off, 0, fld.h - 1)
    tot = upper[gy[:, :, :, None], gx[:, :, None, :]].sum(axis=1)  # heading, dy, dx
    found: list[tuple[int, int, int]] = []
    for flat in np.argsort(-tot, axis=None)[:200]:
        k, a, b = (int(v) for v in np.unravel_index(int(flat), tot.shape))
        if all(abs(k - k2) > 1 or abs(a - a2) > 1 or abs(b - b2) > 1 for k2, a2, b2 in found):
            found.append((k, a, b))
        if len(found) == 4:
            break
    return [
        (guess[0] + off[b] * RES, guess[1] + off[a] * RES, float(heads[k])) for k, a, b in found
    ]


def _robust_step(
    lead: Particle,
    step: Pose,
    pts: FloatArray,
    sub: FloatArray,
    cv: Pose | None,
    search: bool = True,
) -> Pose:
    """The odometry step, corrected by matching against the leading particle's map.

    The hill climb's basin is some tens of centimetres; a front end that
    lands a corridor's step a metre off (zero motion fits a scan-to-scan
    match as well as the true step) or turned round is beyond it, though
    the map, which has seen more than the last scan, tells them apart.
    A searched pose replaces the odometry's only when it scores
    ``STEP_TIE`` per point better, so where the map cannot tell (a corridor
    seen for the first time) the odometry decides, as in GMapping.
    """
    guess = _compose(lead.pose, step)
    fld = _Local(lead.map, guess, pts, margin=SEARCH_M + MARGIN_M)
    base, base_s = _hill_climb(fld, guess, sub)
    best, best_s = base, base_s
    if cv is not None:
        # constant velocity, the filter's own last step: where the map cannot tell (a
        # corridor) a front end may say "no motion" after the robot moved a metre
        p, sc = _hill_climb(fld, _compose(lead.pose, cv), sub)
        if sc > base_s:
            base, base_s, best, best_s = p, sc, p, sc
    # (every heading was tried too: it turned corridors round as often as it mended a turn)
    # a step the front end verified is not searched: on ACES the search swapped good steps
    # for a repeat of the corridor a metre on (ATE 8.3 m with it, 1.4 m without)
    for start in _search(fld, guess, sub) if search else []:
        p, sc = _hill_climb(fld, start, sub)
        if sc > best_s:
            best, best_s = p, sc
    lead.local = fld
    need = STEP_TIE + STEP_PER_M * math.hypot(best[0] - base[0], best[1] - base[1])
    if best_s < base_s + need * len(sub):
        best = base
    return relative(lead.pose, best)


def rbpf_slam(
    scans: list[Scan2D],
    odometry: FloatArray,
    *,
    particles: int = 30,
    seed: int = 0,
    update_m: float = 0.2,
    update_deg: float = 10.0,
    noise: tuple[float, float, float, float] = (0.1, 0.1, 0.1, 0.1),
    robust: bool = True,
    flagged: list[bool] | None = None,
    t_ns: np.ndarray | None = None,
    update_s: float = 0.9,
    progress: Callable[[int, int], None] | None = None,
) -> RbpfResult:
    """Run the filter over ``scans`` with odometry poses ``odometry`` (one per scan).

    ``noise`` is GMapping's (srr, srt, str, stt): translation noise per metre
    moved and per radian turned, rotation noise per metre and per radian.
    ``flagged`` (per match k -> k + 1: its fit check failed) limits the step's
    grid search to the updates whose steps hold an unverified match.
    """
    rng = np.random.default_rng(seed)
    pts_all = []
    for scan in scans:
        xy = scan.points()
        pts_all.append(xy[np.hypot(xy[:, 0], xy[:, 1]) <= MAX_RANGE])
    first = TileMap(RES)
    start: Pose = (float(odometry[0, 0]), float(odometry[0, 1]), float(odometry[0, 2]))
    if len(pts_all[0]):
        _Local(first, start, pts_all[0]).integrate(start, pts_all[0])
    ps = [Particle(start, first.child() if i else first, [start]) for i in range(particles)]
    neff: list[float] = []
    updates = [0]
    resamples = 0
    last_odom: Pose = start
    last_k = 0  # the scan of the last update
    last_t = 0 if t_ns is None else int(t_ns[0])
    cv: Pose | None = None  # the last update's step, when it was one scan before
    srr, srt, str_, stt = noise
    for k in range(1, len(scans)):
        step = relative(last_odom, tuple(odometry[k]))
        dist, turn = math.hypot(step[0], step[1]), abs(step[2])
        # GMapping's linearUpdate / angularUpdate / temporalUpdate: a dense session
        # updates every 0.2 m or 10 deg, a keyframed log (a scan a second or more) every scan
        recent = t_ns is None or int(t_ns[k]) - last_t < update_s * 1e9
        if dist < update_m and turn < math.radians(update_deg) and recent and k != len(scans) - 1:
            cv = None
            for p in ps:
                p.path.append(_compose(p.pose, relative(last_odom, tuple(odometry[k]))))
            if progress is not None:
                progress(k + 1, len(scans))
            continue
        last_odom = (float(odometry[k, 0]), float(odometry[k, 1]), float(odometry[k, 2]))
        last_t = 0 if t_ns is None else int(t_ns[k])
        pts = pts_all[k]
        sub = pts[:: max(1, len(pts) // MATCH_POINTS)]
        if len(sub) >= 10 and robust:
            lead = max(ps, key=lambda p: p.logw)
            # search only where a match since the last update failed its fit check (or
            # when nothing checked the odometry)
            doubt = flagged is None or any(flagged[last_k:k])
            step = _robust_step(lead, step, pts, sub, cv, search=doubt)
        last_k = k
        cv = step
        st = (srr * dist + srt * turn, srr * dist + srt * turn, str_ * dist + stt * turn)
        for p in ps:
            drawn = (
                step[0] + rng.normal(0, st[0]),
                step[1] + rng.normal(0, st[1]),
                step[2] + rng.normal(0, st[2]),
            )
            guess = _compose(p.pose, drawn)
            if p.local is None:  # (the leading particle's is there from the step's search)
                p.local = _Local(p.map, guess, pts) if len(pts) else None
            if p.local is not None and len(sub) >= 10:
                p.pose, ll = _hill_climb(p.local, guess, sub)
                p.logw += ll / max(len(sub), 1) * 10.0  # tempered: scans are not independent
            else:
                p.pose = guess
        w = np.array([p.logw for p in ps])
        w = np.exp(w - w.max())
        w /= w.sum()
        n_eff = float(1.0 / np.sum(w * w))
        neff.append(n_eff)
        if n_eff < particles / 2:
            resamples += 1
            pos = (rng.random() + np.arange(particles)) / particles
            pick = np.searchsorted(np.cumsum(w), pos)
            pick = np.minimum(pick, particles - 1)
            taken: set[int] = set()
            new = []
            for i in pick:
                src = ps[int(i)]
                # the first child keeps the parent's map; the others share its tiles
                m = src.map if int(i) not in taken else src.map.child()
                taken.add(int(i))
                child = Particle(src.pose, m, list(src.path), 0.0)
                # the parent's dense patch is reused only by the child keeping its map
                child.local = src.local if m is src.map else None
                new.append(child)
            ps = new
        else:
            for p, wi in zip(ps, w, strict=True):
                p.logw = math.log(max(float(wi), 1e-300))
        rays = beam_samples(pts)
        for p in ps:
            if len(pts):
                local = p.local if p.local is not None else _Local(p.map, p.pose, pts)
                local.integrate(p.pose, pts, rays)
            p.local = None
            p.path.append(p.pose)
        updates.append(k)
        if progress is not None:
            progress(k + 1, len(scans))
    best = max(ps, key=lambda p: p.logw)
    shared_bytes = sum(
        t.nbytes for t in {id(t): t for p in ps for t in p.map.tiles.values()}.values()
    )
    return RbpfResult(np.array(best.path), neff, resamples, updates, shared_bytes)
