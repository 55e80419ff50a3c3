"""ICP odometry (scan-to-scan or scan-to-local-map) and generalized odometry (seed 002).

ICP odometry chains the scan matcher's relative poses. The initial guess of
each match is the source's own odometry motion when it has one (a CARMEN
log's ``ODOM`` lines), else the previous increment (constant velocity): ICP
only converges from within some tens of centimetres and degrees.

Scan-to-local-map matches each scan against the points of the last
``map_scans`` scans placed with their estimated poses, which averages the
sampling noise of single scans and drifts less than scan-to-scan.

Generalized odometry (seed 002, eqs. 1-9) takes only the *speed* from the
scan matcher (eq. 4: the magnitude of its pose change over time, signed by
whether the motion was forward) and the heading from the bias-corrected gyro
(eq. 7), and integrates ``dx = V dt cos(theta)``, ``dy = V dt sin(theta)``
(eqs. 5, 6, 9) at the IMU rate: track slip does not enter at all, and the
heading does not inherit the scan matcher's rotation errors.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.trajectory import Trajectory
from station.lidar.icp import IcpResult, Target, icp, se2_matrix, se2_params, transform
from station.lidar.scans import FloatArray, Scan2D

Pose = tuple[float, float, float]
MODES = ("scan_to_scan", "scan_to_map")


@dataclass(frozen=True)
class LidarOdometry:
    trajectory: Trajectory  # one pose per scan, the first at the origin (or at ``start``)
    results: list[IcpResult]  # one per scan after the first

    @property
    def degenerate_share(self) -> float:
        return float(np.mean([r.degenerate for r in self.results])) if self.results else 0.0


def relative(a: Pose, b: Pose) -> Pose:
    """``b`` in ``a``'s frame."""
    return se2_params(np.linalg.inv(se2_matrix(*a)) @ se2_matrix(*b))


def odom_lookup(odom: FloatArray) -> Callable[[int], Pose] | None:
    """The latest ODOM pose at or before a time, from a CARMEN log's (t_ns, x, y, th, ..) rows.

    Rows with a zero stamp are dropped: the corrected logs repeat each scan's
    corrected pose as an unstamped ODOM line, which is no odometry.
    """
    od = odom[odom[:, 0] > 0] if len(odom) else odom
    if len(od) < 2 or np.any(np.diff(od[:, 0]) < 0):
        return None

    def at(t_ns: int) -> Pose:
        i = max(int(np.searchsorted(od[:, 0], t_ns, side="right")) - 1, 0)
        return float(od[i, 1]), float(od[i, 2]), float(od[i, 3])

    return at


def icp_odometry(
    scans: list[Scan2D],
    times_ns: np.ndarray | None = None,
    *,
    odom: Callable[[int], Pose] | None = None,
    mode: str = "scan_to_map",
    method: str = "point_to_line",
    map_scans: int = 10,
    max_dist: tuple[float, ...] = (1.0, 0.3),
    trim: float = 0.9,
    min_points: int = 20,
    min_inliers: float = 0.3,
) -> LidarOdometry:
    """Chain ICP matches over ``scans``; ``times_ns`` overrides the scans' stamps."""
    if mode not in MODES:
        raise ValueError(f"unknown ICP odometry mode {mode!r} (one of {', '.join(MODES)})")
    if not scans:
        raise ValueError("ICP odometry needs at least one scan")
    t = np.asarray(times_ns if times_ns is not None else [s.t_ns for s in scans], dtype=np.int64)
    poses: list[Pose] = [(0.0, 0.0, 0.0)]
    results: list[IcpResult] = []
    prev_pts = scans[0].points()
    window: deque[FloatArray] = deque([prev_pts], maxlen=map_scans)
    step: Pose = (0.0, 0.0, 0.0)
    for k in range(1, len(scans)):
        pts = scans[k].points()
        if odom is not None:
            step = relative(odom(scans[k - 1].t_ns), odom(scans[k].t_ns))
        guess = se2_params(se2_matrix(*poses[-1]) @ se2_matrix(*step))
        if len(pts) < min_points or len(prev_pts) < 3:
            pose = guess  # too few returns to match: dead-reckon on the guess
        elif mode == "scan_to_scan":
            r = icp(pts, prev_pts, step, method=method, max_dist=max_dist, trim=trim)
            results.append(r)
            pose = se2_params(se2_matrix(*poses[-1]) @ se2_matrix(r.x, r.y, r.theta))
        else:
            # local map in the frame of the latest pose (keeps coordinates small)
            inv = np.asarray(np.linalg.inv(se2_matrix(*poses[-1])), dtype=np.float64)
            local = transform(np.vstack(window), *se2_params(inv))
            r = icp(pts, Target(local), step, method=method, max_dist=max_dist, trim=trim)
            results.append(r)
            pose = se2_params(se2_matrix(*poses[-1]) @ se2_matrix(r.x, r.y, r.theta))
        if results and results[-1].inlier_share < min_inliers:
            pose = guess  # a failed match: keep the guess, do not chain the failure
        step = relative(poses[-1], pose)
        poses.append(pose)
        if len(pts) >= 3:
            prev_pts = pts
            window.append(transform(pts, *pose))
    p = np.array(poses)
    traj = Trajectory(t, p[:, 0], p[:, 1], np.unwrap(p[:, 2]))
    return LidarOdometry(traj, results)


