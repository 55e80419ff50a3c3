"""SLAM: the robust front end on a real keyframed log, stamps, a loop in a map-made world."""

from __future__ import annotations

import gzip
import itertools
import json
import math
from pathlib import Path

import numpy as np

from shared.occupancy_map import raycast_occupied
from shared.trajectory import Trajectory
from station.lidar.carmen import monotonic_times, read_carmen, scan_times_ns
from station.lidar.grid import OccupancyGrid, load_map_server
from station.lidar.odometry import icp_odometry, relative
from station.lidar.scans import Scan2D
from station.slam.floor import write_floor
from station.slam.graph import LoopClosure, graph_slam
from station.slam.run import run_slam
from tests.conftest import need

CARMEN = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"
OREBRO = CARMEN / "orebro-corrected.log.gz"


def _xyt(traj: Trajectory) -> np.ndarray:
    return np.column_stack((traj.x, traj.y, traj.theta))


def _pair_errors(ref: np.ndarray, est: np.ndarray) -> np.ndarray:
    out = []
    for k in range(1, len(ref)):
        d = relative(
            relative(tuple(ref[k - 1]), tuple(ref[k])), relative(tuple(est[k - 1]), tuple(est[k]))
        )
        out.append(math.hypot(d[0], d[1]))
    return np.array(out)


def test_keyframed_log_is_matched_without_a_guess() -> None:
    """Orebro keeps a scan every 1-3 m: plain ICP from constant velocity falls into wrong
    minima on most pairs; the robust matcher (fit check, starts, search) does not. The whole
    log (237 scans): its first 40 hold most of the failures (5 of its 7 pairs off by more
    than 20 cm), a window that short would measure the start, not the matcher."""
    log = read_carmen(need(OREBRO))
    scans = log.scans
    t = scan_times_ns(scans)
    ref = np.array([s.pose for s in scans])
    plain = icp_odometry(scans, t, mode="scan_to_scan", robust=False).trajectory
    robust = icp_odometry(scans, t, mode="scan_to_scan", robust=True)
    tr = robust.trajectory
    e_plain = _pair_errors(ref, _xyt(plain))
    e_rob = _pair_errors(ref, _xyt(tr))
    print(
        f"orebro {len(scans)} scans: plain median {np.median(e_plain):.3f} m, off>20cm "
        f"{np.mean(e_plain > 0.2):.0%}; robust {np.median(e_rob):.3f} m, "
        f"{np.mean(e_rob > 0.2):.0%}, flagged {sum(robust.flagged)}"
    )
    # measured: plain median 2.4 m, 86 % off; robust 2.8 cm, 3.0 % off by > 20 cm (session 4: 3.4 %)
    assert np.median(e_plain) > 0.5  # the failure mode is there
    assert np.median(e_rob) < 0.04
    assert np.mean(e_rob > 0.2) < 0.05


ACES = CARMEN / "aces-corrected.log.gz"


