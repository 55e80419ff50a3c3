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

from station.lidar.icp import Target, transform
from station.lidar.scans import FloatArray

Pose = tuple[float, float, float]

TYPICAL = 0.2  # a well-constrained match's weakest eigenvalue (per point, normalised)
MAX_SCALE = 100.0  # the sigma grows at most this much along a weak direction
NEAR = 0.3  # m: pairs for the information
HUBER_K = 1.345
FLAGGED_TURN = math.radians(45.0)  # rad: the heading sigma of a flagged match, at least


def base_sigmas(step: Pose, inflate: float) -> FloatArray:
    dist = math.hypot(step[0], step[1])
    sxy = (0.01 + 0.03 * dist) * inflate
    sth = (math.radians(0.25) + 0.02 * abs(step[2])) * inflate
    if inflate > 1:  # a match the front end could not verify may be off by any turn
        sth = max(sth, FLAGGED_TURN)
    return np.array([sxy, sxy, sth])


def information(src: FloatArray, tgt: FloatArray, step: Pose) -> FloatArray | None:
    """The match's 2 x 2 translational information per point (wall normals) in the target frame."""
    if len(src) < 10 or len(tgt) < 10:
        return None
    t = Target(tgt)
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
