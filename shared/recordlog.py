"""The append-only framed record log, and a reader that resynchronises after damage.

A log file starts with an 8-byte magic, ``ODOMLOG2``, followed by frames::

    +-----------+--------------+--------------+----------------+--------------------+
    | sync (4)  | length: u32  | body crc: u32| header crc: u32| body: length bytes |
    +-----------+--------------+--------------+----------------+--------------------+

all little-endian. ``sync`` is a fixed word (``SYNC``), the body CRC is zlib's
CRC-32 of the body and the header CRC is the CRC-32 of the 12 bytes before it.
Bodies are msgpack maps (see ``shared.records``), but this module only knows
bytes, so it can be tested and reused on its own.

Why this layout: the log must survive a power cut at any byte and damage
anywhere. A frame is accepted only when its sync word, header CRC, length and
body CRC all check out, so zeros (a power cut's usual tail) are never a frame,
and after a bad stretch the reader finds the next frame by searching for the
sync word and checking the header there: one damaged frame costs that frame,
never the ones after it. ``repair`` cuts only what follows the last good frame
(the torn tail) and keeps a copy of what it cut.

Logs written before this layout (magic ``ODOMLOG1``: length, body CRC, body)
stay readable. They have no sync word, so after damage the reader tries every
byte offset, accepting a frame whose length is plausible (at most twice the
largest good frame so far), whose body starts like a msgpack map and whose CRC
checks out; an empty body is never a frame (``crc32(b"") == 0``, so eight zero
bytes would otherwise pass).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from shared.errors import UserError

MAGIC = b"ODOMLOG2"
MAGIC_V1 = b"ODOMLOG1"
SYNC = bytes.fromhex("d34f4cb2")
HEADER = struct.Struct("<4sIII")  # sync, length, body crc, header crc
HEADER_V1 = struct.Struct("<II")  # length, body crc
#: A single frame larger than this is treated as corruption, never allocated.
MAX_FRAME_BYTES = 64 * 1024 * 1024
#: What a cut tail is kept as, beside the log (pulled with the session).
CUT_SUFFIX = ".cut"

_WINDOW = 4 << 20
_MSGPACK_MAP = frozenset(range(0x80, 0x90)) | {0xDE, 0xDF}


FrameFn = Callable[["FrameRef", memoryview], None]


class LogFormatError(UserError, ValueError):
    """The file is not a record log (no magic and not one readable frame)."""


@dataclass(frozen=True)
class FrameRef:
    """Where one good frame sits: the frame's first byte, its body's first byte and length."""

    offset: int
    body_offset: int
    length: int

    @property
    def end(self) -> int:
        return self.body_offset + self.length


@dataclass(frozen=True)
class ScanResult:
    """What a scan of a log found."""

    version: int  # 1 (ODOMLOG1) or 2
    index: tuple[FrameRef, ...]
    damaged: tuple[tuple[int, int], ...]  # byte ranges [start, end) that are no whole frame
    good_bytes: int  # offset just after the last good frame (or the magic)
    file_bytes: int
    bad_magic: bool = False

    @property
    def frames(self) -> int:
        return len(self.index)

    @property
    def torn_bytes(self) -> int:
        """Bytes after the last good frame: what ``repair`` cuts."""
        return self.file_bytes - self.good_bytes


def encode_frame(body: bytes) -> bytes:
    head = SYNC + struct.pack("<II", len(body), zlib.crc32(body))
    return head + struct.pack("<I", zlib.crc32(head)) + body


def encode_frame_v1(body: bytes) -> bytes:
    """A frame as ``ODOMLOG1`` logs hold them (for appending to one, and for tests)."""
    return HEADER_V1.pack(len(body), zlib.crc32(body)) + body


class _Reader:
    """Random access to a file through a window of ``pread``: no mmap (a 32-bit Pi
    cannot map a 9 GB log), no whole-file read."""

    def __init__(self, fd: int, size: int) -> None:
        self.fd = fd
        self.size = size
        self.base = 0
        self.buf = b""

    def view(self, pos: int, n: int) -> memoryview | None:
        """Bytes [pos, pos + n), or None when the file ends before."""
        if pos < 0 or pos + n > self.size:
            return None
        if not (self.base <= pos and pos + n <= self.base + len(self.buf)):
            self.base = pos
            self.buf = os.pread(self.fd, max(n, _WINDOW), pos)
            if len(self.buf) < n:  # the file shrank under us
                return None
        start = pos - self.base
        return memoryview(self.buf)[start : start + n]

    def find(self, needle: bytes, pos: int) -> int:
        """The next offset >= pos where ``needle`` starts, or the file size."""
        while pos + len(needle) <= self.size:
            n = min(_WINDOW, self.size - pos)
            if self.view(pos, n) is None:
                break
            i = self.buf.find(needle, pos - self.base, pos - self.base + n)
            if i >= 0:
                return self.base + i
            pos += n - len(needle) + 1
        return self.size


@dataclass
class _Walk:
    """One pass over the frames; collects the damaged ranges as it goes."""

    reader: _Reader
    version: int
    damaged: list[tuple[int, int]] = field(default_factory=list)
    largest: int = 0

    def frame_at(self, pos: int, resync: bool) -> FrameRef | None:
        r = self.reader
        if self.version == 2:
            head = r.view(pos, HEADER.size)
            if head is None or head[:4] != SYNC:
                return None
            _sync, length, crc, head_crc = HEADER.unpack(head)
            if zlib.crc32(head[:12]) != head_crc or length > MAX_FRAME_BYTES:
                return None
            body_at = pos + HEADER.size
        else:
            head = r.view(pos, HEADER_V1.size)
            if head is None:
                return None
            length, crc = HEADER_V1.unpack(head)
            limit = min(MAX_FRAME_BYTES, 2 * self.largest) if resync and self.largest else None
            if length == 0 or length > (limit or MAX_FRAME_BYTES):
                return None
            body_at = pos + HEADER_V1.size
            if resync:
                first = r.view(body_at, 1)
                if first is None or first[0] not in _MSGPACK_MAP:
                    return None
        body = r.view(body_at, length)
        if body is None or zlib.crc32(body) != crc:
            return None
        self.largest = max(self.largest, length)
        return FrameRef(pos, body_at, length)

    def frames(self, start: int) -> Iterator[FrameRef]:
        pos, bad_from = start, None
        size = self.reader.size
        while pos < size:
            ref = self.frame_at(pos, resync=bad_from is not None)
            if ref is not None:
                if bad_from is not None:
                    self.damaged.append((bad_from, pos))
                    bad_from = None
                yield ref
                pos = ref.end
                continue
            if bad_from is None:
                bad_from = pos
            pos = self.reader.find(SYNC, pos + 1) if self.version == 2 else pos + 1
        if bad_from is not None:
            self.damaged.append((bad_from, size))


def _open_walk(fd: int, path: Path) -> tuple[_Walk, int, bool]:
    """The walk for this file's format, where its frames start, and whether the magic is bad."""
    size = os.fstat(fd).st_size
    reader = _Reader(fd, size)
    magic = os.pread(fd, len(MAGIC), 0)
    if magic == MAGIC:
        return _Walk(reader, 2), len(MAGIC), False
    if magic == MAGIC_V1:
        return _Walk(reader, 1), len(MAGIC), False
    if size <= len(MAGIC):
        # cut while its magic was written (or empty): no frame, all of it tail
        return _Walk(reader, 2), 0, magic not in (MAGIC[:size], MAGIC_V1[:size])
    # a damaged magic: the format is the one whose frames are found
    for version, start in ((2, 0), (1, len(MAGIC))):
        if next(_Walk(reader, version).frames(start), None) is not None:
            walk = _Walk(reader, version)
            if start:
                walk.damaged.append((0, start))
            return walk, start, True
    raise LogFormatError(f"{path}: not an odomlab record log (bad magic {magic!r}, no frames)")


