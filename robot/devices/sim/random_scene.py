"""Random overhead scenes: a camera, an arena and a robot the default simulator never shows.

For measuring the ground truth where it is not tuned to one camera
(``bench/groundtruth.py``, and a test): the camera's focal length, height,
tilt, yaw, principal point and lens distortion, the markers' sizes and the
robot marker's height are drawn at random from a seed, and so is every error a
person makes when stating them: surveyed corners (0.5 mm), printed sizes
(0.2 %, the printer's scale) and a tape-measured camera height (1 cm). The
scene renders with the simulator's own renderer, the *true* quantities; the
ground truth only gets the *stated* ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from robot.config import SimRobotConfig
from robot.devices.sim.camera_model import CameraModel
from robot.devices.sim.render import OverheadRenderer
from shared.survey import Survey, parse_survey, square_corners

F64 = npt.NDArray[np.float64]
WIDTH, HEIGHT = 1920, 1080
ARENA = (3.0, 1.5)


@dataclass(frozen=True)
class Scene:
    camera: CameraModel
    truth: Survey  # what is on the floor (as rendered)
    stated: Survey  # what the user wrote down (perturbed)
    stated_with_height: Survey  # the same, with the measured camera height
    robot: SimRobotConfig
    measured_height: float
    description: dict[str, float]


def _rot(axis: int, deg: float) -> F64:
    v = np.zeros(3)
    v[axis] = math.radians(deg)
    r, _ = cv2.Rodrigues(v)
    return np.asarray(r, dtype=np.float64)


def _camera(rng: np.random.Generator) -> tuple[CameraModel, dict[str, float]]:
    """A camera that sees the whole arena (drawn again until it does)."""
    arena_pts = np.array(
        [[x, y, z] for x in (0.0, ARENA[0]) for y in (0.0, ARENA[1]) for z in (0.0, 0.3)]
    )
    while True:
        f = rng.uniform(1000, 1800)
        H = rng.uniform(2.0, 3.5)
        k1 = rng.uniform(-0.30, 0.10)
        k2 = rng.uniform(0.0, 0.15) if k1 < 0 else rng.uniform(-0.05, 0.05)
        p1, p2 = rng.normal(0.0, 0.001, 2)
        cx = (WIDTH - 1) / 2 + rng.uniform(-40, 40)
        cy = (HEIGHT - 1) / 2 + rng.uniform(-40, 40)
        tx, ty = rng.uniform(-5, 5, 2)
        yaw = rng.choice([0.0, 180.0]) + rng.uniform(-10, 10)
        pos = np.array(
            [ARENA[0] / 2 + rng.uniform(-0.15, 0.15), ARENA[1] / 2 + rng.uniform(-0.1, 0.1), H]
        )
        r_max = math.hypot(WIDTH, HEIGHT) / 2 / f
        # the lens must stay one-to-one out to the image corners
        if 1 + 3 * k1 * r_max**2 + 5 * k2 * r_max**4 < 0.4:
            continue
        down = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
        cam_to_world = _rot(0, tx) @ _rot(1, ty) @ _rot(2, yaw) @ down
        w2c = cam_to_world.T
        rvec, _ = cv2.Rodrigues(w2c)
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        model = CameraModel(
            K=K,
            dist=np.array([k1, k2, p1, p2, 0.0]),
            rvec=np.asarray(rvec, float).reshape(3),
            tvec=-w2c @ pos,
            width=WIDTH,
            height=HEIGHT,
        )
        uv = model.project(arena_pts)
        margin = 15
        if (
            (uv[:, 0] > margin).all()
            and (uv[:, 0] < WIDTH - margin).all()
            and (uv[:, 1] > margin).all()
            and (uv[:, 1] < HEIGHT - margin).all()
        ):
            desc = {"focal_px": f, "height_m": H, "k1": k1, "k2": k2, "tilt_x_deg": tx}
            desc.update({"tilt_y_deg": ty, "yaw_deg": yaw, "cx_off": cx - (WIDTH - 1) / 2})
            desc["cy_off"] = cy - (HEIGHT - 1) / 2
            return model, desc


def draw_scene(rng: np.random.Generator) -> Scene:
    camera, desc = _camera(rng)
    marker_size = rng.uniform(0.08, 0.15)
    robot_size = rng.uniform(0.10, 0.18)
    robot_h = rng.uniform(0.10, 0.30)
    true_markers: list[dict[str, Any]] = []
    stated_markers: list[dict[str, Any]] = []
    k = 0
    for y in np.linspace(0.12 + marker_size / 2, ARENA[1] - 0.12 - marker_size / 2, 3):
        for x in np.linspace(0.12 + marker_size / 2, ARENA[0] - 0.12 - marker_size / 2, 5):
            rot = rng.uniform(-math.pi, math.pi)
            printed = marker_size * (1 + rng.normal(0, 0.002))
            true_markers.append(
                {
                    "id": k,
                    "size": printed,
                    "corners": square_corners((x, y), printed, rot).tolist(),
                }
            )
            surveyed = square_corners((x, y), marker_size, rot) + rng.normal(0, 0.0005, (4, 2))
            stated_markers.append({"id": k, "size": marker_size, "corners": surveyed.tolist()})
            k += 1
    robot_printed = robot_size * (1 + rng.normal(0, 0.002))

    def survey(markers: list[dict[str, Any]], rsize: float, extra: dict[str, Any]) -> Survey:
        data = {
            "dictionary": "DICT_4X4_50",
            "arena": {"width": ARENA[0], "height": ARENA[1]},
            "floor_markers": markers,
            "robot_marker": {
                "id": 42,
                "size": rsize,
                "height": robot_h,
                "offset": [0.0, 0.0],
                "rotation_deg": -90.0,
            },
            **extra,
        }
        return parse_survey(data, "random scene")

    H = float(camera.center[2])
    measured = H + float(rng.normal(0, 0.01))
    desc.update({"marker_m": marker_size, "robot_marker_m": robot_size, "robot_h_m": robot_h})
    return Scene(
        camera=camera,
        truth=survey(true_markers, robot_printed, {}),
        stated=survey(stated_markers, robot_size, {}),
        stated_with_height=survey(
            stated_markers, robot_size, {"camera": {"height": measured, "height_tolerance": 0.01}}
        ),
        robot=SimRobotConfig(height=robot_h),
        measured_height=measured,
        description=desc,
    )


def path(n: int, rate_hz: float, rng: np.random.Generator) -> F64:
    """n poses (x, y, theta) and velocities (v, w): a smooth drive over the whole arena."""
    t = np.arange(n) / rate_hz
    a, b = rng.uniform(0.25, 0.35), rng.uniform(0.45, 0.6)
    ph = rng.uniform(0, 2 * math.pi, 2)
    x = ARENA[0] / 2 + 1.2 * np.sin(a * t + ph[0])
    y = ARENA[1] / 2 + 0.5 * np.sin(b * t + ph[1])
    dx, dy = np.gradient(x, t), np.gradient(y, t)
    th = np.unwrap(np.arctan2(dy, dx))
    v = np.hypot(dx, dy)
    w = np.gradient(th, t)
    return np.column_stack([x, y, np.remainder(th + math.pi, 2 * math.pi) - math.pi, v, w])


def render_folder(
    scene: Scene, poses: F64, out: Path, *, seed: int = 0, supersample: int = 2
) -> list[Path]:
    """Render the poses as JPEG files ``frame0.jpg, frame1.jpg, ...`` (no zero padding)."""
    out.mkdir(parents=True, exist_ok=True)
    r = OverheadRenderer(
        scene.camera,
        scene.truth,
        scene.robot,
        noise_sigma=2.0,
        exposure_ms=8.0,
        supersample=supersample,
        jpeg_quality=90,
        rng=np.random.default_rng(seed),
    )
    paths = []
    for i, p in enumerate(poses):
        f = out / f"frame{i}.jpg"
        f.write_bytes(r.render_jpeg((p[0], p[1], p[2]), (p[3], p[4])))
        paths.append(f)
    return paths
