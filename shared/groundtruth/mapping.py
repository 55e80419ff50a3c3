"""Image to floor: a camera model through the floor markers, refined by a thin-plate spline.

The map from raw pixels to floor coordinates is fitted to the surveyed corners
of the floor markers in two layers:

1. a camera model (OpenCV's pinhole with radial distortion: intrinsics from
   ``station calibrate-camera``, or estimated from the floor markers when none
   are given; pose by ``solvePnP``) maps each pixel's ray to where it meets the
   floor. It is physically right everywhere, also beyond the outermost markers,
   and it says where the camera is, which the parallax correction needs;
2. a thin-plate spline (scipy's ``RBFInterpolator``, thin-plate kernel) on the
   residuals absorbs what the model cannot: an uneven floor, a lens that is not
   quite the model, small survey errors. Its smoothing is chosen by
   leave-one-marker-out cross-validation.

A TPS straight from pixels to floor (the paper's way) extrapolates poorly past
the outermost markers, where lens distortion is strongest: held out, an edge
marker comes back centimetres off, so its residual could not tell a wrong
survey entry from the edge of the map. With the camera model underneath, the
held-out residuals are millimetres everywhere and a wrong entry stands out.

``correct_parallax``: a point at height h seen where its ray meets the floor
at p truly lies at c + (p - c) (H - h) / H, c being the point under the camera
and H its height.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt
from scipy.interpolate import RBFInterpolator

from shared.errors import InputError

F64 = npt.NDArray[np.float64]

#: Smoothing values tried by cross-validation (the spline's inputs are metres).
SMOOTHING_GRID = (0.0, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1)
#: Nominal horizontal field of view used as the starting guess when no intrinsics are given.
NOMINAL_HFOV_DEG = 70.0

Groups = dict[int, tuple[F64, F64]]  # marker id -> (image corners 4x2, floor corners 4x2)


@dataclass(frozen=True)
class Intrinsics:
    K: F64
    dist: F64
    width: int
    height: int
    source: str  # "calibrated: <file>" or "estimated from the floor markers"
    #: a calibration's own one-sigma errors (fx, cx, cy, k1, k2, p1, p2), when it states them
    std: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class CameraPose:
    intrinsics: Intrinsics
    rvec: F64
    tvec: F64

    @property
    def center(self) -> F64:
        """The camera's centre in floor coordinates (x, y, height), metres."""
        r, _ = cv2.Rodrigues(self.rvec)
        c: F64 = (-r.T @ self.tvec.reshape(3)).astype(np.float64)
        return c

    def to_floor(self, pixels: F64, z: float = 0.0) -> F64:
        """Where each pixel's ray meets the plane at height z."""
        k = self.intrinsics
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        norm = cv2.undistortPoints(pts, k.K, k.dist).reshape(-1, 2)
        r, _ = cv2.Rodrigues(self.rvec)
        rays = np.c_[norm, np.ones(len(norm))] @ r  # camera -> world directions (R^T d)
        c = self.center
        s = (z - c[2]) / rays[:, 2]
        out: F64 = c[:2] + rays[:, :2] * s[:, None]
        return out

    def project(self, world: F64) -> F64:
        k = self.intrinsics
        uv, _ = cv2.projectPoints(np.asarray(world, np.float64), self.rvec, self.tvec, k.K, k.dist)
        out: F64 = np.asarray(uv, np.float64).reshape(-1, 2)
        return out


def _stack(groups: Groups, ids: list[int]) -> tuple[F64, F64]:
    img = np.concatenate([groups[i][0] for i in ids])
    flo = np.concatenate([groups[i][1] for i in ids])
    return img, flo


def estimate_intrinsics(groups: Groups, width: int, height: int) -> Intrinsics:
    """Focal length and radial distortion from the floor markers alone (one planar view).

    The principal point is fixed at the image centre and the pixels square: from
    a nearly straight-down view of a plane the focal length and the camera's
    height are only weakly separable, so calibrated intrinsics are better.
    """
    img, flo = _stack(groups, sorted(groups))
    f0 = width / (2 * np.tan(np.radians(NOMINAL_HFOV_DEG) / 2))
    k0 = np.array([[f0, 0, (width - 1) / 2], [0, f0, (height - 1) / 2], [0, 0, 1]])
    flags = (
        cv2.CALIB_USE_INTRINSIC_GUESS
        | cv2.CALIB_FIX_PRINCIPAL_POINT
        | cv2.CALIB_FIX_ASPECT_RATIO
        | cv2.CALIB_ZERO_TANGENT_DIST
        | cv2.CALIB_FIX_K3
    )
    obj = np.c_[flo, np.zeros(len(flo))].astype(np.float32)
    _rms, k, dist, _r, _t = cv2.calibrateCamera(
        [obj], [img.astype(np.float32)], (width, height), k0, None, flags=flags
    )
    return Intrinsics(
        np.asarray(k, float),
        np.asarray(dist, float).ravel(),
        width,
        height,
        "estimated from the floor markers",
    )


