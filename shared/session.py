"""Sessions: a folder with a JSON manifest and an append-only record log.

Layout of a session folder::

    <id>/manifest.json    what the session is (see ``Manifest``), replaced atomically
    <id>/records.log      framed records (``shared.recordlog``, ``shared.records``)
    <id>/sim_truth.csv    only for simulated sessions: the simulator's true pose at
                          every record. Simulation truth, never sensor data.
    <id>/.records.idx     the log's index, made by the first reader (shared.index_cache)
"""

from __future__ import annotations

import re
import threading
from collections import Counter, OrderedDict
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import numpy.typing as npt

from shared import index_cache, recordlog
from shared.atomic import write_atomic
from shared.log_index import Entry, LogDamage, build_index, read_bodies
from shared.records import ENCODER_CHANNELS, FIELDS, Record, partial_decoder

MANIFEST = "manifest.json"
RECORDS = "records.log"
SIM_TRUTH = "sim_truth.csv"
SIM_TRUTH_HEADER = (
    "# SIMULATION TRUTH: the simulator's true pose, not sensor data\nseq,t_ns,x,y,theta,v,w\n"
)

FloatArray = npt.NDArray[np.float64]
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,79}$")


class SessionIdError(ValueError):
    pass


class NotASessionError(ValueError):
    """The path given as a session is not a session folder (a file, say)."""


#: Called once per session folder whose log is damaged (``station`` prints one line);
#: set with ``report_damage_with``.
DamageReporter = Callable[[Path, LogDamage], None]
_damage_reporter: DamageReporter | None = None
_reported: set[Path] = set()


def report_damage_with(reporter: DamageReporter | None) -> None:
    global _damage_reporter
    _damage_reporter = reporter
    _reported.clear()


def session_dir(folder: Path) -> Path:
    """``folder`` if it is a folder; a one-line ``NotASessionError`` if not."""
    folder = Path(folder)
    if folder.is_dir():
        return folder
    what = "no such folder" if not folder.exists() else "a file, not a session folder"
    raise NotASessionError(f"{folder}: {what}")


def validate_session_id(session_id: str) -> str:
    """Session ids come from the network too: nothing that could leave the folder."""
    if not isinstance(session_id, str) or not _ID_RE.match(session_id) or ".." in session_id:
        raise SessionIdError(f"invalid session id {session_id!r}")
    return session_id


class Counts(msgspec.Struct):
    records: int = 0
    late_ticks: int = 0
    bytes: int = 0
    frames: int = 0
    lidar_scans: int = 0


class Recovery(msgspec.Struct):
    """Written when a session interrupted by a crash or power cut was recovered."""

    recovered_at_wall: str
    records_kept: int
    bytes_cut: int
    durable_records_before: int  # what the manifest last promised was on disk
    cut_copy: str | None = None  # the file beside the log that holds the bytes cut
    damaged_bytes: int = 0  # bytes before the tail that are no record (left in place)
    duplicates: int = 0  # duplicated frames (left in place; readers drop them)


class Manifest(msgspec.Struct):
    id: str
    label: str
    state: str  # "recording" | "closed" | "recovered"
    software_version: str
    wall_clock_start: str  # ISO 8601, from the wall clock once at start (may be wrong on a Pi)
    start_ns: int  # monotonic clock at start
    stop_ns: int | None = None
    wall_clock_stop: str | None = None
    stop_reason: str | None = None  # "requested" | "disk_full" | "duration" | "shutdown" | ...
    rate_hz: float = 10.0
    simulated: bool = False
    encoder_channels: list[str] = []
    counts: Counts = msgspec.field(default_factory=Counts)
    durable_records: int = 0
    recovery: Recovery | None = None
    config: dict[str, Any] = {}
    survey: dict[str, Any] = {}


def write_manifest(folder: Path, manifest: Manifest) -> None:
    write_atomic(folder / MANIFEST, msgspec.json.format(msgspec.json.encode(manifest)) + b"\n")


