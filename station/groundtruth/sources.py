"""Where frames come from: a recorded session, a video file, or a folder of images.

Each source gives frame times (ns) and random access to frame i as a grey
image, so the pipeline can sample frames for calibration and hand contiguous
blocks of frames to worker processes (which open the source themselves: no
frame data travels between processes).
"""

from __future__ import annotations

import csv
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import numpy.typing as npt

from shared.session import SessionReader, open_session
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

    def frame_name(self, i: int) -> str:
        """How to name frame i to the user (a file name, a record)."""
        ...

    def spec(self) -> SourceSpec:
        """How to reopen this source in a worker process."""
        ...


def _decode(data: bytes) -> U8 | None:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    return None if img is None else np.asarray(img, dtype=np.uint8)


class SessionFrames:
    """The camera frames of a session, by record; records without a frame are skipped.

    Frame i is read through the session's reader at its place in the log, its
    record's ``camera`` field alone decoded.
    """

    def __init__(self, folder: Path | SessionReader) -> None:
        reader = folder if isinstance(folder, SessionReader) else open_session(folder)
        self.reader = reader
        self.folder = reader.folder
        self.name = str(folder if isinstance(folder, Path) else reader.folder)
        self.manifest = reader.manifest
        index = reader.index()
        self._records = [k for k, e in enumerate(index) if e.camera]
        self.record_seq = np.asarray([index[k].seq for k in self._records], dtype=np.int64)
        self.times_ns = np.asarray([index[k].t_ns for k in self._records], dtype=np.int64)

    def survey(self) -> Survey:
        if not self.manifest.survey:
            raise SourceError(f"{self.folder}: the manifest holds no arena survey; pass --survey")
        return parse_survey(self.manifest.survey, f"{self.folder}/manifest.json: survey")

    def jpeg(self, i: int) -> bytes:
        camera = self.reader.record(self._records[i], fields=("camera",)).camera
        assert camera is not None  # the index says this record has a frame
        return camera.data

    def gray(self, i: int) -> U8 | None:
        return _decode(self.jpeg(i))

    def frame_name(self, i: int) -> str:
        return f"record {int(self.record_seq[i])}"

    def spec(self) -> SourceSpec:
        return SourceSpec("session", str(self.folder), "", 0.0)


#: Frame periods a camera can have: 1 ms (1000 fps) to 10 s (a time-lapse).
PLAUSIBLE_PERIOD_S = (1e-3, 10.0)
#: Timestamp columns and their units (s per unit); ``t`` is seconds.
TIME_COLUMNS = {"t_ns": 1e-9, "t_us": 1e-6, "t_ms": 1e-3, "t_s": 1.0, "t": 1.0}


def _rows_list(lines: list[int], limit: int = 5) -> str:
    shown = ", ".join(str(k) for k in lines[:limit])
    return shown + (f" and {len(lines) - limit} more" if len(lines) > limit else "")


def read_timestamps(path: Path) -> npt.NDArray[np.int64]:
    """One time per frame from a CSV (see docs/groundtruth.md), checked for units and order.

    The header names the column and so its unit: ``t_ns``, ``t_us``, ``t_ms``,
    ``t_s`` or ``t`` (seconds). A column whose spacing is not a plausible frame
    period in its unit, or times that do not strictly increase, are errors: both
    would otherwise give a track that looks fine and is wrong.
    """
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            cols = list(reader.fieldnames or [])
            col = next((c for c in TIME_COLUMNS if c in cols), None)
            if col is None:
                raise SourceError(
                    f"{path}: needs a column {', '.join(TIME_COLUMNS)} (found {', '.join(cols)})"
                )
            values: list[float] = []
            exact: list[int] = []  # t_ns as written: a float64 cannot hold 19 digits
            lines: list[int] = []
            for r in reader:
                try:
                    values.append(float(r[col]))
                    text = r[col].strip()
                    exact.append(int(text) if text.lstrip("-").isdigit() else round(values[-1]))
                except (TypeError, ValueError, OverflowError):
                    raise SourceError(
                        f"{path}: line {reader.line_num}: {col}: not a number: {r[col]!r}"
                    ) from None
                lines.append(reader.line_num)
    except FileNotFoundError:
        raise SourceError(f"{path}: no such timestamps file") from None
    except UnicodeDecodeError:
        raise SourceError(f"{path}: not a text (CSV) file") from None
    if not values:
        raise SourceError(f"{path}: no timestamps")
    v = np.asarray(values, dtype=np.float64)
    if not np.isfinite(v).all():
        bad = [lines[i] for i in np.flatnonzero(~np.isfinite(v))]
        raise SourceError(f"{path}: {col}: not a finite number on line(s) {_rows_list(bad)}")
    if col == "t_ns" and (frac := np.flatnonzero(v != np.round(v))).size:
        raise SourceError(
            f"{path}: line {lines[frac[0]]}: t_ns {values[frac[0]]!r} is not whole nanoseconds: "
            "if the times are seconds, name the column t_s"
        )
    back = np.flatnonzero(np.diff(v) <= 0) + 1
    if back.size:
        i = int(back[0])
        step = (v[i] - v[i - 1]) * TIME_COLUMNS[col]
        raise SourceError(
            f"{path}: times must strictly increase, but do not on line(s) "
            f"{_rows_list([lines[k] for k in back])} (line {lines[i]} is {step:+.6g} s after "
            f"line {lines[i - 1]}): sort the rows or fix the clock step"
        )
    if len(v) >= 2:
        spacing = float(np.median(np.diff(v)))
        lo, hi = PLAUSIBLE_PERIOD_S
        period = spacing * TIME_COLUMNS[col]
        if not lo <= period <= hi:
            fits = [c for c, s in TIME_COLUMNS.items() if c != "t" and lo <= spacing * s <= hi]
            hint = f"they look like {' or '.join(fits)}: rename the column" if fits else ""
            raise SourceError(
                f"{path}: {col}: frames {spacing:g} {col} apart (median) is a frame period of "
                f"{period:.3g} s, outside {lo:g}..{hi:g} s; {hint}".rstrip("; ")
            )
    if col == "t_ns":
        return np.asarray(exact, dtype=np.int64)
    return np.round(v * (TIME_COLUMNS[col] * 1e9)).astype(np.int64)