def test_corridor_is_not_slid_along_and_its_ambiguity_is_flagged() -> None:
    """ACES scans 40-70 run down corridors a metre apart: plain ICP slides along them (its
    median step error is metres); the robust matcher keeps the verified step where a slide
    fits as well, flags those matches and inflates their covariance along the corridor."""
    scans = read_carmen(need(ACES)).scans[40:70]
    t = scan_times_ns(scans)
    ref = np.array([s.pose for s in scans])
    plain = icp_odometry(scans, t, mode="scan_to_scan", robust=False).trajectory
    lo = icp_odometry(scans, t, mode="scan_to_scan", robust=True)
    e_plain = _pair_errors(ref, _xyt(plain))
    e_rob = _pair_errors(ref, _xyt(lo.trajectory))
    amb = np.flatnonzero(lo.ambiguous)
    sigma = np.array([math.sqrt(np.linalg.eigvalsh(c)[-1]) for c in lo.covariances])
    print(
        f"aces 40-70: plain median {np.median(e_plain):.3f} m, "
        f"off>20cm {np.mean(e_plain > 0.2):.0%};"
        f" robust {np.median(e_rob):.3f} m, {np.mean(e_rob > 0.2):.0%}, ambiguous {list(amb)},"
        f" sigma ambiguous {sigma[amb].round(2)}, others <= {np.delete(sigma, amb).max():.3f} m"
    )
    # measured: plain 2.02 m median, 90 % off; robust 2.6 cm, none off, 2 ambiguous
    assert np.median(e_plain) > 1.0  # the failure mode is there
    assert np.median(e_rob) < 0.04
    assert np.mean(e_rob > 0.2) < 0.05
    assert 1 <= len(amb) <= 6
    assert all(lo.flagged[i] for i in amb)
    assert np.all(e_rob[amb] < 0.3)  # kept at the prior along the corridor, not slid
    # the graph can tell them apart: ~1 m along the corridor against ~1 cm elsewhere
    assert np.all(sigma[amb] > 0.9) and np.delete(sigma, amb).max() < 0.05
    for i in amb:  # the inflated axis is the match's weak direction (the corridor's)
        w = np.linalg.eigh(lo.covariances[i])[1][:2, -1]
        u = np.array(lo.results[i].weak_direction[:2])
        assert abs(float(w @ u)) / np.linalg.norm(u) > 0.9


def test_backward_stamps_are_fixed_and_the_rest_kept(tmp_path: Path) -> None:
    log = read_carmen(need(OREBRO))
    lines = []
    stamps = 1_000.0 + 0.1 * np.arange(40)
    stamps[[7, 20, 21]] = [999.0, 1001.0, 1000.5]  # a clock that stepped back, thrice
    with gzip.open(OREBRO, "rt") as f:
        flaser = [ln for ln in f if ln.startswith("FLASER")][:40]
    for ln, ts in zip(flaser, stamps, strict=True):
        w = ln.split()
        w[-3] = w[-1] = f"{ts:.6f}"
        lines.append(" ".join(w))
    p = tmp_path / "back.log"
    p.write_text("\n".join(lines) + "\n")
    scans = read_carmen(p).scans
    t, changed = monotonic_times(np.array([s.t_ns for s in scans]))
    assert changed == 3
    assert np.all(np.diff(t) > 0)
    own = np.array([s.t_ns for s in scans])
    keep = np.ones(40, bool)
    keep[[7, 20, 21]] = False
    assert np.array_equal(t[keep], own[keep])
    assert np.array_equal(scan_times_ns(scans), t)
    assert len(log.scans) > 40


def _floor(tmp_path: Path) -> OccupancyGrid:
    """A 20 m x 12 m floor (a loop of corridors round a block of rooms) as a map_server map."""
    return load_map_server(write_floor(tmp_path))


def _loop_path() -> np.ndarray:
    """Round the corridor loop once at 0.25 m a scan, back to the start."""
    corners = np.array([(1.5, 1.5), (18.5, 1.5), (18.5, 10.5), (1.5, 10.5), (1.5, 1.5)])
    pts = []
    for a, b in itertools.pairwise(corners):
        n = int(np.hypot(*(b - a)) / 0.25)
        th = math.atan2(b[1] - a[1], b[0] - a[0])
        pts += [(a[0] + (b[0] - a[0]) * i / n, a[1] + (b[1] - a[1]) * i / n, th) for i in range(n)]
    return np.array(pts)


def _world_scans(grid: OccupancyGrid, path: np.ndarray, seed: int) -> list[Scan2D]:
    rng = np.random.default_rng(seed)
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    occ = grid.occupied()
    out = []
    for k, p in enumerate(path):
        r = raycast_occupied(occ, grid.origin, grid.resolution, p, angles, 8.0)
        r = np.where(r > 0, r + rng.normal(0, 0.01, len(r)), 0.0)
        out.append(Scan2D(k * 100_000_000, angles, r, 8.0))
    return out