def read_manifest(folder: Path) -> Manifest:
    path = session_dir(folder) / MANIFEST
    try:
        return msgspec.json.decode(path.read_bytes(), type=Manifest)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no manifest (is this a session folder?)") from None
    except msgspec.ValidationError as e:
        raise ValueError(f"{path}: bad manifest: {e}") from None
    except msgspec.DecodeError as e:
        raise ValueError(f"{path}: manifest is not valid JSON: {e}") from None


def channels_of(manifest: Manifest) -> tuple[str, ...]:
    """A session's encoder channels in its counts' order: the manifest's, or for a
    session whose manifest lists none, ``ENCODER_CHANNELS``."""
    return tuple(manifest.encoder_channels) or ENCODER_CHANNELS


def standard_counts(counts: npt.ArrayLike, channels: tuple[str, ...]) -> FloatArray:
    """Counts (n x len(channels), a session's order) as n x 4 in ``ENCODER_CHANNELS``
    order, NaN in a column the session does not have: the one remapping of channels."""
    c = np.asarray(counts, dtype=np.float64).reshape(-1, len(channels))
    out = np.full((len(c), len(ENCODER_CHANNELS)), np.nan)
    for j, ch in enumerate(ENCODER_CHANNELS):
        if ch in channels:
            out[:, j] = c[:, channels.index(ch)]
    return out


@dataclass
class ReadStats:
    """What this process has read: for the tests and the bench, which count decodes."""

    index_builds: Counter[str] = field(default_factory=Counter)  # log -> indexes built
    # (log, field) -> records whose field was decoded; "*": the index's validating decode
    decoded: Counter[tuple[str, str]] = field(default_factory=Counter)

    def reset(self) -> None:
        self.index_builds.clear()
        self.decoded.clear()


STATS = ReadStats()


@dataclass(frozen=True)
class SimTruth:
    seq: np.ndarray
    t_ns: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    v: np.ndarray
    w: np.ndarray


