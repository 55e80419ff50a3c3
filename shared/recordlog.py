"""The append-only framed record log.

A log file starts with an 8-byte magic and is followed by frames::

    +----------------+----------------+----------------------+
    | length: u32 LE | crc32: u32 LE  | body: length bytes   |
    +----------------+----------------+----------------------+

The CRC is zlib's CRC-32 of the body. Bodies are msgpack maps (see
``shared.records``), but this module only knows bytes, so it can be tested and
reused on its own.

Why framing by hand rather than a container format: the log must survive a power
cut at any byte. A torn tail (a frame whose length or CRC does not check out at
the end of the file) is detected by scanning from the start and is cut off at
the next start of the daemon; every frame before it stays readable.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

MAGIC = b"ODOMLOG1"
HEADER = struct.Struct("<II")
#: A single frame larger than this is treated as corruption, never allocated.
MAX_FRAME_BYTES = 64 * 1024 * 1024


class LogFormatError(ValueError):
    """The file is not a record log (wrong magic)."""


@dataclass(frozen=True)
class ScanResult:
    """What a scan of a log found."""

    frames: int
    good_bytes: int  # offset just after the last good frame
    file_bytes: int

    @property
    def torn_bytes(self) -> int:
        return self.file_bytes - self.good_bytes


def encode_frame(body: bytes) -> bytes:
    return HEADER.pack(len(body), zlib.crc32(body)) + body


def iter_frames(path: Path) -> Iterator[tuple[int, bytes]]:
    """Yield ``(offset, body)`` of every good frame, stopping at the first bad one."""
    with open(path, "rb") as f:
        magic = f.read(len(MAGIC))
        if magic != MAGIC:
            raise LogFormatError(f"{path}: not an odomlab record log (bad magic {magic!r})")
        offset = len(MAGIC)
        while True:
            header = f.read(HEADER.size)
            if len(header) < HEADER.size:
                return
            length, crc = HEADER.unpack(header)
            if length > MAX_FRAME_BYTES:
                return
            body = f.read(length)
            if len(body) < length or zlib.crc32(body) != crc:
                return
            yield offset, body
            offset += HEADER.size + length


def scan(path: Path) -> ScanResult:
    """Count the good frames and find where the good part of the file ends."""
    size = path.stat().st_size
    if size < len(MAGIC):
        return ScanResult(frames=0, good_bytes=0, file_bytes=size)
    frames = 0
    end = len(MAGIC)
    for offset, body in iter_frames(path):
        frames += 1
        end = offset + HEADER.size + len(body)
    return ScanResult(frames=frames, good_bytes=end, file_bytes=size)


def repair(path: Path) -> ScanResult:
    """Cut a torn tail off the log in place; returns what the scan found before cutting."""
    result = scan(path)
    if result.good_bytes == 0:
        # Not even a complete magic: rewrite an empty log.
        with open(path, "wb") as f:
            f.write(MAGIC)
            f.flush()
            os.fsync(f.fileno())
        return result
    if result.torn_bytes:
        with open(path, "r+b") as f:
            f.truncate(result.good_bytes)
            f.flush()
            os.fsync(f.fileno())
    return result


class LogWriter:
    """Appends frames with one ``write`` system call each.

    Each frame goes to the kernel at once (no user-space buffer to lose on
    kill -9); ``sync`` makes everything written so far durable on the disk.
    A failed write (a full disk) is rolled back to the last whole frame, so
    the file never ends in a partial frame that this process made.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        exists = path.exists() and path.stat().st_size > 0
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        if not exists:
            self._write_all(MAGIC)
        self.size = os.fstat(self._fd).st_size
        self.unsynced = 0

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]

    def append(self, body: bytes) -> int:
        """Append one frame; returns its size in bytes. Raises OSError (e.g. ENOSPC)."""
        frame = encode_frame(body)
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