def test_loop_in_a_map_made_world_is_closed_and_a_false_closure_has_no_effect(
    tmp_path: Path,
) -> None:
    grid = _floor(tmp_path)
    path = _loop_path()
    scans = _world_scans(grid, path, 1)
    t = np.array([s.t_ns for s in scans])
    # dead reckoning with a heading bias: drifts metres round the loop
    rng = np.random.default_rng(2)
    od: list[tuple[float, float, float]] = [(path[0, 0], path[0, 1], path[0, 2])]
    for k in range(1, len(path)):
        st = relative(tuple(path[k - 1]), tuple(path[k]))
        st = (st[0] * 1.03, st[1], st[2] + 0.004 + rng.normal(0, 0.002))
        c, s = math.cos(od[-1][2]), math.sin(od[-1][2])
        od.append(
            (
                od[-1][0] + c * st[0] - s * st[1],
                od[-1][1] + s * st[0] + c * st[1],
                od[-1][2] + st[2],
            )
        )
    dr = np.array(od)
    odo = Trajectory(t, dr[:, 0], dr[:, 1], dr[:, 2])
    dead = relative(od[0], od[-1])
    true_end = relative(tuple(path[0]), tuple(path[-1]))
    drift = math.hypot(dead[0] - true_end[0], dead[1] - true_end[1])
    assert drift > 0.5
    res = run_slam(scans, t, "graph", odometry=odo)
    tr = res.trajectory
    est_end = relative((tr.x[0], tr.y[0], tr.theta[0]), (tr.x[-1], tr.y[-1], tr.theta[-1]))
    err = math.hypot(est_end[0] - true_end[0], est_end[1] - true_end[1])
    acc = [c for c in res.closures if c["accepted"]]
    fr = res.front
    f_end = relative((fr.x[0], fr.y[0], fr.theta[0]), (fr.x[-1], fr.y[-1], fr.theta[-1]))
    f_err = math.hypot(f_end[0] - true_end[0], f_end[1] - true_end[1])
    print(
        f"end-to-start error: dead reckoning {drift:.2f} m, front end {f_err:.3f} m, "
        f"graph {err:.3f} m ({len(acc)} closures)"
    )
    assert acc
    assert err < 0.05
    # a false closure planted: "the last keyframe is where the 40th was" (metres away)
    fp = _xyt(res.front)
    pts = [s.points() for s in scans]
    assert res.key_poses is not None
    n = len(res.keyframes) - 1
    false = LoopClosure(40, n, (0.3, -0.2, 0.5), 1.0, 1.0, planted=True)
    bent = graph_slam(pts, fp, res.front_flags, planted=[false])
    assert not false.accepted  # rejected after optimisation
    moved = np.hypot(*(bent.poses[:, :2] - res.key_poses[:, :2]).T)
    assert moved.max() < 0.02


