"""The camera, estimated jointly from everything the arena offers, with its uncertainty.

From one view of a flat floor, the focal length and the camera's height are
nearly interchangeable: the floor markers alone cannot pin them, and the
parallax correction of the robot's marker (``mapping.correct_parallax``) needs
the height. What breaks the tie:

- the robot's marker, a known square at a known height h, seen in many frames
  as the robot drives across the view: through the floor map it looks
  size x H / (H - h) large, which measures H, and its image positions at height
  h constrain the camera where the flat floor cannot. Each frame's pose is
  solved in closed form inside the residual (a rigid fit on the plane at h), so
  the least squares has only the camera's parameters, however many frames;
- a camera height the user measured (``[camera] height`` in the survey, with
  its tolerance);
- markers at known heights (``floor_markers[].height``: on a box or a wall).

Stated quantities are not exact: the robot marker's size is a parameter with
its stated tolerance as a prior (a 0.2 % print-scale error alone moves H by a
few per cent, since the marker's apparent size changes by only h / H per unit
of H), so its error shows in the uncertainty instead of hiding in the result.
The fit is scipy's ``least_squares`` over OpenCV's own camera model
(``projectPoints`` / ``undistortPoints``); the covariance is the inverse of
JᵀJ at the solution, each group of residuals scaled by its own measured
scatter.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from shared.groundtruth.mapping import Intrinsics
from shared.survey import Survey

F64 = npt.NDArray[np.float64]

_UNDISTORT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
#: Weak priors that keep the lens terms sane when the data say little about them:
#: principal point within tens of pixels of the centre, ordinary distortion.
PRIOR_SIGMA = {"cx": 50.0, "cy": 50.0, "k1": 0.5, "k2": 0.5, "p1": 0.01, "p2": 0.01}
#: ... and a focal length within half of the starting guess's either way (one sigma), and
#: inside hard bounds (times the image width): the floor alone lets it run off.
FOCAL_PRIOR = 0.5
FOCAL_BOUNDS = (0.2, 5.0)
#: Robot-marker frames used at most (spread over the session): more add little.
MAX_ROBOT_FRAMES = 1500
#: The robot marker must be seen in this many frames to help.
MIN_ROBOT_FRAMES = 10

_INTR = ("f", "cx", "cy", "k1", "k2", "p1", "p2")


@dataclass(frozen=True)
class CameraFit:
    intrinsics: Intrinsics
    rvec: F64
    tvec: F64
    height: float  # m, the camera centre above the floor
    height_sigma: float  # m, one sigma
    center_xy_sigma: float  # m, one sigma of the point under the camera
    #: covariance of the camera centre (x, y, height), m^2
    center_cov: F64
    focal_sigma: float  # px
    robot_size: float  # m, the robot marker's size as fitted
    mode: str  # which information pinned the camera
    robot_frames: int
    rms_px: dict[str, float]  # per residual group
    #: (f, cx, cy, k1, k2, p1, p2) as fitted and their covariance (zeros when kept fixed)
    intrinsics_x: F64
    intrinsics_cov: F64

    def parallax_sigma(self, offsets: F64, marker_height: float) -> F64:
        """One sigma (rms length) of the height correction's error at these points, m.

        ``offsets`` (n, 2): the points' floor positions from the point under the
        camera. The correction takes a point seen at p to c + (p - c)(H - h) / H,
        so its error is J d(c, H) with J = [h/H I, (p - c) h / H^2]: propagated
        through the camera centre's covariance (x, y, H correlated), per point.
        """
        h, H = marker_height, self.height
        off = np.asarray(offsets, dtype=np.float64).reshape(-1, 2)
        J = np.zeros((len(off), 2, 3))
        J[:, 0, 0] = J[:, 1, 1] = h / H
        J[:, :, 2] = off * h / H**2
        cov = np.einsum("nij,jk,nlk->nil", J, self.center_cov, J)
        out: F64 = np.sqrt(np.maximum(cov[:, 0, 0] + cov[:, 1, 1], 0.0))
        return out


def intrinsics_vector(K: F64, dist: F64) -> F64:
    """(f, cx, cy, k1, k2, p1, p2): the intrinsics the fit estimates (fx taken for f)."""
    d = np.r_[np.ravel(dist), np.zeros(4)]
    return np.array([K[0, 0], K[0, 2], K[1, 2], d[0], d[1], d[2], d[3]], dtype=np.float64)


def _rigid_fit_batch(local: F64, world: F64) -> tuple[F64, F64]:
    """Per frame, rotation (n,) and translation (n, 2) taking ``local`` (4, 2) to ``world``."""
    lc = local.mean(axis=0)
    a = local - lc
    wc = world.mean(axis=1)
    b = world - wc[:, None, :]
    th = np.arctan2(
        np.sum(a[None, :, 0] * b[..., 1] - a[None, :, 1] * b[..., 0], axis=1),
        np.sum(a[None] * b, axis=(1, 2)),
    )
    c, s = np.cos(th), np.sin(th)
    t = wc - np.stack([c * lc[0] - s * lc[1], s * lc[0] + c * lc[1]], axis=1)
    return th, t


def _square(size: float) -> F64:
    h = size / 2
    return np.array([[-h, h], [h, h], [h, -h], [-h, -h]])


class _Problem:
    """Residuals of the camera parameters against every observation, in units of their sigma."""

    def __init__(
        self,
        floor_obj: F64,
        floor_img: F64,
        robot_px: F64,
        survey: Survey,
        image_size: tuple[int, int],
        fixed: Intrinsics | None,
        measured_height: tuple[float, float] | None,
    ) -> None:
        self.floor_obj = floor_obj
        self.floor_img = floor_img
        self.robot_px = robot_px  # (n, 4, 2)
        rm = survey.robot_marker
        self.h = rm.height
        self.size0, self.size_sigma = rm.size, max(rm.size_tolerance, 1e-9)
        self.center0 = ((image_size[0] - 1) / 2, (image_size[1] - 1) / 2)
        self.fixed = fixed
        self.measured_height = measured_height
        self.sigma = {"floor": 0.3, "robot": 0.3}  # px, refined from the residuals
        # the intrinsics' prior (f, cx, cy, k1, k2, p1, p2): centre and sigma, set by fit_camera
        self.prior_x = np.zeros(7)
        self.prior_sigma = np.ones(7)

    def unpack(self, x: F64) -> tuple[F64, F64, F64, F64, float]:
        if self.fixed is not None:
            K, dist = self.fixed.K, self.fixed.dist
            rest = x
        else:
            f, cx, cy, k1, k2, p1, p2 = x[:7]
            K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
            dist = np.array([k1, k2, p1, p2, 0.0])
            rest = x[7:]
        return K, dist, rest[:3], rest[3:6], float(rest[6])

    def groups(self, x: F64) -> dict[str, F64]:
        K, dist, rvec, tvec, size = self.unpack(x)
        out: dict[str, F64] = {}
        uv, _ = cv2.projectPoints(self.floor_obj, rvec, tvec, K, dist)
        out["floor"] = (uv.reshape(-1, 2) - self.floor_img).ravel() / self.sigma["floor"]
        if len(self.robot_px):
            out["robot"] = self._robot(K, dist, rvec, tvec, size) / self.sigma["robot"]
        r, _ = cv2.Rodrigues(rvec)
        c = -r.T @ tvec
        if self.measured_height is not None:
            out["height"] = np.array([(c[2] - self.measured_height[0]) / self.measured_height[1]])
        out["size"] = np.array([(size - self.size0) / self.size_sigma])
        if self.fixed is None:
            out["prior"] = (x[:7] - self.prior_x) / self.prior_sigma
        return out

    def weak_prior(self, f0: float) -> None:
        """The default prior: sane lens terms, the focal length within half of ``f0``."""
        self.prior_x = np.array([f0, *self.center0, 0.0, 0.0, 0.0, 0.0])
        self.prior_sigma = np.array([FOCAL_PRIOR * f0, *(PRIOR_SIGMA[k] for k in _INTR[1:])])

    def _robot(self, K: F64, dist: F64, rvec: F64, tvec: F64, size: float) -> F64:
        n = len(self.robot_px)
        norm = cv2.undistortPoints(
            self.robot_px.reshape(-1, 1, 2), K, dist, criteria=_UNDISTORT
        ).reshape(-1, 2)
        r, _ = cv2.Rodrigues(rvec)
        rays = np.c_[norm, np.ones(len(norm))] @ r
        c = -r.T @ tvec
        s = (self.h - c[2]) / rays[:, 2]
        world = (c[:2] + rays[:, :2] * s[:, None]).reshape(n, 4, 2)
        local = _square(size)
        th, t = _rigid_fit_batch(local, world)
        cs, sn = np.cos(th)[:, None], np.sin(th)[:, None]
        fitted = (
            np.stack(
                [cs * local[:, 0] - sn * local[:, 1], sn * local[:, 0] + cs * local[:, 1]], axis=2
            )
            + t[:, None, :]
        )
        pts = np.concatenate([fitted.reshape(-1, 2), np.full((4 * n, 1), self.h)], axis=1)
        uv, _ = cv2.projectPoints(pts, rvec, tvec, K, dist)
        out: F64 = (uv.reshape(-1, 2) - self.robot_px.reshape(-1, 2)).ravel()
        return out

    def residuals(self, x: F64) -> F64:
        return np.concatenate(list(self.groups(x).values()))


def _center(rvec: F64, tvec: F64) -> F64:
    r, _ = cv2.Rodrigues(rvec)
    out: F64 = -r.T @ tvec
    return out


def _covariance(J: F64, groups: dict[str, F64], prob: _Problem) -> F64:
    """The parameters' covariance, each data group scaled by its honest scatter.

    The fit weights a group by the median of its absolute residuals (robust to a
    few bad corners), but the covariance needs their root mean square over the
    degrees of freedom left: the robot marker's residuals are heavy-tailed
    (about 1.7x their median-based scale) and each frame's pose, solved inside
    the residual, takes 3 of its 8. With the median-based scale the thousands
    of robot corners claimed about three times the information they hold (on
    the bench's seed 7 the point under the camera was up to 5 sigma off).
    """
    rows = []
    dof = {"floor": 14, "robot": 3 * len(prob.robot_px)}  # parameters each group pins
    for name, g in groups.items():
        scale = 1.0
        if name in dof and len(g) > dof[name] + 8:
            scale = max(1.0, float(np.sqrt(np.sum(g**2) / (len(g) - dof[name]))))
        rows.append(np.full(len(g), 1.0 / scale))
    Jw = J * np.concatenate(rows)[:, None]
    out: F64 = np.linalg.pinv(Jw.T @ Jw)
    return out


def fit_camera(
    floor_obj: F64,
    floor_img: F64,
    robot_px: F64,
    survey: Survey,
    start: Intrinsics,
    *,
    fixed: bool,
    use_markers_at_height: bool,
    prior: tuple[F64, F64] | None = None,
) -> CameraFit:
    """The camera from floor (and raised) marker corners and the robot marker's corners.

    ``floor_obj`` (m, 3-D) and ``floor_img`` (px) are the markers' corners;
    ``robot_px`` (n, 4, 2) the robot marker's corners in n frames; ``start`` the
    intrinsics to start from (kept fixed when ``fixed``: a calibrated camera).
    ``prior``: centre and sigma of (f, cx, cy, k1, k2, p1, p2) (default: weak,
    around ``start``'s focal length and the image centre).
    """
    size = (start.width, start.height)
    robot_px = np.asarray(robot_px, dtype=np.float64).reshape(-1, 4, 2)
    if len(robot_px) > MAX_ROBOT_FRAMES:
        robot_px = robot_px[np.linspace(0, len(robot_px) - 1, MAX_ROBOT_FRAMES).round().astype(int)]
    use_robot = len(robot_px) >= MIN_ROBOT_FRAMES
    if not use_robot:
        robot_px = robot_px[:0]
    measured = (
        (survey.camera.height, survey.camera.tolerance) if survey.camera is not None else None
    )
    prob = _Problem(
        floor_obj, floor_img, robot_px, survey, size, start if fixed else None, measured
    )
    ok, rvec, tvec = cv2.solvePnP(floor_obj, floor_img, start.K, start.dist)
    if not ok:
        raise ValueError("solvePnP found no camera pose for the floor markers")
    pose = np.r_[np.ravel(rvec), np.ravel(tvec), survey.robot_marker.size]
    lo = np.full(len(pose), -np.inf)
    hi = np.full(len(pose), np.inf)
    if fixed:
        x0 = pose
    else:
        prob.weak_prior(float(start.K[0, 0]))
        if prior is not None:
            prob.prior_x, prob.prior_sigma = (np.asarray(a, np.float64) for a in prior)
        x0 = np.r_[intrinsics_vector(start.K, start.dist), pose]
        lo = np.r_[FOCAL_BOUNDS[0] * size[0], np.full(6, -np.inf), lo]
        hi = np.r_[FOCAL_BOUNDS[1] * size[0], np.full(6, np.inf), hi]
        x0[0] = np.clip(x0[0], lo[0] * 1.01, hi[0] * 0.99)
    # twice: the second time with each group weighted by the scatter the first one left
    for _ in range(2):
        sol = least_squares(
            prob.residuals,
            x0,
            method="trf",
            loss="huber",
            f_scale=3.0,
            x_scale="jac",
            bounds=(lo, hi),
        )
        x0 = sol.x
        g = prob.groups(sol.x)
        for name in ("floor", "robot"):
            if name in g and len(g[name]) > 8:
                r = g[name] * prob.sigma[name]
                prob.sigma[name] = max(0.02, 1.4826 * float(np.median(np.abs(r))))
    cov = _covariance(sol.jac, prob.groups(sol.x), prob)
    K, dist, rv, tv, fitted_size = prob.unpack(sol.x)
    c = _center(rv, tv)
    # the camera centre's sensitivity to the parameters, by finite differences
    n_intr = 0 if fixed else 7
    grad = np.zeros((3, len(sol.x)))
    for j in range(n_intr, n_intr + 6):
        e = np.zeros(len(sol.x))
        e[j] = 1e-6
        _k, _d, r2, t2, _s = prob.unpack(sol.x + e)
        grad[:, j] = (_center(r2, t2) - c) / 1e-6
    cc = grad @ cov @ grad.T
    parts = ["calibrated" if fixed else "estimated from the floor markers"]
    if use_robot:
        parts.append(f"the robot marker in {len(robot_px)} frames")
    if measured is not None:
        parts.append(f"a measured camera height ({measured[0]:.3f} ± {measured[1]:.3f} m)")
    if use_markers_at_height:
        parts.append("markers at known heights")
    mode = parts[0] + ("" if len(parts) == 1 else " + " + " + ".join(parts[1:]))
    source = start.source if fixed else f"estimated jointly: {mode}"
    g = prob.groups(sol.x)
    rms: dict[str, float] = {
        k: float(np.sqrt(np.mean((g[k] * prob.sigma[k]) ** 2)))
        for k in ("floor", "robot")
        if k in g
    }
    return CameraFit(
        intrinsics=Intrinsics(K, np.asarray(dist, float), size[0], size[1], source),
        rvec=np.asarray(rv, float),
        tvec=np.asarray(tv, float),
        height=float(c[2]),
        height_sigma=float(np.sqrt(max(cc[2, 2], 0.0))),
        center_xy_sigma=float(np.sqrt(max(cc[0, 0] + cc[1, 1], 0.0) / 2)),
        center_cov=cc,
        focal_sigma=0.0 if fixed else float(np.sqrt(max(cov[0, 0], 0.0))),
        robot_size=fitted_size,
        mode=mode,
        robot_frames=len(robot_px),
        rms_px=rms,
        intrinsics_x=intrinsics_vector(K, dist) if fixed else sol.x[:7].copy(),
        intrinsics_cov=np.zeros((7, 7)) if fixed else cov[:7, :7],
    )
