"""Rao-Blackwellized particle filter SLAM in the manner of GMapping (seed 002's SLAM).

Each particle carries a pose, its path and its own map (a copy-on-write
:class:`~station.slam.tiles.TileMap`). At every map update (the robot moved
``update_m`` or turned ``update_deg`` since the last one, as GMapping's
linearUpdate / angularUpdate):

1. proposal: the odometry step (the front end's, which comes from the chosen
   odometry method) is applied with noise drawn around it, then refined by
   scan matching against the particle's *own* map: a hill climb over
   (x, y, theta) on the scan's likelihood, all candidate poses of a step
   scored at once (numpy), with steps halving;
2. weight: the scan's likelihood at the matched pose (each end point scored
   by the map's blurred occupancy there, as a likelihood field), times the
   particle's previous weight;
3. resampling (low variance) only when the effective number of particles
   ``1 / sum(w^2)`` falls below half of them; children share their parent's
   map tiles until they write;
4. each particle's map integrates the scan at its pose.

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

    def __init__(self, tm: TileMap, guess: Pose, pts: FloatArray) -> None:
        c, s = math.cos(guess[2]), math.sin(guess[2])
        wx = guess[0] + c * pts[:, 0] - s * pts[:, 1]
        wy = guess[1] + s * pts[:, 0] + c * pts[:, 1]
        m = int(MARGIN_M / RES)
        self.x0 = math.floor(min(wx.min(), guess[0]) / RES) - m
        self.y0 = math.floor(min(wy.min(), guess[1]) / RES) - m
        self.w = math.floor(max(wx.max(), guess[0]) / RES) + m - self.x0
        self.h = math.floor(max(wy.max(), guess[1]) / RES) + m - self.y0
        self.tm = tm
        self.lo = tm.patch(self.x0, self.y0, self.w, self.h)
        occ = (self.lo > 0).astype(np.float32)
        near = occ.copy()  # 3 x 3 maximum by shifted slices (separable)
        near[1:] = np.maximum(near[1:], occ[:-1])
        near[:-1] = np.maximum(near[:-1], occ[1:])
        row = near.copy()
        near[:, 1:] = np.maximum(near[:, 1:], row[:, :-1])
        near[:, :-1] = np.maximum(near[:, :-1], row[:, 1:])
        self.logf = np.log(0.05 + np.maximum(occ, 0.5 * near))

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

    def integrate(self, pose: Pose, pts: FloatArray) -> None:
        """The scan at ``pose`` into the map: cells along beams free, end cells occupied."""
        c, s = math.cos(pose[2]), math.sin(pose[2])
        wx = pose[0] + c * pts[:, 0] - s * pts[:, 1]
        wy = pose[1] + s * pts[:, 0] + c * pts[:, 1]
        n = np.maximum((np.hypot(pts[:, 0], pts[:, 1]) / RES).astype(np.intp), 1)
        f = np.repeat(n, n)
        f = (np.arange(len(f)) - np.repeat(np.cumsum(n) - n, n)) / f  # 0..1 along each beam
        b = np.repeat(np.arange(len(pts)), n)
        fx, fy = self.cells(pose[0] + f * (wx[b] - pose[0]), pose[1] + f * (wy[b] - pose[1]))
        ox, oy = self.cells(wx, wy)
        delta = np.zeros_like(self.lo)
        delta[fy, fx] = L_FREE
        delta[oy, ox] = L_OCC  # an end cell is not also cleared by its own scan
        touched = delta != 0
        self.lo[touched] = np.clip(self.lo[touched] + delta[touched], L_MIN, L_MAX)
        self.tm.write_patch(self.x0, self.y0, self.lo, touched)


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


def rbpf_slam(
    scans: list[Scan2D],
    odometry: FloatArray,
    *,
    particles: int = 30,
    seed: int = 0,
    update_m: float = 0.2,
    update_deg: float = 10.0,
    noise: tuple[float, float, float, float] = (0.1, 0.1, 0.1, 0.1),
    progress: Callable[[int, int], None] | None = None,
) -> RbpfResult:
    """Run the filter over ``scans`` with odometry poses ``odometry`` (one per scan).

    ``noise`` is GMapping's (srr, srt, str, stt): translation noise per metre
    moved and per radian turned, rotation noise per metre and per radian.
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
    srr, srt, str_, stt = noise
    for k in range(1, len(scans)):
        step = relative(last_odom, tuple(odometry[k]))
        dist, turn = math.hypot(step[0], step[1]), abs(step[2])
        if dist < update_m and turn < math.radians(update_deg) and k != len(scans) - 1:
            for p in ps:
                p.path.append(_compose(p.pose, relative(last_odom, tuple(odometry[k]))))
            if progress is not None:
                progress(k + 1, len(scans))
            continue
        last_odom = (float(odometry[k, 0]), float(odometry[k, 1]), float(odometry[k, 2]))
        pts = pts_all[k]
        sub = pts[:: max(1, len(pts) // MATCH_POINTS)]
        st = (srr * dist + srt * turn, srr * dist + srt * turn, str_ * dist + stt * turn)
        for p in ps:
            drawn = (
                step[0] + rng.normal(0, st[0]),
                step[1] + rng.normal(0, st[1]),
                step[2] + rng.normal(0, st[2]),
            )
            guess = _compose(p.pose, drawn)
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
        for p in ps:
            if len(pts):
                local = p.local if p.local is not None else _Local(p.map, p.pose, pts)
                local.integrate(p.pose, pts)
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
