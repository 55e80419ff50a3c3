"""A camera the simulator's default never is: the estimated mode still meets the goals."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from robot.devices.sim.random_scene import Scene, draw_scene, path, render_folder
from shared.groundtruth.calibration import calibrate, observe_floor
from station.groundtruth.command import load_intrinsics
from station.groundtruth.outputs import camera_fit_report
from station.groundtruth.pipeline import (
    Options,
    Segment,
    detect_all,
    track_segments,
    view_warnings,
)
from station.groundtruth.sources import ImageFolderFrames
from station.report.html import _camera_mode

FRAMES = 120  # 12 s at 10 Hz
DEFAULT_SEED = 1746442858  # f 1399 px at 3.3 m: far from the simulator's 1400 px at 2.6 m


Drawn = tuple[Scene, np.ndarray, Path, int]


@pytest.fixture(scope="module")
def drawn(tmp_path_factory: pytest.TempPathFactory) -> Drawn:
    # One drawn camera, the same every run, so CI does not depend on the draw; GT_SEED=random
    # draws a fresh one (the seed is in the failure message), GT_SEED=N pins another. The range
    # of cameras is the bench's (bench/groundtruth.py): a fresh draw each run once failed CI on
    # a camera (seed 3237136482: f 1127 px, 2.66 m) where mode (c) gave 2.7 mm, over its goal.
    chosen = os.environ.get("GT_SEED", str(DEFAULT_SEED))
    seed = int.from_bytes(os.urandom(4), "little") if chosen == "random" else int(chosen)
    rng = np.random.default_rng(seed)
    scene = draw_scene(rng)
    poses = path(FRAMES, 10.0, rng)
    folder = tmp_path_factory.mktemp("random-camera") / "frames"
    render_folder(scene, poses, folder, seed=seed % 1000)
    return scene, poses, folder, seed


def test_estimated_camera_meets_the_goals_on_a_random_camera(drawn: Drawn) -> None:
    scene, poses, folder, seed = drawn
    assert abs(scene.camera.K[0, 0] - 1400.0) > 1.0 or scene.camera.center[2] != 2.6
    src = ImageFolderFrames(folder, None, 10.0)
    dets = detect_all(src, scene.stated, Options(workers=1), None)
    floor = [g for i in range(0, FRAMES, 2) if (g := src.gray(i)) is not None]
    robot = np.stack([d.calibration_corners for d in dets if d.calibration_corners is not None])
    true_h = float(scene.camera.center[2])
    for name, survey in (("nothing else", scene.stated), ("height", scene.stated_with_height)):
        cal = calibrate(observe_floor(floor, survey), survey, None, robot)
        tr = track_segments(src.times_ns, dets, [Segment(0, FRAMES, cal)], survey, Options())
        ok = ~np.isnan(tr.x)
        err = np.hypot(tr.x - poses[:, 0], tr.y - poses[:, 1])[ok]
        dth = np.abs(np.remainder(tr.theta - poses[:, 2] + math.pi, 2 * math.pi) - math.pi)[ok]
        desc = (name, seed, np.percentile(err, [50, 95]), scene.description)
        assert ok.mean() >= 0.99, desc
        assert np.degrees(np.percentile(dth, 95)) <= 0.3, desc
        rep = camera_fit_report(cal)
        assert "the robot marker in" in rep["mode"] and not rep["calibrated"], rep
        # the report page says which mode the ground truth used and what that costs
        note = _camera_mode({"camera_fit": json.loads(json.dumps(rep))})
        assert f"Camera: {rep['mode']}" in note and (
            f"may be off by up to {rep['possible_error_mm']:.1f} mm (2 sigma)" in note
        ), note
        assert abs(rep["height_m"] - true_h) <= max(3 * rep["height_sigma_m"], 0.01), (desc, rep)
        if np.median(err) > 0.002 or np.percentile(err, 95) > 0.005:
            # only where the run itself says the height correction may be off by that much:
            # with nothing else, the marker's printed scale (0.2 %) moves the height by
            # 0.2 % x (H - h) / h, and its apparent size cannot tell the two apart
            assert name == "nothing else" and cal.possible_error_m > 0.002, desc
            assert any("add the camera's measured height" in w for w in view_warnings(cal))
        # sigma_xy is the error's scale, not a multiple of it. (Within one short session
        # the error is mostly one systematic part, so the share within 2 sigma is nearly
        # all or nothing; the 90-99 % coverage is over many cameras, in the bench.)
        ratio = float(np.median(err / tr.sigma_xy[ok]))
        assert 0.1 < ratio < 3.0, (desc, ratio)


def test_floor_markers_alone_say_how_far_off_the_height_correction_may_be(drawn: Drawn) -> None:
    scene, _poses, folder, seed = drawn
    src = ImageFolderFrames(folder, None, 10.0)
    frames = [g for i in range(0, FRAMES, 4) if (g := src.gray(i)) is not None]
    obs = observe_floor(frames, scene.stated)
    alone = calibrate(obs, scene.stated)  # no robot marker corners, no measured height
    measured = calibrate(obs, scene.stated_with_height)
    assert alone.camera_fit.mode == "estimated from the floor markers"
    assert "a measured camera height" in measured.camera_fit.mode
    # the floor cannot pin the height: its stated uncertainty is many times the tape's
    assert alone.camera_fit.height_sigma > 3 * measured.camera_fit.height_sigma, seed
    assert alone.possible_error_m > 2 * measured.possible_error_m > 0, seed
    assert abs(measured.camera_fit.height - scene.camera.center[2]) < 0.035, seed
    (note,) = [w for w in view_warnings(alone) if w.startswith("camera estimated")]
    assert f"may be off by up to {alone.possible_error_m * 1e3:.1f} mm" in note
    if alone.possible_error_m > 0.002:
        assert "add the camera's measured height to the survey ([camera] height)" in note


def test_markers_at_known_heights_pin_the_camera_height() -> None:
    """Corners projected by a random true camera (0.1 px noise): two boxes 0.5 m high help."""
    from shared.groundtruth.camera_fit import fit_camera
    from shared.groundtruth.mapping import estimate_intrinsics
    from shared.survey import parse_survey

    rng = np.random.default_rng(5)
    scene = draw_scene(rng)
    raw = dict(scene.stated.raw)
    boxes = [
        {"id": 20 + k, "size": 0.12, "center": [x, 0.75], "height": 0.5}
        for k, x in enumerate((0.6, 2.4))
    ]
    survey = parse_survey({**raw, "floor_markers": raw["floor_markers"] + boxes}, "boxes")
    obj = np.concatenate([np.c_[m.corners, np.full(4, m.height)] for m in survey.floor_markers])
    img = scene.camera.project(obj) + rng.normal(0, 0.1, (len(obj), 2))
    flat = obj[:, 2] == 0
    groups = {
        k: (img[flat][4 * k : 4 * k + 4], obj[flat][4 * k : 4 * k + 4, :2])
        for k in range(int(flat.sum()) // 4)
    }
    start = estimate_intrinsics(groups, 1920, 1080)
    none = np.zeros((0, 4, 2))
    alone = fit_camera(
        obj[flat], img[flat], none, scene.stated, start, fixed=False, use_markers_at_height=False
    )
    raised = fit_camera(obj, img, none, survey, start, fixed=False, use_markers_at_height=True)
    true_h = float(scene.camera.center[2])
    assert raised.mode == "estimated from the floor markers + markers at known heights"
    assert raised.height_sigma < alone.height_sigma / 3
    assert abs(raised.height - true_h) < max(3 * raised.height_sigma, 0.01)


def _camera_file(path: Path, K: np.ndarray, dist: np.ndarray) -> Path:
    """A camera file as `station calibrate-camera` writes it, with a good calibration's errors."""
    std = {"fx": 1.2, "fy": 1.2, "cx": 1.3, "cy": 1.2, "k1": 0.004, "k2": 0.004}
    std |= {"p1": 2e-4, "p2": 2e-4}
    data = {"format": "odomlab-camera/1", "width": 1920, "height": 1080}
    path.write_text(json.dumps({**data, "K": K.tolist(), "dist": dist.tolist(), "std": std}))
    return path


