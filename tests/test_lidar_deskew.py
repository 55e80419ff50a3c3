"""Motion de-skew of spinning-LiDAR scans, ICP odometry in fast turns, generalized's heading.

The scans here are cast beam by beam from the pose at each beam's own time,
as ``robot.devices.sim.sensors.SimLidar`` does, with that pose computed
independently of ``station.lidar.deskew`` (closed-form arcs, or a fine
numerical integration), so the tests do not check the code against itself.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from odomlab_testkit.sessions import SimSessions
from shared.trajectory import Trajectory
from station.evaluation import evaluate
from station.lidar.deskew import GyroHeading, advance, deskew, deskew_along, sweep_poses, twist
from station.lidar.geometry import arena_walls
from station.lidar.icp import Target, icp, transform
from station.lidar.odometry import (
    generalized_odometry,
    icp_odometry,
    interpolate,
    remove_heading_drift,
)
from station.lidar.scans import Scan2D, session_scans
from station.odometry.source import load_session

WALLS = arena_walls(3.0, 1.5)  # the simulator's arena
BEAMS = 360
PERIOD_NS = round(1e9 / 7)  # the simulated LiDAR's 7 revolutions a second
ANGLES = np.linspace(0.0, 2 * math.pi, BEAMS, endpoint=False)
PoseAt = Callable[[np.ndarray], np.ndarray]  # times (ns) -> poses (n x 3)


def _cast(poses: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Range of beam i from poses[i] along angles[i] (sensor frame) to the nearest wall."""
    ang = poses[:, 2] + angles
    dx, dy = np.cos(ang), np.sin(ang)
    best = np.full(len(ang), np.inf)
    for x0, y0, x1, y1 in WALLS:
        ex, ey = x1 - x0, y1 - y0
        den = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((x0 - poses[:, 0]) * ey - (y0 - poses[:, 1]) * ex) / den
            u = ((x0 - poses[:, 0]) * dy - (y0 - poses[:, 1]) * dx) / den
        hit = (np.abs(den) > 1e-12) & (s > 0) & (u >= 0) & (u <= 1)
        best = np.where(hit & (s < best), s, best)
    return np.where(np.isfinite(best), best, 0.0)


