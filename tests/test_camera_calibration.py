"""Camera calibration end to end on the simulated rig, whose intrinsics are known.

``robotd simulate-charuco`` renders the ChArUco board through the simulated
overhead camera (lens distortion included); ``station calibrate-camera`` must
then recover ``sim.camera``. The bounds are what a careful calibration with a
28 x 20 cm board gets: fx, fy to 0.5 %, the principal point to 2 px (its own
standard deviation is about 1 px with 20 images), k1 to 0.01, RMS < 0.5 px.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from robot.config import SimConfig
from robot.devices.sim.camera_model import CameraModel
from robot.devices.sim.charuco import CharucoRenderer
from shared.survey import DEFAULT_SURVEY, load_survey
from station.camera_calibration import (
    DEFAULT_BOARD,
    FEW_CORNERS,
    MIN_CORNERS,
    CameraCalibrationError,
    CameraFileError,
    calibrate,
    collect_images,
    detect_board,
    load_camera,
    make_detector,
    parse_board,
)
from tests.conftest import robotd, station

COUNT = 20
SEED = 5


@pytest.fixture(scope="module")
def images(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("charuco")
    r = robotd("simulate-charuco", "--out", str(out), "--count", str(COUNT), "--seed", str(SEED))
    assert r.returncode == 0, r.stderr
    assert f"wrote {COUNT} ChArUco images (1920x1080)" in r.stdout
    return out


@pytest.fixture(scope="module")
def renderer() -> CharucoRenderer:
    """Noise-free, so that corner accuracy is the renderer's and the detector's own."""
    model = CameraModel.from_config(SimConfig().camera, 1920, 1080)
    return CharucoRenderer(model, rng=np.random.default_rng(3), noise_sigma=0.0)


@pytest.fixture(scope="module")
def camera_json(images: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cal") / "camera.json"
    r = station("calibrate-camera", str(images), "-o", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"wrote {out}" in r.stdout
    return out


def test_board_stays_clear_of_the_arena() -> None:
    """The board's marker ids are not the arena's, so no detector can confuse the two."""
    st = DEFAULT_BOARD
    assert st.describe() == "7,5,0.04,0.03,DICT_4X4_50,15"
    survey = load_survey(DEFAULT_SURVEY)
    arena_ids = {m.id for m in survey.floor_markers} | {survey.robot_marker.id}
    board_ids = set(st.board().getIds().ravel().tolist())
    assert board_ids == set(st.ids) and not board_ids & arena_ids


def test_rendered_corners_are_where_the_model_projects(renderer: CharucoRenderer) -> None:
    """Renderer and corner detection together are exact enough for a reference.

    The station's corners (ChArUco detection, then its own sub-pixel pass) land
    within a tenth of a pixel of where the camera model projects the board's
    corners (boards far away, with squares ~25 px wide, are the worst), and on
    average on them: a half-pixel slip in the renderer's pixel convention would
    show as a mean offset of ~0.5 px. (OpenCV's ChArUco refinement alone leaves
    some corners 0.3 px off.)
    """
    r, model = renderer, renderer.model
    board = DEFAULT_BOARD.board()
    det = make_detector(board)
    offsets = []
    for rvec, tvec in r.covering_poses(5):
        obj, pts, _, note = detect_board(r.render(rvec, tvec), DEFAULT_BOARD, board, det)
        assert obj is not None, note
        truth, _ = cv2.projectPoints(obj, rvec, tvec, model.K, model.dist)
        offsets.append(pts.reshape(-1, 2) - truth.reshape(-1, 2))
    d = np.concatenate(offsets)
    e = np.linalg.norm(d, axis=1)
    assert len(e) >= 60
    assert np.median(e) < 0.1 and e.max() < 0.25, e
    assert np.abs(d.mean(axis=0)).max() < 0.03


def test_recovers_the_simulated_camera(camera_json: Path) -> None:
    cam = SimConfig().camera
    data = json.loads(camera_json.read_text())
    intr = load_camera(camera_json)
    assert (intr.width, intr.height) == (1920, 1080) == (data["width"], data["height"])
    K = intr.K
    assert K[0, 0] == pytest.approx(cam.focal_px, rel=0.005)
    assert K[1, 1] == pytest.approx(cam.focal_px, rel=0.005)
    assert abs(K[0, 2] - 959.5) < 2.0 and abs(K[1, 2] - 539.5) < 2.0
    assert abs(intr.dist[0] - cam.k1) < 0.01
    assert abs(intr.dist[1] - cam.k2) < 0.01
    assert intr.dist[2] == intr.dist[3] == 0.0  # tangential terms not fitted by default
    assert data["rms_px"] < 0.5
    # What went into it, image by image.
    assert data["images_used"] >= COUNT - 3
    used = [im for im in data["images"] if im["rms_px"] is not None]
    assert len(used) == data["images_used"]
    assert sum(im["corners"] for im in used) == data["corners_used"]
    assert all(0 < im["rms_px"] < 0.5 for im in used)
    assert data["board"] == DEFAULT_BOARD.to_json()
    assert {"fx", "fy", "cx", "cy", "k1", "k2"} == set(data["std"])


def test_cli_reports_per_image(images: Path, tmp_path: Path) -> None:
    out = tmp_path / "camera.json"
    r = station("calibrate-camera", *map(str, sorted(images.glob("*.jpg"))[:12]), "-o", str(out))
    assert r.returncode == 0, r.stderr
    for k in range(12):
        assert f"charuco-{k:02d}.jpg" in r.stdout
    assert "RMS reprojection error" in r.stdout and "principal point" in r.stdout
    assert load_camera(out).K[0, 0] == pytest.approx(1400, rel=0.01)


def test_images_with_few_corners_are_warned_about(
    images: Path, renderer: CharucoRenderer, tmp_path: Path
) -> None:
    """Images showing a corner of the board only are named in a warning; neither is fatal.

    One shows 4 x 2 chessboard corners (used, but said to add little), the other
    fewer than a pose needs (skipped).
    """
    r = renderer
    # The board 80 cm in front of the camera, a little tilted and turned.
    rvec, tvec = np.array([0.1, -0.05, 0.2]), np.array([-0.14, -0.1, 0.8])
    img = r.render(rvec, tvec)
    uv = r.project_corners(rvec, tvec)  # 6 corners a row
    square = float(np.linalg.norm(uv[1] - uv[0]))
    few, fewer = tmp_path / "few.png", tmp_path / "fewer.png"
    for path, ids, margin in ((few, [0, 3, 6, 9], 1.0), (fewer, [0, 2, 6, 8], 0.8)):
        # Keep a box around those corners, the rest of the image goes grey.
        x0, y0 = np.floor(uv[ids].min(axis=0) - margin * square).astype(int)
        x1, y1 = np.ceil(uv[ids].max(axis=0) + margin * square).astype(int)
        masked = np.full_like(img, 90)
        masked[y0:y1, x0:x1] = img[y0:y1, x0:x1]
        cv2.imwrite(str(path), masked)
    cal = calibrate([*sorted(images.glob("*.jpg"))[:8], few, fewer])
    res = {Path(im.file).name: im for im in cal.images}
    assert res["few.png"].corners == 8 < FEW_CORNERS
    assert res["few.png"].used and "few corners" in res["few.png"].note
    assert 0 < res["fewer.png"].corners < MIN_CORNERS and not res["fewer.png"].used
    assert any(w.startswith(f"{few}: only 8 of the board's 24 corners") for w in cal.warnings)
    assert any(w.startswith(f"{fewer}: skipped: only") for w in cal.warnings), cal.warnings
    assert cal.images_used == 9


# -- bad inputs ---------------------------------------------------------------------------------


def one_line_error(*args: str) -> str:
    r = station("calibrate-camera", *args)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("station: "), r.stderr
    assert "Traceback" not in r.stderr
    return lines[0]


def test_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("not an image")
    line = one_line_error(str(tmp_path / "empty"), "-o", str(tmp_path / "c.json"))
    assert f"{tmp_path / 'empty'}: no images in this folder" in line
    assert not (tmp_path / "c.json").exists()


def test_missing_path(tmp_path: Path) -> None:
    line = one_line_error(str(tmp_path / "nope"), "-o", str(tmp_path / "c.json"))
    assert f"{tmp_path / 'nope'}: no such file or folder" in line


def test_images_without_a_board(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    for k in range(4):
        noise = cv2.GaussianBlur(rng.normal(100, 40, (1080, 1920)), (0, 0), 5)
        cv2.imwrite(str(tmp_path / f"room-{k}.jpg"), np.clip(noise, 0, 255).astype(np.uint8))
    line = one_line_error(str(tmp_path), "-o", str(tmp_path / "c.json"))
    assert "only 0 of 4 images show enough of the board" in line
    assert "7,5,0.04,0.03,DICT_4X4_50,15" in line  # says which board it looked for


def test_wrong_board_ids(images: Path, tmp_path: Path) -> None:
    """The sim's board (ids from 15) looked for as a board numbered from 0: a clear hint."""
    paths = sorted(images.glob("*.jpg"))[:4]
    with pytest.raises(CameraCalibrationError, match=r"is --board right\? .*starts at id 0"):
        calibrate(paths, parse_board("7,5,0.04,0.03,DICT_4X4_50"))