def _times(n: int, fps: float, timestamps: Path | None, where: str) -> npt.NDArray[np.int64]:
    if timestamps is None:
        if fps <= 0:
            raise SourceError(f"{where}: no frame rate known; pass --timestamps or --fps")
        return np.round(np.arange(n) * 1e9 / fps).astype(np.int64)
    t = read_timestamps(timestamps)
    if len(t) != n:
        raise SourceError(f"{timestamps}: {len(t)} timestamps for {n} frames in {where}")
    return t


def natural_key(name: str) -> list[int | str]:
    """Sort key that puts ``frame2`` before ``frame10`` (numbers compared as numbers)."""
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", name)]


def _frame_number_gaps(files: list[Path]) -> list[tuple[Path, Path, int]]:
    """(before, after, frames missing) where the numbers in the file names skip.

    Only when every name has a number and they increase: the step between
    consecutive names is then the smallest one (1 for ``f0, f1, ...``).
    """
    nums = []
    for p in files:
        m = re.findall(r"\d+", p.stem)
        if not m:
            return []
        nums.append(int(m[-1]))
    d = np.diff(nums)
    if len(d) == 0 or (d <= 0).any():
        return []
    step = int(np.gcd.reduce(d))
    return [(files[i], files[i + 1], int(d[i] // step) - 1) for i in np.flatnonzero(d > step)]


class ImageFolderFrames:
    def __init__(self, folder: Path, timestamps: Path | None, fps: float) -> None:
        self.name = str(folder)
        self.files = sorted(
            (p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
            key=lambda p: natural_key(p.name),
        )
        if not self.files:
            raise SourceError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
        if timestamps is None and (gaps := _frame_number_gaps(self.files)):
            missing = sum(g[2] for g in gaps)
            a, b, _k = gaps[0]
            raise SourceError(
                f"{folder}: the frame numbers in the file names skip ({missing} frames missing, "
                f"first between {a.name} and {b.name}), so --fps would give every later frame "
                "the wrong time: pass --timestamps with each frame's time"
            )
        self.times_ns = _times(len(self.files), fps, timestamps, str(folder))
        self._spec = SourceSpec("images", str(folder), str(timestamps or ""), fps)

    def frame_name(self, i: int) -> str:
        return self.files[i].name

    def gray(self, i: int) -> U8 | None:
        return _decode(self.files[i].read_bytes())

    def spec(self) -> SourceSpec:
        return self._spec


class VideoFrames:
    """A video file, read sequentially (videos do not seek exactly): one pass per use."""

    def __init__(self, path: Path, timestamps: Path | None, fps: float = 0.0) -> None:
        self.name = str(path)
        self.path = Path(path)
        self.warnings: list[str] = []
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise SourceError(f"{path}: cannot open the video")
        container_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        stated = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        n = 0
        while cap.grab():
            n += 1
        cap.release()
        if n == 0:
            raise SourceError(f"{path}: no frames could be decoded")
        if fps > 0 and container_fps > 0 and abs(fps / container_fps - 1) > 0.01:
            raise SourceError(
                f"{path}: --fps {fps:g} but the video says {container_fps:g} fps "
                f"({n} frames, {n / container_fps:.1f} s): drop --fps, or pass --timestamps"
            )
        if stated > 0 and abs(stated - n) > max(1, n // 100):
            self.warnings.append(
                f"{path}: the container says {stated} frames but {n} could be decoded: frames "
                "after a damaged one are timed too early; pass --timestamps if you have them"
            )
        self.times_ns = _times(n, fps or container_fps, timestamps, str(path))
        if timestamps is not None and container_fps > 0 and n > 1:
            span = (self.times_ns[-1] - self.times_ns[0]) / 1e9
            expected = (n - 1) / container_fps
            if abs(span / expected - 1) > 0.05:
                self.warnings.append(
                    f"{timestamps}: the times span {span:.2f} s but the video's {n} frames at "
                    f"{container_fps:g} fps last {expected:.2f} s: check that the timestamps "
                    "belong to this video and are in the column's unit"
                )

    def frame_name(self, i: int) -> str:
        return f"frame {i} of {self.path.name}"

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