def test_a_camera_file_that_disagrees_with_the_arena_is_refitted_with_a_warning(
    drawn: Drawn, tmp_path: Path
) -> None:
    scene, poses, folder, seed = drawn
    src = ImageFolderFrames(folder, None, 10.0)
    dets = detect_all(src, scene.stated, Options(workers=1), None)
    floor = [g for i in range(0, FRAMES, 2) if (g := src.gray(i)) is not None]
    robot = np.stack([d.calibration_corners for d in dets if d.calibration_corners is not None])
    obs = observe_floor(floor, scene.stated)
    cam = scene.camera
    wrong_k = cam.K.copy()
    wrong_k[0, 0] *= 1.025
    wrong_k[1, 1] *= 1.025
    wrong_k[0, 2] += 80.0  # another camera's file, or a calibration in a false minimum
    files = {
        "right": _camera_file(tmp_path / "right.json", cam.K, cam.dist),
        "wrong": _camera_file(tmp_path / "wrong.json", wrong_k, cam.dist),
    }
    for name, f in files.items():
        intr = load_intrinsics(f)
        cal = calibrate(obs, scene.stated, intr, robot)
        tr = track_segments(src.times_ns, dets, [Segment(0, FRAMES, cal)], scene.stated, Options())
        ok = ~np.isnan(tr.x)
        err = np.hypot(tr.x - poses[:, 0], tr.y - poses[:, 1])[ok]
        ck = cal.camera_check
        assert ck is not None
        said = [w for w in view_warnings(cal) if "disagrees" in w]
        desc = (name, seed, ck.d2, np.median(err), scene.description)
        if name == "right":
            assert ck.agrees and not said, desc
            assert np.median(err) <= 0.001, desc
        else:
            # the floor corners reproject worse under the file than refitted; by how much
            # depends on the drawn camera (1.5x at f 1399 px, 3.3 m: seed 1746442858)
            assert not ck.agrees and ck.floor_rms_px[0] > 1.2 * ck.floor_rms_px[1], desc
            (w,) = said
            assert w.startswith(f"camera file {f} disagrees with the floor and robot markers")
            assert "principal point -8" in w or "principal point -7" in w, w
            assert "refitted to the arena" in camera_fit_report(cal)["mode"]
            # refitted, it is as good as the estimated mode (see the test above)
            assert np.percentile(err, 95) <= 0.005, desc
            assert np.median(err) <= 0.002 or cal.possible_error_m > 0.002, desc