def test_mixed_image_sizes(images: Path, tmp_path: Path) -> None:
    small = tmp_path / "small.jpg"
    cv2.imwrite(str(small), np.full((480, 640), 128, np.uint8))
    with pytest.raises(
        CameraCalibrationError, match=r"small.jpg: 640x480 pixels, but .* is 1920x1080"
    ):
        calibrate([*sorted(images.glob("*.jpg"))[:2], small])


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("7,5,0.04", "expected SQUARES_X,SQUARES_Y"),
        ("7,5,0.04,0.05,DICT_4X4_50", "need 0 < MARKER_M < SQUARE_M"),
        ("7,5,0.04,0.03,DICT_9X9_50", "unknown ArUco dictionary"),
        ("7,5,0.04,0.03,DICT_4X4_50,40", "ids 40..56 do not fit in DICT_4X4_50"),
        ("2,5,0.04,0.03,DICT_4X4_50", "at least 3 x 3"),
    ],
)
def test_bad_board_spec(spec: str, expected: str) -> None:
    with pytest.raises(CameraCalibrationError, match=expected):
        parse_board(spec)


def test_bad_board_spec_cli(tmp_path: Path) -> None:
    line = one_line_error(str(tmp_path), "--board", "7,5", "-o", str(tmp_path / "c.json"))
    assert "--board '7,5'" in line