def test_simulated_lidar_sees_the_walls_of_a_map_made_floor(tmp_path: Path) -> None:
    """robotd simulate with sim.lidar.world_map: scans of the floor's walls, beyond the arena."""
    from shared.session import SessionReader
    from station.lidar.scans import session_scans
    from tests.conftest import robotd

    grid = _floor(tmp_path)
    cfg = tmp_path / "floor.toml"
    cfg.write_text(
        '[devices.camera]\nbackend = "none"\n'
        f'[sim.lidar]\nworld_map = "{tmp_path / "floor.yaml"}"\ndropout = 0.0\n'
    )
    script = tmp_path / "still.toml"
    script.write_text("[[segments]]\nlinear = 0.0\nangular = 0.0\nduration = 3.0\n")
    out = tmp_path / "s"
    r = robotd(
        "simulate",
        "--duration",
        "2",
        "--no-camera",
        "--config",
        str(cfg),
        "--drive-script",
        str(script),
        "--out",
        str(out),
        "-q",
    )
    assert r.returncode == 0, r.stderr
    scans = session_scans(out)
    truth = SessionReader(out).sim_truth()
    assert scans and truth is not None
    pose = np.array([truth.x[0], truth.y[0], truth.theta[0]])
    s = scans[-1]
    want = raycast_occupied(grid.occupied(), grid.origin, grid.resolution, pose, s.angles, 8.0)
    both = (s.ranges > 0) & (want > 0)
    assert both.mean() > 0.8
    assert np.median(np.abs(s.ranges[both] - want[both])) < 0.03
    assert s.ranges.max() > 6.0  # walls far beyond the camera's arena
    bad = tmp_path / "bad.toml"
    bad.write_text(f'[sim.lidar]\nworld_map = "{tmp_path / "missing.yaml"}"\n')
    r = robotd(
        "simulate",
        "--duration",
        "1",
        "--no-camera",
        "--config",
        str(bad),
        "--out",
        str(tmp_path / "b"),
        "-q",
    )
    assert r.returncode == 2 and "missing.yaml" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_slam_command_writes_map_trajectory_summary_and_refuses_bad_input(tmp_path: Path) -> None:
    from shared.trajectory import read_tum
    from tests.conftest import station

    with gzip.open(need(CARMEN / "seattle-corrected.log.gz"), "rt") as f:
        lines = [ln for ln in f if ln.startswith("FLASER")][:30]
    log = tmp_path / "short.log"
    log.write_text("".join(lines))
    out = tmp_path / "out"
    p = station("slam", str(log), "--method", "rbpf", "--particles", "5", "-o", str(out))
    assert p.returncode == 0, p.stderr
    assert {f.name for f in out.iterdir()} == {
        "map.pgm",
        "map.yaml",
        "map.png",
        "trajectory.tum",
        "summary.json",
    }
    assert len(read_tum(out / "trajectory.tum")) == 30
    s = json.loads((out / "summary.json").read_text())
    assert s["method"] == "rbpf" and len(s["neff"]) >= 1 and s["scans"] == 30
    assert (out / "map.pgm").read_bytes().startswith(b"P5")
    before = (out / "map.pgm").read_bytes()
    bad = tmp_path / "bad.log"
    bad.write_text(lines[0] + "FLASER 180 1 2 3\n")
    for args in (
        ["slam", str(bad)],
        ["slam", str(log), "--odometry", "bogus"],
    ):
        p = station(*args, "-o", str(out))
        assert p.returncode == 2, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
    assert (out / "map.pgm").read_bytes() == before  # the good results still stand


def test_rbpf_mends_an_odometry_step_a_metre_and_a_half_off(tmp_path: Path) -> None:
    """A keyframed log's failure: the odometry (a front end) puts one step 1.4 m off,
    beyond the particles' hill climb; the particle map, which saw the walls, tells."""
    grid = _floor(tmp_path)
    path = _loop_path()[:60]
    scans = _world_scans(grid, path, 3)
    t = np.array([s.t_ns for s in scans])
    od = [tuple(path[0])]
    for k in range(1, len(path)):
        st = relative(tuple(path[k - 1]), tuple(path[k]))
        if k == 30:  # one wrong step: a metre further and a metre to the left
            st = (st[0] + 1.0, st[1] + 1.0, st[2])
        c, s = math.cos(od[-1][2]), math.sin(od[-1][2])
        x, y = od[-1][0] + c * st[0] - s * st[1], od[-1][1] + s * st[0] + c * st[1]
        od.append((x, y, od[-1][2] + st[2]))
    dr = np.array(od)
    odo = Trajectory(t, dr[:, 0], dr[:, 1], dr[:, 2])
    res = run_slam(scans, t, "rbpf", odometry=odo, particles=10)
    tr = res.trajectory
    est = _xyt(tr)
    err = _pair_errors(path, est)
    rest = np.delete(err, 29).max()
    print(f"rbpf pair error at the wrong step {err[29]:.3f} m, worst elsewhere {rest:.3f} m")
    assert _pair_errors(path, dr)[29] > 1.3  # the odometry's step is wrong
    assert err[29] < 0.1
    assert rest < 0.1