@contextlib.contextmanager
def _walk_file(path: Path) -> Iterator[tuple[_Walk, Iterator[FrameRef], bool, int]]:
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    try:
        walk, start, bad_magic = _open_walk(fd, path)
        yield walk, walk.frames(start), bad_magic, start
    finally:
        os.close(fd)


def iter_frames(path: Path) -> Iterator[tuple[int, bytes]]:
    """Yield ``(offset, body)`` of every good frame in file order, skipping damage."""
    with _walk_file(path) as (walk, frames, _bad, _start):
        for ref in frames:
            view = walk.reader.view(ref.body_offset, ref.length)
            assert view is not None  # frame_at has just read it
            yield ref.offset, bytes(view)


def scan(path: Path, on_frame: FrameFn | None = None) -> ScanResult:
    """Every good frame's place, the damaged ranges, and where the last good frame ends.

    ``on_frame(ref, body)`` is called with each good frame as it is found (one
    pass over the file for a caller that also wants the bodies); ``body`` is
    valid only during the call.
    """
    with _walk_file(path) as (walk, frames, bad_magic, start):
        index = []
        for ref in frames:
            index.append(ref)
            if on_frame is not None:
                view = walk.reader.view(ref.body_offset, ref.length)
                assert view is not None  # frame_at has just read it
                on_frame(ref, view)
        return ScanResult(
            version=walk.version,
            index=tuple(index),
            damaged=tuple(walk.damaged),
            good_bytes=index[-1].end if index else start,
            file_bytes=walk.reader.size,
            bad_magic=bad_magic,
        )