def icp_odometry_log(path: Path | str, **kw: object) -> LidarOdometry:
    """ICP odometry over a CARMEN log, seeded by its ODOM lines."""
    from station.lidar.carmen import read_carmen, scan_times_ns

    log = read_carmen(path)
    return icp_odometry(log.scans, scan_times_ns(log.scans), odom=odom_lookup(log.odom), **kw)  # type: ignore[arg-type]


def icp_odometry_session(folder: Path | str, **kw: object) -> LidarOdometry:
    from station.lidar.scans import session_scans

    return icp_odometry(session_scans(Path(folder)), **kw)  # type: ignore[arg-type]


def interpolate(traj: Trajectory, t_ns: np.ndarray) -> Trajectory:
    """Poses at ``t_ns`` (linear, held at the ends), for one pose per record."""
    tq = np.asarray(t_ns, dtype=np.int64)
    ts = (traj.t_ns - traj.t_ns[0]).astype(np.float64)
    q = (tq - traj.t_ns[0]).astype(np.float64)
    return Trajectory(
        tq, np.interp(q, ts, traj.x), np.interp(q, ts, traj.y), np.interp(q, ts, traj.theta)
    )


def scan_speed(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Signed speed (m/s) per scan interval (eqs. 2-4) and the intervals' end times.

    The sign is the direction of the motion in the robot frame at the
    interval's start: eq. 4's magnitude alone would turn reversing into
    driving forward.
    """
    dx, dy = np.diff(traj.x), np.diff(traj.y)
    dt = np.diff(traj.t_ns) / 1e9
    c, s = np.cos(traj.theta[:-1]), np.sin(traj.theta[:-1])
    forward = c * dx + s * dy
    v = np.hypot(dx, dy) / dt * np.where(forward < 0, -1.0, 1.0)
    return v, traj.t_ns[1:]


def generalized_odometry(
    scan_traj: Trajectory, imu_t: np.ndarray, heading: np.ndarray, out_t: np.ndarray
) -> Trajectory:
    """Integrate eqs. 5-9: speed from ``scan_traj``, heading (rad at ``imu_t``) from the gyro.

    Each IMU interval uses the speed of the scan interval it falls in; the
    result is sampled at ``out_t`` and starts at the origin.
    """
    v, v_end = scan_speed(scan_traj)
    it = np.asarray(imu_t, dtype=np.int64)
    th = np.asarray(heading, dtype=np.float64)
    if len(it) < 2:
        raise ValueError("generalized odometry needs gyro samples")
    k = np.clip(np.searchsorted(v_end, it[1:], side="left"), 0, len(v) - 1)
    inside = (it[1:] > scan_traj.t_ns[0]) & (it[1:] <= scan_traj.t_ns[-1])
    speed = np.where(inside, v[k], 0.0)
    dt = np.diff(it) / 1e9
    mid = 0.5 * (th[1:] + th[:-1])  # heading at the interval's middle
    x = np.concatenate(([0.0], np.cumsum(speed * dt * np.cos(mid))))
    y = np.concatenate(([0.0], np.cumsum(speed * dt * np.sin(mid))))
    full = Trajectory(it, x, y, th - th[0])
    return rebase(interpolate(full, out_t))


def rebase(traj: Trajectory) -> Trajectory:
    """The trajectory seen from its first pose (which becomes the origin)."""
    c, s = math.cos(traj.theta[0]), math.sin(traj.theta[0])
    dx, dy = traj.x - traj.x[0], traj.y - traj.y[0]
    return Trajectory(traj.t_ns, c * dx + s * dy, -s * dx + c * dy, traj.theta - traj.theta[0])
