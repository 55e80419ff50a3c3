"""CARMEN reader and ICP scan matching, on simulated scans and the real ACES / CSAIL logs."""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import numpy as np
import pytest

from station.lidar.carmen import CarmenFormatError, read_carmen, scan_times_ns
from station.lidar.geometry import arena_walls, raycast
from station.lidar.icp import Target, icp, se2_matrix, se2_params, transform
from station.lidar.odometry import odom_lookup, relative, voxel_means
from tests.conftest import need

CARMEN = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"
ACES = CARMEN / "aces-corrected.log.gz"
CSAIL = CARMEN / "csail-corrected.log.gz"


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


def test_reused_pairs_answer_as_the_tree_does() -> None:
    """ICP-like small moves, a jump, two gates, points beyond them: the tree's own answers."""
    rng = np.random.default_rng(3)
    target = Target(_arena_points((1.2, 0.7, 0.3)), reuse_pairs=True)
    src = np.vstack((_arena_points((1.3, 0.6, 0.35)), rng.uniform(-9.0, 9.0, (40, 2))))
    pose, undecided = np.zeros(3), 0
    for k in range(60):
        # millimetre steps, and every 20th a jump of decimetres (a new start)
        pose += rng.normal(0.0, 0.3 if k % 20 == 0 else 0.002, 3) * (1.0, 1.0, 0.2)
        moved = transform(src, *pose)
        gate = 1.0 if k % 10 < 4 else 0.3
        p = target._pairings.get(len(src))
        if p is not None:  # how many points the pairs kept cannot decide
            undecided += int((~p._among(moved, p.cx, p.cy, p.base, p.dk, gate)[2]).sum())
        d, i = target.nearest(moved, gate)
        d_tree, i_tree = target.tree.query(moved, distance_upper_bound=gate)
        assert np.array_equal(d, d_tree)
        paired = np.isfinite(d_tree)
        assert np.array_equal(i[paired], i_tree[paired])
        assert 0 < paired.sum() < len(src)  # both kinds of answer were asked for
    # the pairs did carry over: most points were decided without the tree
    assert undecided < 0.3 * 59 * len(src)


def test_reused_pairs_leave_scan_to_map_odometry_as_it_was() -> None:
    from station.lidar.odometry import icp_odometry
    from station.lidar.scans import Scan2D

    ang = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    scans = []
    for k in range(12):
        pose = (1.0 + 0.04 * k, 0.6 + 0.01 * k, 0.2 + 0.03 * k)
        r = raycast(arena_walls(3.0, 1.5), pose, ang, 8.0)
        scans.append(Scan2D(t_ns=k * 100_000_000, angles=ang, ranges=r, max_range=8.0))
    on = icp_odometry(scans).trajectory
    with pytest.MonkeyPatch.context() as mp:
        import station.lidar.odometry as odometry

        mp.setattr(odometry, "Target", lambda points, **_kw: Target(points))
        off = icp_odometry(scans).trajectory
    assert np.array_equal(on.x, off.x) and np.array_equal(on.theta, off.theta)
    assert abs(on.x[-1] - on.x[0]) > 0.1  # it did move


def test_aces_scan_to_scan_agrees_with_corrected_poses() -> None:
    """Consecutive scans (~1 m, ~10 deg apart) against the corrected (SLAM) poses.

    Measured 3.0 cm / 0.27 deg median, 10.9 cm / 0.96 deg p95: the 2 cm goal is
    not met, and the next test shows why: the reference's own relative poses
    scatter by about 2 cm. What was ruled out (full figures in the ICP
    module's docstring): the error is no bias (mean 0.2 / 0.5 mm, no scale
    error, no laser lever arm: a fitted mounting offset is < 1 cm and does not
    carry over between halves of the log), the beam angles are right (offsets
    of +-0.5 deg or 180/179 deg steps do worse), and a dozen ICP variants
    (normals, gates, kernels, trimming, PL-ICP, 2-D GICP, symmetric) and two
    libraries (small_gicp, KISS-ICP) all land at 2.9-3.5 cm. The p95 is the
    corridors: the worst 5 % are degenerate along the corridor.
    """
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
    assert med_t < 0.035 and med_r < 0.35
    assert p95_t < 0.15 and p95_r < 1.2


