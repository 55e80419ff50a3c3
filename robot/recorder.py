"""Sessions on disk: start, append records durably, close, and recover after a crash.

The recorder knows records and files, nothing about devices or sockets.
Durability: every record goes to the kernel in one write; every
``durable_interval_s`` the log is fdatasync'ed and the manifest says how many
records are on the disk for sure. After a kill -9 or a power cut, ``recover``
keeps every whole frame, cuts the torn tail and marks the session recovered.
"""

from __future__ import annotations

import datetime as dt
import errno
import logging
import os
import secrets
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shared import __version__, recordlog
from shared.atomic import write_atomic
from shared.errors import UserError
from shared.log_index import Entry, build_index, read_bodies
from shared.records import ENCODER_CHANNELS, Record, decode_record, encode_record
from shared.session import (
    MANIFEST,
    RECORDS,
    SIM_TRUTH,
    SIM_TRUTH_HEADER,
    Counts,
    Manifest,
    Recovery,
    read_manifest,
    validate_session_id,
    write_manifest,
)

log = logging.getLogger("robotd.recorder")

#: Space held back in every recording session for its final manifest (see ``close``).
RESERVE = ".reserve"
RESERVE_BYTES = 256 * 1024

#: (x, y, theta, v, w) of the simulator's true state at a time, for sim_truth.csv.
TruthSource = Callable[[int], tuple[float, float, float, float, float]]


class SessionError(UserError, RuntimeError):
    """A session cannot be started or continued; the message says why."""


class DiskFull(SessionError):
    pass


def wall_now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds")


def free_mb(path: Path) -> float:
    return shutil.disk_usage(path).free / 1e6


#: statvfs costs about as much as encoding a record, so the recorder asks the file system
#: again only when this much was written since it last answered, a second went by, or what
#: it said, less what was written since, is within this much of the floor (stop_free_mb);
#: anything else filling the disk in between still ends in ENOSPC, closed cleanly
FREE_RECHECK_BYTES = 1_000_000
FREE_RECHECK_NS = 1_000_000_000


def new_session_id(label: str) -> str:
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    slug = "".join(c if c.isalnum() or c in "-_" else "-" for c in label.strip())[:32].strip("-")
    sid = f"{stamp}-{secrets.token_hex(2)}" + (f"-{slug}" if slug else "")
    return validate_session_id(sid)


@dataclass
class RecorderLimits:
    durable_interval_ns: int
    min_free_mb: float
    stop_free_mb: float