class SessionReader:
    """Reads a session folder: its manifest, its records, its simulation truth if any.

    Records come one per ``seq``, in ``seq`` order, whatever damage the log has
    (``shared.log_index``); ``damage`` says what is missing or was dropped.
    The index of the records' places is built once per log and kept beside it
    (``shared.index_cache``); then any record can be read on its own
    (``record(i)``, ``frame(i)``), and ``iter_records(fields=...)`` decodes
    only the fields asked for (``shared.records.partial_decoder``).
    """

    def __init__(self, folder: Path) -> None:
        self.folder = session_dir(folder)
        self.manifest = read_manifest(self.folder)
        self.log_path = self.folder / RECORDS
        if not self.log_path.is_file():
            raise FileNotFoundError(f"{self.log_path}: session has no record log")
        self._index: tuple[list[Entry], LogDamage] | None = None
        self._key = str(self.log_path.resolve())

    @property
    def channels(self) -> tuple[str, ...]:
        """The session's encoder channels, in the order of its counts vectors."""
        return channels_of(self.manifest)

    def index(self) -> list[Entry]:
        """The records' places, by seq (the log is read once, then its cache beside it)."""
        if self._index is None:
            expected = self.manifest.counts.records
            self._index = index_cache.load(self.log_path, expected)
            if self._index is None:
                self._index = build_index(self.log_path, expected)
                STATS.index_builds[self._key] += 1
                STATS.decoded[self._key, "*"] += len(self._index[0])
                index_cache.save(self.log_path, *self._index)
        # checked on every call: a reader shared by two commands in one process
        # (open_session) still gives each its one warning line
        damage = self._index[1]
        if damage.any and _damage_reporter is not None:
            key = self.folder.resolve()
            if key not in _reported:
                _reported.add(key)
                _damage_reporter(self.folder, damage)
        return self._index[0]

    @property
    def damage(self) -> LogDamage:
        self.index()
        assert self._index is not None
        return self._index[1]

    def __len__(self) -> int:
        return len(self.index())

    def frames(self) -> Iterator[tuple[Entry, bytes]]:
        """Each record's place and msgpack body (its log frame's, checked again), by seq."""
        return read_bodies(self.log_path, self.index())

    def bodies(self) -> Iterator[bytes]:
        """The records' msgpack bodies, by seq."""
        for _entry, body in self.frames():
            yield body

    def frame(self, i: int) -> bytes:
        """The body of the i-th record (in seq order), read at its place and checked."""
        with open(self.log_path, "rb") as f:
            return recordlog.read_body(f.fileno(), self.index()[i].ref)

    def record(self, i: int, fields: Collection[str] | None = None) -> Any:
        """The i-th record (in seq order), whole, or only ``fields`` of it (see iter_records)."""
        entry = self.index()[i]
        decoder = self._decoder(fields)
        r = self._decode(decoder, entry, self.frame(i))
        self._count(decoder, 1)
        if r is None:
            raise recordlog.LogFormatError(
                f"{self.log_path}: the frame at byte {entry.ref.offset} is not record {entry.seq}"
            )
        return r

    def iter_records(self, fields: Collection[str] | None = None) -> Iterator[Any]:
        """Every record, by seq: a ``Record``, or with ``fields`` a struct of only those
        fields (and ``seq``), every other field skipped unread."""
        for _entry, _body, r in self.decoded(fields):
            yield r

    def decoded(self, fields: Collection[str] | None = None) -> Iterator[tuple[Entry, bytes, Any]]:
        """Each record's place, body and (``fields`` of the) record, by seq. A frame that
        is not the record indexed there (changed since) is left out, as damage is."""
        decoder = self._decoder(fields)
        n = 0
        try:
            for entry, body in self.frames():
                n += 1
                r = self._decode(decoder, entry, body)
                if r is not None:
                    yield entry, body, r
        finally:
            self._count(decoder, n)

    @staticmethod
    def _decode(decoder: msgspec.msgpack.Decoder[Any], entry: Entry, body: bytes) -> Any:
        try:
            r = decoder.decode(body)
        except (msgspec.DecodeError, msgspec.ValidationError):
            return None
        return r if r.seq == entry.seq else None

    def __iter__(self) -> Iterator[Record]:
        return self.iter_records()

    def records(self) -> list[Record]:
        return list(self)

    def _decoder(self, fields: Collection[str] | None) -> msgspec.msgpack.Decoder[Any]:
        return partial_decoder(FIELDS if fields is None else fields)

    def _count(self, decoder: msgspec.msgpack.Decoder[Any], n: int) -> None:
        for name in decoder.type.__struct_fields__:
            STATS.decoded[self._key, name] += n

    def sim_truth(self) -> SimTruth | None:
        path = self.folder / SIM_TRUTH
        if not path.exists():
            return None
        data = np.loadtxt(path, delimiter=",", comments="#", skiprows=2, ndmin=2)
        if data.size == 0:
            data = np.zeros((0, 7))
        return SimTruth(
            seq=data[:, 0].astype(np.int64),
            t_ns=data[:, 1].astype(np.int64),
            x=data[:, 2],
            y=data[:, 3],
            theta=data[:, 4],
            v=data[:, 5],
            w=data[:, 6],
        )


#: readers ``open_session`` keeps: the sessions a process works on at once
KEEP_OPEN = 4
_open: OrderedDict[tuple[object, ...], SessionReader] = OrderedDict()
_open_lock = threading.Lock()


def open_session(folder: Path) -> SessionReader:
    """A reader of ``folder`` shared by everything in this process that reads it (the
    ground truth, the methods, the maps), while its log and manifest are unchanged."""
    folder = session_dir(folder)
    try:
        log, man = (folder / RECORDS).stat(), (folder / MANIFEST).stat()
    except OSError:
        return SessionReader(folder)  # no log or no manifest: the reader says which
    # the folder as given (messages name it so) and the very files, as they are now
    key = (
        str(folder),
        *(log.st_dev, log.st_ino, log.st_size, log.st_mtime_ns),
        *(man.st_ino, man.st_size, man.st_mtime_ns),
    )
    with _open_lock:
        if key in _open:
            _open.move_to_end(key)
            return _open[key]
    reader = SessionReader(folder)
    with _open_lock:
        _open[key] = reader
        while len(_open) > KEEP_OPEN:
            _open.popitem(last=False)
    return reader