def _sweep(pose_at: PoseAt, t0_ns: int) -> Scan2D:
    """One revolution starting at ``t0_ns``, each beam cast from the pose at its time."""
    times = t0_ns + np.arange(BEAMS, dtype=np.int64) * (PERIOD_NS // BEAMS)
    t1 = t0_ns + PERIOD_NS * (BEAMS - 1) // BEAMS
    ranges = _cast(pose_at(times), ANGLES)
    return Scan2D((t0_ns + t1) // 2, ANGLES, ranges, 8.0, t_start_ns=t0_ns, t_end_ns=t1)


def _arc(start: tuple[float, float, float], v: float, w: float, t0_ns: int) -> PoseAt:
    """Poses on a circular arc (forward speed v, turn rate w), closed form."""

    def at(t_ns: np.ndarray) -> np.ndarray:
        t = (np.asarray(t_ns) - t0_ns) / 1e9
        x0, y0, th0 = start
        th = th0 + w * t
        x = x0 + v / w * (np.sin(th) - math.sin(th0))
        y = y0 - v / w * (np.cos(th) - math.cos(th0))
        return np.column_stack((x, y, th))

    return at


def _wall_distance(points: np.ndarray) -> np.ndarray:
    """Each point's distance (world frame) to the nearest arena wall."""
    d = np.full(len(points), np.inf)
    for x0, y0, x1, y1 in WALLS:
        e = np.array([x1 - x0, y1 - y0])
        s = np.clip(((points - (x0, y0)) @ e) / (e @ e), 0.0, 1.0)
        d = np.minimum(d, np.hypot(*(points - (x0, y0) - s[:, None] * e).T))
    return d


def test_beam_offsets_and_instantaneous_scans() -> None:
    ranges = np.ones(5)
    ranges[1] = 0.0  # no return: left out, like points()
    s = Scan2D(1_000, np.zeros(5), ranges, 8.0, t_start_ns=0, t_end_ns=2_000)
    assert s.timed
    assert s.beam_offsets_s() == pytest.approx(np.array([-1000, 0, 500, 1000]) / 1e9)
    flat = Scan2D(1_000, np.zeros(5), ranges, 8.0)  # a CARMEN scan: no beam times
    assert not flat.timed and np.all(flat.beam_offsets_s() == 0)
    assert np.array_equal(deskew(flat, (1.0, 0.0, 3.0)), flat.points())


def test_twist_and_advance_are_inverse_and_match_an_arc() -> None:
    t0 = 0
    at = _arc((0.0, 0.0, 0.0), 0.4, 2.5, t0)
    end = at(np.array([PERIOD_NS]))[0]
    v = twist((float(end[0]), float(end[1]), float(end[2])), PERIOD_NS / 1e9)
    assert v == pytest.approx((0.4, 0.0, 2.5), abs=1e-9)
    assert advance(v, PERIOD_NS / 1e9) == pytest.approx(tuple(end), abs=1e-12)
    # the sweep's poses are the arc's, seen from the pose at offset 0
    tau = np.linspace(-0.07, 0.07, 141)
    p = sweep_poses(tau, v)
    mid = at(np.array([PERIOD_NS // 2]))[0]
    truth = transform(at(PERIOD_NS // 2 + tau * 1e9)[:, :2] - mid[:2], 0.0, 0.0, -mid[2])
    assert np.abs(p[:, :2] - truth).max() < 1e-6
    assert p[:, 2] == pytest.approx(2.5 * tau)


def test_deskew_restores_a_scan_taken_while_turning_fast() -> None:
    """2.5 rad/s (0.36 rad a revolution) while driving at 0.3 m/s: the geometry comes back."""
    t0 = 10_000_000_000
    at = _arc((1.1, 0.6, 0.4), 0.3, 2.5, t0)
    scan = _sweep(at, t0)
    mid = at(np.array([scan.t_ns]))[0]
    mid_pose = (float(mid[0]), float(mid[1]), float(mid[2]))
    skewed = scan.points()
    fixed = deskew(scan, (0.3, 0.0, 2.5))
    # placed with the true mid-revolution pose, de-skewed points lie on the walls
    assert _wall_distance(transform(skewed, *mid_pose)).max() > 0.2
    assert _wall_distance(transform(fixed, *mid_pose)).max() < 1e-5
    # matched against a scan taken standing still at that pose: identity
    still = Scan2D(scan.t_ns, ANGLES, _cast(np.tile(mid, (BEAMS, 1)), ANGLES), 8.0)
    target = Target(still.points())
    good = icp(fixed, target, method="point_to_line")
    assert math.hypot(good.x, good.y) < 1e-3 and abs(math.degrees(good.theta)) < 0.05
    assert good.rmse < 1e-3
    bad = icp(skewed, target, method="point_to_line")
    assert bad.rmse > 10 * good.rmse  # no rigid motion fits a skewed scan


def test_gyro_follows_a_spin_that_speeds_up() -> None:
    """Accelerating at 8 rad/s^2 in a spin: constant velocity misses, the gyro does not."""
    t0, w0, alpha = 5_000_000_000, 1.6, 8.0
    start = (1.0, 0.55, -0.3)

    def at(t_ns: np.ndarray) -> np.ndarray:
        t = (np.asarray(t_ns) - t0) / 1e9
        th = start[2] + w0 * t + 0.5 * alpha * t * t
        return np.column_stack((np.full(len(t), start[0]), np.full(len(t), start[1]), th))

    scan = _sweep(at, t0)
    mid = at(np.array([scan.t_ns]))[0]
    mid_pose = (float(mid[0]), float(mid[1]), float(mid[2]))
    w_mid = w0 + alpha * (scan.t_ns - t0) / 1e9
    # 200 Hz samples, each the mean rate over the interval before it (a linear rate:
    # its value at the interval's middle)
    gt = np.arange(t0 - 50_000_000, t0 + PERIOD_NS + 50_000_000, 5_000_000, dtype=np.int64)
    rate = w0 + alpha * ((gt - 2_500_000) - t0) / 1e9
    gyro = GyroHeading(gt, rate)
    constant = deskew(scan, (0.0, 0.0, w_mid))
    measured = deskew(scan, (0.0, 0.0, 0.0), gyro)  # the gyro overrides the rate
    err_cv = _wall_distance(transform(constant, *mid_pose)).max()
    err_gyro = _wall_distance(transform(measured, *mid_pose)).max()
    assert err_gyro < 1e-4
    assert err_cv > 20 * err_gyro


def _drive(profile: list[tuple[float, float, float]], start: tuple[float, float, float]) -> PoseAt:
    """Poses of a (duration s, v, w) profile, integrated on a 0.1 ms grid."""
    dt = 1e-4
    v = np.concatenate([np.full(round(d / dt), vv) for d, vv, _ in profile])
    w = np.concatenate([np.full(round(d / dt), ww) for d, _, ww in profile])
    # ramp the steps over 0.3 s: the drive arbiter's 8 rad/s^2 limit on the turn rate
    k = np.ones(3000) / 3000
    v, w = np.convolve(v, k, "same"), np.convolve(w, k, "same")
    th = start[2] + np.concatenate(([0.0], np.cumsum(w * dt)))
    x = start[0] + np.concatenate(([0.0], np.cumsum(v * np.cos(th[:-1]) * dt)))
    y = start[1] + np.concatenate(([0.0], np.cumsum(v * np.sin(th[:-1]) * dt)))
    grid = np.arange(len(th)) * dt

    def at(t_ns: np.ndarray) -> np.ndarray:
        t = np.asarray(t_ns) / 1e9
        return np.column_stack(
            (np.interp(t, grid, x), np.interp(t, grid, y), np.interp(t, grid, th))
        )

    return at


def test_icp_odometry_survives_fast_spins() -> None:
    """Spins at 2.5 rad/s between short drives: without de-skew the heading goes."""
    profile = [(0.5, 0.0, 0.0), (1.2, 0.0, 2.5), (0.6, 0.3, 0.0), (1.2, 0.0, -2.5), (0.5, 0.0, 0)]
    at = _drive(profile, (1.0, 0.6, 0.2))
    total = sum(d for d, _, _ in profile)
    scans = [_sweep(at, t0) for t0 in range(0, int((total - 0.2) * 1e9), PERIOD_NS)]
    gt = np.arange(0, int(total * 1e9), 5_000_000, dtype=np.int64)
    th = at(gt)[:, 2]
    rate = np.diff(th, prepend=th[0]) / 0.005  # the mean rate over each sample's interval
    truth = at(np.array([s.t_ns for s in scans]))

    def errors(**kw: object) -> tuple[float, float, float]:
        """Largest position (m) and heading (deg) errors over the run, and the final heading's."""
        tr = icp_odometry(scans, **kw).trajectory  # type: ignore[arg-type]
        # the truth seen from the first scan's pose, as the odometry starts at the origin
        rel = transform(truth[:, :2] - truth[0, :2], 0.0, 0.0, -truth[0, 2])
        heading = np.degrees(tr.theta - (truth[:, 2] - truth[0, 2]))
        return (
            float(np.hypot(tr.x - rel[:, 0], tr.y - rel[:, 1]).max()),
            float(np.abs(heading).max()),
            abs(float(heading[-1])),
        )

    # measured (scan_to_map): 1.8 cm / 12.4 deg / 12.4 deg without de-skew; 0.7 cm /
    # 1.5 deg / 0.1 deg with constant velocity; 0.2 cm / 0.07 deg / 0.02 deg with the gyro
    _, _, raw_final = errors(deskew=False)
    cv_t, cv_r, cv_final = errors()
    gyro_t, gyro_r, gyro_final = errors(gyro=(gt, rate))
    assert gyro_t < 0.005 and gyro_r < 0.3 and gyro_final < 0.1
    assert cv_t < 0.015 and cv_r < 3.0 and cv_final < 0.5
    assert raw_final > 5.0


def test_deskew_fixes_icp_odometry_on_a_simulated_session(sim_sessions: SimSessions) -> None:
    """30 s of the random operator (turns at the 1.7 rad/s the tracks reach), with slip."""
    out = sim_sessions(30, camera=False, seed=4)  # test_lidar_map's session
    data = load_session(out)
    scans = session_scans(out)
    assert scans and all(s.timed for s in scans)
    assert data.truth is not None
    gyro = (data.imu_t, data.gyro[:, 2])

    def ate(**kw: object) -> float:
        lo = icp_odometry(scans, **kw)  # type: ignore[arg-type]
        assert data.truth is not None
        ev = evaluate(data.truth, interpolate(lo.trajectory, data.t_ns), align="origin")
        return ev.ate.rmse

    skewed, fixed, with_gyro = ate(deskew=False), ate(), ate(gyro=gyro)
    print(f"ATE: no de-skew {skewed:.3f} m, de-skew {fixed:.3f} m, with gyro {with_gyro:.3f} m")
    assert with_gyro < 0.02 and fixed < 0.02
    assert skewed > 4 * max(fixed, with_gyro)


def test_generalized_heading_drift_is_taken_out_against_the_scan_heading() -> None:
    """A gyro bias no standstill revealed: the scan matcher's heading takes its drift out."""
    rng = np.random.default_rng(3)
    imu_t = np.arange(0, 120_000_000_000, 5_000_000, dtype=np.int64)  # 2 min at 200 Hz
    s = imu_t / 1e9
    true_heading = 1.5 * np.sin(0.3 * s) + 0.2 * s
    gyro = true_heading + 0.01 * s  # 0.01 rad/s of bias: 69 degrees in two minutes
    scan_t = imu_t[::28]  # ~7 Hz
    noisy = true_heading[::28] + rng.normal(0.0, 0.004, len(scan_t))  # scan matcher's noise
    speed = 0.2  # m/s forward, on the true heading
    xy = np.cumsum(speed * 0.14 * np.column_stack((np.cos(noisy), np.sin(noisy))), axis=0)
    scans = Trajectory(scan_t, xy[:, 0], xy[:, 1], noisy)
    fixed = remove_heading_drift(scans, imu_t, gyro, 30.0)
    err = (fixed - fixed[0]) - (true_heading - true_heading[0])
    assert np.abs(err).max() < math.radians(0.2)  # measured 0.04 deg
    # the whole method, against the path integrated on the true heading
    out = scan_t[::7]
    truth = generalized_odometry(scans, imu_t, true_heading, out)
    plain = generalized_odometry(scans, imu_t, gyro, out)
    locked = generalized_odometry(scans, imu_t, gyro, out, drift_window_s=30.0)
    gap_plain = np.hypot(plain.x - truth.x, plain.y - truth.y).max()
    gap_locked = np.hypot(locked.x - truth.x, locked.y - truth.y).max()
    assert gap_plain > 1.0 and gap_locked < 0.01  # measured 1.9 m and 1.2 mm


def test_deskew_along_known_poses_puts_every_beam_on_the_walls() -> None:
    """A map drawn from known poses: each beam placed from the pose at its own time."""
    t0 = 10_000_000_000
    at = _arc((1.1, 0.6, 0.4), 0.3, 2.5, t0)
    scans = [_sweep(at, t0 + k * PERIOD_NS) for k in range(3)]
    t = t0 + np.arange(0, 4 * PERIOD_NS, 1_000_000, dtype=np.int64)
    p = at(t)
    traj = Trajectory(t, p[:, 0], p[:, 1], p[:, 2])
    for raw, flat in zip(scans, deskew_along(scans, traj), strict=True):
        assert not flat.timed  # now drawn from the one pose at t_ns
        mid = at(np.array([raw.t_ns]))[0]
        skewed = _wall_distance(transform(raw.points(), *mid))
        placed = _wall_distance(transform(flat.points(), *mid))
        assert np.median(skewed) > 0.02  # drawn from one pose, the walls smear
        assert placed.max() < 1e-3  # from each beam's own pose, every end point is on a wall


def test_poses_past_the_last_scan_are_extrapolated_then_held() -> None:
    """A session's last records come after its last revolution: held there, a robot turning
    at 1.7 rad/s read 20 degrees off at the last record; the end interval's velocity carries
    the pose on for up to two intervals."""
    t = np.arange(6, dtype=np.int64) * 142_857_143  # 7 Hz scans
    w, v = 1.7, 0.3  # rad/s, m/s along x (a straight-line model suffices for the check)
    s = t / 1e9
    traj = Trajectory(t, v * s, 0.0 * s, w * s)
    q = np.array([-1000, t[-1] + 50_000_000, t[-1] + 2 * 142_857_143, t[-1] + 10 * 142_857_143])
    out = interpolate(traj, q)
    qs = (q - t[0]) / 1e9
    assert out.theta[0] == pytest.approx(w * qs[0], abs=1e-9)  # before the first, the same way
    assert out.theta[1] == pytest.approx(w * qs[1], abs=1e-9)
    assert out.theta[2] == pytest.approx(w * qs[2], abs=1e-9)
    assert out.x[2] == pytest.approx(v * qs[2], abs=1e-9)
    assert out.theta[3] == pytest.approx(out.theta[2], abs=1e-9)  # beyond two intervals: held
    inside = interpolate(traj, t[1:3] + 1000)
    assert inside.theta == pytest.approx(w * (t[1:3] + 1000) / 1e9, abs=1e-9)
