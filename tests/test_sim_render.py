"""The simulated overhead camera: geometry round trips and rendered-marker accuracy.

These render real frames and detect them with OpenCV's ArUco detector, since the
frames exist to feed the ArUco ground-truth pipeline.

A note on tolerances: ``cornerSubPix`` (ArUco's CORNER_REFINE_SUBPIX) is biased
on L-shaped marker corners, by 0.1-0.3 px depending on angle and sub-pixel
phase even for an ideal area-sampled square. So the ArUco checks allow 0.3 px
(floor markers, median 0.2 px) and 0.35 px (the robot marker, whose corners
land at ~0.27-0.31 px with the chosen pose, depending on the noise drawn), and
the renderer's own accuracy is checked directly, and more tightly, by locating
the ink/paper edges along the projected marker outlines
(``test_marker_edges_are_where_the_model_projects``).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from robot.config import SimCameraConfig, SimConfig
from robot.devices.sim.camera_model import CameraModel
from robot.devices.sim.render import OverheadRenderer
from shared.survey import DEFAULT_SURVEY, Survey, load_survey

F64 = npt.NDArray[np.float64]

POSE = (1.2, 0.6, 0.4)  # robot clear of every floor marker
POSE_OVER_7 = (1.5, 0.75, 0.3)  # robot standing on floor marker 7


@pytest.fixture(scope="module")
def survey() -> Survey:
    return load_survey(DEFAULT_SURVEY)


@pytest.fixture(scope="module")
def model() -> CameraModel:
    return CameraModel.from_config(SimConfig().camera, 1920, 1080)


@pytest.fixture(scope="module")
def renderer(model: CameraModel, survey: Survey) -> OverheadRenderer:
    sim = SimConfig()
    cam = sim.camera
    return OverheadRenderer(
        model,
        survey,
        sim.robot,
        noise_sigma=cam.noise_sigma,
        exposure_ms=cam.exposure_ms,
        supersample=cam.supersample,
        jpeg_quality=90,
        rng=np.random.default_rng(7),
    )


@pytest.fixture(scope="module")
def detector(survey: Survey) -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    # The default stops iterating once a step is below 0.1 px: too coarse here.
    params.cornerRefinementMinAccuracy = 0.01
    params.cornerRefinementMaxIterations = 100
    params.relativeCornerRefinmentWinSize = 0.5
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, survey.dictionary))
    return cv2.aruco.ArucoDetector(dictionary, params)


def detect(detector: cv2.aruco.ArucoDetector, img: npt.NDArray[np.uint8]) -> dict[int, F64]:
    corners, ids, _ = detector.detectMarkers(img)
    if ids is None:
        return {}
    return {
        int(i): np.asarray(c, dtype=np.float64).reshape(4, 2)
        for c, i in zip(corners, ids.ravel(), strict=True)
    }


def robot_marker_world(survey: Survey, pose: tuple[float, float, float]) -> F64:
    rm = survey.robot_marker
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    xy = rm.corners_in_robot() @ np.array([[c, s], [-s, c]]) + (x, y)
    return np.column_stack([xy, np.full(4, rm.height)])


def floor_world(corners: F64) -> F64:
    return np.column_stack([corners, np.zeros(4)])


def edge_offsets(model: CameraModel, img: npt.NDArray[np.uint8], corners: F64) -> F64:
    """Outward offsets (px) of the ink/paper 50% crossings from the projected outline.

    Samples the image across each edge of a marker's black square (world corners
    4 x 3) at points along the edge away from the corners, where the edge is a
    clean step whose mid-level crossing is an unbiased position estimate.
    """
    f = img.astype(np.float32)
    centre = model.project(corners.mean(axis=0, keepdims=True))[0]
    s = np.arange(-2.5, 2.5, 0.02)
    out = []
    for e in range(4):
        a, b = corners[e], corners[(e + 1) % 4]
        uv = model.project(a + np.linspace(0.15, 0.85, 12)[:, None] * (b - a))
        d = np.gradient(uv, axis=0)
        n = np.column_stack([d[:, 1], -d[:, 0]]) / np.linalg.norm(d, axis=1, keepdims=True)
        n *= np.sign(((uv - centre) * n).sum(axis=1))[:, None]
        for p, nk in zip(uv, n, strict=True):
            q = (p + s[:, None] * nk).astype(np.float32)
            prof = cv2.remap(f, q[:, :1], q[:, 1:], cv2.INTER_CUBIC).ravel()
            level = (prof[:10].mean() + prof[-10:].mean()) / 2
            j = int(np.argmax(prof > level))
            out.append(s[j - 1] + (level - prof[j - 1]) / (prof[j] - prof[j - 1]) * 0.02)
    return np.array(out)


def gradient_energy(img: npt.NDArray[np.uint8], uv: F64, pad: int = 12) -> float:
    x0, y0 = (uv.min(axis=0) - pad).astype(int)
    x1, y1 = (uv.max(axis=0) + pad).astype(int)
    roi = img[y0:y1, x0:x1].astype(np.float32)
    gx = cv2.Sobel(roi, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(roi, cv2.CV_32F, 0, 1)
    return float((gx**2 + gy**2).mean())


# -- the camera model -------------------------------------------------------------------


def test_untilted_camera_looks_down_with_image_up_towards_floor_y() -> None:
    cam = SimCameraConfig(position=(1.0, 2.0, 3.0), tilt_deg=0.0, yaw_deg=0.0)
    m = CameraModel.from_config(cam, 1920, 1080)
    np.testing.assert_allclose(m.center, (1.0, 2.0, 3.0), atol=1e-12)
    uv = m.project([[1.0, 2.0, 0.0], [1.1, 2.0, 0.0], [1.0, 2.1, 0.0]])
    np.testing.assert_allclose(uv[0], (959.5, 539.5), atol=1e-9)
    assert uv[1, 0] > uv[0, 0] and abs(uv[1, 1] - uv[0, 1]) < 1e-9  # floor +x: image right
    assert uv[2, 1] < uv[0, 1] and abs(uv[2, 0] - uv[0, 0]) < 1e-9  # floor +y: image up


def test_tilt_and_yaw_point_where_configured() -> None:
    cam = SimCameraConfig(tilt_deg=10.0, tilt_azimuth_deg=90.0, yaw_deg=90.0)
    m = CameraModel.from_config(cam, 1920, 1080)
    axis = m.rays(959.5, 539.5)
    t = math.radians(10.0)
    np.testing.assert_allclose(axis, (0.0, math.sin(t), -math.cos(t)), atol=1e-12)
    right = m.rays(1500.0, 539.5)  # yaw 90: image right is floor +y
    assert right[1] > axis[1] and abs(right[0]) < 1e-12


@pytest.mark.parametrize("h", [0.0, 0.18])
def test_floor_from_pixels_inverts_project(model: CameraModel, h: float) -> None:
    rng = np.random.default_rng(3)
    pixels = rng.uniform((-0.5, -0.5), (1919.5, 1079.5), (500, 2))  # all over, corners too
    pixels[:4] = [(-0.5, -0.5), (1919.5, -0.5), (1919.5, 1079.5), (-0.5, 1079.5)]
    xy = model.floor_from_pixels(pixels, h)
    uv = model.project(np.column_stack([xy, np.full(len(xy), h)]))
    np.testing.assert_allclose(uv, pixels, atol=1e-6, rtol=0)
    np.testing.assert_allclose(model.floor_from_pixels(uv, h), xy, atol=1e-6, rtol=0)
    d = model.rays(uv[:, 0], uv[:, 1])
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    s = (xy - model.center[:2]) / d[:, :2]  # each ray passes through its floor point
    np.testing.assert_allclose(s[:, 0], s[:, 1], rtol=1e-9)


# -- rendered frames --------------------------------------------------------------------


def test_frame_format(renderer: OverheadRenderer) -> None:
    img = renderer.render(POSE, (0.0, 0.0))
    assert img.shape == (1080, 1920) and img.dtype == np.uint8
    jpeg = renderer.render_jpeg(POSE, (0.0, 0.0))
    decoded = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert decoded is not None and decoded.shape == (1080, 1920)
    assert np.abs(decoded.astype(int) - img.astype(int)).mean() < 4  # noise differs per frame


def test_floor_markers_detected_at_their_projections(
    renderer: OverheadRenderer,
    model: CameraModel,
    survey: Survey,
    detector: cv2.aruco.ArucoDetector,
) -> None:
    found = detect(detector, renderer.render(POSE, (0.0, 0.0)))
    errors = []
    for m in survey.floor_markers:
        assert m.id in found, f"floor marker {m.id} not detected"
        errors.append(np.linalg.norm(found[m.id] - model.project(floor_world(m.corners)), axis=1))
    err = np.concatenate(errors)
    assert err.max() <= 0.3, err.max()
    assert np.median(err) <= 0.2, np.median(err)
    assert set(found) == {m.id for m in survey.floor_markers} | {survey.robot_marker.id}


def test_robot_occludes_the_marker_beneath(
    renderer: OverheadRenderer, survey: Survey, detector: cv2.aruco.ArucoDetector
) -> None:
    found = detect(detector, renderer.render(POSE_OVER_7, (0.0, 0.0)))
    assert 7 not in found
    assert survey.robot_marker.id in found
    assert {m.id for m in survey.floor_markers} - {7} <= set(found)


def test_robot_marker_detected_at_its_height(
    renderer: OverheadRenderer,
    model: CameraModel,
    survey: Survey,
    detector: cv2.aruco.ArucoDetector,
) -> None:
    found = detect(detector, renderer.render(POSE, (0.0, 0.0)))
    expected = model.project(robot_marker_world(survey, POSE))
    err = np.linalg.norm(found[survey.robot_marker.id] - expected, axis=1)
    assert err.max() <= 0.35, err  # see the module docstring
    # Projected at floor level instead, the corners would be pixels away: height matters.
    flat = model.project(floor_world(robot_marker_world(survey, POSE)[:, :2]))
    assert np.linalg.norm(found[survey.robot_marker.id] - flat, axis=1).min() > 5


def test_marker_edges_are_where_the_model_projects(
    renderer: OverheadRenderer, model: CameraModel, survey: Survey
) -> None:
    """The renderer's own accuracy: edges within ~0.1 px, unbiased to 0.02 px.

    (Noise-free, the worst edge sample is ~0.075 px off; sensor noise adds a few
    hundredths to single samples, hence the looser bound on the maximum.)
    """
    img = renderer.render(POSE, (0.0, 0.0))
    outlines = [floor_world(m.corners) for m in survey.floor_markers]
    outlines.append(robot_marker_world(survey, POSE))
    off = np.concatenate([edge_offsets(model, img, c) for c in outlines])
    assert np.percentile(np.abs(off), 95) <= 0.1, np.percentile(np.abs(off), 95)
    assert np.abs(off).max() <= 0.15, np.abs(off).max()
    assert abs(off.mean()) <= 0.02, off.mean()


def test_motion_blur_grows_with_speed(
    renderer: OverheadRenderer,
    model: CameraModel,
    survey: Survey,
    detector: cv2.aruco.ArucoDetector,
) -> None:
    uv = model.project(robot_marker_world(survey, POSE))
    assert len(renderer.exposure_poses(POSE, (0.0, 0.0))) == 1
    assert len(renderer.exposure_poses(POSE, (0.5, 0.0))) > 1
    energy = []
    for v in (0.0, 0.2, 0.5):
        img = renderer.render(POSE, (v, 0.0))
        energy.append(gradient_energy(img, uv))
        found = detect(detector, img)
        assert survey.robot_marker.id in found, f"robot marker lost at {v} m/s"
        # The pose is mid-exposure, so the symmetric blur keeps the corners in place.
        assert np.linalg.norm(found[survey.robot_marker.id] - uv, axis=1).max() <= 0.5
    assert energy[0] > energy[1] > energy[2]
    assert energy[2] < 0.92 * energy[0], energy
    # Floor markers do not move and do not blur.
    still, moving = renderer.render(POSE, (0.0, 0.0)), renderer.render(POSE, (0.5, 2.0))
    m0 = model.project(floor_world(survey.floor_markers[0].corners))
    assert gradient_energy(moving, m0) == pytest.approx(gradient_energy(still, m0), rel=0.05)


def test_robot_out_of_view_leaves_the_floor(renderer: OverheadRenderer) -> None:
    far = renderer.render((-20.0, -20.0, 0.0), (0.5, 1.0)).astype(int)
    near = renderer.render(POSE, (0.0, 0.0)).astype(int)
    assert far.shape == near.shape
    assert (np.abs(far - near) > 40).mean() > 0.005  # the robot is only in one of them
