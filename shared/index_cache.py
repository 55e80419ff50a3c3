"""The index of a record log, kept beside it so that it is built once, not per read.

Building the index (``shared.log_index.build_index``) decodes and validates
every record, which costs as much as reading the whole session; the index
itself is a few numbers per record. So the first reader writes it to
``.records.idx`` beside the log (atomically, ``shared.atomic``; a dotfile, so
the robot's archive never serves it and ``station verify`` never counts it)
and later readers load it instead.

A cache is a hint, never trusted: it is used only when its own checksum holds,
it decodes, its numbers are consistent (seqs strictly increasing, every frame
inside the file) and it was made from this very log: the same size, the same
modification time and the same digest of the log's first and last 64 KiB. A
cache that fails any of these (truncated, bit-flipped, copied from another
session, older than the log) is ignored and rebuilt. And a record read through
it is checked again anyway: its frame's CRC (``recordlog.read_body``) and its
seq. What a cache cannot see is a rewrite of the log's middle that keeps its
size, both ends and its modification time (within the clock's tick); the
per-read checks then still refuse every changed frame.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import msgspec
import numpy as np

from shared import recordlog
from shared.atomic import write_atomic
from shared.log_index import Entry, LogDamage

CACHE_NAME = ".records.idx"
_MAGIC = b"ODOMIDX1"
_SUM = 16  # bytes of blake2b over the body
_ENDS = 64 * 1024  # bytes of each end of the log in its digest


class _Cache(msgspec.Struct, frozen=True):
    log_size: int
    log_mtime_ns: int
    log_digest: bytes
    # per entry, packed little-endian int64 (camera: uint8)
    seq: bytes
    t_ns: bytes
    camera: bytes
    offset: bytes
    body_offset: bytes
    length: bytes
    # the damage, less what depends on the manifest (LogDamage.expected)
    damaged: list[tuple[int, int]]
    duplicates: int
    reordered: int
    undecodable: int
    bad_magic: bool


_decoder = msgspec.msgpack.Decoder(_Cache)
_encoder = msgspec.msgpack.Encoder()


def cache_path(log: Path) -> Path:
    return log.with_name(CACHE_NAME)


def _fingerprint(log: Path) -> tuple[int, int, bytes]:
    """The log's size, modification time and a digest of its two ends."""
    with open(log, "rb") as f:
        st = os.fstat(f.fileno())
        h = hashlib.blake2b(digest_size=16)
        h.update(os.pread(f.fileno(), _ENDS, 0))
        h.update(os.pread(f.fileno(), _ENDS, max(0, st.st_size - _ENDS)))
    return st.st_size, st.st_mtime_ns, h.digest()


def _i8(values: list[int]) -> bytes:
    return np.asarray(values, dtype="<i8").tobytes()


def save(log: Path, entries: list[Entry], damage: LogDamage) -> bool:
    """Write the cache beside ``log``; False when the folder is not writable (no cache)."""
    size, mtime, digest = _fingerprint(log)
    cache = _Cache(
        log_size=size,
        log_mtime_ns=mtime,
        log_digest=digest,
        seq=_i8([e.seq for e in entries]),
        t_ns=_i8([e.t_ns for e in entries]),
        camera=np.asarray([e.camera for e in entries], dtype=np.uint8).tobytes(),
        offset=_i8([e.ref.offset for e in entries]),
        body_offset=_i8([e.ref.body_offset for e in entries]),
        length=_i8([e.ref.length for e in entries]),
        damaged=list(damage.damaged),
        duplicates=damage.duplicates,
        reordered=damage.reordered,
        undecodable=damage.undecodable,
        bad_magic=damage.bad_magic,
    )
    body = _encoder.encode(cache)
    head = _MAGIC + hashlib.blake2b(body, digest_size=_SUM).digest()
    try:
        write_atomic(cache_path(log), head + body)
    except OSError:
        return False  # a read-only copy of a session: read it without a cache
    return True


def load(log: Path, manifest_records: int) -> tuple[list[Entry], LogDamage] | None:
    """The cached index of ``log`` and its damage, or None when there is no usable cache."""
    try:
        data = cache_path(log).read_bytes()
        fingerprint = _fingerprint(log)
    except OSError:
        return None
    head, body = data[: len(_MAGIC) + _SUM], data[len(_MAGIC) + _SUM :]
    if head != _MAGIC + hashlib.blake2b(body, digest_size=_SUM).digest():
        return None
    try:
        c = _decoder.decode(body)
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None
    if (c.log_size, c.log_mtime_ns, c.log_digest) != fingerprint:
        return None
    try:
        cols = [np.frombuffer(b, dtype="<i8") for b in (c.seq, c.t_ns, c.offset, c.body_offset)]
        length = np.frombuffer(c.length, dtype="<i8")
        camera = np.frombuffer(c.camera, dtype=np.uint8)
    except ValueError:  # a length that is no whole number of items
        return None
    seq, t_ns, offset, body_offset = cols
    n = len(seq)
    if any(len(a) != n for a in (t_ns, offset, body_offset, length, camera)):
        return None
    if n and not (
        np.all(np.diff(seq) > 0)
        and seq[0] >= 0
        and np.all(offset >= 0)
        and np.all(body_offset > offset)
        and np.all(length > 0)
        and np.all(body_offset + length <= c.log_size)
        and np.all(camera <= 1)
    ):
        return None
    entries = [
        Entry(s, t, bool(k), recordlog.FrameRef(o, b, ln))
        for s, t, k, o, b, ln in zip(
            seq.tolist(),
            t_ns.tolist(),
            camera.tolist(),
            offset.tolist(),
            body_offset.tolist(),
            length.tolist(),
            strict=True,
        )
    ]
    damage = LogDamage(
        records=n,
        expected=max(manifest_records, int(seq[-1]) + 1 if n else 0),
        damaged=tuple((int(a), int(b)) for a, b in c.damaged),
        duplicates=c.duplicates,
        reordered=c.reordered,
        undecodable=c.undecodable,
        bad_magic=c.bad_magic,
    )
    return entries, damage
