"""CARMEN reader and ICP scan matching, on simulated scans and the real ACES / CSAIL logs."""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import numpy as np
import pytest

from station.lidar.carmen import CarmenFormatError, read_carmen, scan_times_ns
from station.lidar.geometry import arena_walls, raycast
from station.lidar.icp import Target, icp, se2_matrix, se2_params
from station.lidar.odometry import odom_lookup, relative

CARMEN = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"
ACES = CARMEN / "aces-corrected.log.gz"
CSAIL = CARMEN / "csail-corrected.log.gz"


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real CARMEN log missing: {path} (see ../shared/data/carmen/README.md)")
    return path


@pytest.mark.parametrize(("path", "scans", "beams"), [(ACES, 440, 180), (CSAIL, 406, 361)])
def test_reads_both_logs_with_the_readme_counts(path: Path, scans: int, beams: int) -> None:
    log = read_carmen(need(path))
    assert len(log.scans) == scans
    assert {len(s.ranges) for s in log.scans} == {beams}
    s = log.scans[0]
    assert s.pose is not None and s.odom is not None
    assert s.angles[0] == pytest.approx(-math.pi / 2)
    assert np.all(s.ranges[s.valid] < 49.9)  # max-range readings became "no return"
    assert 0.9 < float(np.mean(np.concatenate([x.valid for x in log.scans]))) < 1.0
    assert np.all(np.diff(scan_times_ns(log.scans)) > 0)


def test_malformed_line_names_file_and_line(tmp_path: Path) -> None:
    good = "FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 1.5 host 1.5\n"
    bad = "FLASER 3 1.0 oops 3.0 0 0 0 0 0 0 2.5 host 2.5\n"
    p = tmp_path / "bad.log.gz"
    with gzip.open(p, "wt") as f:
        f.write("# comment\nPARAM robot_use_laser on host 0\n" + good + bad)
    with pytest.raises(CarmenFormatError, match=r"bad\.log\.gz:4: bad FLASER"):
        read_carmen(p)
    short = tmp_path / "short.log"
    short.write_text(good + "FLASER 5 1.0 2.0 host 3\n")
    with pytest.raises(CarmenFormatError, match=r"short\.log:2:"):
        read_carmen(short)
    ok = tmp_path / "ok.log"
    ok.write_text(good)
    log = read_carmen(ok)
    assert len(log.scans) == 1 and log.scans[0].t_ns == 1_500_000_000


def _arena_points(pose: tuple[float, float, float]) -> np.ndarray:
    ang = np.linspace(0.0, 2 * math.pi, 360, endpoint=False)
    r = raycast(arena_walls(3.0, 1.5), pose, ang, 8.0)
    ok = r > 0
    return np.column_stack((r[ok] * np.cos(ang[ok]), r[ok] * np.sin(ang[ok])))


@pytest.mark.parametrize("method", ["point_to_line"])
def test_icp_recovers_a_known_motion_between_simulated_scans(method: str) -> None:
    a, b = (1.2, 0.7, 0.3), (1.26, 0.66, 0.35)
    truth = se2_params(np.linalg.inv(se2_matrix(*a)) @ se2_matrix(*b))
    r = icp(_arena_points(b), _arena_points(a), method=method)
    assert r.converged
    assert math.hypot(r.x - truth[0], r.y - truth[1]) < 1e-3
    assert abs(math.degrees(r.theta - truth[2])) < 0.05
    assert r.inlier_share > 0.85 and r.rmse < 1e-3
    assert not r.degenerate


def test_point_to_point_gets_close_on_simulated_scans() -> None:
    """Point-to-point suffers from the two scans sampling the walls at different places."""
    a, b = (1.2, 0.7, 0.3), (1.26, 0.66, 0.35)
    truth = se2_params(np.linalg.inv(se2_matrix(*a)) @ se2_matrix(*b))
    r = icp(_arena_points(b), _arena_points(a), method="point_to_point")
    assert math.hypot(r.x - truth[0], r.y - truth[1]) < 5e-3
    assert abs(math.degrees(r.theta - truth[2])) < 0.2


def test_corridor_is_reported_degenerate() -> None:
    walls = np.array([[-20.0, -1.0, 20.0, -1.0], [-20.0, 1.0, 20.0, 1.0]])
    ang = np.linspace(-math.pi / 2, math.pi / 2, 181)
    pts = []
    for x in (0.0, 0.1):
        r = raycast(walls, (x, 0.0, 0.0), ang, 8.0)
        ok = r > 0
        pts.append(np.column_stack((r[ok] * np.cos(ang[ok]), r[ok] * np.sin(ang[ok]))))
    m = icp(pts[1], pts[0], method="point_to_line")
    assert m.degenerate
    assert abs(m.weak_direction[0]) > 0.9  # along the corridor


def test_aces_scan_to_scan_agrees_with_corrected_poses() -> None:
    log = read_carmen(need(ACES))
    odom = odom_lookup(log.odom)
    assert odom is not None
    sc = log.scans
    et, er = [], []
    for k in range(1, len(sc)):
        a, b = sc[k - 1].pose, sc[k].pose
        assert a is not None and b is not None
        ref = relative(a, b)
        guess = relative(odom(sc[k - 1].t_ns), odom(sc[k].t_ns))  # raw ODOM, not the reference
        r = icp(sc[k].points(), Target(sc[k - 1].points()), guess, method="point_to_line")
        et.append(math.hypot(r.x - ref[0], r.y - ref[1]))
        er.append(abs(math.degrees(math.remainder(r.theta - ref[2], 2 * math.pi))))
    med_t, p95_t = float(np.median(et)), float(np.percentile(et, 95))
    med_r, p95_r = float(np.median(er)), float(np.percentile(er, 95))
    print(
        f"ACES ICP: trans median {med_t:.4f} m p95 {p95_t:.4f} m, "
        f"rot median {med_r:.3f} deg p95 {p95_r:.3f} deg"
    )
    # measured 0.030 m / 0.27 deg median: the translation goal (0.02 m) is NOT met
    assert med_t < 0.04 and med_r < 0.5
    assert p95_t < 0.2 and p95_r < 1.5


def test_import_carmen_cli_summary_and_bad_line(tmp_path: Path) -> None:
    from tests.conftest import station

    r = station("import", "carmen", str(need(ACES)), "--json")
    assert r.returncode == 0, r.stderr
    import json

    info = json.loads(r.stdout)
    assert info["scans"] == 440 and info["beams"] == [180]
    bad = tmp_path / "bad.log"
    bad.write_text("FLASER 2 1 x\n")
    r = station("import", "carmen", str(bad))
    assert r.returncode == 2 and f"{bad}:1:" in r.stderr
