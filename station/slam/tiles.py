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

    def write_cells(self, x0: int, y0: int, patch: np.ndarray, idx: np.ndarray) -> None:
        """Store ``patch`` (cells from ``(x0, y0)``) back into the tiles holding cells ``idx``.

        ``idx`` are the changed cells, flat in ``patch``. Untouched tiles stay shared;
        a touched one is copied first if shared.
        """
        h, w = patch.shape
        tx0, ty0 = x0 // TILE, y0 // TILE
        ntx = (x0 + w - 1) // TILE + 1 - tx0
        rows = idx // w
        hit = np.zeros(((y0 + h - 1) // TILE + 1 - ty0) * ntx, dtype=bool)
        hit[((rows + y0) // TILE - ty0) * ntx + (idx - rows * w + x0) // TILE - tx0] = True
        for flat in np.flatnonzero(hit):
            ty, tx = divmod(int(flat), ntx)
            ty, tx = ty + ty0, tx + tx0
            ax, ay = max(x0, tx * TILE), max(y0, ty * TILE)
            bx, by = min(x0 + w, (tx + 1) * TILE), min(y0 + h, (ty + 1) * TILE)
            t = self._writable((tx, ty))
            t[ay - ty * TILE : by - ty * TILE, ax - tx * TILE : bx - tx * TILE] = patch[
                ay - y0 : by - y0, ax - x0 : bx - x0
            ]
