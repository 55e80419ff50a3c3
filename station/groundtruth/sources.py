"""Where frames come from: a recorded session, a video file, or a folder of images.

Each source gives frame times (ns) and random access to frame i as a grey
image, so the pipeline can sample frames for calibration and hand contiguous
blocks of frames to worker processes (which open the source themselves: no
frame data travels between processes).
"""

from __future__ import annotations

import csv
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import numpy.typing as npt

from shared import recordlog
from shared.records import decode_record
from shared.session import SessionReader
from shared.survey import Survey, parse_survey

U8 = npt.NDArray[np.uint8]
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


class SourceError(ValueError):
    pass


@dataclass(frozen=True)
class SourceSpec:
    kind: str
    path: str
    timestamps: str
    fps: float


class RandomAccessFrames(Protocol):
    """A source whose frame i can be read directly (sessions, image folders)."""

    name: str
    times_ns: npt.NDArray[np.int64]

    def gray(self, i: int) -> U8 | None: ...

    def spec(self) -> SourceSpec:
        """How to reopen this source in a worker process."""
        ...


def _decode(data: bytes) -> U8 | None:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    return None if img is None else np.asarray(img, dtype=np.uint8)


class SessionFrames:
    """The camera frames of a session, by record; records without a frame are skipped."""

    def __init__(self, folder: Path) -> None:
        reader = SessionReader(folder)
        self.folder = reader.folder
        self.name = str(folder)
        self.manifest = reader.manifest
        self._log = reader.log_path
        with_frames = [e for e in reader.index() if e.camera]
        self.refs = [e.ref for e in with_frames]
        self.record_seq = np.asarray([e.seq for e in with_frames], dtype=np.int64)
        self.times_ns = np.asarray([e.t_ns for e in with_frames], dtype=np.int64)
        self._f = open(self._log, "rb")  # noqa: SIM115 (lives as long as the source)

    def survey(self) -> Survey:
        if not self.manifest.survey:
            raise SourceError(f"{self.folder}: the manifest holds no arena survey; pass --survey")
        return parse_survey(self.manifest.survey, f"{self.folder}/manifest.json: survey")

    def jpeg(self, i: int) -> bytes:
        r = decode_record(recordlog.read_body(self._f.fileno(), self.refs[i]))
        assert r.camera is not None
        return r.camera.data

    def gray(self, i: int) -> U8 | None:
        return _decode(self.jpeg(i))

    def spec(self) -> SourceSpec:
        return SourceSpec("session", str(self.folder), "", 0.0)


def read_timestamps(path: Path) -> npt.NDArray[np.int64]:
    """One time per frame: a CSV with a header naming the column t_ns, t_s or t (seconds)."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except FileNotFoundError:
        raise SourceError(f"{path}: no such timestamps file") from None
    if not rows:
        raise SourceError(f"{path}: no timestamps")
    cols = rows[0].keys()
    for col, scale in (("t_ns", 1.0), ("t_s", 1e9), ("t", 1e9)):
        if col in cols:
            try:
                return np.asarray([round(float(r[col]) * scale) for r in rows], dtype=np.int64)
            except (TypeError, ValueError) as e:
                raise SourceError(f"{path}: column {col}: not a number ({e})") from None
    raise SourceError(f"{path}: needs a column t_ns, t_s or t (found {', '.join(cols)})")


def _times(n: int, fps: float, timestamps: Path | None, where: str) -> npt.NDArray[np.int64]:
    if timestamps is None:
        if fps <= 0:
            raise SourceError(f"{where}: no frame rate known; pass --timestamps or --fps")
        return np.round(np.arange(n) * 1e9 / fps).astype(np.int64)
    t = read_timestamps(timestamps)
    if len(t) != n:
        raise SourceError(f"{timestamps}: {len(t)} timestamps for {n} frames in {where}")
    return t


class ImageFolderFrames:
    def __init__(self, folder: Path, timestamps: Path | None, fps: float) -> None:
        self.name = str(folder)
        self.files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise SourceError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
        self.times_ns = _times(len(self.files), fps, timestamps, str(folder))
        self._spec = SourceSpec("images", str(folder), str(timestamps or ""), fps)

    def gray(self, i: int) -> U8 | None:
        return _decode(self.files[i].read_bytes())

    def spec(self) -> SourceSpec:
        return self._spec


class VideoFrames:
    """A video file, read sequentially (videos do not seek exactly): one pass per use."""

    def __init__(self, path: Path, timestamps: Path | None) -> None:
        self.name = str(path)
        self.path = Path(path)
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise SourceError(f"{path}: cannot open the video")
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        n = 0
        while cap.grab():
            n += 1
        cap.release()
        if n == 0:
            raise SourceError(f"{path}: no frames could be decoded")
        self.times_ns = _times(n, fps, timestamps, str(path))

    def frames(self, wanted: set[int] | None = None) -> Iterator[tuple[int, U8]]:
        """(index, grey frame) in order, only the wanted indices if given."""
        cap = cv2.VideoCapture(str(self.path))
        i = 0
        try:
            while True:
                if wanted is not None and i not in wanted:
                    if not cap.grab():
                        return
                else:
                    ok, img = cap.read()
                    if not ok:
                        return
                    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
                    yield i, np.asarray(gray, dtype=np.uint8)
                i += 1
        finally:
            cap.release()


def open_source(spec: SourceSpec) -> SessionFrames | ImageFolderFrames:
    """Reopen a random-access source (in a worker process)."""
    if spec.kind == "session":
        return SessionFrames(Path(spec.path))
    if spec.kind == "images":
        return ImageFolderFrames(
            Path(spec.path), Path(spec.timestamps) if spec.timestamps else None, spec.fps
        )
    raise SourceError(f"a {spec.kind} source cannot be reopened")
