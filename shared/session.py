"""Sessions: a folder with a JSON manifest and an append-only record log.

Layout of a session folder::

    <id>/manifest.json    what the session is (see ``Manifest``), replaced atomically
    <id>/records.log      framed records (``shared.recordlog``, ``shared.records``)
    <id>/sim_truth.csv    only for simulated sessions: the simulator's true pose at
                          every record. Simulation truth, never sensor data.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from shared.atomic import write_atomic
from shared.errors import InputError, MissingFileError, UserError
from shared.log_index import Entry, LogDamage, build_index, read_bodies
from shared.records import Record, decode_record

MANIFEST = "manifest.json"
RECORDS = "records.log"
SIM_TRUTH = "sim_truth.csv"
SIM_TRUTH_HEADER = (
    "# SIMULATION TRUTH: the simulator's true pose, not sensor data\nseq,t_ns,x,y,theta,v,w\n"
)

_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,79}$")


class SessionIdError(UserError, ValueError):
    pass


class NotASessionError(UserError, ValueError):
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
        raise MissingFileError(f"{path}: no manifest (is this a session folder?)") from None
    except msgspec.ValidationError as e:
        raise InputError(f"{path}: bad manifest: {e}") from None
    except msgspec.DecodeError as e:
        raise InputError(f"{path}: manifest is not valid JSON: {e}") from None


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
    """

    def __init__(self, folder: Path) -> None:
        self.folder = session_dir(folder)
        self.manifest = read_manifest(self.folder)
        self.log_path = self.folder / RECORDS
        if not self.log_path.is_file():
            raise MissingFileError(f"{self.log_path}: session has no record log")
        self._index: tuple[list[Entry], LogDamage] | None = None

    def index(self) -> list[Entry]:
        """The records' places, by seq (the log is read once, the first time)."""
        if self._index is None:
            self._index = build_index(self.log_path, self.manifest.counts.records)
            damage = self._index[1]
            key = self.folder.resolve()
            if damage.any and _damage_reporter is not None and key not in _reported:
                _reported.add(key)
                _damage_reporter(self.folder, damage)
        return self._index[0]

    @property
    def damage(self) -> LogDamage:
        self.index()
        assert self._index is not None
        return self._index[1]

    def bodies(self) -> Iterator[bytes]:
        """The records' msgpack bodies, by seq."""
        for _entry, body in read_bodies(self.log_path, self.index()):
            yield body

    def __iter__(self) -> Iterator[Record]:
        for body in self.bodies():
            yield decode_record(body)

    def records(self) -> list[Record]:
        return list(self)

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