def test_graph_closes_the_loops_of_a_real_log() -> None:
    """Seattle (241 keyframed scans, several loops): the closures take the front end's
    drift out, and at nearly every kept closure the result's relative pose is the
    corrected poses' one."""
    from station.evaluation import align_se2

    log = read_carmen(need(CARMEN / "seattle-corrected.log.gz"))
    t = scan_times_ns(log.scans)
    ref = np.array([s.pose for s in log.scans])
    res = run_slam(log.scans, t, "graph")
    gt = Trajectory(t, ref[:, 0], ref[:, 1], np.unwrap(ref[:, 2]))

    def ate(tr: Trajectory) -> float:
        al = align_se2(gt, tr).apply(tr)
        return float(np.sqrt(np.mean((al.x - gt.x) ** 2 + (al.y - gt.y) ** 2)))

    acc = [c for c in res.closures if c["accepted"]]
    wrong = 0
    for c in acc:
        i, j = int(str(c["i"])), int(str(c["j"]))
        tr = res.trajectory
        est = relative((tr.x[i], tr.y[i], tr.theta[i]), (tr.x[j], tr.y[j], tr.theta[j]))
        d = relative(relative(tuple(ref[i]), tuple(ref[j])), est)
        wrong += math.hypot(d[0], d[1]) > 0.3
    print(
        f"seattle: front ATE {ate(res.front):.3f} m, graph {ate(res.trajectory):.3f} m, "
        f"{len(acc)} closures kept, {wrong} of them off by > 0.3 m"
    )
    assert len(acc) >= 10
    assert wrong <= len(acc) // 10
    assert ate(res.trajectory) < 0.6 * ate(res.front)
    assert ate(res.trajectory) < 0.2


def test_corridor_after_turns_on_the_spot_keeps_the_straight_steps_prior() -> None:
    """ACES scans 300-325: four keyframes turning on the spot (~0 m, 30 deg each), then six
    metre-long steps down a featureless corridor, each ambiguous along it. Their prior along
    the corridor is the median of the last straight steps, not of the turns: with one prior
    for both, all six were kept at zero motion (1.0-1.2 m off each)."""
    scans = read_carmen(need(ACES)).scans[300:326]
    t = scan_times_ns(scans)
    ref = np.array([s.pose for s in scans])
    lo = icp_odometry(scans, t, mode="scan_to_scan", robust=True)
    e = _pair_errors(ref, _xyt(lo.trajectory))
    amb = np.flatnonzero(lo.ambiguous)
    print(f"aces 300-326: ambiguous {amb.tolist()}, errors {e[amb].round(2)}, max {e.max():.2f}")
    # measured: pairs 14-19 (scans 314-320) ambiguous, 0.01-0.09 m off; with one prior for
    # turns and straight steps, 15-17 ambiguous and 1.0-1.2 m off
    assert len(amb) >= 3  # the corridor is there, and flagged
    assert np.all(e[amb] < 0.3)
    assert np.mean(e > 0.2) < 0.05


def test_keyframe_step_refined_when_close_and_kept_when_not(tmp_path: Path) -> None:
    """A front-end step 3 % short is re-matched to the true one; a step 0.4 m off is kept."""
    from station.lidar.icp import Target
    from station.slam.edges import refine

    grid = _floor(tmp_path)
    a, b = np.array([6.0, 1.55, 0.0]), np.array([6.3, 1.55, 0.02])  # a corridor with pillars
    sa, sb = _world_scans(grid, np.array([a, b]), 3)
    true = relative(tuple(a), tuple(b))
    t = Target(sa.points())
    short = (true[0] * 0.97, true[1], true[2])
    got = refine(sb.points(), t, short)
    assert math.hypot(got[0] - true[0], got[1] - true[1]) < 0.003  # from 9 mm off
    far = (true[0] + 0.4, true[1], true[2])
    assert refine(sb.points(), t, far) == far
