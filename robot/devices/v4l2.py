"""The overhead camera: a USB (UVC) camera through OpenCV's V4L2 backend, or a network stream.

The device runtime (``robot.devices.runtime``) owns the capture thread: it
opens the camera (and reopens it after it vanishes, e.g. a USB cable pulled
and replugged); this driver asks for the configured format, size, rate,
exposure and focus, and then grabs continuously, so the kernel's queue (one
buffer: ``CAP_PROP_BUFFERSIZE=1``) never fills up and ``latest()`` always
answers with the newest frame, never a stale queued one, however slowly it is
called.

Frames are kept as the camera's own JPEG bytes when it delivers MJPEG
(OpenCV's raw mode: ``CAP_PROP_CONVERT_RGB=0`` on V4L2, ``CAP_PROP_FORMAT=-1``
on FFmpeg, both return the 1 x N buffer as it came); only a camera that
delivers decoded pixels (YUYV, H.264 streams) is encoded, at ``jpeg_quality``
and lazily, for the frames somebody asks for.

``device`` is a V4L2 node (``/dev/video0``, or a udev name such as
``/dev/odomlab-camera``) or a URL (``http://.../stream.mjpg``, ``rtsp://...``),
opened through OpenCV's FFmpeg backend: an IP camera, or the emulator
(``robot.devices.camera_emulator``) the tests use. The V4L2 controls are all
in ``_apply_v4l2_settings``; for URLs they are skipped, and said so.

The contract of ``latest()`` (the daemon records whatever it returns with a
new ``seq``): ``seq`` rises by one per captured frame, never repeats and
never goes back, across reconnects too; while the camera is lost (gone, or
no frame for ``stale_s``) ``latest()`` returns None, so no consumer can
take an old frame for a current one. ``health()`` says why.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import cv2
import numpy as np

from robot.devices.base import CheckHints, Frame
from robot.devices.runtime import DeviceRuntime

if TYPE_CHECKING:
    from robot.config import CameraConfig
    from robot.devices.backends import BuildContext

log = logging.getLogger(__name__)

# OpenCV's V4L2 backend waits this long (s, default 10) in select() for a frame before
# grab() fails; it reads the variable once per process. 2 s: a hung camera is reopened
# soon, while health already says "lost" after stale_s from the last frame's time.
os.environ.setdefault("OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT", "2")

_JPEG_FOURCCS = ("MJPG", "JPEG", "mjpg", "jpeg")
#: A kernel timestamp older than this at grab time is not believed (another clock, or garbage).
_KERNEL_TS_WINDOW_NS = 1_000_000_000
_RATE_WINDOW_S = 1.0
_ERROR_WINDOW_NS = 2_000_000_000


@dataclass
class _Captured:
    """A frame as the capture thread stores it (encoded lazily if it came decoded)."""

    seq: int
    t_ns: int
    rx_ns: int
    width: int
    height: int
    jpeg: bytes | None
    image: np.ndarray | None = None


@dataclass
class _Source:
    """An opened camera and what was negotiated with it."""

    cap: cv2.VideoCapture
    is_url: bool
    passthrough: bool  # retrieve() gives the camera's JPEG bytes
    kernel_ts: bool  # CAP_PROP_POS_MSEC is the V4L2 buffer timestamp (CLOCK_MONOTONIC)
    mode: str
    refused: list[str] = field(default_factory=list)


class CameraOpenError(Exception):
    pass


class V4l2Camera(DeviceRuntime[_Source]):
    """The ``Camera`` interface for a V4L2 camera or an MJPEG/RTSP network stream."""

    name = "camera"
    noun = "frames"
    hints = CheckHints("is the camera plugged in?", "video")
    error_noun = "bad frames"
    rate_unit = "fps"
    open_errors = (CameraOpenError, cv2.error)  # OpenCV asserts on some broken devices
    serve_errors = (cv2.error,)
    stat_keys = (
        "passthrough",  # frames kept as the camera's own JPEG
        "encoded",  # frames encoded here (the camera delivered pixels)
        "bad_frames",  # empty, truncated or not a JPEG: skipped
        "untimed",  # delivered from a buffer without a kernel timestamp: skipped
        "kernel_timestamps",
        "host_timestamps",
    )

    def __init__(
        self,
        device: str,
        *,
        width: int = 1920,
        height: int = 1080,
        fps: float = 30.0,
        fourcc: str = "MJPG",
        exposure_ms: float = 0.0,
        focus: int = -1,
        jpeg_quality: int = 90,
        latency_ms: float | None = None,
        stale_s: float | None = None,
        reconnect_s: float = 0.5,
        open_timeout_s: float = 2.0,
        read_timeout_s: float = 1.0,
        now_ns: Callable[[], int] = time.monotonic_ns,
        start: bool = True,
    ) -> None:
        super().__init__(
            device,
            now_ns=now_ns,
            reconnect_s=reconnect_s,
            stale_s=stale_s if stale_s is not None else max(1.0, 3 / fps),
            error_window_s=_ERROR_WINDOW_NS / 1e9,
            rate_window_s=_RATE_WINDOW_S,
            expected_hz=fps,
            # grab() returns within a frame period, or the read / select timeout
            join_s=read_timeout_s + 2.5,
        )
        self.device = device
        self.is_url = "://" in device
        if self.is_url:
            self.absent_phrase = "no stream at"
        self.gone_phrase = "disconnected"
        self.width = width
        self.height = height
        self.fps = fps
        self.fourcc = fourcc
        self.exposure_ms = exposure_ms
        self.focus = focus
        self.jpeg_quality = jpeg_quality
        self.period_ns = round(1e9 / fps)
        # Host-time fallback: a frame is complete about one period after its exposure
        # (readout and transfer at the frame rate), plus half the exposure if it is known.
        if latency_ms is None:
            latency_ms = 1e3 / fps + exposure_ms / 2
        self._latency_ns = round(latency_ms * 1e6)
        self._half_exposure_ns = round(exposure_ms * 1e6 / 2)
        self._open_timeout_s = open_timeout_s
        self._read_timeout_s = read_timeout_s
        self._encode_lock = threading.Lock()
        self._seq = 0
        self._newest: _Captured | None = None
        self._frame: Frame | None = None  # the newest frame handed out, for repeated calls
        self._last_t_ns = 0
        self._refused: list[str] = []
        self.mode = ""  # what was negotiated, e.g. "1920x1080 MJPG 30 fps, JPEG passthrough"
        if start:
            self.start()

    @classmethod
    def from_config(
        cls, cfg: CameraConfig, ctx: BuildContext | None = None, **kw: Any
    ) -> V4l2Camera:
        if ctx is not None:
            kw.setdefault("now_ns", ctx.clock.now_ns)
        return cls(
            cfg.device,
            width=cfg.width,
            height=cfg.height,
            fps=cfg.fps,
            fourcc=cfg.fourcc,
            exposure_ms=cfg.exposure_ms,
            focus=cfg.focus,
            jpeg_quality=cfg.jpeg_quality,
            **kw,
        )

    # -- the Camera interface -----------------------------------------------------------------

    def latest(self) -> Frame | None:
        """The newest frame, or None before the first and whenever the camera is lost."""
        now = self.now_ns()
        with self._lock:
            c = self._newest
            if c is None or not self._connected or now - c.rx_ns > self._stale_ns:
                return None
            if c.rx_ns < self._connected_ns:  # reconnected: that frame is from before the gap
                return None
            if self._frame is not None and self._frame.seq == c.seq:
                return self._frame
        jpeg = c.jpeg if c.jpeg is not None else self._encode(c)
        if jpeg is None:
            return None
        frame = Frame(t_ns=c.t_ns, seq=c.seq, width=c.width, height=c.height, jpeg=jpeg)
        with self._lock:
            if self._frame is None or self._frame.seq < frame.seq:
                self._frame = frame
        return frame

    def problems(self, now_ns: int) -> list[str]:
        with self._lock:
            refused = list(self._refused)
        return ["camera refused " + ", ".join(refused)] if refused else []

    # -- the runtime's hooks ------------------------------------------------------------------

    def describe(self, e: BaseException) -> str:
        return str(e) if isinstance(e, CameraOpenError) else _short(e)

    def on_connect(self, handle: _Source) -> None:
        with self._lock:
            self._refused = list(handle.refused)
            self.mode = handle.mode
        log.info("camera %s: %s", self.device, handle.mode)
        if handle.refused:
            log.warning("camera %s refused %s", self.device, ", ".join(handle.refused))

    def serve(self, handle: _Source) -> str:
        return self._capture(handle)

    def release(self, handle: _Source) -> None:
        with contextlib.suppress(Exception):
            handle.cap.release()

    def open(self) -> _Source:
        if self.is_url:
            _probe_tcp(self.device, self._open_timeout_s)
        caps: list[cv2.VideoCapture] = []  # released here if opening fails half-way
        try:
            return self._open_url(caps) if self.is_url else self._open_v4l2(caps)
        except BaseException:
            for cap in caps:
                with contextlib.suppress(Exception):
                    cap.release()
            raise

    def _open_url(self, caps: list[cv2.VideoCapture]) -> _Source:
        timeouts = [
            cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, round(self._open_timeout_s * 1000),
            cv2.CAP_PROP_READ_TIMEOUT_MSEC, round(self._read_timeout_s * 1000),
        ]  # fmt: skip
        # raw mode first: an MJPEG stream's packets are the camera's JPEG files
        cap = cv2.VideoCapture(self.device, cv2.CAP_FFMPEG, [cv2.CAP_PROP_FORMAT, -1, *timeouts])
        caps.append(cap)
        if not cap.isOpened():
            raise CameraOpenError("the server answers but OpenCV cannot open the stream")
        codec = _fourcc_str(cap.get(cv2.CAP_PROP_FOURCC))
        passthrough = codec in _JPEG_FOURCCS
        if not passthrough:  # H.264 and the like: decode here, encode to JPEG
            cap.release()
            cap = cv2.VideoCapture(self.device, cv2.CAP_FFMPEG, timeouts)
            caps.append(cap)
            if not cap.isOpened():
                raise CameraOpenError(f"OpenCV cannot decode the {codec!r} stream")
        refused = []
        if self.exposure_ms > 0 or self.focus >= 0:
            refused.append("exposure/focus (V4L2 controls: not applied to a network stream)")
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if w and h and (w, h) != (self.width, self.height):
            refused.append(f"{self.width}x{self.height} (the stream is {w}x{h})")
        how = "JPEG passthrough" if passthrough else f"{codec} decoded and re-encoded"
        # FFmpeg's reported rate for MJPEG over HTTP is a guess (25): only the achieved one counts
        mode = f"{w}x{h} {codec} stream, {how}, host timestamps (V4L2 controls skipped for URLs)"
        return _Source(cap, True, passthrough, False, mode, refused)

    def _open_v4l2(self, caps: list[cv2.VideoCapture]) -> _Source:
        path = self.device
        # say why before OpenCV tries: it only logs a warning and returns "not opened"
        denied = "permission denied (is the user in the video group?)"
        try:
            os.stat(path)
        except FileNotFoundError:
            raise CameraOpenError("no such device") from None
        except PermissionError:
            raise CameraOpenError(denied) from None
        except OSError as e:
            raise CameraOpenError(e.strerror or str(e)) from None
        if not os.access(path, os.R_OK | os.W_OK):
            raise CameraOpenError(denied)
        cap = cv2.VideoCapture(path, cv2.CAP_V4L2)
        caps.append(cap)
        if not cap.isOpened():
            raise CameraOpenError("cannot open it as a V4L2 capture device (busy? not a camera?)")
        refused, fmt = _apply_v4l2_settings(
            cap, self.fourcc, self.width, self.height, self.fps, self.exposure_ms, self.focus
        )
        passthrough = fmt in _JPEG_FOURCCS and cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = cap.get(cv2.CAP_PROP_FPS)
        how = "JPEG passthrough" if passthrough else "decoded and re-encoded"
        return _Source(cap, False, passthrough, True, f"{w}x{h} {fmt} {fps:g} fps, {how}", refused)

    def _capture(self, src: _Source) -> str:
        """Grab until the camera goes away; returns why it went."""
        cap = src.cap
        failures = 0
        while not self.stopping:
            t_call = self.now_ns()
            ok = cap.grab()
            rx = self.now_ns()
            if not ok:
                if src.is_url:  # FFmpeg's end of stream and read timeout are both sticky
                    if rx - t_call >= 0.9 * self._read_timeout_s * 1e9:
                        return f"no frame for {self._read_timeout_s:g} s (read timeout)"
                    return "the stream ended"
                if not os.path.exists(self.device):
                    return "the device node disappeared (unplugged?)"
                failures += 1
                self._error(rx)
                if failures >= 3:
                    return "grab failed 3 times in a row"
                continue
            failures = 0
            with self._lock:
                self.received(rx)
            t_ns = self._capture_time(cap, src, rx, rx - t_call)
            if t_ns is None:
                continue
            ok, mat = cap.retrieve()
            if not ok or mat is None or mat.size == 0:
                self._error(rx)
                continue
            self._store(src, mat, t_ns, rx)
        return "stopped"

    def _capture_time(
        self, cap: cv2.VideoCapture, src: _Source, rx: int, waited: int
    ) -> int | None:
        """Middle of the exposure on the monotonic clock, or None when it cannot be known."""
        if src.kernel_ts:
            # V4L2 buffer timestamp: uvcvideo stamps CLOCK_MONOTONIC when the frame's first
            # USB packet arrives (V4L2_BUF_FLAG_TSTAMP_SRC_SOF), i.e. just after the exposure
            ts = round(cap.get(cv2.CAP_PROP_POS_MSEC) * 1e6)
            if 0 <= rx - ts < _KERNEL_TS_WINDOW_NS:
                self.stats.extra["kernel_timestamps"] += 1
                return ts - self._half_exposure_ns
            src.kernel_ts = False  # another clock (some drivers use CLOCK_REALTIME): host time
            log.warning("camera %s: buffer timestamps are not monotonic: host time", self.device)
        if waited < self.period_ns // 4:
            # grab() did not wait: the frame had been sitting in a buffer (FFmpeg probing at
            # open, a burst from the network) and the host clock cannot tell when it was taken
            self.stats.extra["untimed"] += 1
            return None
        self.stats.extra["host_timestamps"] += 1
        return rx - self._latency_ns

    def _store(self, src: _Source, mat: np.ndarray, t_ns: int, rx: int) -> None:
        if src.passthrough:
            data = mat.tobytes()
            size = jpeg_size(data)
            if size is None or b"\xff\xd9" not in data[-4096:]:
                self._error(rx)  # not a JPEG, or truncated (a USB transfer error)
                return
            w, h = size
            c = _Captured(0, t_ns, rx, w, h, data)
            self.stats.extra["passthrough"] += 1
        else:
            h, w = mat.shape[:2]
            c = _Captured(0, t_ns, rx, w, h, None, mat)
        with self._lock:
            if t_ns <= self._last_t_ns:
                c.t_ns = self._last_t_ns + 1  # host-time jitter: keep capture times increasing
            self._last_t_ns = c.t_ns
            c.seq = self._seq
            self._seq += 1
            self._newest = c
            self.stats.samples += 1

    def _encode(self, c: _Captured) -> bytes | None:
        assert c.image is not None
        with self._encode_lock:
            ok, buf = cv2.imencode(".jpg", c.image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            self._error(self.now_ns())
            return None
        self.stats.extra["encoded"] += 1
        return buf.tobytes()

    def _error(self, t: int) -> None:
        with self._lock:
            self.flag_errors(t)
            self.stats.extra["bad_frames"] += 1


# -- V4L2 controls (not reachable from the emulator: no /dev/video* on CI) ---------------------


def _apply_v4l2_settings(
    cap: cv2.VideoCapture,
    fourcc: str,
    width: int,
    height: int,
    fps: float,
    exposure_ms: float,
    focus: int,
) -> tuple[list[str], str]:
    """Ask for format, size, rate, one buffer, exposure and focus; read each back.

    Returns (the settings the camera refused, as "asked (gave ...)", the pixel
    format it delivers). Order matters: the format decides which sizes and
    rates exist, and every format or size change restarts the stream.
    """
    refused = []
    cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*fourcc))
    got = _fourcc_str(cap.get(cv2.CAP_PROP_FOURCC))
    if got != fourcc:
        refused.append(f"{fourcc} (gave {got})")
    cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)  # OpenCV applies the size on the second call
    cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
    w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    if (w, h) != (width, height):
        refused.append(f"{width}x{height} (gave {w}x{h})")
    cap.set(cv2.CAP_PROP_FPS, fps)
    got_fps = cap.get(cv2.CAP_PROP_FPS)
    if abs(got_fps - fps) > 0.5:
        refused.append(f"{fps:g} fps (gave {got_fps:g})")
    # one kernel buffer: a frame can wait in the queue for at most one period
    cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
    # OpenCV passes these straight to the V4L2 controls (unless the process sets
    # OPENCV_VIDEOIO_V4L_RANGE_NORMALIZED): auto_exposure is the V4L2 menu
    # 0 auto, 1 manual, 2 shutter priority, 3 aperture priority (UVC "auto");
    # exposure_time_absolute is in 100 us units.
    if exposure_ms > 0:
        units = max(1, round(exposure_ms * 10))
        cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)
        cap.set(cv2.CAP_PROP_EXPOSURE, units)
        mode, got_units = cap.get(cv2.CAP_PROP_AUTO_EXPOSURE), cap.get(cv2.CAP_PROP_EXPOSURE)
        if mode != 1:
            refused.append(f"manual exposure (auto_exposure is {mode:g})")
        elif abs(got_units - units) > 1:
            refused.append(f"exposure {exposure_ms:g} ms (gave {got_units / 10:g} ms)")
    elif not cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 3):
        cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 0)  # a camera with full auto but no aperture priority
    if focus >= 0:
        cap.set(cv2.CAP_PROP_AUTOFOCUS, 0)  # may fail: a camera with manual focus only
        if not cap.set(cv2.CAP_PROP_FOCUS, focus):
            refused.append(f"focus {focus} (no focus control)")
        elif (got_focus := cap.get(cv2.CAP_PROP_FOCUS)) != focus:
            refused.append(f"focus {focus} (gave {got_focus:g})")
    else:
        cap.set(cv2.CAP_PROP_AUTOFOCUS, 1)  # fails on fixed-focus cameras: nothing to do
    return refused, _fourcc_str(cap.get(cv2.CAP_PROP_FOURCC))


# -- helpers ----------------------------------------------------------------------------------

_SOF_MARKERS = frozenset(
    {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
)


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header, or None if it is not a JPEG."""
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
            continue
        if marker == 0xDA:  # start of scan before any frame header
            return None
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if marker in _SOF_MARKERS and i + 9 <= n:
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            return (width, height) if width and height else None
        i += 2 + length
    return None


def _fourcc_str(value: float) -> str:
    code = int(value) & 0xFFFFFFFF
    return "".join(chr((code >> (8 * k)) & 0xFF) for k in range(4)).strip("\x00") or "?"


def _probe_tcp(url: str, timeout_s: float) -> None:
    """Say why a network camera cannot be reached, before OpenCV tries (and logs) it."""
    parts = urlsplit(url)
    default = {"http": 80, "https": 443, "rtsp": 554}.get(parts.scheme)
    try:
        port = parts.port  # raises on a port that is not a number in 0-65535
    except ValueError as e:
        raise CameraOpenError(f"bad camera URL {url!r}: {e}") from None
    if parts.hostname is None or (port is None and default is None):
        return  # a scheme FFmpeg knows and we do not: let it try
    try:
        with socket.create_connection((parts.hostname, port or default), timeout_s):
            pass
    except ConnectionRefusedError:
        raise CameraOpenError("connection refused") from None
    except OSError as e:
        raise CameraOpenError(f"cannot connect: {e.strerror or e}") from None


def _short(e: BaseException) -> str:
    return (str(e) or type(e).__name__).strip().splitlines()[-1][:120]
