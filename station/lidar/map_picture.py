"""An occupancy grid as a PNG, drawn with numpy, OpenCV and Pillow (no matplotlib).

A map figure is an image with a frame, ticks, a path and a legend: drawing
it through matplotlib (imshow, tight_layout, savefig) took 0.65 s a map, and
``station process`` draws about 23 maps a session (one per pose source, one
per SLAM run). Here the grid is scaled into the frame directly (nearest
cells when enlarged, the darkest of a block when shrunk, so a thin wall stays
visible), the lines are OpenCV's anti-aliased ones and the text is Pillow's:
about 20 ms of CPU a map against 280 ms (a simulated session's 81 x 105
cells). The picture is the same at every run (no font cache, no backend
state), so serial and parallel runs give the same bytes.

Layout at ``dpi`` 100: 800 px wide (matplotlib's 8 inches), the map's aspect
kept, room for a two-line title above whatever the title is (so every map of
one extent has the same size), ticks in metres at 1, 2 or 5 times a power of
ten.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
from PIL import Image, ImageDraw, ImageFont

from station.lidar.scans import FloatArray

RGB = tuple[int, int, int]
#: matplotlib's tab:red, tab:green, tab:blue (the figures elsewhere in the report)
RED: RGB = (214, 39, 40)
GREEN: RGB = (44, 160, 44)
BLUE: RGB = (31, 119, 180)
UNKNOWN_GREY = 128  # p = 0.5 drawn as 1 - p
WIDTH_IN = 8.0
MAX_ASPECT = 3.0  # a map taller than this many widths is drawn narrower instead


def _font(size: float) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=max(6.0, size))


def nice_step(span: float, target: int = 7) -> float:
    """A tick step of 1, 2 or 5 times a power of ten giving about ``target`` ticks."""
    raw = span / max(target, 1)
    if not raw > 0:
        return 1.0
    p = 10.0 ** math.floor(math.log10(raw))
    return next((m * p for m in (1.0, 2.0, 5.0) if m * p >= raw), 10.0 * p)


def _ticks(lo: float, hi: float, step: float) -> list[float]:
    first = math.ceil(lo / step - 1e-9)
    return [k * step for k in range(first, math.floor(hi / step + 1e-9) + 1)]


def _label(v: float, step: float) -> str:
    digits = max(0, -math.floor(math.log10(step) + 1e-9)) if step < 1 else 0
    return f"{v:.{digits}f}" if abs(v) > step / 1e6 else "0"


def _darkest(picture: npt.NDArray[np.uint8], scale: float) -> npt.NDArray[np.uint8]:
    """Shrunk by whole blocks keeping each block's darkest cell: a wall one cell thick in a
    big map stays a black line (an average would fade it to the free space's grey)."""
    f = math.ceil(1.0 / scale - 1e-9) if scale < 1 else 1
    if f <= 1:
        return np.ascontiguousarray(picture)
    h, w = picture.shape
    hh, ww = -(-h // f) * f, -(-w // f) * f
    padded = np.pad(picture, ((0, hh - h), (0, ww - w)), mode="edge")
    return np.ascontiguousarray(padded.reshape(hh // f, f, ww // f, f).min(axis=(1, 3)))


def render_map(
    picture: npt.NDArray[np.uint8],
    extent: tuple[float, float, float, float],
    path: Path,
    trajectory_xy: FloatArray | None,
    *,
    title: str | None,
    dpi: int,
    links: Sequence[tuple[npt.ArrayLike, npt.ArrayLike]] = (),
) -> Path:
    """Write the figure of ``picture`` (grey levels, row 0 the lowest y) covering ``extent``.

    ``trajectory_xy`` is drawn in red (broken where it holds NaN), its first
    point a green dot; ``links`` (pairs of points) are loop closures in blue.
    """
    s = dpi / 100.0
    h_cells, w_cells = picture.shape
    left, right, top, bottom = round(62 * s), round(16 * s), round(46 * s), round(44 * s)
    width = round(WIDTH_IN * dpi)
    plot_w = width - left - right
    scale = min(plot_w / w_cells, MAX_ASPECT * plot_w / h_cells)  # pixels per cell
    pw, ph = max(1, round(w_cells * scale)), max(1, round(h_cells * scale))
    x0 = left + (plot_w - pw) // 2
    canvas = np.full((top + ph + bottom, width, 3), 255, dtype=np.uint8)
    img = cv2.resize(_darkest(picture[::-1], scale), (pw, ph), interpolation=cv2.INTER_NEAREST)
    canvas[top : top + ph, x0 : x0 + pw] = img[:, :, None]

    xmin, ymin, xmax, ymax = extent
    sx, sy = pw / (xmax - xmin), ph / (ymax - ymin)

    def to_px(xy: FloatArray) -> npt.NDArray[np.int32]:
        # OpenCV's sub-pixel lines: 4 fractional bits (shift=4)
        u = (x0 + (xy[:, 0] - xmin) * sx) * 16
        v = (top + ph - (xy[:, 1] - ymin) * sy) * 16
        return np.column_stack((u, v)).round().astype(np.int32)

    thick = max(1, round(s))
    for a, b in links:
        ends = to_px(np.array([np.asarray(a, float)[:2], np.asarray(b, float)[:2]]))
        cv2.line(canvas, tuple(ends[0]), tuple(ends[1]), BLUE, thick, cv2.LINE_AA, shift=4)
    has_path = trajectory_xy is not None and len(trajectory_xy) > 0
    if has_path:
        assert trajectory_xy is not None
        ok = np.asarray(np.isfinite(trajectory_xy).all(axis=1), dtype=bool)
        # one polyline per unbroken stretch (NaN: the path left the map)
        cuts = np.flatnonzero(np.diff(ok.astype(np.int8)))
        for part in np.split(np.arange(len(ok)), cuts + 1):
            if len(part) > 1 and ok[part[0]]:
                pts = to_px(trajectory_xy[part])
                cv2.polylines(canvas, [pts], False, RED, thick, cv2.LINE_AA, shift=4)
        if ok[0]:
            u, v = to_px(trajectory_xy[:1])[0]
            cv2.circle(canvas, (int(u), int(v)), round(4 * s) * 16, GREEN, -1, cv2.LINE_AA, 4)

    pil = Image.fromarray(canvas)
    draw = ImageDraw.Draw(pil)
    small, mid, big = _font(10 * s), _font(12 * s), _font(14 * s)
    draw.rectangle((x0 - 1, top - 1, x0 + pw, top + ph), outline=(0, 0, 0), width=1)
    tick = round(4 * s)
    step = nice_step(max(xmax - xmin, ymax - ymin))
    for x in _ticks(xmin, xmax, step):
        u = x0 + (x - xmin) * sx
        draw.line((u, top + ph, u, top + ph + tick), fill=(0, 0, 0))
        draw.text((u, top + ph + tick + 2), _label(x, step), fill=(0, 0, 0), font=small,
                  anchor="mt")  # fmt: skip
    for y in _ticks(ymin, ymax, step):
        v = top + ph - (y - ymin) * sy
        draw.line((x0 - tick, v, x0 - 1, v), fill=(0, 0, 0))
        draw.text((x0 - tick - 3, v), _label(y, step), fill=(0, 0, 0), font=small, anchor="rm")
    draw.text((x0 + pw / 2, top + ph + bottom - 4), "x [m]", fill=(0, 0, 0), font=mid, anchor="md")
    ylabel = Image.new("RGB", (round(60 * s), round(16 * s)), (255, 255, 255))
    ImageDraw.Draw(ylabel).text((ylabel.width / 2, ylabel.height / 2), "y [m]", fill=(0, 0, 0),
                                font=mid, anchor="mm")  # fmt: skip
    rotated = ylabel.rotate(90, expand=True)
    pil.paste(rotated, (round(2 * s), top + ph // 2 - rotated.height // 2))
    if title:
        draw.multiline_text((width / 2, top / 2), title, fill=(0, 0, 0), font=big, anchor="mm",
                            align="center", spacing=round(3 * s))  # fmt: skip
    _legend(draw, x0 + pw, top, s, small, has_path, bool(links))
    path = Path(path)
    pil.save(path, format="PNG", compress_level=3)
    return path


def _legend(
    draw: ImageDraw.ImageDraw,
    right: int,
    top: int,
    s: float,
    font: ImageFont.FreeTypeFont | ImageFont.ImageFont,
    path: bool,
    links: bool,
) -> None:
    """The legend in the frame's upper right corner: what the greys and lines mean."""
    items: list[tuple[str, str, RGB]] = [
        ("patch", "occupied", (0, 0, 0)),
        ("patch", "free", (255, 255, 255)),
        ("patch", "unknown", (UNKNOWN_GREY,) * 3),
    ]
    if path:
        items += [("line", "path", RED), ("dot", "start", GREEN)]
    if links:
        items.append(("line", "loop closure", BLUE))
    row, sw, pad = round(14 * s), round(18 * s), round(5 * s)
    text_w = max(draw.textlength(t, font=font) for _, t, _ in items)
    w = pad * 3 + sw + round(text_w)
    h = pad * 2 + row * len(items)
    bx, by = right - w - pad, top + pad
    draw.rectangle((bx, by, bx + w, by + h), fill=(255, 255, 255), outline=(190, 190, 190))
    for k, (kind, text, colour) in enumerate(items):
        cy = by + pad + row * k + row / 2
        sx = bx + pad
        if kind == "patch":
            draw.rectangle((sx, cy - 4 * s, sx + sw, cy + 4 * s), fill=colour, outline=(128,) * 3)
        elif kind == "line":
            draw.line((sx, cy, sx + sw, cy), fill=colour, width=max(1, round(1.5 * s)))
        else:
            r = 3 * s
            draw.ellipse((sx + sw / 2 - r, cy - r, sx + sw / 2 + r, cy + r), fill=colour)
        draw.text((sx + sw + pad, cy), text, fill=(0, 0, 0), font=font, anchor="lm")