def solve_pose(groups: Groups, ids: list[int], intrinsics: Intrinsics) -> CameraPose:
    img, flo = _stack(groups, ids)
    obj = np.c_[flo, np.zeros(len(flo))]
    ok, rvec, tvec = cv2.solvePnP(
        obj, img, intrinsics.K, intrinsics.dist, flags=cv2.SOLVEPNP_ITERATIVE
    )
    if not ok:
        raise ValueError("solvePnP found no camera pose for the floor markers")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, intrinsics.K, intrinsics.dist, rvec, tvec)
    return CameraPose(
        intrinsics, np.asarray(rvec, np.float64).reshape(3), np.asarray(tvec, np.float64).reshape(3)
    )


@dataclass(frozen=True)
class FloorMapping:
    """Pixels (N x 2) -> floor metres (N x 2): camera model, then the residual spline."""

    camera: CameraPose
    smoothing: float
    #: the spline's data: floor points by the camera model, and their corrections
    model_points: F64
    corrections: F64
    _rbf: RBFInterpolator = field(repr=False, compare=False)

    def __call__(self, pixels: npt.ArrayLike, z: float = 0.0) -> F64:
        """Where the rays of these pixels meet the floor (z = 0), with the spline's refinement."""
        base = self.camera.to_floor(np.asarray(pixels, dtype=np.float64).reshape(-1, 2), z)
        out: F64 = base + self._rbf(base)
        return out

    @property
    def camera_xy(self) -> F64:
        return self.camera.center[:2]

    @property
    def camera_height(self) -> float:
        return float(self.camera.center[2])


def fit_mapping(
    groups: Groups, ids: list[int], intrinsics: Intrinsics, smoothing: float
) -> FloorMapping:
    pose = solve_pose(groups, ids, intrinsics)
    img, flo = _stack(groups, ids)
    base = pose.to_floor(img)
    corr = flo - base
    rbf = RBFInterpolator(base, corr, kernel="thin_plate_spline", smoothing=smoothing, degree=1)
    return FloorMapping(pose, smoothing, base, corr, rbf)


@dataclass(frozen=True)
class CrossValidation:
    smoothing: float
    #: marker id -> RMS distance (m) of its corners predicted by a map fitted without it
    held_out: dict[int, float]
    rmse: float  # over every held-out corner, m
    by_smoothing: dict[float, float]  # smoothing -> held-out RMSE (m)


def cross_validate(
    groups: Groups, intrinsics: Intrinsics, grid: tuple[float, ...] = SMOOTHING_GRID
) -> CrossValidation:
    """Leave-one-marker-out: refit everything (camera pose and spline) without each marker.

    Holding out a whole marker, not single corners, tests the map where it has
    no data of its own, which is how it is used for the robot between markers.
    """
    ids = sorted(groups)
    if len(ids) < 5:
        raise InputError(f"need at least 5 floor markers to fit and cross-validate, got {len(ids)}")
    by_s: dict[float, float] = {}
    per_marker: dict[float, dict[int, float]] = {}
    for s in grid:
        errs: dict[int, float] = {}
        sq = []
        for held in ids:
            m = fit_mapping(groups, [i for i in ids if i != held], intrinsics, s)
            d = np.linalg.norm(m(groups[held][0]) - groups[held][1], axis=1)
            errs[held] = float(np.sqrt(np.mean(d**2)))
            sq.append(d**2)
        by_s[s] = float(np.sqrt(np.mean(np.concatenate(sq))))
        per_marker[s] = errs
    best = min(grid, key=lambda s: by_s[s])
    return CrossValidation(best, per_marker[best], by_s[best], by_s)


def find_bad_markers(
    groups: Groups,
    intrinsics: Intrinsics | None,
    image_size: tuple[int, int],
    *,
    floor_m: float = 0.005,
    factor: float = 5.0,
) -> tuple[list[int], CrossValidation, Intrinsics]:
    """Markers whose held-out residual says their survey entry (or detection) is wrong.

    One wrong marker also pulls the map near its neighbours, so their held-out
    residuals rise too: flag the worst marker beyond max(floor_m, factor x
    median), drop it, cross-validate again, and repeat. ``intrinsics`` None
    means estimate them (again after each drop, as a wrong entry skews them).
    Returns (flagged ids, the cross-validation without them, the intrinsics used).
    """
    current = dict(groups)
    flagged: list[int] = []
    while True:
        intr = intrinsics or estimate_intrinsics(current, *image_size)
        cv = cross_validate(current, intr)
        worst = max(cv.held_out, key=lambda i: cv.held_out[i])
        limit = max(floor_m, factor * float(np.median(list(cv.held_out.values()))))
        if cv.held_out[worst] <= limit or len(current) <= 5:
            return sorted(flagged), cv, intr
        flagged.append(worst)
        current.pop(worst)


def correct_parallax(points: F64, camera_xy: F64, camera_height: float, height: float) -> F64:
    """Floor positions of points at ``height`` whose rays met the floor at ``points``."""
    c = np.asarray(camera_xy, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    out: F64 = c + (p - c) * (camera_height - height) / camera_height
    return out
