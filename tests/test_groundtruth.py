"""Ground truth from the overhead camera, checked against the simulator's true pose."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from odomlab_testkit.sessions import SimSessions
from robot.config import load_config
from robot.devices.sim.camera_model import CameraModel
from robot.devices.sim.render import OverheadRenderer
from shared.groundtruth.calibration import calibrate, observe_floor
from shared.groundtruth.mapping import Intrinsics, correct_parallax
from shared.groundtruth.pose import PoseEstimator, decode_gray
from shared.session import SessionReader
from shared.survey import DEFAULT_SURVEY, load_survey, parse_survey
from station.groundtruth.track import TrackOptions, track
from tests.conftest import station


@pytest.fixture(scope="module")
def session(sim_sessions: SimSessions) -> Path:
    return sim_sessions(20, seed=11)  # test_report's too


@pytest.fixture(scope="module")
def session_gt(session: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """``station groundtruth SESSION --json`` run once: its output folder and its stdout
    (the tests that only read them share the one run)."""
    out = tmp_path_factory.mktemp("session-gt") / "gt"
    r = station("groundtruth", str(session), "-o", str(out), "--json", timeout=300)
    assert r.returncode == 0, r.stderr
    return out, r.stdout


@pytest.fixture(scope="module")
def camera() -> CameraModel:
    cfg = load_config(None)
    return CameraModel.from_config(cfg.sim.camera, 1920, 1080)


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _frames(folder: Path, step: int = 1) -> list[np.ndarray]:
    out = []
    for r in SessionReader(folder).records()[::step]:
        assert r.camera is not None
        g = decode_gray(r.camera.data)
        assert g is not None
        out.append(g)
    return out


def test_mapping_takes_surveyed_corners_back_within_a_millimetre(session: Path) -> None:
    survey = load_survey(DEFAULT_SURVEY)
    obs = observe_floor(_frames(session, 10), survey)
    cal = calibrate(obs, survey)
    med = obs.median()
    for m in survey.floor_markers:
        err = np.linalg.norm(cal.mapping(med[m.id]) - m.corners, axis=1)
        assert err.max() < 0.001, (m.id, err)
    # held out, every marker still comes back within 2 mm
    assert max(cal.cv.held_out.values()) < 0.002 and not cal.flagged


def test_parallax_correction_removes_the_height_error_at_the_edge(camera: CameraModel) -> None:
    cfg = load_config(None)
    survey = load_survey(DEFAULT_SURVEY)
    render = OverheadRenderer(
        camera,
        survey,
        cfg.sim.robot,
        noise_sigma=2.0,
        exposure_ms=8.0,
        supersample=3,
        jpeg_quality=90,
        rng=np.random.default_rng(0),
    )
    poses = [(2.75, 1.30, 0.4), (0.25, 0.2, -2.0), (1.5, 0.75, 1.0)]
    frames = [decode_gray(render.render_jpeg((1.5, 0.75, 0.0), (0.0, 0.0)))]
    cal = calibrate(
        observe_floor(frames, survey),
        survey,  # type: ignore[arg-type]
        Intrinsics(camera.K, camera.dist, 1920, 1080, "the simulator's camera"),
    )
    est = PoseEstimator(cal.mapping, survey)
    h = survey.robot_marker.height
    for pose in poses:
        gray = decode_gray(render.render_jpeg(pose, (0.0, 0.0)))
        assert gray is not None
        corners = est.tracker.find(gray)
        assert corners is not None
        m = est.from_corners(corners)
        corrected = math.hypot(m.x - pose[0], m.y - pose[1])
        # the same corners without the height correction: centre where the rays meet the floor
        raw = cal.mapping(corners).mean(axis=0)
        uncorrected = math.hypot(raw[0] - pose[0], raw[1] - pose[1])
        r = math.hypot(pose[0] - cal.mapping.camera_xy[0], pose[1] - cal.mapping.camera_xy[1])
        expected = h * r / (cal.mapping.camera_height - h)  # what parallax would do
        assert abs(uncorrected - expected) < 0.003, (pose, uncorrected, expected)
        assert corrected < 0.001, (pose, corrected)
        if r > 1.0:
            assert uncorrected > 0.07  # centimetres at the edge of the view
    # the correction itself: a point straight below the camera does not move
    c = cal.mapping.camera_xy
    assert np.allclose(correct_parallax(c[None, :], c, 2.6, 0.18), c[None, :])


def test_wrong_survey_entry_is_flagged(session: Path) -> None:
    survey = load_survey(DEFAULT_SURVEY)
    raw = dict(survey.raw)
    markers = [dict(m) for m in raw["floor_markers"]]
    markers[6]["center"] = [markers[6]["center"][0] + 0.015, markers[6]["center"][1]]
    raw["floor_markers"] = markers
    wrong = parse_survey(raw, "wrong.toml")
    cal = calibrate(observe_floor(_frames(session, 10), wrong), wrong)
    assert cal.flagged == [6]
    assert 6 not in cal.cv.held_out and max(cal.cv.held_out.values()) < 0.002


def test_gaps_are_filled_or_flagged_and_outliers_rejected() -> None:
    t = np.arange(40, dtype=np.int64) * 100_000_000  # 10 Hz
    meas: list[tuple[float, float, float, float] | None] = [
        (0.01 * i, 0.5, 0.0, 0.0001) for i in range(40)
    ]
    for i in (5, 6, 7):  # 0.4 s gap: filled
        meas[i] = None
    for i in range(15, 25):  # 1.1 s gap: left empty
        meas[i] = None
    meas[30] = (5.0, 5.0, 0.0, 0.0001)  # 5 m in 0.1 s: impossible
    tr = track(
        t,
        meas,
        sigma_corner_m=0.0005,
        marker_half_diagonal_m=0.106,
        opts=TrackOptions(max_gap_s=0.5),
    )
    assert [tr.status[i] for i in (5, 6, 7)] == ["interpolated"] * 3
    assert abs(tr.x[6] - 0.06) < 1e-12 and tr.sigma_xy[6] > tr.sigma_xy[4]
    assert all(tr.status[i] == "missing" for i in range(15, 25)) and np.isnan(tr.x[20])
    assert tr.detection[30] == "rejected" and tr.status[30] == "interpolated"
    assert abs(tr.x[30] - 0.30) < 1e-9
    assert tr.detection[4] == "found" and tr.status[4] == "detected"
    cov = tr.coverage()
    assert abs(cov["missing"] - 10 / 40) < 1e-12


def test_session_groundtruth_command_against_the_true_pose(
    session: Path, session_gt: tuple[Path, str]
) -> None:
    out, stdout = session_gt
    rep = json.loads(stdout)
    assert rep["coverage"]["detected"] > 0.99
    rows = _rows(out / "groundtruth.csv")
    truth = SessionReader(session).sim_truth()
    assert truth is not None and len(rows) == len(truth.seq)
    ex = np.array([float(row["x"]) for row in rows])
    ey = np.array([float(row["y"]) for row in rows])
    eth = np.array([float(row["theta"]) for row in rows])
    err = np.hypot(ex - truth.x, ey - truth.y)
    dth = np.abs(np.remainder(eth - truth.theta + math.pi, 2 * math.pi) - math.pi)
    # intrinsics estimated from the floor markers only: the weaker of the two modes
    assert np.median(err) < 0.002 and np.percentile(err, 95) < 0.005
    assert np.degrees(np.percentile(dth, 95)) < 0.3
    tum = (out / "groundtruth.tum").read_text().split()
    assert len(tum) == 8 * len(rows)
    png = cv2.imread(str(out / "calibration.png"))
    assert png is not None and png.shape[0] > 400
    assert len(rep["calibrations"][0]["held_out_residual_mm"]) == 15


def test_image_folder_and_video_give_the_session_poses(
    session: Path, session_gt: tuple[Path, str], tmp_path: Path
) -> None:
    records = SessionReader(session).records()
    folder = tmp_path / "frames"
    folder.mkdir()
    with open(tmp_path / "times.csv", "w") as f:
        f.write("t_ns\n")
        for r in records:
            assert r.camera is not None
            (folder / f"{r.seq:06d}.jpg").write_bytes(r.camera.data)
            f.write(f"{r.t_ns}\n")
    b = station(
        "groundtruth",
        "--video",
        str(folder),
        "--survey",
        str(DEFAULT_SURVEY),
        "--timestamps",
        str(tmp_path / "times.csv"),
        "-o",
        str(tmp_path / "b.csv"),
        timeout=300,
    )
    assert b.returncode == 0, b.stderr
    rows_a = _rows(session_gt[0] / "groundtruth.csv")  # the session's own ground truth
    rows_b = _rows(tmp_path / "b.csv")
    assert [r["t_ns"] for r in rows_a] == [r["t_ns"] for r in rows_b]
    for key in ("x", "y", "theta", "status"):
        assert [r[key] for r in rows_a] == [r[key] for r in rows_b], key
    # a video file (re-encoded, so not bit-identical): the same poses within a millimetre
    video = tmp_path / "run.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (1920, 1080), False)
    for r in records:
        assert r.camera is not None
        w.write(decode_gray(r.camera.data))
    w.release()
    c = station(
        "groundtruth",
        "--video",
        str(video),
        "--survey",
        str(DEFAULT_SURVEY),
        "-o",
        str(tmp_path / "c.csv"),
        timeout=300,
    )
    assert c.returncode == 0, c.stderr
    rows_c = _rows(tmp_path / "c.csv")
    assert len(rows_c) == len(rows_a)
    d = [
        math.hypot(float(p["x"]) - float(q["x"]), float(p["y"]) - float(q["y"]))
        for p, q in zip(rows_a, rows_c, strict=True)
        if p["x"] and q["x"]
    ]
    assert len(d) > 0.95 * len(rows_a) and float(np.median(d)) < 0.001
    # without timestamps the video's frame rate times the frames
    assert abs(float(rows_c[10]["t"]) - 1.0) < 1e-6


def test_bad_survey_file_is_a_clear_error(session: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'dictionary = "DICT_4X4_50"\n[arena]\nwidth = 3\nheight = 1.5\n'
        "[[floor_markers]]\nid = 1\nsize = 0.1\n[robot_marker]\nid = 42\nsize = 0.15\n"
        "height = 0.18\n"
    )
    r = station("groundtruth", str(session), "--survey", str(bad), "-o", str(tmp_path / "o"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1] == (
        f"station: {bad}: floor_markers[0]: give either 'center' (and 'rotation_deg') or 'corners'"
    )
    assert not (tmp_path / "o" / "groundtruth.csv").exists()


def test_a_bumped_camera_is_detected_and_recalibrated(tmp_path: Path) -> None:
    """Half way through, the camera turns by half a degree: the floor markers move in the image."""
    import msgspec

    from station.groundtruth.pipeline import Options, run_random_access
    from station.groundtruth.sources import ImageFolderFrames

    cfg = load_config(None)
    survey = load_survey(DEFAULT_SURVEY)
    before = CameraModel.from_config(cfg.sim.camera, 1920, 1080)
    bumped_cam = msgspec.structs.replace(cfg.sim.camera, yaw_deg=cfg.sim.camera.yaw_deg + 0.5)
    after = CameraModel.from_config(bumped_cam, 1920, 1080)
    folder = tmp_path / "frames"
    folder.mkdir()
    poses = [(0.8 + 0.04 * k, 0.6 + 0.01 * k, 0.05 * k) for k in range(40)]
    renders = [
        OverheadRenderer(
            model,
            survey,
            cfg.sim.robot,
            noise_sigma=2.0,
            exposure_ms=0.0,
            supersample=2,
            jpeg_quality=90,
            rng=np.random.default_rng(seed),
        )
        for seed, model in enumerate((before, after))
    ]
    for k, pose in enumerate(poses):
        render = renders[0 if k < 20 else 1]
        (folder / f"{k:04d}.jpg").write_bytes(render.render_jpeg(pose, (0.0, 0.0)))
    src = ImageFolderFrames(folder, None, fps=10.0)
    gt = run_random_access(src, survey, None, Options(workers=1, bump_check_s=0.5))
    assert [b["frame"] for b in gt.bumps] == [20], gt.bumps
    assert [(s.start, s.stop) for s in gt.segments] == [(0, 20), (20, 40)]
    assert any("camera moved at frame 20" in w for w in gt.warnings)
    # each half measured with its own calibration: the poses stay right after the bump
    tr = gt.track
    err = [math.hypot(tr.x[k] - p[0], tr.y[k] - p[1]) for k, p in enumerate(poses)]
    assert max(err) < 0.005, err
