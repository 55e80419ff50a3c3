"""ICP odometry (scan-to-scan or scan-to-local-map) and generalized odometry (seed 002).

ICP odometry chains the scan matcher's relative poses. The initial guess of
each match is the source's own odometry motion when it has one (a CARMEN
log's ``ODOM`` lines), else the previous increment (constant velocity), with
its rotation replaced by the gyro's turn when a gyro is given: ICP only
converges from within some tens of centimetres and degrees.

A session's scans are skewed: the robot turns during the revolution (see
:mod:`station.lidar.deskew`). Each one is de-skewed before it is matched,
with the guess's motion (and the gyro's rotation), then once more with the
motion its match found. Measured on 3-5 minute simulated sessions of the
random operator (turns at up to 1.72 rad/s, track slip), scan-to-map ATE
(SE(2)-aligned RMSE): 29-52 cm without de-skew, 0.8-1.4 cm with it at
constant velocity, 0.5-0.8 cm with the gyro.

Scan-to-local-map matches each scan against the points of the last
``map_scans`` scans placed with their estimated poses, which averages the
sampling noise of single scans and drifts less than scan-to-scan (on the
same sessions, de-skewed: 3-5 cm). The map is thinned to one mean point per
``map_voxel`` cell (:func:`voxel_means`).

Generalized odometry (seed 002, eqs. 1-9) takes only the *speed* from the
scan matcher (eq. 4: the magnitude of its pose change over time, signed by
whether the motion was forward) and the heading from the bias-corrected gyro
(eq. 7), and integrates ``dx = V dt cos(theta)``, ``dy = V dt sin(theta)``
(eqs. 5, 6, 9) at the IMU rate: track slip does not enter at all, and the
heading does not inherit the scan matcher's rotation errors. It needs the
gyro's bias taken out; where no standstill allows that, its heading drifts
(7-41 cm ATE on those sessions, driven by an operator who never stopped for
a second), and ``drift_window_s`` takes the drift out against the scan
matcher's heading instead (1.7-2.5 cm with 30 s).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from shared.trajectory import Trajectory
from station.lidar.deskew import GyroHeading, advance, twist
from station.lidar.deskew import deskew as deskew_scan
from station.lidar.frontend import Reference, robust_match
from station.lidar.icp import IcpResult, Target, icp, se2_matrix, se2_params, transform
from station.lidar.scans import FloatArray, Scan2D

Pose = tuple[float, float, float]
MODES = ("scan_to_scan", "scan_to_map")


@dataclass(frozen=True)
class LidarOdometry:
    trajectory: Trajectory  # one pose per scan, the first at the origin (or at ``start``)
    results: list[IcpResult]  # one per scan after the first
    #: per matched scan: whether the match is not to be trusted in full (robust only): its
    #: fit check failed even after the search, or it was ambiguous along a weak direction
    flagged: list[bool] = field(default_factory=list)
    searched: int = 0  # matches that needed more than the cheap starts
    #: per matched scan (robust only): ambiguous along its weak direction (a corridor's
    #: axis), where the prior's position along it was kept
    ambiguous: list[bool] = field(default_factory=list)
    #: per matched scan (robust only): the step's (x, y, theta) covariance, inflated along
    #: an ambiguous direction
    covariances: list[FloatArray] = field(default_factory=list)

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
    # stamps that repeat (CSAIL prints 10 s resolution) cannot place odometry between
    # scans: every guess would be a zero step and one a jump of metres
    if len(od) < 2 or np.any(np.diff(od[:, 0]) <= 0):
        return None

    def at(t_ns: int) -> Pose:
        i = max(int(np.searchsorted(od[:, 0], t_ns, side="right")) - 1, 0)
        return float(od[i, 1]), float(od[i, 2]), float(od[i, 3])

    return at


#: a second de-skew pass is skipped when it would move no point by more than this (m):
#: a fifth of the simulated range noise (measured: 1 mm instead costs 25 % in speed,
#: and moves the simulated sessions' ATE by at most 0.3 cm, either way)
RESKEW_M = 2e-3
#: an ambiguous match (a corridor) keeps the median of this many last verified steps along
#: its weak direction: one wrong step that looked verified must not become the prior
STEADY_STEPS = 5
#: ... of the steps turning as much as the match, more or less than this (rad): a turn on the
#: spot says nothing of the speed along the corridor that follows it (ACES: four such keyframes,
#: then six metre-long steps down a featureless corridor all kept at zero), and a straight
#: step nothing of a turn (ACES: turns on the spot put a metre forward)
STEADY_TURN = math.radians(15.0)
STEADY_KIND = 3  # ... when it has this many steps of the match's kind (else all of them)
#: ICP iterations of the last gate at most (see icp.COARSE_MAX_ITER)
MAX_ITER = 20


def _skew_change(
    scan: Scan2D, pts: FloatArray, used: Pose, found: Pose, heading: GyroHeading | None
) -> float:
    """A bound on how far de-skewing with ``found`` instead of ``used`` moves a point (m).

    A velocity change dv moves a beam taken tau from the reference by
    |tau| |dv| (and by |tau| |dw| r for a point at range r); where the gyro
    gives the rotation, the turn rate does not enter. Steady motion changes
    little from one increment to the next, so most second passes are skipped.
    """
    assert scan.t_start_ns is not None and scan.t_end_ns is not None
    half = max(abs(scan.t_start_ns - scan.t_ns), abs(scan.t_end_ns - scan.t_ns)) / 1e9
    dw = abs(found[2] - used[2])
    if heading is not None and heading.covers(scan.t_start_ns, scan.t_end_ns):
        dw = 0.0
    reach = float(np.sqrt(np.max(np.einsum("ij,ij->i", pts, pts)))) if len(pts) else 0.0
    return half * (math.hypot(found[0] - used[0], found[1] - used[1]) + dw * reach)


def voxel_means(points: FloatArray, cell: float) -> FloatArray:
    """One point per occupied ``cell`` x ``cell`` square: the mean of the points in it.

    The local map stacks ten scans of the same walls, so a point's five
    nearest neighbours lie within a centimetre of it, all range noise, and
    their PCA normal points anywhere: measured on a simulated session, that
    tripled scan-to-map's ATE. Averaging per 3 cm cell both removes the
    duplicates (normals then span ~10 cm of wall) and averages the noise.
    """
    key = np.floor(points / cell).astype(np.int64)
    # one int64 per cell (2**31 cells a side is 64 000 km at 3 cm): a 1-D unique is
    # several times faster than np.unique(axis=0)
    flat = key[:, 0] * (1 << 31) + key[:, 1]
    _, inverse, count = np.unique(flat, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    return np.column_stack(
        (
            np.bincount(inverse, points[:, 0]) / count,
            np.bincount(inverse, points[:, 1]) / count,
        )
    )


def _steady_prior(steady: dict[bool | None, deque[Pose]]) -> Callable[[float], Pose]:
    """The prior step for a match turning by a given angle: the median of its kind's steps.

    Of all last steps (``steady[None]``) while its kind has fewer than
    ``STEADY_KIND`` (two turns, one on the spot and one driving, are no median).
    """

    def prior(theta: float) -> Pose:
        kind = steady[abs(theta) >= STEADY_TURN]
        m = np.median(np.array(kind if len(kind) >= STEADY_KIND else steady[None]), axis=0)
        return float(m[0]), float(m[1]), float(m[2])

    return prior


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
    deskew: bool = True,
    gyro: tuple[np.ndarray, np.ndarray] | None = None,
    deskew_passes: int = 2,
    map_voxel: float = 0.03,
    robust: bool = True,
) -> LidarOdometry:
    """Chain ICP matches over ``scans``; ``times_ns`` overrides the scans' stamps.

    ``gyro`` is ``(t_ns, rate)``: turn-rate samples (rad/s about z, same clock
    as the scans). Where they span a scan interval, the guess's rotation is
    the gyro's turn over it, and the de-skew's rotation within each
    revolution too. ``deskew`` (scans with beam times only: a session's, not
    a CARMEN log's) moves every beam to its scan's time before matching;
    without a gyro the motion is the previous increment's (constant
    velocity). With ``deskew_passes=2`` a scan is de-skewed again with the
    motion its own match found and matched again from there: the previous
    increment lags the scan's motion by a revolution, which in a spin that
    speeds up is most of the skew (skipped when it would move no point by
    more than ``RESKEW_M``). ``map_voxel`` (m, scan_to_map) thins the local
    map to one mean point per cell; 0 keeps every point.
    """
    if mode not in MODES:
        raise ValueError(f"unknown ICP odometry mode {mode!r} (one of {', '.join(MODES)})")
    if not scans:
        raise ValueError("ICP odometry needs at least one scan")
    if deskew_passes not in (1, 2):
        raise ValueError(f"deskew_passes must be 1 or 2, got {deskew_passes}")
    t = np.asarray(times_ns if times_ns is not None else [s.t_ns for s in scans], dtype=np.int64)
    heading = GyroHeading(*gyro) if gyro is not None else None

    def points(scan: Scan2D, velocity: Pose) -> FloatArray:
        return deskew_scan(scan, velocity, heading) if deskew else scan.points()

    def match(pts: FloatArray, target: Target, init: Pose) -> IcpResult:
        return icp(
            pts, target, init, method=method, max_dist=max_dist, trim=trim, max_iter=MAX_ITER
        )

    poses: list[Pose] = [(0.0, 0.0, 0.0)]
    results: list[IcpResult] = []
    flagged: list[bool] = []
    ambiguous: list[bool] = []
    covariances: list[FloatArray] = []
    searched = 0
    velocity: Pose = (0.0, 0.0, 0.0)  # body frame, m/s and rad/s: the last increment's
    # the last increment a match verified (fit passed, not ambiguous): the prior of the next
    # step. A corridor's ambiguous or failed match must not become the next guess, or one
    # zero step along a corridor makes every following one zero too
    trusted: Pose = (0.0, 0.0, 0.0)
    # the last verified steps, straight and turning apart: a keyframed log keeps a scan per
    # metre straight on and per 20-30 degrees on the spot, and each is the other's poor prior
    steady = {kind: deque[Pose](maxlen=STEADY_STEPS) for kind in (False, True, None)}
    prev_pts = points(scans[0], velocity)
    window: deque[FloatArray] = deque([prev_pts], maxlen=map_scans)
    for k in range(1, len(scans)):
        a, b = scans[k - 1], scans[k]
        dt = (t[k] - t[k - 1]) / 1e9
        # the source's odometry, else constant velocity (over this scan's own interval)
        cv = advance(velocity, dt)
        step = relative(odom(a.t_ns), odom(b.t_ns)) if odom is not None else cv
        starts: list[tuple[Pose, str]] = []
        if odom is None and robust:
            # the last verified step first: the keyframed logs keep a scan per metre or
            # 20 degrees at any speed, and constant velocity over an interval four times
            # the last one turns a 30-degree step into 120 degrees
            step, starts = trusted, [(cv, "velocity")]
        prior: Callable[[float], Pose] | None = None  # the guess's: the odometry knows best
        if odom is None and steady[None]:
            prior = _steady_prior(steady)
        if heading is not None and heading.covers(a.t_ns, b.t_ns):
            step = (step[0], step[1], heading.change(a.t_ns, b.t_ns))
        guess = se2_params(se2_matrix(*poses[-1]) @ se2_matrix(*step))
        used = twist(step, dt)
        pts = points(b, used)
        if len(pts) < min_points or len(prev_pts) < 3:
            pose = guess  # too few returns to match: dead-reckon on the guess
        else:
            if mode == "scan_to_scan":
                target = Target(prev_pts)
            else:
                # local map in the frame of the latest pose (keeps coordinates small)
                inv = np.asarray(np.linalg.inv(se2_matrix(*poses[-1])), dtype=np.float64)
                local = transform(np.vstack(window), *se2_params(inv))
                pts_map = voxel_means(local, map_voxel) if map_voxel > 0 else local
                # two long matches (the de-skew passes) from close starts: pairs carry over
                target = Target(pts_map, reuse_pairs=True)
            if robust:
                rm = robust_match(
                    pts, Reference(target, prev_pts), step, match, starts=starts, prior=prior
                )
                r = rm.result
                flagged.append(not rm.ok or rm.ambiguous)
                ambiguous.append(rm.ambiguous)
                assert rm.covariance is not None
                covariances.append(rm.covariance)
                searched += rm.start in ("search", "correlative")
            else:
                r = match(pts, target, step)
            if deskew and deskew_passes == 2 and b.timed and r.inlier_share >= min_inliers:
                found = twist((r.x, r.y, r.theta), dt)
                if _skew_change(b, pts, used, found, heading) > RESKEW_M:
                    pts = points(b, found)
                    r = match(pts, target, (r.x, r.y, r.theta))
            results.append(r)
            pose = se2_params(se2_matrix(*poses[-1]) @ se2_matrix(r.x, r.y, r.theta))
            if r.inlier_share < min_inliers:
                pose = guess  # a failed match: keep the guess, do not chain the failure
            elif not robust or not flagged[-1]:
                trusted = relative(poses[-1], pose)
                steady[abs(trusted[2]) >= STEADY_TURN].append(trusted)
                steady[None].append(trusted)
        velocity = twist(relative(poses[-1], pose), dt)
        poses.append(pose)
        if len(pts) >= 3:
            prev_pts = pts
            window.append(transform(pts, *pose))

    p = np.array(poses)
    traj = Trajectory(t, p[:, 0], p[:, 1], np.unwrap(p[:, 2]))
    return LidarOdometry(traj, results, flagged, searched, ambiguous, covariances)


#: beyond its first or last scan a trajectory is extrapolated at its end interval's
#: velocity for at most this many of those intervals, then held
EXTRAPOLATE_INTERVALS = 2.0


def interpolate(traj: Trajectory, t_ns: np.ndarray) -> Trajectory:
    """Poses at ``t_ns``, for one pose per record: linear, extrapolated a little at the ends.

    A session's last records come after its last complete revolution (up to
    one revolution and a record later): held there, a robot turning at
    1.7 rad/s showed a 20-degree heading error at the last record. The end
    intervals' velocities carry the poses on for up to
    ``EXTRAPOLATE_INTERVALS`` of them; beyond that the pose is held.
    """
    tq = np.asarray(t_ns, dtype=np.int64)
    ts = (traj.t_ns - traj.t_ns[0]).astype(np.float64)
    q = (tq - traj.t_ns[0]).astype(np.float64)
    out = [np.interp(q, ts, v) for v in (traj.x, traj.y, traj.theta)]
    if len(ts) >= 2:
        for end, nb, side in ((0, 1, q < ts[0]), (-1, -2, q > ts[-1])):
            span = ts[end] - ts[nb]
            if span == 0 or not side.any():
                continue
            reach = EXTRAPOLATE_INTERVALS * abs(span)
            dt = np.clip(q[side] - ts[end], -reach, reach)
            for o, v in zip(out, (traj.x, traj.y, traj.theta), strict=True):
                o[side] = v[end] + (v[end] - v[nb]) / span * dt
    return Trajectory(tq, out[0], out[1], out[2])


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
    scan_traj: Trajectory,
    imu_t: np.ndarray,
    heading: np.ndarray,
    out_t: np.ndarray,
    *,
    drift_window_s: float | None = None,
) -> Trajectory:
    """Integrate eqs. 5-9: speed from ``scan_traj``, heading (rad at ``imu_t``) from the gyro.

    Each IMU interval uses the speed of the scan interval it falls in; the
    result is sampled at ``out_t`` and starts at the origin.

    ``drift_window_s`` (off by default) first removes the heading's slow
    drift against the scan matcher's heading (:func:`remove_heading_drift`),
    for gyros whose bias could not be estimated from standstills.
    """
    v, v_end = scan_speed(scan_traj)
    it = np.asarray(imu_t, dtype=np.int64)
    th = np.asarray(heading, dtype=np.float64)
    if len(it) < 2:
        raise ValueError("generalized odometry needs gyro samples")
    if drift_window_s is not None:
        th = remove_heading_drift(scan_traj, it, th, drift_window_s)
    k = np.clip(np.searchsorted(v_end, it[1:], side="left"), 0, len(v) - 1)
    inside = (it[1:] > scan_traj.t_ns[0]) & (it[1:] <= scan_traj.t_ns[-1])
    speed = np.where(inside, v[k], 0.0)
    dt = np.diff(it) / 1e9
    th = th - th[0]  # the path and its heading in one frame, whatever the heading's zero
    mid = 0.5 * (th[1:] + th[:-1])  # heading at the interval's middle
    x = np.concatenate(([0.0], np.cumsum(speed * dt * np.cos(mid))))
    y = np.concatenate(([0.0], np.cumsum(speed * dt * np.sin(mid))))
    full = Trajectory(it, x, y, th)
    return rebase(interpolate(full, out_t))


def remove_heading_drift(
    scan_traj: Trajectory, imu_t: np.ndarray, heading: np.ndarray, window_s: float
) -> FloatArray:
    """``heading`` less its drift against the scan matcher's heading: a complementary filter.

    The gyro is precise over seconds but drifts by its bias (0.01 rad/s is
    0.6 deg a second); the scan matcher's heading does not drift like that
    but is noisier from scan to scan. Their difference, smoothed over
    ``window_s`` (a line fitted in a centred window), is the gyro's drift and
    is subtracted, so the result follows the gyro within the window and the
    scans beyond it. Where
    ``gyro_heading`` finds no standstill to estimate the bias (a run that
    never stops for a second), this is what keeps the generalized odometry's
    heading: measured on three 3-5 minute simulated sessions of such a run,
    ATE 7-41 cm without it, 1.7-2.5 cm with a 30 s window.
    """
    if window_s <= 0:
        raise ValueError(f"drift window must be > 0 s, got {window_s}")
    it = np.asarray(imu_t, dtype=np.int64)
    ts = scan_traj.t_ns
    # seconds from the first scan: absolute ns in float64 would round to 256 ns
    q = (it - ts[0]) / 1e9
    s = (ts - ts[0]) / 1e9
    gyro_at_scans = np.interp(s, q, heading)
    d = (gyro_at_scans - gyro_at_scans[0]) - (scan_traj.theta - scan_traj.theta[0])
    # a straight line fitted to the difference within the window, evaluated at the
    # scan's time: a window's mean would lag a bias's ramp wherever the window is
    # cut short (the first and last window_s / 2), by up to a quarter window of bias
    lo = np.searchsorted(s, s - window_s / 2, side="left")
    hi = np.searchsorted(s, s + window_s / 2, side="right")

    def window_sum(v: FloatArray) -> FloatArray:
        c = np.concatenate(([0.0], np.cumsum(v)))
        return np.asarray(c[hi] - c[lo], dtype=np.float64)

    u = s - s.mean()  # centred: the sums below then keep their precision
    n, su, suu = window_sum(np.ones_like(u)), window_sum(u), window_sum(u * u)
    sd, sud = window_sum(d), window_sum(u * d)
    det = n * suu - su * su
    flat = det <= 1e-12 * np.maximum(n * suu, 1e-300)  # one scan in the window: its mean
    slope = np.where(flat, 0.0, (n * sud - su * sd) / np.where(flat, 1.0, det))
    drift = (sd - slope * su) / n + slope * u
    return np.asarray(heading - np.interp(q, s, drift), dtype=np.float64)


def rebase(traj: Trajectory) -> Trajectory:
    """The trajectory seen from its first pose (which becomes the origin)."""
    c, s = math.cos(traj.theta[0]), math.sin(traj.theta[0])
    dx, dy = traj.x - traj.x[0], traj.y - traj.y[0]
    return Trajectory(traj.t_ns, c * dx + s * dy, -s * dx + c * dy, traj.theta - traj.theta[0])
