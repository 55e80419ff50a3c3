"""Odometry edges whose covariance knows a scan match's weak direction.

In a corridor a scan match is sure across it and unsure along it: the
point-to-line information (each point's wall normal, and its lever for the
rotation) is small along the corridor. Measured on Freiburg-101, Orebro and
ACES, the front end's wrong pairs (off by 0.3-5.7 m) are off along the weak
direction (|cos| 0.8-1.0 on nearly all) and their weakest eigenvalue is 0.01-0.1
where the median pair's is about 0.2. So each edge's covariance is the
step's base sigma scaled per eigen-direction by how much weaker that direction
is than a typical match's (capped), and the edge enters with a Huber kernel:
a loop closure then moves the error into the weak edges instead of spreading
it over all of them.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from station.lidar.icp import Target, icp, transform
from station.lidar.scans import FloatArray

Pose = tuple[float, float, float]

TYPICAL = 0.2  # a well-constrained match's weakest eigenvalue (per point, normalised)
MAX_SCALE = 100.0  # the sigma grows at most this much along a weak direction
NEAR = 0.3  # m: pairs for the information
HUBER_K = 1.345
FLAGGED_TURN = math.radians(45.0)  # rad: the heading sigma of a flagged match, at least
#: a keyframe step re-matched (refine) is kept when it moves the front end's by at most this
#: (m, plus per m of the step; deg) and at least REFINE_SHARE of its points pair up
REFINE_M = (0.02, 0.05)
REFINE_DEG = 1.0
REFINE_SHARE = 0.5


def base_sigmas(step: Pose, inflate: float) -> FloatArray:
    dist = math.hypot(step[0], step[1])
    sxy = (0.01 + 0.03 * dist) * inflate
    sth = (math.radians(0.25) + 0.02 * abs(step[2])) * inflate
    if inflate > 1:  # a match the front end could not verify may be off by any turn
        sth = max(sth, FLAGGED_TURN)
    return np.array([sxy, sxy, sth])


def refine(src: FloatArray, t: Target, step: Pose) -> Pose:
    """The keyframe step re-matched from the front end's, when the two agree closely.

    The front end chains scan-to-scan matches and each stops a little short of
    the minimum along a corridor: measured on the simulated floor, its steps are
    1.1 % short in every direction (a consistent, shrunken map that no closure
    between laps can correct), while one ICP between the two keyframes, started
    at the chained step, is 0.03 % off. The re-matched step is kept only close
    to the chained one, so a keyframe pair that ICP cannot settle (a flagged
    match, a bare corridor) keeps the front end's. Only for keyframes several
    scans apart (a chain of matches): one scan apart, the step is a match already.
    """
    r = icp(src, t, step, method="point_to_line", max_dist=(1.0, 0.3), trim=0.9)
    dist = math.hypot(r.x - step[0], r.y - step[1])
    near = dist <= REFINE_M[0] + REFINE_M[1] * math.hypot(step[0], step[1])
    turn = abs(math.degrees(r.theta - step[2]))
    if near and turn <= REFINE_DEG and r.inlier_share >= REFINE_SHARE:
        return (r.x, r.y, r.theta)
    return step


def information(src: FloatArray, t: Target, step: Pose) -> FloatArray | None:
    """The match's 2 x 2 translational information per point (wall normals) in the target frame."""
    p = transform(src, *step)
    d, i = t.tree.query(p, distance_upper_bound=NEAR)
    ok = np.isfinite(d)
    if ok.sum() < 10:
        return None
    n = t.normals[i[ok]]
    return np.asarray(n.T @ n / len(p))


def odometry_covariance(step: Pose, inflate: float, info: FloatArray | None) -> FloatArray:
    """The base sigmas' covariance, stretched along the match's weak direction."""
    s = base_sigmas(step, inflate)
    cov = np.diag(s**2)
    if info is not None:
        vals, vecs = np.linalg.eigh(info)
        scale = np.clip((TYPICAL / np.maximum(vals, 1e-9)) ** 2, 1.0, MAX_SCALE)
        cov_t = vecs @ np.diag((s[0] * scale) ** 2) @ vecs.T  # in the target frame
        # Pose2's between-factor error is in the newer pose's frame: rotate by -theta
        c, sn = math.cos(step[2]), math.sin(step[2])
        rot = np.array([[c, sn], [-sn, c]])
        cov[:2, :2] = rot @ cov_t @ rot.T
    return cov


def odometry_noise(cov: FloatArray) -> gtsam.noiseModel.Base:
    """A Huber-robust Gaussian: past a few sigmas an edge costs linearly, so the error of a
    loop gathers in the edges that are wrong instead of spreading over all of them."""
    g = gtsam.noiseModel.Gaussian.Covariance(cov)
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K), g)