class SessionRecorder:
    def __init__(
        self,
        folder: Path,
        manifest: Manifest,
        limits: RecorderLimits,
        truth: TruthSource | None,
        *,
        auto_sync: bool = True,
    ) -> None:
        self.folder = folder
        self.manifest = manifest
        self.limits = limits
        self._truth = truth
        _make_reserve(folder)
        self._log = recordlog.LogWriter(folder / RECORDS)
        self._truth_fd = -1
        self._truth_size = 0
        if truth is not None:
            self._truth_fd = os.open(folder / SIM_TRUTH, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
            self._truth_size = os.write(self._truth_fd, SIM_TRUTH_HEADER.encode())
        self._auto_sync = auto_sync
        self._last_sync_ns = time.monotonic_ns()
        self._free_mb = free_mb(folder)
        self._free_at_ns = self._last_sync_ns
        self._written = 0  # bytes since the file system last said how much is free
        self._lock = threading.RLock()
        self.closed = False

    @classmethod
    def create(
        cls,
        folder: Path,
        *,
        label: str,
        start_ns: int,
        rate_hz: float,
        limits: RecorderLimits,
        config: dict[str, Any],
        survey: dict[str, Any],
        simulated: bool,
        truth: TruthSource | None = None,
        auto_sync: bool = True,
    ) -> SessionRecorder:
        """Create the session in ``folder`` (which must not exist or be empty).

        With ``auto_sync`` the recorder syncs from ``append`` every durability
        interval; without, the caller calls ``sync`` on its own schedule.
        """
        validate_session_id(folder.name)
        if folder.exists() and any(folder.iterdir()):
            raise SessionError(f"{folder} exists and is not empty")
        folder.mkdir(parents=True, exist_ok=True)
        free = free_mb(folder)
        if free < limits.min_free_mb:
            folder.rmdir()
            raise DiskFull(
                f"only {free:.0f} MB free in {folder.parent}; a session needs at least "
                f"{limits.min_free_mb:.0f} MB (session.min_free_mb)"
            )
        manifest = Manifest(
            id=folder.name,
            label=label,
            state="recording",
            software_version=__version__,
            wall_clock_start=wall_now(),
            start_ns=start_ns,
            rate_hz=rate_hz,
            simulated=simulated,
            encoder_channels=list(ENCODER_CHANNELS),
            config=config,
            survey=survey,
        )
        write_manifest(folder, manifest)
        return cls(folder, manifest, limits, truth, auto_sync=auto_sync)

    @property
    def counts(self) -> Counts:
        return self.manifest.counts

    def append(self, record: Record) -> None:
        """Write one record. Raises DiskFull (after closing the session cleanly)."""
        if self.closed:
            raise SessionError("session is closed")
        body = encode_record(record)
        if self._free_now_mb() - len(body) / 1e6 < self.limits.stop_free_mb:
            self.close("disk_full", record.t_ns)
            raise DiskFull(f"disk nearly full ({free_mb(self.folder):.1f} MB free): session closed")
        truth_size = self._truth_size
        try:
            if self._truth is not None:
                # truth first: if the record then fails, the row is rolled back with it
                x, y, th, v, w = self._truth(record.t_ns)
                line = f"{record.seq},{record.t_ns},{x:.6f},{y:.6f},{th:.7f},{v:.5f},{w:.5f}\n"
                self._truth_size += os.write(self._truth_fd, line.encode())
            n = self._log.append(body)
        except OSError as e:
            if self._truth_fd >= 0:
                os.ftruncate(self._truth_fd, truth_size)
                self._truth_size = truth_size
            if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
                self.close("disk_full", record.t_ns)
                raise DiskFull(f"disk full while writing a record: session closed ({e})") from None
            raise
        self._written += n + self._truth_size - truth_size
        c = self.manifest.counts
        c.records += 1
        c.bytes += n
        c.late_ticks += int(record.late)
        c.frames += int(record.camera is not None)
        c.lidar_scans += len(record.lidar)
        # Durability is about real time (what a power cut would lose), so the
        # timer runs on the monotonic clock even when the records are on a virtual one.
        due = time.monotonic_ns() - self._last_sync_ns >= self.limits.durable_interval_ns
        if self._auto_sync and due:
            self.sync()

    def _free_now_mb(self) -> float:
        """The free space (MB): as the file system last said, less what was written since."""
        now = time.monotonic_ns()
        free = self._free_mb - self._written / 1e6
        if (
            self._written >= FREE_RECHECK_BYTES
            or now - self._free_at_ns >= FREE_RECHECK_NS
            or free - FREE_RECHECK_BYTES / 1e6 < self.limits.stop_free_mb
        ):
            self._free_mb, self._free_at_ns, self._written = free_mb(self.folder), now, 0
            free = self._free_mb
        return free

    def sync(self) -> None:
        """Make everything written so far durable, then say so in the manifest.

        Safe to call from another thread than ``append`` (the daemon syncs in
        its own thread so that a slow fdatasync never holds up the next record).
        """
        with self._lock:
            if self.closed:
                return
            written = self.manifest.counts.records  # a lower bound if append runs meanwhile
            self._log.sync()
            if self._truth_fd >= 0:
                os.fdatasync(self._truth_fd)
            self.manifest.durable_records = written
            self._last_sync_ns = time.monotonic_ns()
            try:
                write_manifest(self.folder, self.manifest)
            except OSError as e:
                if e.errno != errno.ENOSPC:
                    raise
                # the log itself is durable; the manifest catches up at close or recovery

    def close(self, reason: str, stop_ns: int) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            # a full disk must still take the final manifest: give back the reserve first
            (self.folder / RESERVE).unlink(missing_ok=True)
            self._log.close()
            if self._truth_fd >= 0:
                os.fdatasync(self._truth_fd)
                os.close(self._truth_fd)
            m = self.manifest
            m.state = "closed"
            m.stop_reason = reason
            m.stop_ns = stop_ns
            m.wall_clock_stop = wall_now()
            m.durable_records = m.counts.records
            write_manifest(self.folder, m)


@dataclass(frozen=True)
class RecoveryReport:
    session_id: str
    records_kept: int
    bytes_cut: int
    durable_records_before: int
    damage: str = ""  # the reader's one-line damage summary, when the log has damage

    def __str__(self) -> str:
        text = (
            f"recovered session {self.session_id}: kept {self.records_kept} records, "
            f"cut {self.bytes_cut} torn bytes (manifest promised {self.durable_records_before})"
        )
        return text + (f"; log damaged: {self.damage}" if self.damage else "")


def recover_interrupted(sessions_dir: Path) -> list[RecoveryReport]:
    """Find sessions left 'recording' by a crash, repair them, mark them recovered.

    A session that cannot be recovered (say, its log is no log at all) is logged
    and left as it is: it never stops the daemon from starting.
    """
    reports: list[RecoveryReport] = []
    if not sessions_dir.is_dir():
        return reports
    for folder in sorted(p for p in sessions_dir.iterdir() if (p / MANIFEST).is_file()):
        try:
            m = read_manifest(folder)
        except ValueError:
            continue
        if m.state != "recording":
            continue
        try:
            reports.append(_recover(folder, m))
        except (OSError, ValueError) as e:
            log.error("cannot recover session %s: %s (left as it is)", folder.name, e)
    return reports


def _recover(folder: Path, m: Manifest) -> RecoveryReport:
    """Cut only the torn tail (kept in records.log.cut), recount what the reader gets."""
    log_path = folder / RECORDS
    if not log_path.exists():
        log_path.write_bytes(recordlog.MAGIC)
    scan = recordlog.repair(log_path)
    entries, damage = build_index(log_path, 0)
    counts = _recount(log_path, entries)
    kept = {e.seq for e in entries}
    truth = folder / SIM_TRUTH
    if truth.exists():
        _cut_truth(truth, kept)
    before = m.durable_records
    m.state = "recovered"
    m.stop_reason = "interrupted"
    m.stop_ns = max((e.t_ns for e in entries), default=None)
    m.counts = counts
    m.durable_records = counts.records
    cut = log_path.name + recordlog.CUT_SUFFIX if scan.torn_bytes else None
    m.recovery = Recovery(
        recovered_at_wall=wall_now(),
        records_kept=counts.records,
        bytes_cut=scan.torn_bytes,
        durable_records_before=before,
        cut_copy=cut,
        damaged_bytes=damage.damaged_bytes,
        duplicates=damage.duplicates,
    )
    write_manifest(folder, m)
    (folder / RESERVE).unlink(missing_ok=True)
    return RecoveryReport(
        m.id, counts.records, scan.torn_bytes, before, damage.summary() if damage.any else ""
    )


def _make_reserve(folder: Path) -> None:
    """Hold back a little disk space for closing the session if the disk fills up."""
    fd = os.open(folder / RESERVE, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        os.posix_fallocate(fd, 0, RESERVE_BYTES)
    finally:
        os.close(fd)


def _recount(log_path: Path, entries: list[Entry]) -> Counts:
    """Counts of the records a reader gets from a (repaired) log."""
    c = Counts(bytes=log_path.stat().st_size)
    for _entry, body in read_bodies(log_path, entries):
        r = decode_record(body)
        c.records += 1
        c.late_ticks += int(r.late)
        c.frames += int(r.camera is not None)
        c.lidar_scans += len(r.lidar)
    return c


def _cut_truth(path: Path, kept: set[int]) -> None:
    """Keep the header and one row per kept record (seq in ``kept``); drop torn lines."""
    lines = path.read_bytes().split(b"\n")
    header = lines[:2]
    rows: dict[int, bytes] = {}
    for ln in lines[2:]:
        head = ln.split(b",", 1)[0]
        if ln.count(b",") == 6 and head.isdigit() and int(head) in kept:
            rows.setdefault(int(head), ln)
    write_atomic(path, b"\n".join(header + [rows[k] for k in sorted(rows)]) + b"\n")