def test_collect_images_sorted_and_filtered(tmp_path: Path) -> None:
    for name in ("b.JPG", "a.png", "c.txt", "d.jpeg"):
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in collect_images([tmp_path])] == ["a.png", "b.JPG", "d.jpeg"]


GOOD = {
    "format": "odomlab-camera/1",
    "width": 1920,
    "height": 1080,
    "K": [[1400.0, 0.0, 959.5], [0.0, 1400.0, 539.5], [0.0, 0.0, 1.0]],
    "dist": [-0.12, 0.03, 0.0, 0.0, 0.0],
}


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        ({"K": None}, "missing field 'K'"),
        ({"K": [[1400.0, 0.0], [0.0, 1400.0]]}, "K: expected a 3x3 array"),
        ({"K": [[1400.0, 0.0, 959.5], [0.0, 1400.0, 539.5], [0.0, 0.0, 2.0]]}, "K: not a camera"),
        ({"K": "identity"}, "K: expected"),
        ({"dist": [0.1, 0.2, 0.3]}, "dist: expected 4, 5, 8, 12 or 14 coefficients"),
        ({"dist": None}, "missing field 'dist'"),
        ({"width": "1920"}, "width: expected a positive whole number"),
        ({"height": 0}, "height: expected a positive whole number"),
        ({"format": "something-else"}, "format: expected 'odomlab-camera/1'"),
        ({"std": [1.0, 2.0]}, "std: expected an object of one-sigma errors"),
        ({"std": {"fx": -1.0}}, "std.fx: expected a number >= 0"),
        ({"std": {"cx": "small"}}, "std.cx: expected a number >= 0"),
    ],
)
def test_malformed_camera_file(tmp_path: Path, change: dict[str, object], expected: str) -> None:
    data = {**GOOD, **change}
    data = {k: v for k, v in data.items() if v is not None}
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(data))
    with pytest.raises(CameraFileError, match=expected) as e:
        load_camera(path)
    assert str(e.value).startswith(f"{path}: ")


