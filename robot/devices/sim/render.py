"""Synthetic overhead-camera frames: the arena floor, its markers and the robot.

The frames feed the same ArUco ground-truth pipeline as a real camera, which
needs marker corners accurate to ~0.1 px, so every textured surface is drawn by
casting supersampled pixel rays onto its plane, sampling a texture bilinearly
(``cv2.remap``) and averaging back down (``cv2.resize`` INTER_AREA): each pixel
is the area average of what it sees, the way a sensor integrates light.

The floor never changes and is rendered once. A frame copies it and redraws
only a region of interest around the robot (body, side faces and marker, motion
blurred over the exposure), then adds precomputed sensor noise: cheap enough
for 30 fps on one core.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from robot.config import SimRobotConfig
from robot.devices.sim.camera_model import CameraModel
from shared.survey import Survey

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

# Grey levels (before vignetting). Paper is not pure white so noise rarely clips.
_FLOOR, _OUTSIDE = 128.0, 80.0
_PAPER, _INK = 215.0, 20.0
_TOP, _SIDE_DARK, _SIDE_LIGHT = 55, 28, 46
_LIGHT_AZIMUTH = math.radians(45.0)  # sides facing this way are lit a little more

_FLOOR_TEXEL = 0.002  # m; the floor texture is smooth, ~ one pixel footprint is plenty
_MAX_SUBFRAMES = 5  # motion-blur sub-renders per frame at most
_BLUR_STEP_PX = 0.75  # at most this much image motion between two sub-renders
_NOISE_FIELDS = 2
_NOISE_PAD = 64  # noise fields are larger than the image; a frame takes a random window
_FIX = 4  # fractional bits of the fillPoly coordinates
_EDGE_STEPS = 6  # box edges are split so that lens distortion bends them


def _affine(rot: float, tx: float = 0.0, ty: float = 0.0, scale: float = 1.0) -> F64:
    """3 x 3 homogeneous 2-D transform: scale * R(rot), then translate."""
    c, s = math.cos(rot) * scale, math.sin(rot) * scale
    return np.array([[c, -s, tx], [s, c, ty], [0.0, 0.0, 1.0]])


def _to_u8(img: npt.NDArray[np.floating]) -> U8:
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


class _Sheet:
    """A printed marker with a one-module white margin, as a premultiplied texture.

    Two planes, grey * coverage and the paper's coverage, so that bilinear sampling
    with a zero border also anti-aliases the paper's own edge. (Two one-channel
    remaps are ~4x faster than one two-channel remap.)
    ``texel_from_local`` maps the marker's frame (metres, centre origin, x right,
    y towards the marker's top) to texel coordinates for ``cv2.remap``.
    """

    def __init__(self, dictionary: cv2.aruco.Dictionary, marker_id: int, size: float, texel: float):
        bits = dictionary.markerSize + 2  # the code plus its one-bit black border
        module = size / bits
        # Texels about as large as a supersample: bilinear ramps one sample wide make
        # the sum over samples exactly linear in an edge's position (no staircase).
        px = max(4, round(module / texel))
        img = cv2.aruco.generateImageMarker(dictionary, marker_id, bits * px)
        n = (bits + 2) * px
        grey = np.full((n, n), _PAPER, np.float32)
        grey[px:-px, px:-px] = np.where(img > 127, _PAPER, _INK)
        self.grey: F32 = grey  # already grey * coverage: the coverage is 1 on the paper
        self.cover: F32 = np.ones_like(grey)
        self.paper = size * (bits + 2) / bits
        k = n / self.paper
        self.texel_from_local: F64 = np.array(
            [[k, 0.0, n / 2 - 0.5], [0.0, -k, n / 2 - 0.5], [0.0, 0.0, 1.0]]
        )

    def corners(self) -> F64:
        """The paper's corners in the marker frame, 4 x 2."""
        h = self.paper / 2
        return np.array([[-h, h], [h, h], [h, -h], [-h, -h]])

    def sample(self, floor_xy: F32, texel_from_floor: F64) -> tuple[F32, F32]:
        """Premultiplied grey and coverage where rays through ``floor_xy`` meet the sheet."""
        m = cv2.transform(floor_xy, texel_from_floor[:2])
        # A two-channel map needs no map2; some OpenCV releases' stubs do not know that.
        remap: Any = cv2.remap
        grey, cover = (
            remap(t, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            for t in (self.grey, self.cover)
        )
        return np.asarray(grey, dtype=np.float32), np.asarray(cover, dtype=np.float32)


class OverheadRenderer:
    """Renders grayscale frames of the arena seen by ``model``.

    Poses are (x, y, theta) on the floor at the middle of the exposure;
    velocities are (forward m/s, counter-clockwise rad/s) in the robot frame.
    """

    def __init__(
        self,
        model: CameraModel,
        survey: Survey,
        robot: SimRobotConfig,
        *,
        noise_sigma: float = 2.0,
        exposure_ms: float = 8.0,
        supersample: int = 3,
        jpeg_quality: int = 90,
        rng: np.random.Generator,
    ):
        self.model = model
        self.survey = survey
        self.robot = robot
        self.exposure_s = exposure_ms / 1000.0
        self.ss = int(supersample)
        self.jpeg_quality = int(jpeg_quality)
        self._rng = rng
        self._center = model.center
        w, h = model.width, model.height
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, survey.dictionary))

        # Floor point of every pixel centre, with a one-pixel frame around the image
        # so that supersampling a region by interpolation never needs to extrapolate.
        u, v = np.meshgrid(np.arange(-1.0, w + 1), np.arange(-1.0, h + 1))
        rays = model.rays(u, v)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -self._center[2] / rays[..., 2]
        floor = self._center[:2] + s[..., None] * rays[..., :2]
        floor[~(s > 0)] = 1e4  # above the horizon: far away, samples nothing
        self._floor_map: F32 = floor.astype(np.float32)
        axis = model.rotation[2]  # the optical axis in world coordinates
        cos = np.clip(rays[1:-1, 1:-1] @ axis, 0.0, 1.0)
        self._gain: F32 = (1.0 - 0.35 * (1.0 - cos**4)).astype(np.float32)  # mild vignetting
        del rays, floor, s

        bg = self._floor_background()
        for marker in survey.floor_markers:
            self._paint_floor_marker(bg, dictionary, marker.id, marker.size, marker.corners)
        self._bg: F32 = bg
        self._static: U8 = _to_u8(bg * self._gain)

        # The robot marker's sheet, with texels sized for its plane's supersamples.
        rm = survey.robot_marker
        self._top_h = float(robot.height)
        self._marker_h = float(rm.height)
        self._sheet = _Sheet(dictionary, rm.id, rm.size, self._texel_at(self._marker_h))
        self._robot_from_local = _affine(rm.rotation, *rm.offset)
        self._local_from_robot = np.linalg.inv(self._robot_from_local)
        self._body = self._body_outline()
        px_per_m = model.K[0, 0] / (self._center[2] - max(self._top_h, self._marker_h))
        self._blur_px_per_m = px_per_m * self.exposure_s

        self._noise: list[tuple[U8, U8]] = []
        if noise_sigma > 0:
            for _ in range(_NOISE_FIELDS):
                n = np.rint(rng.normal(0.0, noise_sigma, (h + _NOISE_PAD, w + _NOISE_PAD)))
                self._noise.append(
                    (np.clip(n, 0, 255).astype(np.uint8), np.clip(-n, 0, 255).astype(np.uint8))
                )

    # -- the static floor --------------------------------------------------------------

    def _texel_at(self, h: float) -> float:
        """Size on the plane z = h of one supersample near the image centre, m."""
        return float((self._center[2] - h) / (self.model.K[0, 0] * self.ss))

    def _floor_background(self) -> F32:
        """Grey floor with mild low-frequency texture, darker outside the arena."""
        arena = self.survey.arena
        seen = self._floor_map.reshape(-1, 2)
        lo = np.maximum(seen.min(axis=0), -2.0)  # no texture beyond 2 m outside the arena
        hi = np.minimum(seen.max(axis=0), (arena.width + 2.0, arena.height + 2.0))
        t = _FLOOR_TEXEL
        nx, ny = (np.ceil((hi - lo) / t).astype(int) + 2).tolist()
        xs = lo[0] + t * np.arange(nx)
        ys = lo[1] + t * np.arange(ny)
        # Coverage of each texel by the arena rectangle (anti-aliased boundary).
        cx = np.clip(np.minimum(xs / t + 0.5, (arena.width - xs) / t + 0.5), 0, 1)
        cy = np.clip(np.minimum(ys / t + 0.5, (arena.height - ys) / t + 0.5), 0, 1)
        inside = cy[:, None] * cx[None, :]
        tex = _OUTSIDE + (_FLOOR - _OUTSIDE) * inside
        for scale_m, amp in ((0.08, 6.0), (0.012, 2.5)):
            k = max(1, round(scale_m / t))
            white = self._rng.normal(0.0, 1.0, (ny // k + 3, nx // k + 3)).astype(np.float32)
            coarse = np.asarray(cv2.GaussianBlur(white, (0, 0), 1.0), dtype=np.float32)
            coarse /= max(float(coarse.std()), 1e-6)
            fine = cv2.resize(coarse, None, fx=k, fy=k, interpolation=cv2.INTER_CUBIC)[:ny, :nx]
            tex = tex + amp * fine
        tex = tex.astype(np.float32)
        interior = self._floor_map[1:-1, 1:-1]
        mx = ((interior[..., 0] - lo[0]) / t).astype(np.float32)
        my = ((interior[..., 1] - lo[1]) / t).astype(np.float32)
        out = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return np.asarray(out, dtype=np.float32)

    def _paint_floor_marker(
        self, bg: F32, dictionary: cv2.aruco.Dictionary, marker_id: int, size: float, corners: F64
    ) -> None:
        """Lay a printed marker at its surveyed corners onto the floor image ``bg``.

        The marker frame comes from a least-squares affine fit of the corners, so a
        surveyed quad that is not quite a square of ``size`` is still drawn through
        its corners (exactly, if it is a parallelogram).
        """
        sheet = _Sheet(dictionary, marker_id, size, self._texel_at(0.0))
        h = size / 2
        local = np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
        fit = np.linalg.lstsq(np.column_stack([local, np.ones(4)]), corners, rcond=None)[0]
        floor_from_local = np.vstack([fit.T, [0.0, 0.0, 1.0]])
        paper = sheet.corners() @ fit[:2] + fit[2]
        roi = self._roi(self.model.project(np.column_stack([paper, np.zeros(4)])))
        if roi is None:
            return
        x0, y0, x1, y1 = roi
        texel_from_floor = sheet.texel_from_local @ np.linalg.inv(floor_from_local)
        grey, cover = sheet.sample(self._floor_ss(roi), texel_from_floor)
        grey, cover = (self._downsample(p, x1 - x0, y1 - y0) for p in (grey, cover))
        sub = bg[y0:y1, x0:x1]
        sub[...] = grey + (1.0 - cover) * sub

    # -- regions of interest -----------------------------------------------------------

    def _roi(self, uv: F64, pad: int = 3) -> tuple[int, int, int, int] | None:
        """Pixel box (x0, y0, x1, y1), clipped to the image, around image points."""
        uv = uv[np.isfinite(uv).all(axis=1)]
        if len(uv) == 0:
            return None
        x0 = max(0, math.floor(float(uv[:, 0].min())) - pad)
        y0 = max(0, math.floor(float(uv[:, 1].min())) - pad)
        x1 = min(self.model.width, math.ceil(float(uv[:, 0].max())) + pad + 1)
        y1 = min(self.model.height, math.ceil(float(uv[:, 1].max())) + pad + 1)
        if x1 <= x0 or y1 <= y0:
            return None
        return x0, y0, x1, y1

    def _floor_ss(self, roi: tuple[int, int, int, int]) -> F32:
        """Floor points of the supersample centres of a pixel box, (h*ss, w*ss, 2).

        Bilinear interpolation of the per-pixel map: the map is so smooth that the
        error is ~1e-5 px, and it spares undistorting millions of points per frame.
        INTER_LINEAR's half-pixel convention puts output sample i of pixel j at
        j + (i + 0.5) / ss - 0.5, exactly where the supersamples belong.
        """
        x0, y0, x1, y1 = roi
        s = self.ss
        src = self._floor_map[y0 : y1 + 2, x0 : x1 + 2]  # one pixel of frame each side
        if s == 1:
            return np.ascontiguousarray(src[1:-1, 1:-1])
        up = cv2.resize(src, ((x1 - x0 + 2) * s, (y1 - y0 + 2) * s), interpolation=cv2.INTER_LINEAR)
        return np.ascontiguousarray(up[s:-s, s:-s])

    def _downsample(self, img: F32, w: int, h: int) -> F32:
        if self.ss == 1:
            return img
        return np.asarray(cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA), dtype=np.float32)

    # -- the robot ---------------------------------------------------------------------

    def _body_outline(self) -> dict[str, F64]:
        """Robot-frame points to project per pose: box edges (split) and the sheet."""
        hl, hw, hb = self.robot.length / 2, self.robot.width / 2, self._top_h
        box = np.array([[hl, -hw], [hl, hw], [-hl, hw], [-hl, -hw]])  # counter-clockwise
        f = np.linspace(0.0, 1.0, _EDGE_STEPS + 1)[:-1, None]
        ring = np.concatenate([box[i] + f * (box[(i + 1) % 4] - box[i]) for i in range(4)])
        sheet = (
            self._sheet.corners() @ self._robot_from_local[:2, :2].T + self._robot_from_local[:2, 2]
        )
        return {
            "top": np.column_stack([ring, np.full(len(ring), hb)]),
            "bottom": np.column_stack([ring, np.zeros(len(ring))]),
            "sheet": np.column_stack([sheet, np.full(4, self._marker_h)]),
        }

    def exposure_poses(
        self, pose: tuple[float, float, float], velocity: tuple[float, float]
    ) -> F64:
        """Poses (n x 3) at the middles of n equal slices of the exposure.

        n grows with the image motion during the exposure so the blur stays
        smooth, and is 1 for a robot at rest (no blur, no cost).
        """
        x, y, th = pose
        v, w = velocity
        reach = math.hypot(self.robot.length, self.robot.width) / 2
        blur_px = (abs(v) + abs(w) * reach) * self._blur_px_per_m
        n = 1 if blur_px < 0.1 else min(_MAX_SUBFRAMES, 1 + math.ceil(blur_px / _BLUR_STEP_PX))
        t = ((np.arange(n) + 0.5) / n - 0.5) * self.exposure_s
        ths = th + w * t
        if abs(w) > 1e-9:
            xs = x + v / w * (np.sin(ths) - math.sin(th))
            ys = y - v / w * (np.cos(ths) - math.cos(th))
        else:
            xs = x + v * t * math.cos(th)
            ys = y + v * t * math.sin(th)
        return np.column_stack([xs, ys, ths])

    def _draw_robot(self, frame: U8, poses: F64) -> None:
        """Composite the robot, averaged over the sub-render ``poses``, into the frame.

        Coverage and grey * coverage are summed at supersample resolution over the
        sub-renders, then area-averaged to pixels and laid over the floor, so the
        robot's edges (and its motion blur) blend with whatever it occludes.
        """
        n = len(poses)
        pts = np.concatenate([self._body["top"], self._body["bottom"], self._body["sheet"]])
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        world = np.empty((n, len(pts), 3))
        world[..., 0] = poses[:, :1] + c[:, None] * pts[:, 0] - s[:, None] * pts[:, 1]
        world[..., 1] = poses[:, 1:2] + s[:, None] * pts[:, 0] + c[:, None] * pts[:, 1]
        world[..., 2] = pts[:, 2]
        uv = self.model.project(world.reshape(-1, 3)).reshape(n, len(pts), 2)
        roi = self._roi(uv.reshape(-1, 2))
        if roi is None:
            return
        x0, y0, x1, y1 = roi
        ss = self.ss
        acc_f = np.zeros(((y1 - y0) * ss, (x1 - x0) * ss), np.float32)  # grey * coverage
        acc_a = np.zeros_like(acc_f)  # coverage
        label = np.empty(acc_f.shape, np.uint8)
        # fillPoly takes fixed-point supersample coordinates: pixel u -> (u + 0.5) * ss - 0.5.
        fix = np.rint(((uv - (x0, y0)) * ss + (ss - 1) / 2) * (1 << _FIX)).astype(np.int32)
        nr = len(self._body["top"])
        # The marker's box (inside the robot's box): floor points of its supersamples.
        sheet_roi = self._roi(uv[:, 2 * nr :].reshape(-1, 2))
        if sheet_roi is not None:
            floor_ss = self._floor_ss(sheet_roi)
            oy, ox = (sheet_roi[1] - y0) * ss, (sheet_roi[0] - x0) * ss
            sl = np.s_[oy : oy + floor_ss.shape[0], ox : ox + floor_ss.shape[1]]
        for k in range(n):
            label.fill(0)
            self._fill_body(
                label, fix[k, :nr], fix[k, nr : 2 * nr], world[k, nr : 2 * nr], poses[k, 2]
            )
            cv2.add(acc_f, label, dst=acc_f, dtype=cv2.CV_32F)
            mask = cv2.threshold(label, 0, 1, cv2.THRESH_BINARY)[1]
            cv2.add(acc_a, mask, dst=acc_a, dtype=cv2.CV_32F)
            if sheet_roi is None:
                continue
            # The marker: composite the sheet over the body just added (as a correction).
            p, a = self._sheet.sample(floor_ss, self._texel_from_floor(poses[k]))
            # acc_f += p - a * label; acc_a += a * (1 - body coverage); cv2 is ~3x numpy here.
            cv2.subtract(p, cv2.multiply(a, label[sl], dtype=cv2.CV_32F), dst=p)
            cv2.add(acc_f[sl], p, dst=acc_f[sl])
            uncovered = cv2.threshold(label[sl], 0, 1, cv2.THRESH_BINARY_INV)[1]
            cv2.add(acc_a[sl], cv2.multiply(a, uncovered, dtype=cv2.CV_32F), dst=acc_a[sl])

        grey = self._downsample(acc_f, x1 - x0, y1 - y0) / n
        cover = self._downsample(acc_a, x1 - x0, y1 - y0) / n
        out = self._gain[y0:y1, x0:x1] * (grey + (1.0 - cover) * self._bg[y0:y1, x0:x1])
        frame[y0:y1, x0:x1] = _to_u8(out)

    def _fill_body(
        self,
        label: U8,
        top: npt.NDArray[np.int32],
        bottom: npt.NDArray[np.int32],
        ring: F64,
        theta: float,
    ) -> None:
        """Draw the box's camera-facing sides, then its top face, into a supersampled label image.

        For a convex box seen from above its height, those faces cover exactly its
        silhouette, and the top face always is in front of the sides.
        """
        nr = len(top)
        for face in range(4):
            i = np.arange(face * _EDGE_STEPS, (face + 1) * _EDGE_STEPS + 1) % nr
            normal = theta + face * math.pi / 2  # outward, world azimuth
            to_cam = self._center[:2] - ring[i[len(i) // 2], :2]
            if to_cam[0] * math.cos(normal) + to_cam[1] * math.sin(normal) <= 0:
                continue  # faces away from the camera
            lit = 0.5 + 0.5 * math.cos(normal - _LIGHT_AZIMUTH)
            grey = round(_SIDE_DARK + (_SIDE_LIGHT - _SIDE_DARK) * lit)
            quad = np.concatenate([top[i], bottom[i][::-1]])
            cv2.fillPoly(label, [quad], grey, lineType=cv2.LINE_8, shift=_FIX)
        cv2.fillPoly(label, [top], _TOP, lineType=cv2.LINE_8, shift=_FIX)

    def _texel_from_floor(self, pose: F64) -> F64:
        """Floor point of a ray -> texel of the robot's sheet where that ray meets it."""
        x, y, th = (float(q) for q in pose)
        cz = self._center[2]
        k = (cz - self._marker_h) / cz  # the ray's point at marker height, about the camera
        plane_from_floor = _affine(0.0, (1 - k) * self._center[0], (1 - k) * self._center[1], k)
        robot_from_world = np.linalg.inv(_affine(th, x, y))
        return np.asarray(
            self._sheet.texel_from_local
            @ self._local_from_robot
            @ robot_from_world
            @ plane_from_floor
        )

    # -- frames ------------------------------------------------------------------------

    def render(self, pose: tuple[float, float, float], velocity: tuple[float, float]) -> U8:
        """One grayscale frame (height x width, uint8) with the robot at ``pose``."""
        frame = self._static.copy()
        self._draw_robot(frame, self.exposure_poses(pose, velocity))
        if self._noise:
            pos, neg = self._noise[int(self._rng.integers(len(self._noise)))]
            dy, dx = (int(d) for d in self._rng.integers(0, _NOISE_PAD, 2))
            h, w = frame.shape
            cv2.add(frame, pos[dy : dy + h, dx : dx + w], dst=frame)
            cv2.subtract(frame, neg[dy : dy + h, dx : dx + w], dst=frame)
        return frame

    def encode(self, frame: U8) -> bytes:
        ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return bytes(buf)

    def render_jpeg(self, pose: tuple[float, float, float], velocity: tuple[float, float]) -> bytes:
        """``render`` then JPEG-encode at ``jpeg_quality``."""
        return self.encode(self.render(pose, velocity))
