"""Occupancy grid: synthetic beams, the real ACES log, map_server files, map agreement."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from station.lidar.carmen import read_carmen
from station.lidar.grid import (
    OccupancyGrid,
    load_map_server,
    map_agreement,
    save_map_server,
    save_png,
)
from station.lidar.scans import Scan2D
from tests.conftest import need

CARMEN = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"
ACES = CARMEN / "aces-corrected.log.gz"


@pytest.fixture(scope="module")
def aces_grid() -> OccupancyGrid:
    log = read_carmen(need(ACES))
    return OccupancyGrid.from_scans(log.scans, resolution=0.05)


def _cell(g: OccupancyGrid, x: float, y: float) -> tuple[int, int]:
    iy, ix = g.cell_of(x, y)
    assert 0 <= iy < g.shape[0] and 0 <= ix < g.shape[1]
    return iy, ix


def test_wall_cells_are_occupied_and_the_space_before_free() -> None:
    wall_x = 2.03  # not on a cell border
    ang = np.radians(np.arange(-20.0, 20.5, 1.0))
    scan = Scan2D(0, ang, wall_x / np.cos(ang), max_range=8.0)
    g = OccupancyGrid.empty(0.1, (-0.5, -1.5, 3.0, 1.5))
    for _ in range(5):  # enough pass-throughs to fall below the free threshold
        g.integrate(scan, (0.0, 0.0, 0.0))
    occ, free = g.occupied(), g.free()
    hits = scan.points()
    for x, y in hits:
        assert occ[_cell(g, x, y)], (x, y)
    # occupied cells are exactly the wall's column
    iy, ix = np.nonzero(occ)
    assert set(ix.tolist()) == {g.cell_of(wall_x, 0.0)[1]}
    assert len(iy) == len({g.cell_of(x, y) for x, y in hits})
    # along the centre beam: free from the sensor up to the wall, unknown behind it
    for x in np.arange(0.05, 1.95, 0.1):
        assert free[_cell(g, float(x), 0.0)], x
    assert not g.known()[_cell(g, 2.5, 0.0)]
    assert not g.known()[_cell(g, 1.0, 1.2)]  # outside the fan
    p = g.probabilities()
    assert np.all((p > 0) & (p < 1))
    assert g.log_odds.max() <= g.l_max and g.log_odds.min() >= g.l_min


def test_no_return_beam_only_clears_up_to_max_range() -> None:
    scan = Scan2D(0, np.array([math.pi / 2]), np.array([0.0]), max_range=1.0)
    g = OccupancyGrid.empty(0.1, (-1.0, -1.0, 1.0, 2.0))
    g.integrate(scan, (0.05, 0.05, 0.0))
    assert not g.occupied(0.5).any()
    known = g.known()
    assert np.all(g.log_odds[known] < 0)
    col = g.cell_of(0.05, 0.0)[1]
    assert set(np.nonzero(known)[1].tolist()) == {col}
    rows = np.nonzero(known[:, col])[0]
    assert rows.min() == g.cell_of(0.0, 0.05)[0]
    assert rows.max() == g.cell_of(0.0, 1.05)[0]  # the sensor is at y = 0.05
    # a shorter clearing range on request
    g2 = OccupancyGrid.empty(0.1, (-1.0, -1.0, 1.0, 2.0))
    g2.integrate(scan, (0.05, 0.05, 0.0), no_return_range=0.5)
    assert np.nonzero(g2.known()[:, col])[0].max() == g2.cell_of(0.0, 0.55)[0]


def test_extent_from_poses_and_ranges() -> None:
    ang = np.array([0.0, math.pi / 2])
    scans = [Scan2D(0, ang, np.array([2.0, 0.0]), 8.0, pose=(1.0, 1.0, 0.0))]
    g = OccupancyGrid.from_scans(scans, resolution=0.1, margin=0.5)
    xmin, ymin, xmax, ymax = g.extent
    assert xmin == pytest.approx(0.5) and ymin == pytest.approx(0.5)
    assert xmax >= 3.5 - 1e-9 and ymax >= 1.5 - 1e-9
    assert g.occupied()[g.cell_of(3.0, 1.0)]
    # the no-return beam cleared up to the grid's edge, without widening the grid
    assert g.known()[g.cell_of(1.0, ymax - 0.05)]


def test_aces_map_round_trips_through_map_server_files(
    aces_grid: OccupancyGrid, tmp_path: Path
) -> None:
    g = aces_grid
    assert g.occupied().sum() > 5000 and g.free().sum() > 100_000
    pgm, yml = save_map_server(g, tmp_path, "aces")
    assert pgm.read_bytes().startswith(b"P5\n")
    text = yml.read_text()
    for key in ("image: aces.pgm", "negate: 0", "occupied_thresh: 0.65", "free_thresh: 0.196"):
        assert key in text
    back = load_map_server(yml)
    assert back.resolution == g.resolution
    assert back.origin == pytest.approx(g.origin, abs=1e-12)
    assert back.shape == g.shape
    assert np.array_equal(back.occupied(), g.occupied())
    assert np.array_equal(back.free(), g.free())
    assert np.array_equal(back.known(), g.occupied() | g.free())
    # map_server's image: top row is the highest y
    img = np.frombuffer(pgm.read_bytes()[-g.shape[0] * g.shape[1] :], dtype=np.uint8)
    img = img.reshape(g.shape)
    assert set(np.unique(img).tolist()) <= {0, 205, 254}
    assert np.array_equal(img[0] == 0, g.occupied()[-1])
    xy = np.array([s.pose[:2] for s in read_carmen(ACES).scans if s.pose is not None])
    png = save_png(g, tmp_path / "aces.png", xy)
    assert png.stat().st_size > 10_000


def test_map_agreement_self_and_shifted(aces_grid: OccupancyGrid) -> None:
    g = aces_grid
    assert map_agreement(g, g) == (1.0, 1.0)
    r = g.resolution
    shifted = OccupancyGrid(r, (g.origin[0] + 3 * r, g.origin[1] + 3 * r), g.log_odds.copy())
    a_in_b, b_in_a = map_agreement(g, shifted)
    print(f"ACES map vs itself shifted 3 cells: {a_in_b:.3f} / {b_in_a:.3f}")
    assert a_in_b < 0.5 and b_in_a < 0.5
    # one cell of shift is within the tolerance; different origins are resampled
    one = OccupancyGrid(r, (g.origin[0] + r, g.origin[1] - 7 * r), g.log_odds.copy())
    moved = OccupancyGrid(r, (g.origin[0], g.origin[1] - 8 * r), g.log_odds.copy())
    assert map_agreement(one, moved) == (1.0, 1.0)
    with pytest.raises(ValueError, match="resolutions differ"):
        map_agreement(g, OccupancyGrid(0.1, g.origin, g.log_odds))