def test_camera_file_not_json_or_missing(tmp_path: Path) -> None:
    bad = tmp_path / "camera.json"
    bad.write_text("{not json")
    with pytest.raises(CameraFileError, match=f"{bad}: not valid JSON"):
        load_camera(bad)
    with pytest.raises(CameraFileError, match="no such camera file"):
        load_camera(tmp_path / "none.json")
    good = tmp_path / "good.json"
    good.write_text(json.dumps(GOOD))
    cam = load_camera(good)
    assert cam.K.shape == (3, 3) and cam.dist.tolist() == GOOD["dist"]


def test_a_board_at_the_edge_of_a_strong_lens_does_not_leave_a_false_minimum() -> None:
    """A random bench camera (k1 = -0.25) whose 15 views put OpenCV's solver, started from
    no distortion, in a false minimum (0.6 px, the principal point 100 px off); the
    corners are the board's projected through the true lens with 0.05 px of noise."""
    from robot.devices.sim.random_scene import draw_scene, path
    from station.camera_calibration import _calibrate_opencv

    rng = np.random.default_rng(11)
    for _ in range(9):  # bench/groundtruth.py --seed 11, camera 8
        scene = draw_scene(rng)
        path(200, 10.0, rng)
    cam = scene.camera
    # only the renderer's pose drawing is needed, not its per-pixel rays (slow to set up)
    r = object.__new__(CharucoRenderer)
    r.model, r.spec, r._rng = cam, DEFAULT_BOARD, np.random.default_rng(1)
    obj = np.asarray(DEFAULT_BOARD.board().getChessboardCorners(), np.float32)
    noise = np.random.default_rng(0)
    objs, pts = [], []
    for rvec, tvec in r.covering_poses(15):
        uv = r.project_corners(rvec, tvec)
        inside = (uv[:, 0] > 3) & (uv[:, 0] < 1916) & (uv[:, 1] > 3) & (uv[:, 1] < 1076)
        objs.append(obj[inside])
        pts.append((uv[inside] + noise.normal(0, 0.05, uv[inside].shape)).astype(np.float32))
    flags = cv2.CALIB_FIX_K3
    plain = cv2.calibrateCameraExtended(objs, pts, (1920, 1080), None, None, flags=flags)  # type: ignore[call-overload]
    assert plain[0] > 0.3 and abs(plain[1][0, 2] - cam.K[0, 2]) > 30  # the trap is there
    rms, K, _dist, _std, per_view = _calibrate_opencv(objs, pts, (1920, 1080), flags)
    assert rms < 0.1 and float(np.max(per_view)) < 0.2
    assert abs(K[0, 2] - cam.K[0, 2]) < 5 and abs(K[0, 0] / cam.K[0, 0] - 1) < 0.005
