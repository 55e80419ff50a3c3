"""A downscaled camera preview for operators, kept off the sampler's path.

A console or a Foxglove bridge wants to show what the camera sees, a few
times a second and small. Making that picture must never make a tick late,
so it runs on its own thread (never the sampler's camera thread), and its
cost is bounded whatever the stations ask: at most one new picture per
``min_period_s`` (5 per second by default); a request inside that period gets
the picture already made. Decoding uses libjpeg's DCT scaling
(``IMREAD_REDUCED_COLOR_N``), a fraction of a full decode's cost.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from robot.devices.base import Frame

#: At most this many new preview pictures a second, however many stations ask.
MAX_PREVIEW_HZ = 5.0
PREVIEW_JPEG_QUALITY = 70

_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4}
_REDUCED[8] = cv2.IMREAD_REDUCED_COLOR_8


@dataclass(frozen=True)
class Preview:
    t_ns: int  # the frame's capture time
    seq: int  # the frame's sequence number
    width: int
    height: int
    jpeg: bytes


def _decode_scale(width: int, max_width: int) -> int:
    """The largest libjpeg reduction (1, 2, 4, 8) that still leaves >= max_width pixels."""
    scale = 1
    for s in (2, 4, 8):
        if width // s >= max_width:
            scale = s
    return scale


def make_preview(frame: Frame, max_width: int) -> Preview | None:
    """The frame as a JPEG at most ``max_width`` wide; None if its JPEG cannot be decoded."""
    buf = np.frombuffer(frame.jpeg, dtype=np.uint8)
    img = cv2.imdecode(buf, _REDUCED[_decode_scale(frame.width, max_width)])
    if img is None:
        return None
    h, w = img.shape[:2]
    if w > max_width:
        img = cv2.resize(img, (max_width, round(h * max_width / w)), interpolation=cv2.INTER_AREA)
    ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, PREVIEW_JPEG_QUALITY])
    if not ok:
        return None
    return Preview(
        t_ns=frame.t_ns, seq=frame.seq, width=img.shape[1], height=img.shape[0], jpeg=jpeg.tobytes()
    )


class PreviewSource:
    """Rate-limited previews of a camera's newest frame; call ``get`` from one worker thread."""

    def __init__(
        self,
        latest: Callable[[], Frame | None],
        now_ns: Callable[[], int],
        max_hz: float = MAX_PREVIEW_HZ,
    ) -> None:
        self._latest = latest
        self._now_ns = now_ns
        self._min_period_ns = round(1e9 / max_hz)
        self._lock = threading.Lock()
        self._last: Preview | None = None
        self._last_made_ns = 0
        self.made = 0  # pictures made (what the rate limit bounds)

    def get(self, max_width: int) -> Preview | None:
        """The newest preview, made from a new frame only when the last is older than the rate
        allows; inside that period a narrower request shrinks the last picture instead."""
        with self._lock:
            now = self._now_ns()
            last = self._last
            if last is not None and now - self._last_made_ns < self._min_period_ns:
                if last.width <= max_width:
                    return last
                as_frame = Frame(last.t_ns, last.seq, last.width, last.height, last.jpeg)
                return make_preview(as_frame, max_width)
            frame = self._latest()
            if frame is None:
                return None
            self._last_made_ns = now
            self._last = make_preview(frame, max_width)
            self.made += 1
            return self._last
