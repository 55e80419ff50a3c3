"""Camera intrinsics from photographs of a ChArUco board.

The overhead ground truth needs the camera's focal length, principal point and
lens distortion; they come from a separate set of photographs of a printed
ChArUco board held under the camera at many poses (tilted, near the image
corners, near and far). The board is used for nothing else: the arena's floor
markers are never part of these images, and the arena's images never contain
the board.

A ChArUco board's markers are numbered 0..N-1 by default, which would collide
with the arena's floor markers (ids 0..14 in the simulated arena). The default
board therefore uses ids 15..31 of DICT_4X4_50, clear of the floor markers and
of the robot's marker (42). A board made by another generator usually starts
at id 0: pass its first id as the sixth field of ``--board``.

The default board, 7 x 5 squares of 4 cm with 3 cm markers, is 28 x 20 cm:
it fits A4 landscape printed at 100 % (with ~8 mm margins) but not US
letter; print it larger (A3) or pass a smaller board's ``--board``, knowing
that a smaller board pins the principal point down less well.

The result is a JSON file (``load_camera`` reads it back, with errors that
name the file and the field). The lens model is radial k1, k2 by default:
with a board this small, the tangential terms p1, p2 and a third radial term
k3 trade off against the principal point and mostly fit noise; ask for them
explicitly when a lens needs them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from shared.atomic import write_atomic
from shared.charuco_board import DEFAULT_BOARD, BoardSpec
from shared.errors import UserError
from shared.textfile import read_user_text

F64 = npt.NDArray[np.float64]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
FORMAT = "odomlab-camera/1"
MIN_CORNERS = 6  # fewer do not constrain a view's pose (and may all lie on a line)
FEW_CORNERS = 10  # below this an image is used, but said to contribute little
MIN_IMAGES = 3
FEW_IMAGES = 10
_DIST_NAMES = ("k1", "k2", "p1", "p2", "k3")


class CameraCalibrationError(UserError, ValueError):
    """Calibration cannot proceed; the message says which input is at fault."""


class CameraFileError(UserError, ValueError):
    """A camera file that cannot be used; the message names the file and the field."""


def _dictionary_size(name: str) -> int:
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    return int(d.bytesList.shape[0])


def parse_board(text: str) -> BoardSpec:
    """``SQUARES_X,SQUARES_Y,SQUARE_M,MARKER_M,DICT[,FIRST_ID]`` -> BoardSpec.

    FIRST_ID defaults to 0 here, as other board generators number their
    markers; the built-in default board (``DEFAULT_BOARD``) starts at 15.
    """
    parts = [p.strip() for p in text.split(",")]
    usage = "SQUARES_X,SQUARES_Y,SQUARE_M,MARKER_M,DICT[,FIRST_ID], e.g. 7,5,0.04,0.03,DICT_4X4_50"
    if len(parts) not in (5, 6):
        raise CameraCalibrationError(f"--board {text!r}: expected {usage}")
    try:
        sx, sy = int(parts[0]), int(parts[1])
        square, marker = float(parts[2]), float(parts[3])
        first = int(parts[5]) if len(parts) == 6 else 0
    except ValueError:
        raise CameraCalibrationError(f"--board {text!r}: expected {usage}") from None
    name = parts[4].upper()
    if not name.startswith("DICT_"):
        name = f"DICT_{name}"
    if not isinstance(getattr(cv2.aruco, name, None), int):
        raise CameraCalibrationError(f"--board {text!r}: unknown ArUco dictionary {parts[4]!r}")
    if sx < 3 or sy < 3:
        raise CameraCalibrationError(f"--board {text!r}: a board needs at least 3 x 3 squares")
    if not (0 < marker < square) or not math.isfinite(square):
        raise CameraCalibrationError(
            f"--board {text!r}: need 0 < MARKER_M < SQUARE_M (metres), got {marker:g}, {square:g}"
        )
    spec = BoardSpec(sx, sy, square, marker, name, first)
    size = _dictionary_size(name)
    if first < 0 or first + spec.n_markers > size:
        raise CameraCalibrationError(
            f"--board {text!r}: ids {first}..{first + spec.n_markers - 1} do not fit in "
            f"{name} (ids 0..{size - 1})"
        )
    return spec


# -- inputs -------------------------------------------------------------------------------


def collect_images(inputs: Iterable[Path]) -> list[Path]:
    """Image files named directly, or found (not recursively) in the folders named."""
    found: list[Path] = []
    for p in inputs:
        p = Path(p)
        if p.is_dir():
            files = sorted(
                f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES
            )
            if not files:
                raise CameraCalibrationError(
                    f"{p}: no images in this folder ({', '.join(IMAGE_SUFFIXES)})"
                )
            found.extend(files)
        elif p.is_file():
            found.append(p)
        else:
            raise CameraCalibrationError(f"{p}: no such file or folder")
    if not found:
        raise CameraCalibrationError("no images given")
    return found


# -- calibration ------------------------------------------------------------------------------


@dataclass
class ImageResult:
    file: str
    corners: int = 0
    rms_px: float | None = None  # None: not used
    note: str = ""

    @property
    def used(self) -> bool:
        return self.rms_px is not None


@dataclass
class Calibration:
    width: int
    height: int
    K: F64
    dist: F64
    rms_px: float
    board: BoardSpec
    images: list[ImageResult]
    std: dict[str, float]
    flags: list[str]
    warnings: list[str] = field(default_factory=list)

    @property
    def images_used(self) -> int:
        return sum(r.used for r in self.images)

    @property
    def corners_used(self) -> int:
        return sum(r.corners for r in self.images if r.used)

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "dist_model": list(_DIST_NAMES[: len(self.dist)]),
            "rms_px": self.rms_px,
            "images_used": self.images_used,
            "corners_used": self.corners_used,
            "std": self.std,
            "flags": self.flags,
            "board": self.board.to_json(),
            "images": [
                {"file": r.file, "corners": r.corners, "rms_px": r.rms_px, "note": r.note}
                for r in self.images
            ],
            "warnings": self.warnings,
            "opencv": cv2.__version__,
        }


def _refine(img: Any, corners: Any, marker_corners: Any, spec: BoardSpec) -> Any:
    """Chessboard corners refined again, in a window sized to the board's squares in the image.

    The ChArUco detector's own refinement leaves some corners 0.2-0.4 px off
    (measured on rendered boards with known corners); ``cornerSubPix`` with a
    window about a fifth of a square (clear of the neighbouring markers'
    edges) brings them to a few hundredths. A corner that moves more than a
    pixel is left as detected.
    """
    edges = [
        np.linalg.norm(np.roll(c.reshape(4, 2), -1, axis=0) - c.reshape(4, 2), axis=1)
        for c in marker_corners
    ]
    square_px = float(np.median(np.concatenate(edges))) * spec.square_m / spec.marker_m
    half = int(np.clip(round(square_px / 10), 2, 6))
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    refined = cv2.cornerSubPix(img, corners.copy(), (half, half), (-1, -1), criteria)
    moved = np.linalg.norm((refined - corners).reshape(-1, 2), axis=1) > 1.0
    refined[moved] = corners[moved]
    return refined


def make_detector(board: cv2.aruco.CharucoBoard) -> cv2.aruco.CharucoDetector:
    """A ChArUco detector that also finds the board held far away.

    OpenCV ignores markers whose outline is under 3 % of the image's larger
    side (58 px on a 1920 px image), which drops a 28 cm board beyond ~2 m;
    2 % still keeps tiny specks of clutter out.
    """
    params = cv2.aruco.DetectorParameters()
    params.minMarkerPerimeterRate = 0.02
    return cv2.aruco.CharucoDetector(board, cv2.aruco.CharucoParameters(), params)


def detect_board(
    img: Any, spec: BoardSpec, board: cv2.aruco.CharucoBoard, detector: cv2.aruco.CharucoDetector
) -> tuple[Any, Any, int, str]:
    """(object points, image points, corners found, note) of one grayscale image.

    The points are None when the image cannot be used; the note says why.
    """
    corners, ids, marker_corners, marker_ids = detector.detectBoard(img)
    n = 0 if ids is None else len(ids)
    if n == 0:
        markers = 0 if marker_ids is None else len(marker_ids)
        why = f"no board corners ({markers} board markers)" if markers else "no board found"
        return None, None, 0, why
    if n < MIN_CORNERS:
        return None, None, n, f"only {n} corners (need {MIN_CORNERS})"
    if board.checkCharucoCornersCollinear(ids):
        return None, None, n, "corners on one line"
    corners = _refine(img, corners, marker_corners, spec)
    match: Any = board.matchImagePoints  # OpenCV's stubs want a list of corner arrays
    obj, pts = match(corners, ids)
    return obj, pts, n, ""


def _high_error(per_view: F64) -> npt.NDArray[np.bool_]:
    errors = np.asarray(per_view, dtype=np.float64).ravel()
    out: npt.NDArray[np.bool_] = errors > max(0.5, 3 * float(np.median(errors)))
    return out


def _calibrate_opencv(
    objs: list[Any], pts: list[Any], size: tuple[int, int], flags: int
) -> tuple[Any, ...]:
    """(rms, K, dist, std, per-view rms) of OpenCV's calibration, out of a false minimum.

    Started from no distortion, OpenCV's solver can settle in a false minimum
    when a board sits at the edge of a strongly distorted image (found on a
    simulated k1 = -0.25 lens: a view at 1.9 px, the principal point 105 px
    off, while each of that view's corners is within 0.1 px of the true lens).
    So views far above the others' error are left out once, and the solver
    restarted on every view from that result; the better of the two is kept.
    """
    calibrate_ext: Any = cv2.calibrateCameraExtended  # the stubs do not allow None guesses
    rms, K, dist, _, _, std, _, per_view = calibrate_ext(objs, pts, size, None, None, flags=flags)
    high = _high_error(per_view)
    if high.any() and (~high).sum() >= MIN_IMAGES:
        keep = [i for i in range(len(objs)) if not high[i]]
        guess = calibrate_ext(
            [objs[i] for i in keep], [pts[i] for i in keep], size, None, None, flags=flags
        )
        again = calibrate_ext(
            objs,
            pts,
            size,
            guess[1].copy(),
            guess[2].copy(),
            flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS,
        )
        if again[0] < rms:
            rms, K, dist, _, _, std, _, per_view = again
    return rms, K, dist, std, per_view


def calibrate(
    paths: Sequence[Path],
    spec: BoardSpec = DEFAULT_BOARD,
    *,
    tangential: bool = False,
    k3: bool = False,
) -> Calibration:
    """Detect the board in every image and calibrate on those that show enough of it.

    Images that show too little of the board are skipped (and said so);
    images of another size than the first are an error, since they cannot be
    from the same camera mode.
    """
    if not paths:
        raise CameraCalibrationError("no images given")
    found = _detect_all(paths, spec)
    size = _require_enough(found, paths, spec)
    rms, K, dist, std = _solve(found, size, tangential=tangential, k3=k3)
    _flag_high_errors(found)
    return Calibration(
        width=size[0],
        height=size[1],
        K=K,
        dist=dist,
        rms_px=rms,
        board=spec,
        images=found.results,
        std=std,
        flags=["fix_k3"] * (not k3) + ["zero_tangent_dist"] * (not tangential),
        warnings=found.warnings + _quality_warnings(len(found.objs), std, K),
    )


@dataclass
class _Detections:
    """What the board detection found in the images, for the solve."""

    results: list[ImageResult] = field(default_factory=list)
    objs: list[Any] = field(default_factory=list)  # board points of each usable image
    pts: list[Any] = field(default_factory=list)  # and where they are in it
    used_idx: list[int] = field(default_factory=list)  # which results the usable ones are
    size: tuple[int, int] | None = None
    size_from: str = ""
    warnings: list[str] = field(default_factory=list)


def _detect_all(paths: Sequence[Path], spec: BoardSpec) -> _Detections:
    """The board in every image; every image one camera mode (one size)."""
    board = spec.board()
    detector = make_detector(board)
    found = _Detections()
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            found.results.append(ImageResult(file=str(p), note="not a readable image"))
            found.warnings.append(f"{p}: skipped: not a readable image")
            continue
        img_size = (int(img.shape[1]), int(img.shape[0]))
        if found.size is None:
            found.size, found.size_from = img_size, str(p)
        elif img_size != found.size:
            raise CameraCalibrationError(
                f"{p}: {img_size[0]}x{img_size[1]} pixels, but {found.size_from} is "
                f"{found.size[0]}x{found.size[1]}: calibrate one camera mode at a time"
            )
        obj, img_pts, n, note = detect_board(img, spec, board, detector)
        r = ImageResult(file=str(p), corners=n, note=note)
        found.results.append(r)
        if obj is None:
            found.warnings.append(f"{p}: skipped: {note}")
            continue
        if n < FEW_CORNERS:
            r.note = f"few corners ({n} of {spec.n_corners})"
            found.warnings.append(f"{p}: only {n} of the board's {spec.n_corners} corners")
        found.objs.append(obj)
        found.pts.append(img_pts)
        found.used_idx.append(len(found.results) - 1)
    return found


def _require_enough(found: _Detections, paths: Sequence[Path], spec: BoardSpec) -> tuple[int, int]:
    """The images' size, once enough of them show the board (else a CameraCalibrationError)."""
    if found.size is None:
        raise CameraCalibrationError(f"none of the {len(paths)} files is a readable image")
    if len(found.objs) < MIN_IMAGES:
        showing = sum(r.corners > 0 for r in found.results)
        raise CameraCalibrationError(
            f"only {len(found.objs)} of {len(paths)} images show enough of the board "
            f"(need {MIN_IMAGES}; {showing} show any of it); board {spec.describe()} "
            f"(marker ids {spec.ids.start}..{spec.ids.stop - 1}): is --board right? "
            "a board from another generator usually starts at id 0"
        )
    return found.size


def _solve(
    found: _Detections, size: tuple[int, int], *, tangential: bool, k3: bool
) -> tuple[float, F64, F64, dict[str, float]]:
    """OpenCV's calibration: RMS, K, the distortion and the standard deviations it fitted.

    Each used image's own reprojection error goes into its result.
    """
    flags = cv2.CALIB_FIX_K3 * (not k3) + cv2.CALIB_ZERO_TANGENT_DIST * (not tangential)
    rms, K, dist, std_in, per_view = _calibrate_opencv(found.objs, found.pts, size, int(flags))
    K = np.asarray(K, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64).ravel()[:5]
    sd = np.asarray(std_in, dtype=np.float64).ravel()
    std = {name: float(sd[i]) for i, name in enumerate(("fx", "fy", "cx", "cy", *_DIST_NAMES))}
    if not k3:
        std.pop("k3")
    if not tangential:
        std.pop("p1")
        std.pop("p2")
    errors = np.asarray(per_view, dtype=np.float64).ravel()
    for i, e in zip(found.used_idx, errors, strict=True):
        found.results[i].rms_px = float(e)
    return float(rms), K, dist, std


def _flag_high_errors(found: _Detections) -> None:
    """Mark (and warn of) the images whose reprojection error stands out from the median."""
    errors = np.array([found.results[i].rms_px or 0.0 for i in found.used_idx])
    median = float(np.median(errors))
    for i, high in zip(found.used_idx, _high_error(errors), strict=True):
        r = found.results[i]
        err = r.rms_px or 0.0
        if high:
            r.note = (r.note + "; " if r.note else "") + "high error"
            found.warnings.append(
                f"{r.file}: reprojection error {err:.2f} px ({median:.2f} px median): "
                "a blurred, bent or moving board?"
            )


def _quality_warnings(n_used: int, std: dict[str, float], K: F64) -> list[str]:
    """Warnings about the calibration as a whole: too few images, a poorly fixed K."""
    warnings: list[str] = []
    if n_used < FEW_IMAGES:
        warnings.append(
            f"only {n_used} usable images: take {FEW_IMAGES}-30, the board tilted and "
            "near the image corners as well as the centre"
        )
    if max(std["cx"], std["cy"]) > 3.0 or std["fx"] > 0.005 * K[0, 0]:
        warnings.append(
            f"poorly determined: fx ±{std['fx']:.1f} px, principal point "
            f"±{std['cx']:.1f}, ±{std['cy']:.1f} px: add images with the board tilted "
            "(20-40°), closer, and near the image corners"
        )
    return warnings


def write_camera(path: Path, cal: Calibration) -> None:
    path = Path(path)
    if path.parent and not path.parent.exists():
        raise CameraCalibrationError(f"{path}: the folder {path.parent} does not exist")
    write_atomic(path, (json.dumps(cal.to_json(), indent=2) + "\n").encode())


# -- loading ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraIntrinsics:
    """What the ground-truth code needs of a camera: OpenCV's K and distortion."""

    K: F64  # 3 x 3
    dist: F64  # OpenCV order: k1, k2, p1, p2[, k3, ...]
    width: int
    height: int
    #: the calibration's own one-sigma errors (fx, cx, k1, ...), empty when the file has none
    std: dict[str, float] = field(default_factory=dict)


def _std(src: str, data: dict[str, Any]) -> dict[str, float]:
    raw = data.get("std", {})
    if not isinstance(raw, dict):
        raise CameraFileError(f"{src}: std: expected an object of one-sigma errors, got {raw!r}")
    out = {}
    for k, v in raw.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
            raise CameraFileError(f"{src}: std.{k}: expected a number >= 0, got {v!r}")
        out[str(k)] = float(v)
    return out


def _matrix(src: str, data: dict[str, Any], key: str, shape: tuple[int, ...] | None) -> F64:
    if key not in data:
        raise CameraFileError(f"{src}: missing field '{key}'")
    try:
        a = np.asarray(data[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise CameraFileError(f"{src}: {key}: expected numbers, got {data[key]!r}") from None
    if shape is not None and a.shape != shape:
        raise CameraFileError(
            f"{src}: {key}: expected a {'x'.join(map(str, shape))} array, got shape {a.shape}"
        )
    if not np.isfinite(a).all():
        raise CameraFileError(f"{src}: {key}: not all finite numbers")
    return a


def load_camera(path: Path) -> CameraIntrinsics:
    """Read a camera file written by ``station calibrate-camera``."""
    src = str(path)
    text = read_user_text(Path(path), "camera file", CameraFileError)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise CameraFileError(f"{src}: not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise CameraFileError(f"{src}: expected a JSON object")
    fmt = data.get("format", FORMAT)
    if fmt != FORMAT:
        raise CameraFileError(f"{src}: format: expected {FORMAT!r}, got {fmt!r}")
    dims = []
    for key in ("width", "height"):
        v = data.get(key)
        if key not in data:
            raise CameraFileError(f"{src}: missing field '{key}'")
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise CameraFileError(f"{src}: {key}: expected a positive whole number, got {v!r}")
        dims.append(v)
    K = _matrix(src, data, "K", (3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise CameraFileError(
            f"{src}: K: not a camera matrix (need fx, fy > 0 and last row 0, 0, 1)"
        )
    dist = _matrix(src, data, "dist", None)
    if dist.ndim != 1 or len(dist) not in (4, 5, 8, 12, 14):
        raise CameraFileError(
            f"{src}: dist: expected 4, 5, 8, 12 or 14 coefficients (OpenCV order), "
            f"got {data['dist']!r}"
        )
    return CameraIntrinsics(K=K, dist=dist, width=dims[0], height=dims[1], std=_std(src, data))
