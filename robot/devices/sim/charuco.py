"""ChArUco calibration images as the simulated overhead camera would take them.

On the real rig the camera's intrinsics come from photographs of a printed
ChArUco board held under the camera (``station calibrate-camera``). So that a
user of the simulated rig can do exactly the same, this renders that board,
held at random poses, through the simulated camera's own model (lens distortion
included): every supersample's pixel ray is intersected with the board's plane
and the board texture (``cv2.aruco.CharucoBoard.generateImage``) is sampled
there, then the supersamples are area-averaged down to pixels, the way
``render.py`` draws the arena. The calibration then has a known answer: the
``sim.camera`` section of the config.

The board is only ever used for intrinsics, in its own set of images, but its
marker ids start after the simulated arena's floor markers (0..14) and stay
clear of the robot's marker (42), so no detector can confuse the two.

The board is ``shared.charuco_board.DEFAULT_BOARD``, the one the station looks for.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from robot.devices.sim.camera_model import CameraModel
from shared.charuco_board import DEFAULT_BOARD, BoardSpec

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

# Grey levels as in render.py: paper is not pure white so noise rarely clips.
_PAPER, _INK = 215.0, 20.0
_MIN_SQUARE_TEXELS = 8


class _BoardTexture:
    """The printed board as premultiplied (grey, coverage) planes, ``n`` texels a square.

    ``texel_from_board`` maps board coordinates (metres; OpenCV's ChArUco frame:
    origin at the chessboard's top-left outer corner, x right, y down) to
    ``cv2.remap`` texel coordinates (texel centres at integers).
    """

    def __init__(self, spec: BoardSpec, n: int):
        margin = max(1, round(spec.margin_m / spec.square_m * n))
        size = (spec.squares_x * n + 2 * margin, spec.squares_y * n + 2 * margin)
        img = spec.board().generateImage(size, marginSize=margin, borderBits=1)
        self.grey: F32 = np.where(img > 127, _PAPER, _INK).astype(np.float32)
        self.cover: F32 = np.ones_like(self.grey)
        k = n / spec.square_m
        self.texel_from_board: F64 = np.array(
            [[k, 0.0, margin - 0.5], [0.0, k, margin - 0.5], [0.0, 0.0, 1.0]]
        )
        paper_w = spec.squares_x * spec.square_m + 2 * margin / k
        paper_h = spec.squares_y * spec.square_m + 2 * margin / k
        lo = -margin / k
        self.outline: F64 = np.array(
            [[lo, lo], [lo + paper_w, lo], [lo + paper_w, lo + paper_h], [lo, lo + paper_h]]
        )


class CharucoRenderer:
    """Grayscale images of a ChArUco board seen by ``model``; poses in the camera frame.

    A pose (rvec, tvec) maps board points into the camera frame as
    ``cv2.projectPoints`` expects. Only the camera's intrinsics matter here: the
    board is held in front of the camera wherever that is mounted.
    """

    def __init__(
        self,
        model: CameraModel,
        spec: BoardSpec = DEFAULT_BOARD,
        *,
        supersample: int = 3,
        noise_sigma: float = 2.0,
        jpeg_quality: int = 92,
        rng: np.random.Generator,
    ):
        self.model = model
        self.spec = spec
        self.ss = int(supersample)
        self.noise_sigma = float(noise_sigma)
        self.jpeg_quality = int(jpeg_quality)
        self._rng = rng
        self._textures: dict[int, _BoardTexture] = {}
        w, h = model.width, model.height
        # Normalised (undistorted, z = 1) camera-frame coordinates of every pixel
        # centre, with a one-pixel frame so that upsampling a region never
        # extrapolates. The camera never moves, so this is done once, and each
        # image is then a homography away from the board's texture.
        u, v = np.meshgrid(np.arange(-1.0, w + 1), np.arange(-1.0, h + 1))
        d_cam = model.rays(u, v) @ model.rotation.T  # world rays back into the camera frame
        self._norm: F32 = (d_cam[..., :2] / d_cam[..., 2:3]).astype(np.float32)
        cos = d_cam[1:-1, 1:-1, 2]  # unit rays: the cosine to the optical axis
        self._gain: F32 = (1.0 - 0.3 * (1.0 - cos**4)).astype(np.float32)  # mild vignetting
        del d_cam, u, v, cos

    # -- poses -------------------------------------------------------------------------

    def random_pose(
        self,
        *,
        target_px: tuple[float, float] | None = None,
        distance: tuple[float, float] = (0.6, 2.5),
        max_tilt_deg: float = 40.0,
        min_visible: float = 0.6,
    ) -> tuple[F64, F64]:
        """A pose whose board centre is seen near ``target_px`` (default: anywhere).

        The board is ``distance`` m from the camera, turned by a random angle in
        its plane and tilted away from facing the camera by up to ``max_tilt_deg``
        (never less than a quarter of that: views straight on say little about
        the focal length). At least ``min_visible`` of its chessboard corners
        land inside the image, so boards near the edges are partly cut off,
        which is how the image corners (where distortion is largest) get covered.
        """
        rng = self._rng
        w, h = self.model.width, self.model.height
        spec = self.spec
        centre = np.array(
            [spec.squares_x * spec.square_m / 2, spec.squares_y * spec.square_m / 2, 0.0]
        )
        corners = np.asarray(self.spec.board().getChessboardCorners(), dtype=np.float64)
        mid = np.array([(w - 1) / 2, (h - 1) / 2])
        tries = 200
        for k in range(tries):
            if target_px is None:
                px = (rng.uniform(0, w - 1), rng.uniform(0, h - 1))
            else:  # a target on the image's edge may need pulling in a little
                px = tuple(mid + (np.asarray(target_px) - mid) * (1 - k / tries))
            ray = cv2.undistortPoints(
                np.array([[px]], dtype=np.float64), self.model.K, self.model.dist
            ).reshape(2)
            ray3 = np.array([ray[0], ray[1], 1.0])
            ray3 /= np.linalg.norm(ray3)
            dist = math.exp(rng.uniform(math.log(distance[0]), math.log(distance[1])))
            # Facing the camera: the board's +z (into the board) along the line of sight.
            face = _rotation_taking_z_to(ray3)
            spin = _rot_z(rng.uniform(-math.pi, math.pi))
            tilt_axis = rng.uniform(0, 2 * math.pi)
            tilt = math.radians(rng.uniform(max_tilt_deg / 2, max_tilt_deg))
            axis = np.array([math.cos(tilt_axis), math.sin(tilt_axis), 0.0])
            r_tilt, _ = cv2.Rodrigues(axis * tilt)
            rot = face @ r_tilt @ spin
            tvec = dist * ray3 - rot @ centre
            cam = corners @ rot.T + tvec
            if (cam[:, 2] < 0.1).any():
                continue
            uv = self._project(corners, rot, tvec)
            inside = (uv[:, 0] > 3) & (uv[:, 0] < w - 4) & (uv[:, 1] > 3) & (uv[:, 1] < h - 4)
            if inside.mean() >= min_visible:
                rvec, _ = cv2.Rodrigues(rot)
                return np.asarray(rvec, dtype=np.float64).reshape(3), tvec
        raise RuntimeError(f"no board pose found that shows the board near pixel {target_px}")

    def covering_poses(self, count: int, **kw: Any) -> list[tuple[F64, F64]]:
        """``count`` poses whose board centres are spread over a grid of image cells.

        Random targets alone often leave a corner of the image without a single
        board, and it is the corners that pin down the distortion; so the image
        is split into cells and every cell is visited before any is repeated.
        """
        w, h = self.model.width, self.model.height
        nx, ny = 4, 3
        cells: list[tuple[int, int]] = []
        poses = []
        for _ in range(count):
            if not cells:
                cells = [(i, j) for i in range(nx) for j in range(ny)]
                self._rng.shuffle(cells)
            i, j = cells.pop()
            px = (
                (i + self._rng.uniform()) * (w - 1) / nx,
                (j + self._rng.uniform()) * (h - 1) / ny,
            )
            poses.append(self.random_pose(target_px=px, **kw))
        return poses

    # -- rendering ---------------------------------------------------------------------

    def _project(self, board_xy: F64, rot: F64, tvec: F64) -> F64:
        pts = np.column_stack([board_xy[:, :2], np.zeros(len(board_xy))]).reshape(-1, 1, 3)
        rvec, _ = cv2.Rodrigues(rot)
        uv, _ = cv2.projectPoints(pts, rvec, tvec, self.model.K, self.model.dist)
        return np.asarray(uv, dtype=np.float64).reshape(-1, 2)

    def project_corners(self, rvec: F64, tvec: F64) -> F64:
        """Where the board's chessboard corners land in the image (N x 2), by the model."""
        rot = np.asarray(cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0], dtype=np.float64)
        corners = np.asarray(self.spec.board().getChessboardCorners(), dtype=np.float64)
        return self._project(corners, rot, np.asarray(tvec, dtype=np.float64))

    def _texture(self, depth: float) -> _BoardTexture:
        """The board texture with texels about one supersample wide at ``depth``.

        Texels about as large as a supersample keep the bilinear ramps one sample
        wide, which makes each pixel's area average linear in an edge's position
        (see render.py); much smaller texels would alias, much larger ones blur.
        Textures come in steps of 4 texels a square and are kept for reuse.
        """
        footprint = depth / (self.model.K[0, 0] * self.ss)
        n = max(_MIN_SQUARE_TEXELS, 4 * round(self.spec.square_m / footprint / 4))
        if n not in self._textures:
            # generateImage trips an assertion at some sizes (OpenCV 5.1, e.g. 40 texels
            # a square for 35/25 mm boards): a neighbouring size serves as well.
            for k in (n, n + 4, n - 4, n + 8, n - 8):
                try:
                    self._textures[n] = _BoardTexture(self.spec, max(k, _MIN_SQUARE_TEXELS))
                    break
                except cv2.error:
                    continue
            else:
                raise RuntimeError(f"cannot draw the board {self.spec.describe()} at {n} px")
        return self._textures[n]

    def _background(self) -> F32:
        """A dim, smoothly varying room behind the board, different in every image."""
        w, h = self.model.width, self.model.height
        coarse = self._rng.normal(0.0, 1.0, (h // 60 + 3, w // 60 + 3)).astype(np.float32)
        coarse = np.asarray(cv2.GaussianBlur(coarse, (0, 0), 1.0), dtype=np.float32)
        coarse /= max(float(coarse.std()), 1e-6)
        big = cv2.resize(coarse, None, fx=60, fy=60, interpolation=cv2.INTER_CUBIC)[:h, :w]
        return np.asarray(self._rng.uniform(70, 110) + 15.0 * big, dtype=np.float32)

    def render(self, rvec: F64, tvec: F64) -> U8:
        """One grayscale image (height x width, uint8) of the board at pose (rvec, tvec)."""
        rot = np.asarray(cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0], dtype=np.float64)
        tvec = np.asarray(tvec, dtype=np.float64).reshape(3)
        w, h = self.model.width, self.model.height
        spec = self.spec
        mid = np.array([spec.squares_x * spec.square_m / 2, spec.squares_y * spec.square_m / 2, 0])
        board_centre = rot @ mid + tvec
        tex = self._texture(float(np.linalg.norm(board_centre)))
        img = self._background()

        # Pixel box around the paper; its edges are split so distortion bends them.
        f = np.linspace(0.0, 1.0, 9)[:-1, None]
        o = tex.outline
        ring = np.concatenate([o[i] + f * (o[(i + 1) % 4] - o[i]) for i in range(4)])
        uv = self._project(ring, rot, tvec)
        x0 = max(0, math.floor(float(uv[:, 0].min())) - 3)
        y0 = max(0, math.floor(float(uv[:, 1].min())) - 3)
        x1 = min(w, math.ceil(float(uv[:, 0].max())) + 4)
        y1 = min(h, math.ceil(float(uv[:, 1].max())) + 4)
        if x1 > x0 and y1 > y0:
            s = self.ss
            src = self._norm[y0 : y1 + 2, x0 : x1 + 2]
            # INTER_LINEAR's half-pixel convention puts output sample i of pixel j at
            # j + (i + 0.5) / s - 0.5: exactly the supersample centres.
            up = cv2.resize(src, ((x1 - x0 + 2) * s, (y1 - y0 + 2) * s))
            norm_ss = np.ascontiguousarray(up[s:-s, s:-s])
            # Normalised camera point -> board point is the inverse of the plane's
            # homography [r1 r2 t]; its last row gives 1 / depth, > 0 in front.
            board_from_norm = np.linalg.inv(np.column_stack([rot[:, 0], rot[:, 1], tvec]))
            m = tex.texel_from_board @ board_from_norm
            texel = cv2.perspectiveTransform(norm_ss, m)
            inv_depth = (
                board_from_norm[2, 0] * norm_ss[..., 0]
                + board_from_norm[2, 1] * norm_ss[..., 1]
                + board_from_norm[2, 2]
            )
            texel[inv_depth <= 0] = -1e4  # rays that meet the plane behind the camera
            remap: Any = cv2.remap
            grey, cover = (
                np.asarray(
                    cv2.resize(
                        remap(t, texel, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
                        (x1 - x0, y1 - y0),
                        interpolation=cv2.INTER_AREA,
                    ),
                    dtype=np.float32,
                )
                for t in (tex.grey, tex.cover)
            )
            # Paper facing the light is brighter; a board tipped away is a little dimmer.
            light = 0.8 + 0.2 * abs(float(rot[2, 2]))
            sub = img[y0:y1, x0:x1]
            sub[...] = light * grey + (1.0 - cover) * sub
        img *= self._gain * self._rng.uniform(0.9, 1.05)
        if self.noise_sigma > 0:
            img += self._rng.normal(0.0, self.noise_sigma, img.shape).astype(np.float32)
        return np.clip(img + 0.5, 0, 255).astype(np.uint8)

    def encode(self, img: U8) -> bytes:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return bytes(buf)


def _rot_z(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotation_taking_z_to(d: F64) -> F64:
    """The smallest rotation that turns +z into the unit vector ``d``."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, d)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.eye(3)
    angle = math.atan2(s, float(z @ d))
    r, _ = cv2.Rodrigues(axis / s * angle)
    return np.asarray(r, dtype=np.float64)


def write_charuco_images(
    model: CameraModel,
    out: Path,
    *,
    count: int = 20,
    seed: int = 1,
    spec: BoardSpec = DEFAULT_BOARD,
    supersample: int = 3,
    noise_sigma: float = 2.0,
    jpeg_quality: int = 90,
) -> list[Path]:
    """Render ``count`` board images into ``out`` (created) as charuco-NN.jpg."""
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    renderer = CharucoRenderer(
        model,
        spec,
        supersample=supersample,
        noise_sigma=noise_sigma,
        jpeg_quality=jpeg_quality,
        rng=rng,
    )
    paths = []
    for k, (rvec, tvec) in enumerate(renderer.covering_poses(count)):
        p = out / f"charuco-{k:02d}.jpg"
        p.write_bytes(renderer.encode(renderer.render(rvec, tvec)))
        paths.append(p)
    return paths
