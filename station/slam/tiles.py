"""A log-odds grid stored as square tiles that particles share until they write (copy on write).

After resampling many particles descend from one; they start with the same
map, so each child takes its parent's tile table (a dict of references, a
few hundred entries) and copies a tile only when it first writes to it.
Thirty particles then cost about the map of one plus the tiles each changed
since the last resampling, not thirty maps.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from station.lidar.grid import L_FREE, L_MAX, L_MIN, L_OCC

TILE = 64  # cells a side
Key = tuple[int, int]


class TileMap:
    def __init__(self, resolution: float) -> None:
        self.res = resolution
        self.tiles: dict[Key, npt.NDArray[np.float32]] = {}
        self.owned: set[Key] = set()  # tiles only this map refers to (writable in place)

    def child(self) -> TileMap:
        """A map equal to this one sharing every tile; both copy a tile before writing."""
        c = TileMap(self.res)
        c.tiles = dict(self.tiles)
        self.owned.clear()
        return c

    def _writable(self, key: Key) -> npt.NDArray[np.float32]:
        t = self.tiles.get(key)
        if t is None:
            t = np.zeros((TILE, TILE), dtype=np.float32)
        elif key not in self.owned:
            t = t.copy()
        self.tiles[key] = t
        self.owned.add(key)
        return t

    def update(self, ix: np.ndarray, iy: np.ndarray, delta: float) -> None:
        """Add ``delta`` once to each of the cells (global indices), clamped."""
        if len(ix) == 0:
            return
        tx, ty = ix // TILE, iy // TILE
        flat = (tx.astype(np.int64) << 32) + (ty.astype(np.int64) & 0xFFFFFFFF)
        order = np.argsort(flat, kind="stable")
        flat, ix, iy = flat[order], ix[order], iy[order]
        cuts = np.flatnonzero(np.diff(flat)) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(flat)], strict=True):
            key = (int(ix[a] // TILE), int(iy[a] // TILE))
            t = self._writable(key)
            lx, ly = ix[a:b] - key[0] * TILE, iy[a:b] - key[1] * TILE
            t[ly, lx] = np.clip(t[ly, lx] + delta, L_MIN, L_MAX)

    def patch(self, x0: int, y0: int, w: int, h: int) -> npt.NDArray[np.float32]:
        """Cells ``[y0, y0 + h) x [x0, x0 + w)`` as one dense array (unknown = 0)."""
        out = np.zeros((h, w), dtype=np.float32)
        for ty in range(y0 // TILE, (y0 + h - 1) // TILE + 1):
            for tx in range(x0 // TILE, (x0 + w - 1) // TILE + 1):
                t = self.tiles.get((tx, ty))
                if t is None:
                    continue
                ax, ay = max(x0, tx * TILE), max(y0, ty * TILE)
                bx, by = min(x0 + w, (tx + 1) * TILE), min(y0 + h, (ty + 1) * TILE)
                out[ay - y0 : by - y0, ax - x0 : bx - x0] = t[
                    ay - ty * TILE : by - ty * TILE, ax - tx * TILE : bx - tx * TILE
                ]
        return out

    def integrate(self, pose: tuple[float, float, float], pts: np.ndarray) -> None:
        """A scan (sensor-frame end points) seen from ``pose``: beams free, hits occupied."""
        c, s = np.cos(pose[2]), np.sin(pose[2])
        wx = pose[0] + c * pts[:, 0] - s * pts[:, 1]
        wy = pose[1] + s * pts[:, 0] + c * pts[:, 1]
        r = np.hypot(pts[:, 0], pts[:, 1])
        n = np.maximum((r / (0.5 * self.res)).astype(np.intp), 1)
        f = np.concatenate([np.arange(k) / k for k in n])  # fractions along each beam
        b = np.repeat(np.arange(len(pts)), n)
        fx = np.floor((pose[0] + f * (wx[b] - pose[0])) / self.res).astype(np.int64)
        fy = np.floor((pose[1] + f * (wy[b] - pose[1])) / self.res).astype(np.int64)
        ox = np.floor(wx / self.res).astype(np.int64)
        oy = np.floor(wy / self.res).astype(np.int64)
        occ = np.unique((ox << 32) + (oy & 0xFFFFFFFF))
        free = np.setdiff1d(np.unique((fx << 32) + (fy & 0xFFFFFFFF)), occ, assume_unique=True)
        for cells, delta in ((free, L_FREE), (occ, L_OCC)):
            self.update(cells >> 32, (cells & 0xFFFFFFFF).astype(np.int64) - _wrap(cells), delta)

    def nbytes(self) -> int:
        return sum(t.nbytes for t in self.tiles.values())


def _wrap(cells: np.ndarray) -> np.ndarray:
    # the low 32 bits hold y as unsigned: negative y came back as y + 2**32
    low = cells & 0xFFFFFFFF
    return np.where(low >= 1 << 31, np.int64(1) << 32, 0)
