"""Log-odds occupancy grid from scans and poses; ROS map_server files; map agreement.

The grid is ``log_odds[iy, ix]``: row ``iy`` covers ``y`` in
``[oy + iy * res, oy + (iy + 1) * res)``, column ``ix`` likewise in ``x``, with
``origin = (ox, oy)`` the outer corner of cell (0, 0). Row 0 is the *lowest*
``y``; :func:`save_map_server` flips it so the image's top row is the highest
``y`` (the map_server convention).

Integration is vectorised per scan. Every beam is sampled at ``step_cells``
(half a cell by default) from the sensor to its end; each cell any sample of
the scan falls in gets one free update, each cell a beam ends in gets one
occupied update instead (an end cell is never also cleared by the same scan,
even when another beam passes through it). So a cell is updated at most once
a scan, whatever the beam density near the sensor. A no-return beam
(range 0) only clears, up to ``no_return_range`` (the scan's ``max_range``
unless given). Samples and end points outside the grid are dropped; log-odds
are clamped to ``[l_min, l_max]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from shared.occupancy_map import read_map_server
from station.lidar.scans import FloatArray, Scan2D

Pose = tuple[float, float, float]
BoolArray = npt.NDArray[np.bool_]

#: log-odds of one hit (p = 0.7) and of one pass-through (p = 0.4)
L_OCC = math.log(0.7 / 0.3)
L_FREE = math.log(0.4 / 0.6)
#: clamp (p ~ 0.018 .. 0.982), so a cell can change its mind after a few scans
L_MIN = -4.0
L_MAX = 4.0

#: map_server thresholds written to the YAML
OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196
PGM_OCCUPIED, PGM_FREE, PGM_UNKNOWN = 0, 254, 205


class OccupancyGrid:
    """A log-odds occupancy grid (see the module docstring for the frame)."""

    def __init__(
        self,
        resolution: float,
        origin: tuple[float, float],
        log_odds: FloatArray,
        *,
        l_occ: float = L_OCC,
        l_free: float = L_FREE,
        l_min: float = L_MIN,
        l_max: float = L_MAX,
    ) -> None:
        if not resolution > 0:
            raise ValueError(f"resolution must be > 0, got {resolution}")
        lo = np.asarray(log_odds, dtype=np.float64)
        if lo.ndim != 2:
            raise ValueError(f"log_odds must be 2-D, got shape {lo.shape}")
        self.resolution = float(resolution)
        self.origin = (float(origin[0]), float(origin[1]))
        self.log_odds: FloatArray = np.ascontiguousarray(lo)
        self.l_occ, self.l_free = float(l_occ), float(l_free)
        self.l_min, self.l_max = float(l_min), float(l_max)

    # ------------------------------------------------------------------ building

    @classmethod
    def empty(
        cls,
        resolution: float,
        extent: tuple[float, float, float, float],
        **params: float,
    ) -> OccupancyGrid:
        """An all-unknown grid covering ``extent = (xmin, ymin, xmax, ymax)`` in metres."""
        xmin, ymin, xmax, ymax = extent
        if not (xmax > xmin and ymax > ymin):
            raise ValueError(f"empty extent {extent}")
        w = max(1, math.ceil((xmax - xmin) / resolution - 1e-9))
        h = max(1, math.ceil((ymax - ymin) / resolution - 1e-9))
        return cls(resolution, (xmin, ymin), np.zeros((h, w)), **params)

    @staticmethod
    def extent_for(
        scans: Sequence[Scan2D], poses: Sequence[Pose], margin: float = 1.0
    ) -> tuple[float, float, float, float]:
        """Bounding box of the poses and every beam's end point, grown by ``margin`` metres.

        No-return beams do not widen it (their clearing is cut at the grid's edge).
        """
        xs: list[FloatArray] = []
        ys: list[FloatArray] = []
        for s, (px, py, pth) in zip(scans, poses, strict=True):
            ok = s.valid
            a = s.angles[ok] + pth
            r = s.ranges[ok]
            xs.append(np.append(px + r * np.cos(a), px))
            ys.append(np.append(py + r * np.sin(a), py))
        if not xs:
            raise ValueError("no scans to size the grid from")
        x, y = np.concatenate(xs), np.concatenate(ys)
        return (
            float(x.min()) - margin,
            float(y.min()) - margin,
            float(x.max()) + margin,
            float(y.max()) + margin,
        )

    @classmethod
    def from_scans(
        cls,
        scans: Sequence[Scan2D],
        poses: Sequence[Pose] | None = None,
        resolution: float = 0.05,
        *,
        extent: tuple[float, float, float, float] | None = None,
        margin: float = 1.0,
        no_return_range: float | None = None,
        step_cells: float = 0.5,
        **params: float,
    ) -> OccupancyGrid:
        """Map ``scans`` seen from ``poses`` (sensor poses; default: each scan's ``pose``).

        ``extent`` (xmin, ymin, xmax, ymax) fixes the area; otherwise it is
        :meth:`extent_for` with ``margin``. ``params`` are the log-odds
        settings (``l_occ``, ``l_free``, ``l_min``, ``l_max``).
        """
        ps = _poses(scans, poses)
        box = extent if extent is not None else cls.extent_for(scans, ps, margin)
        grid = cls.empty(resolution, box, **params)
        for s, p in zip(scans, ps, strict=True):
            grid.integrate(s, p, no_return_range=no_return_range, step_cells=step_cells)
        return grid

    def integrate(
        self,
        scan: Scan2D,
        pose: Pose | None = None,
        *,
        no_return_range: float | None = None,
        step_cells: float = 0.5,
    ) -> None:
        """Add one scan seen from ``pose`` (default ``scan.pose``) to the grid in place."""
        if pose is None:
            if scan.pose is None:
                raise ValueError("the scan has no pose; pass one")
            pose = scan.pose
        if not step_cells > 0:
            raise ValueError("step_cells must be > 0")
        h, w = self.log_odds.shape
        res = self.resolution
        # sensor position and beam directions in cell units
        gx = (pose[0] - self.origin[0]) / res
        gy = (pose[1] - self.origin[1]) / res
        ang = scan.angles + pose[2]
        c, s = np.cos(ang), np.sin(ang)
        valid = scan.valid
        clear = float(scan.max_range if no_return_range is None else no_return_range)
        length = np.where(valid, np.nan_to_num(scan.ranges, nan=0.0), max(clear, 0.0)) / res

        # free samples t = k * step, k = 0.. while t < length (hit beams) or <= length
        # (no-return beams), cut to the part of the ray inside the grid (slab test)
        t0, t1 = _ray_box(gx, gy, c, s, w, h)
        t1 = np.minimum(t1, length)
        k0 = np.ceil(t0 / step_cells)
        k1 = np.where(valid, np.ceil(t1 / step_cells), np.floor(t1 / step_cells) + 1)
        counts = np.maximum(k1 - k0, 0).astype(np.intp)
        total = int(counts.sum())
        lo = self.log_odds.reshape(-1)

        if valid.any():
            hx = gx + length[valid] * c[valid]
            hy = gy + length[valid] * s[valid]
            inside = (hx >= 0) & (hx < w) & (hy >= 0) & (hy < h)
            hit = hy[inside].astype(np.intp) * w + hx[inside].astype(np.intp)
        else:
            hit = np.empty(0, dtype=np.intp)
        before = lo[hit]

        if total:
            starts = np.cumsum(counts) - counts
            # distance of every sample along its beam, in cells
            k = np.arange(total, dtype=np.float64)
            k += np.repeat(k0 - starts, counts)
            k *= step_cells
            # the slab cut keeps every sample inside, so truncation is a valid index
            ix = (np.repeat(c, counts) * k + gx).astype(np.intp)
            k *= np.repeat(s, counts)
            k += gy
            iy = k.astype(np.intp)
            iy *= w
            iy += ix
            # fancy "+=" with repeated indices updates each cell once (the point)
            lo[iy] = np.maximum(lo[iy] + self.l_free, self.l_min)
        if len(hit):
            lo[hit] = np.minimum(before + self.l_occ, self.l_max)

    # ------------------------------------------------------------------ reading

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) = (cells in y, cells in x)."""
        h, w = self.log_odds.shape
        return int(h), int(w)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) in metres."""
        h, w = self.shape
        ox, oy = self.origin
        return ox, oy, ox + w * self.resolution, oy + h * self.resolution

    def probabilities(self) -> FloatArray:
        """Occupancy probability of every cell (0.5 where never observed)."""
        return np.asarray(1.0 / (1.0 + np.exp(-self.log_odds)), dtype=np.float64)

    def occupied(self, threshold: float = OCCUPIED_THRESH) -> BoolArray:
        """Cells with an occupancy probability above ``threshold``."""
        return np.asarray(self.probabilities() > threshold)

    def free(self, threshold: float = FREE_THRESH) -> BoolArray:
        """Cells with an occupancy probability below ``threshold``."""
        return np.asarray(self.probabilities() < threshold)

    def known(self) -> BoolArray:
        """Cells observed at least once (log-odds not 0)."""
        return np.asarray(self.log_odds != 0)

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """(row, column) of the cell holding the point (x, y); may be outside the grid."""
        return (
            math.floor((y - self.origin[1]) / self.resolution),
            math.floor((x - self.origin[0]) / self.resolution),
        )

    def cell_centres(self, cells: BoolArray) -> FloatArray:
        """Centres (N x 2, metres) of the cells where ``cells`` is true."""
        iy, ix = np.nonzero(cells)
        return np.column_stack(
            (
                self.origin[0] + (ix + 0.5) * self.resolution,
                self.origin[1] + (iy + 0.5) * self.resolution,
            )
        ).astype(np.float64)


def _poses(scans: Sequence[Scan2D], poses: Sequence[Pose] | None) -> list[Pose]:
    if poses is not None:
        if len(poses) != len(scans):
            raise ValueError(f"{len(scans)} scans but {len(poses)} poses")
        return [(float(p[0]), float(p[1]), float(p[2])) for p in poses]
    out: list[Pose] = []
    for i, s in enumerate(scans):
        if s.pose is None:
            raise ValueError(f"scan {i} has no pose; pass poses")
        out.append(s.pose)
    return out


def _ray_box(
    gx: float, gy: float, c: FloatArray, s: FloatArray, w: int, h: int
) -> tuple[FloatArray, FloatArray]:
    """Entry and exit distance (cells) of rays from (gx, gy) along (c, s) through the grid.

    The box is shrunk by a hair so that truncating a sample gives a valid index.
    """
    eps = 1e-6
    lo_x, hi_x, lo_y, hi_y = eps, w - eps, eps, h - eps
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_c, inv_s = 1.0 / c, 1.0 / s
        ax, bx = (lo_x - gx) * inv_c, (hi_x - gx) * inv_c
        ay, by = (lo_y - gy) * inv_s, (hi_y - gy) * inv_s
    inx = lo_x <= gx <= hi_x
    iny = lo_y <= gy <= hi_y
    # a ray parallel to an axis: unbounded along it if inside that slab, empty if not
    big = np.inf
    txmin = np.where(c == 0, -big if inx else big, np.minimum(ax, bx))
    txmax = np.where(c == 0, big if inx else -big, np.maximum(ax, bx))
    tymin = np.where(s == 0, -big if iny else big, np.minimum(ay, by))
    tymax = np.where(s == 0, big if iny else -big, np.maximum(ay, by))
    t0 = np.maximum(np.maximum(txmin, tymin), 0.0)
    t1 = np.minimum(txmax, tymax)
    return t0, t1


# ---------------------------------------------------------------------- map_server


def save_map_server(
    grid: OccupancyGrid, folder: Path | str, name: str = "map"
) -> tuple[Path, Path]:
    """Write ``name.pgm`` (P5) and ``name.yaml`` in ROS map_server format; return both paths.

    0 = occupied (p > 0.65), 254 = free (p < 0.196), 205 = unknown; the image's
    top row is the grid's highest ``y``.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    p = grid.probabilities()
    img = np.full(p.shape, PGM_UNKNOWN, dtype=np.uint8)
    img[p < FREE_THRESH] = PGM_FREE
    img[p > OCCUPIED_THRESH] = PGM_OCCUPIED
    img = np.ascontiguousarray(img[::-1])
    h, w = grid.shape
    pgm = folder / f"{name}.pgm"
    pgm.write_bytes(
        f"P5\n# odomlab occupancy grid, resolution {grid.resolution} m\n{w} {h}\n255\n".encode(
            "ascii"
        )
        + img.tobytes()
    )
    yml = folder / f"{name}.yaml"
    yml.write_text(
        f"image: {pgm.name}\n"
        f"resolution: {grid.resolution!r}\n"
        f"origin: [{grid.origin[0]!r}, {grid.origin[1]!r}, 0.0]\n"
        "negate: 0\n"
        f"occupied_thresh: {OCCUPIED_THRESH}\n"
        f"free_thresh: {FREE_THRESH}\n",
        encoding="ascii",
    )
    return pgm, yml


def load_map_server(yaml_path: Path | str) -> OccupancyGrid:
    """Read a map_server YAML + image back into a grid (trinary, like map_server).

    Occupied cells get log-odds ``L_MAX``, free ones ``L_MIN``, the rest 0
    (unknown), so saving the result again gives the same image.
    """
    m = read_map_server(yaml_path)
    lo = np.zeros(m.p.shape)
    lo[m.p > m.occupied_thresh] = L_MAX
    lo[m.p < m.free_thresh] = L_MIN
    return OccupancyGrid(m.resolution, m.origin, lo)


# ---------------------------------------------------------------------- picture


def save_png(
    grid: OccupancyGrid,
    path: Path | str,
    trajectory_xy: npt.ArrayLike | None = None,
    *,
    title: str | None = None,
    dpi: int = 150,
    links: Sequence[tuple[npt.ArrayLike, npt.ArrayLike]] = (),
) -> Path:
    """The map in grey (black occupied, white free, mid-grey unknown), trajectory in red.

    Drawn without matplotlib (:mod:`station.lidar.map_picture`: 15x less CPU).
    """
    from station.lidar.map_picture import render_map

    grey = np.rint((1.0 - grid.probabilities()) * 255).astype(np.uint8)
    xy = None
    if trajectory_xy is not None:
        xy = np.asarray(trajectory_xy, dtype=np.float64).reshape(-1, 2)
    return render_map(grey, grid.extent, Path(path), xy, title=title, dpi=dpi, links=links)


# ---------------------------------------------------------------------- agreement


def map_agreement(
    a: OccupancyGrid,
    b: OccupancyGrid,
    tolerance_cells: int = 1,
    threshold: float = OCCUPIED_THRESH,
) -> tuple[float, float]:
    """(a_in_b, b_in_a): share of a's occupied cells within ``tolerance_cells`` of b's, and back.

    "Within" is the square (8-neighbour) distance in cells. Both grids need
    the same resolution; b's occupied cells are put into a's lattice by their
    centres, so origins may differ. A grid with no occupied cell gives nan.
    """
    from scipy.ndimage import binary_dilation

    if not math.isclose(a.resolution, b.resolution, rel_tol=1e-9):
        raise ValueError(f"resolutions differ: {a.resolution} vs {b.resolution}")
    if tolerance_cells < 0:
        raise ValueError("tolerance_cells must be >= 0")
    res = a.resolution
    ay, ax_ = np.nonzero(a.occupied(threshold))
    cb = b.cell_centres(b.occupied(threshold))
    bx = np.floor((cb[:, 0] - a.origin[0]) / res).astype(np.intp)
    by = np.floor((cb[:, 1] - a.origin[1]) / res).astype(np.intp)
    if len(ax_) == 0 or len(bx) == 0:
        return (
            float("nan") if len(ax_) == 0 else 0.0,
            float("nan") if len(bx) == 0 else 0.0,
        )
    # one common lattice covering both sets of cells, padded by the tolerance
    pad = tolerance_cells
    x0 = min(int(ax_.min()), int(bx.min())) - pad
    y0 = min(int(ay.min()), int(by.min())) - pad
    w = max(int(ax_.max()), int(bx.max())) - x0 + pad + 1
    h = max(int(ay.max()), int(by.max())) - y0 + pad + 1
    ma = np.zeros((h, w), dtype=bool)
    mb = np.zeros((h, w), dtype=bool)
    ma[ay - y0, ax_ - x0] = True
    mb[by - y0, bx - x0] = True
    if tolerance_cells:
        st = np.ones((2 * tolerance_cells + 1,) * 2, dtype=bool)
        da, db = binary_dilation(ma, st), binary_dilation(mb, st)
    else:
        da, db = ma, mb
    return float(np.mean(db[ma])), float(np.mean(da[mb]))
