"""station map: occupancy grids from a session's LiDAR scans and from a real CARMEN log."""

from __future__ import annotations

from pathlib import Path

import pytest

from odomlab_testkit.sessions import SimSessions
from station.lidar.grid import load_map_server, map_agreement
from tests.conftest import station

ACES = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen" / "aces-corrected.log.gz"


def test_map_of_a_simulated_session_from_truth_and_from_odometry(
    tmp_path: Path, sim_sessions: SimSessions
) -> None:
    session = sim_sessions(30, camera=False, seed=4)  # test_lidar_deskew's session
    truth_map, odo_map = tmp_path / "truth", tmp_path / "rotary"
    r = station("map", str(session), "-o", str(truth_map))
    assert r.returncode == 0, r.stderr
    r = station("map", str(session), "--poses", "rotary", "-o", str(odo_map))
    assert r.returncode == 0, r.stderr
    for d in (truth_map, odo_map):
        assert (d / "map.pgm").exists() and (d / "map.png").exists()
    ref = load_map_server(truth_map / "map.yaml")
    odo = load_map_server(odo_map / "map.yaml")
    assert ref.resolution == pytest.approx(0.05)
    same = map_agreement(ref, ref)
    assert same == (1.0, 1.0)
    # wheel odometry with track slip smears the walls; encoders + gyro (EKF) keep them
    a, b = map_agreement(odo, ref)
    assert a < 0.95 and b < 0.95
    r = station("map", str(session), "--poses", "ekf", "-o", str(tmp_path / "ekf"))
    assert r.returncode == 0, r.stderr
    ea, eb = map_agreement(load_map_server(tmp_path / "ekf" / "map.yaml"), ref)
    assert ea > a and eb > b and ea > 0.8


def test_map_of_the_aces_log(tmp_path: Path) -> None:
    if not ACES.exists():
        pytest.skip(f"real CARMEN log missing: {ACES} (see ../shared/data/carmen/README.md)")
    r = station("map", str(ACES), "-o", str(tmp_path / "aces"))
    assert r.returncode == 0, r.stderr
    assert "map from 440 scans" in r.stdout
    m = load_map_server(tmp_path / "aces" / "map.yaml")
    assert m.resolution == pytest.approx(0.05) and m.occupied().sum() > 5000


def test_map_errors_are_one_line(tmp_path: Path) -> None:
    r = station("map", str(tmp_path / "nope.log"), "-o", str(tmp_path / "o"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