def test_aces_reference_is_no_finer_than_two_centimetres() -> None:
    """The corrected poses disagree with their own map by about the 2 cm goal.

    Each of two consecutive scans is matched against the map of the *other*
    scans at their corrected poses (itself and the two scans either side left
    out, so no consecutive pair enters); the relative pose of the two then
    changes by 2.0 cm / 0.13 deg median (measured on every pair: 1.98 cm; here
    every third, 1.95 cm). Iterated to a self-consistent set, the poses move
    2.6 cm from the corrected ones, and scan-to-scan ICP agrees with those to
    2.4 cm. A reference that moves this much when checked against its own
    map cannot show a 2 cm scan matcher.
    """
    log = read_carmen(need(ACES))
    sc = log.scans
    poses = np.array([s.pose for s in sc])
    world = [transform(s.points(), *p) for s, p in zip(sc, poses, strict=True)]

    def refined(k: int) -> tuple[float, float, float] | None:
        near = [
            j
            for j in range(len(sc))
            if abs(j - k) > 2 and math.dist(poses[j, :2], poses[k, :2]) < 8.0
        ]
        if len(near) < 3:
            return None
        inv = se2_params(np.asarray(np.linalg.inv(se2_matrix(*poses[k])), dtype=np.float64))
        local = transform(np.vstack([world[j] for j in near]), *inv)
        local = local[np.hypot(local[:, 0], local[:, 1]) < 30.0]
        r = icp(
            sc[k].points(),
            Target(local, normal_k=8),  # a dense map: wider neighbourhoods for its normals
            method="point_to_line",
            max_dist=(0.3, 0.1),  # the corrected pose is within centimetres
            trim=0.8,
        )
        if r.inlier_share < 0.5:
            return None
        return se2_params(se2_matrix(*poses[k]) @ se2_matrix(r.x, r.y, r.theta))

    change_t, change_r = [], []
    for k in range(1, len(sc), 3):
        a, b = refined(k - 1), refined(k)
        if a is None or b is None:
            continue
        before, after = relative(tuple(poses[k - 1]), tuple(poses[k])), relative(a, b)
        change_t.append(math.hypot(after[0] - before[0], after[1] - before[1]))
        change_r.append(abs(math.degrees(after[2] - before[2])))
    assert len(change_t) > 100
    med_t, med_r = float(np.median(change_t)), float(np.median(change_r))
    print(f"ACES reference vs its own map: relative poses change {med_t:.4f} m, {med_r:.3f} deg")
    assert med_t > 0.015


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


def test_voxel_means_keeps_one_mean_point_per_cell() -> None:
    pts = np.array([[0.01, 0.01], [0.02, 0.02], [0.05, 0.01], [-0.01, 0.0], [-0.02, 0.0]])
    out = voxel_means(pts, 0.03)
    got = sorted(map(tuple, np.round(out, 6)))
    assert got == [(-0.015, 0.0), (0.015, 0.015), (0.05, 0.01)]


def test_odometry_with_repeated_stamps_is_no_guess() -> None:
    """CSAIL-like stamps (10 s resolution) cannot place odometry between scans."""
    rows = np.array([[t, 0.1 * k, 0.0, 0.0, 0.0, 0.0] for k, t in enumerate([1e18] * 3 + [2e18])])
    assert odom_lookup(rows) is None
    rows[:, 0] = [1e18, 2e18, 3e18, 4e18]
    at = odom_lookup(rows)
    assert at is not None and at(int(2.5e18)) == pytest.approx((0.1, 0.0, 0.0))