def read_body(fd: int, ref: FrameRef) -> bytes:
    """The body of a frame that ``scan`` found (checked again: the file may have changed)."""
    data = os.pread(fd, ref.length, ref.body_offset)
    head = os.pread(fd, ref.body_offset - ref.offset, ref.offset)
    crc = HEADER.unpack(head)[2] if len(head) == HEADER.size else HEADER_V1.unpack(head)[1]
    if len(data) != ref.length or zlib.crc32(data) != crc:
        raise LogFormatError(f"frame at byte {ref.offset} changed since the log was scanned")
    return data


def repair(path: Path) -> ScanResult:
    """Cut the torn tail (everything after the last good frame) off the log in place.

    Nothing before the last good frame is touched, however damaged: the reader
    skips it. What is cut is first copied to ``<log>.cut`` and flushed to disk
    (if that fails, say on a full disk, nothing is cut), so even a tail that was
    damaged rather than torn is kept. Returns what the scan found before cutting.
    """
    result = scan(path)
    if not result.torn_bytes:
        return result
    with open(path, "r+b") as f:
        f.seek(result.good_bytes)
        _keep_cut(path, f)
        if result.good_bytes < len(MAGIC):
            # not even a whole magic: start an empty log
            f.seek(0)
            f.write(MAGIC)
            f.truncate(len(MAGIC))
        else:
            f.truncate(result.good_bytes)
        f.flush()
        os.fsync(f.fileno())
    return result


def _keep_cut(path: Path, tail: BinaryIO) -> None:
    """Copy the rest of ``tail`` to ``<log>.cut`` in pieces (it may be large), durably."""
    from shared.atomic import fsync_dir

    cut = path.with_name(path.name + CUT_SUFFIX)
    tmp = cut.with_name(f".{cut.name}.tmp")
    try:
        with open(tmp, "wb") as out:
            shutil.copyfileobj(tail, out, _WINDOW)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, cut)
    finally:
        tmp.unlink(missing_ok=True)
    fsync_dir(path.parent)


def _magic(path: Path) -> bytes:
    with open(path, "rb") as f:
        return f.read(len(MAGIC))


class LogWriter:
    """Appends frames with one ``write`` system call each.

    Each frame goes to the kernel at once (no user-space buffer to lose on
    kill -9); ``sync`` makes everything written so far durable on the disk.
    A failed write (a full disk) is rolled back to the last whole frame, so
    the file never ends in a partial frame that this process made. An existing
    ``ODOMLOG1`` log is continued in its own format.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        exists = path.exists() and path.stat().st_size > 0
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self._encode = encode_frame
        if not exists:
            self._write_all(MAGIC)
        elif _magic(path) == MAGIC_V1:
            self._encode = encode_frame_v1
        self.size = os.fstat(self._fd).st_size
        self.unsynced = 0

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]

    def append(self, body: bytes) -> int:
        """Append one frame; returns its size in bytes. Raises OSError (e.g. ENOSPC)."""
        frame = self._encode(body)
        try:
            self._write_all(frame)
        except OSError:
            os.ftruncate(self._fd, self.size)
            raise
        self.size += len(frame)
        self.unsynced += 1
        return len(frame)

    def sync(self) -> None:
        os.fdatasync(self._fd)
        self.unsynced = 0

    def close(self) -> None:
        if self._fd >= 0:
            try:
                self.sync()
            finally:
                os.close(self._fd)
                self._fd = -1
