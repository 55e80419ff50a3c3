"""Download session archives from the robot: pipelined, resumable, verified end to end.

The robot serves a session as one virtual tar archive (``shared.archive``),
read at any offset with ``pull_chunk``. One request at a time would leave the
link idle for a round trip per chunk, so this is the ZeroMQ Guide's
credit-based transfer (fileio3): a window of ``window`` chunk requests is kept
in flight and each reply buys the next request. Each chunk is its own task on
the robot, so replies may come out of order: they are buffered (at most
``window`` chunks) and written in order; the part file is therefore always a prefix of
the archive, which is what makes resuming simple and exact.

On the station's disk, a download in progress is two files in
``DEST/.partial``: ``<id>.tar.part``, the prefix received so far, and
``<id>.json``, written before the first byte, with the archive's size and
SHA-256 as ``pull_open`` reported them. A later pull of the same archive
(same size and digest) resumes from the part file's length: the bytes already
there are re-hashed to continue the running SHA-256 and never requested again.
If the robot's archive changed, or the sidecar is missing or unreadable, the
download starts over. The running digest is checked once the last byte is in;
a mismatch (a corrupted part file, say) discards the part files so that the
next pull starts from scratch. Only a verified archive is unpacked, by
``shared.archive.verify_and_unpack``, which merges it into an existing session
folder: the pulled files are replaced, what the station made there stays
(``shared.pulled``). A session already pulled from an archive with the
robot's digest, its files unchanged since, is skipped (``force`` fetches it).
Session ids from the robot are validated as the robot validates them before
they name any file here.

The part file is not fsync'ed while it grows: after a station crash it is a
prefix of the archive; after a power cut it may not be, which the final digest
catches (costing one download from scratch, never a bad copy). POSIX only
(``pread``, ``pwrite``, ``flock``).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgspec

from shared import pulled
from shared.archive import ArchiveError, verify_and_unpack
from shared.atomic import write_atomic
from shared.protocol import MAX_CHUNK_BYTES, ArchiveInfo, SessionSummary, decode_reply
from shared.session import SessionIdError, validate_session_id

if TYPE_CHECKING:
    from station.client import RobotClient

#: Chosen by measurement (bench/link.py, loopback, CurveZMQ, 2 CPUs): per-chunk costs
#: (a request, a task and a thread hand-off on the robot) stop mattering from 1 MiB
#: (CPU per MB: 4.2 ms at 256 KiB, 3.2-3.4 ms from 1 to 4 MiB); a window of 4 to 8
#: keeps the robot's archive thread busy, 8 was best, and more only adds memory
#: (the reorder buffer holds up to a window of chunks).
DEFAULT_CHUNK_BYTES = 1 << 20
DEFAULT_WINDOW = 8
#: How long ``pull_open`` may take while the robot still answers ``status``: the
#: robot hashes the whole session first (minutes for many GB on an SD card).
OPEN_TIMEOUT_S = 3600.0
PARTIAL_DIR = ".partial"
SIDECAR_FORMAT = 1
_HASH_READ = 1 << 20

#: ``progress(done_bytes, total_bytes)``: called once at the start (done =
#: resumed_from) and after every chunk written.
ProgressFn = Callable[[int, int], None]


class PullError(ArchiveError):
    """A download cannot be completed as it stands (bad reply, digest mismatch, busy)."""


@dataclass(frozen=True)
class PullResult:
    """One session pulled; ``station pull --json`` prints these fields as they are."""

    id: str
    path: str  # the unpacked session folder
    bytes: int  # archive size
    sha256: str
    resumed_from: int  # bytes already in the part file when this pull started
    sent_bytes: int  # archive bytes the robot sent during this pull
    deleted_remote: bool
    transfer_s: float  # from pull_open's answer to the last byte written
    verify_s: float  # verify_and_unpack (re-hash, unpack, fsync)
    skipped: bool = False  # already pulled from an archive of this digest, files unchanged

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


class Sidecar(msgspec.Struct, forbid_unknown_fields=True):
    """What the part file is a prefix of; written before its first byte."""

    format: int
    id: str
    size: int
    sha256: str
    chunk_bytes: int


def partial_paths(dest: Path, session_id: str) -> tuple[Path, Path]:
    """(part file, sidecar) of a download of ``session_id`` into ``dest``."""
    validate_session_id(session_id)  # the robot's ids name files here: nothing outside dest
    folder = Path(dest) / PARTIAL_DIR
    return folder / f"{session_id}.tar.part", folder / f"{session_id}.json"


def _read_sidecar(path: Path) -> Sidecar | None:
    try:
        return msgspec.json.decode(path.read_bytes(), type=Sidecar)
    except (OSError, msgspec.DecodeError):
        return None  # none, or not one we can trust: the download starts over


def _discard(part: Path, sidecar: Path) -> None:
    part.unlink(missing_ok=True)
    sidecar.unlink(missing_ok=True)


@contextlib.contextmanager
def _locked_part(part: Path) -> Iterator[int]:
    """An fd on the part file, exclusively locked: two pulls of one session into one
    folder would interleave their bytes, so the second one fails at once instead.

    The lock is taken on the file itself (released by the kernel if we are killed);
    if the file was replaced between open and lock (another pull finished and
    removed it), the fresh one is opened instead.
    """
    while True:
        fd = os.open(part, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                if e.errno in (errno.EWOULDBLOCK, errno.EACCES):
                    raise PullError(
                        f"{part}: another station pull is downloading this session "
                        "into the same folder"
                    ) from None
                raise
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(part))
            except FileNotFoundError:
                same = False
        except BaseException:
            os.close(fd)
            raise
        if same:
            break
        os.close(fd)
    try:
        yield fd
    finally:
        os.close(fd)


def _hash_prefix(fd: int, length: int) -> tuple[Any, int]:
    """SHA-256 state over the part file's first ``length`` bytes, and how many were read."""
    h = hashlib.sha256()
    done = 0
    while done < length:
        data = os.pread(fd, min(_HASH_READ, length - done), done)
        if not data:
            break
        h.update(data)
        done += len(data)
    return h, done


def _pwrite_all(fd: int, data: memoryview, offset: int) -> None:
    view = data
    while view:
        n = os.pwrite(fd, view, offset)
        view = view[n:]
        offset += n


def open_archive(
    client: RobotClient, session_id: str, *, open_timeout_s: float = OPEN_TIMEOUT_S
) -> ArchiveInfo:
    """``pull_open``, waiting as long as the robot is alive and still hashing.

    The robot computes the archive's digest before answering, which for a large
    session on an SD card outlasts any sensible reply timeout. So each time the
    client timeout passes without an answer a ``status`` ping goes out (answered at
    once, even while the robot hashes); a robot that answers neither is down.
    """
    from station.client import RobotError, RobotTimeout

    req_id = client.send("pull_open", id=session_id)
    give_up = time.monotonic() + open_timeout_s
    ping: int | None = None
    while True:
        try:
            reply, _extra = client.recv()
        except RobotTimeout:
            if ping is not None:
                raise  # not even the ping came back
            ping = client.send("status")
            continue
        if reply.id == ping:
            ping = None
            if time.monotonic() > give_up:
                raise RobotTimeout(
                    f"the robot answers but pull_open of {session_id} took more than "
                    f"{open_timeout_s:g} s"
                ) from None
            continue
        if reply.id != req_id:
            continue  # a late answer to an earlier request
        if not reply.ok:
            assert reply.error is not None
            raise RobotError(reply.error.code, reply.error.message)
        return msgspec.convert(reply.result, type=ArchiveInfo)


def _transfer(
    client: RobotClient,
    info: ArchiveInfo,
    fd: int,
    hasher: Any,
    start: int,
    *,
    chunk_bytes: int,
    window: int,
    progress: ProgressFn | None,
    part: Path,
) -> int:
    """Fetch [start, size) into fd with ``window`` requests in flight; returns bytes received."""
    from station.client import RobotError, RobotTimeout

    size = info.size
    timeout_ms = round(client.cfg.timeout_s * 1000)
    next_req = start  # the first byte not yet requested
    next_write = start  # the first byte not yet written (the part file's length)
    in_flight: dict[int, tuple[int, int]] = {}  # request id -> (offset, length)
    arrived: dict[int, memoryview] = {}  # offset -> data, waiting for the bytes before it
    received = 0
    while next_write < size:
        while len(in_flight) < window and next_req < size:
            length = min(chunk_bytes, size - next_req)
            req_id = client.send("pull_chunk", id=info.id, offset=next_req, length=length)
            in_flight[req_id] = (next_req, length)
            next_req += length
        if not client.sock.poll(timeout_ms):
            raise RobotTimeout(
                f"no reply from {client.cfg.robot}:{client.cfg.control_port} within "
                f"{client.cfg.timeout_s:g} s; {next_write} of {size} bytes of {info.id} are "
                f"kept in {part}: pull again to resume"
            )
        # not RobotClient.recv: it copies every frame, and a chunk frame is 1 MiB that is
        # only hashed and written, which a zero-copy view of ZeroMQ's buffer does as well
        frames = client.sock.recv_multipart(copy=False)
        reply = decode_reply(frames[0].bytes)
        if reply.id not in in_flight:
            continue  # a late answer to a request of an earlier operation
        offset, length = in_flight.pop(reply.id)
        if not reply.ok:
            assert reply.error is not None
            raise RobotError(reply.error.code, reply.error.message)
        data = frames[1].buffer if len(frames) == 2 else memoryview(b"")
        result = reply.result if isinstance(reply.result, dict) else {}
        if result.get("offset") != offset or len(data) != length:
            raise PullError(
                f"{info.id}: asked for {length} bytes at {offset}, the robot sent "
                f"{len(data)} at {result.get('offset')} (did the session change?)"
            )
        received += length
        arrived[offset] = data
        while next_write in arrived:
            data = arrived.pop(next_write)
            _pwrite_all(fd, data, next_write)
            hasher.update(data)
            next_write += len(data)
            if progress is not None:
                progress(next_write, size)
    return received


def pull_session(
    client: RobotClient,
    session_id: str,
    dest: Path,
    *,
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    window: int = DEFAULT_WINDOW,
    delete_remote: bool = False,
    progress: ProgressFn | None = None,
    force: bool = False,
) -> PullResult:
    """Download one session into ``dest/<id>``, resuming a part file of the same archive.

    Raises ``RobotError`` (the robot refused: unknown or still recording session),
    ``RobotTimeout`` (no reply: the part file stays, pull again to resume) or
    ``PullError`` (digest mismatch: the part files were discarded).
    With ``delete_remote``, the robot's session is deleted once the local copy is
    verified and unpacked, never before. A session already pulled from an archive
    with the robot's digest, whose pulled files are unchanged, is not fetched again
    unless ``force`` or ``delete_remote`` (``skipped`` in the result).
    """
    if not 1 <= chunk_bytes <= MAX_CHUNK_BYTES:
        raise ValueError(f"chunk size must be 1 to {MAX_CHUNK_BYTES} bytes, not {chunk_bytes}")
    if window < 1:
        raise ValueError(f"window must be at least 1, not {window}")
    dest = Path(dest)
    validate_session_id(session_id)
    info = open_archive(client, session_id)
    if info.id != session_id:
        raise PullError(f"asked for session {session_id}, the robot offers {info.id}")
    part, sidecar_path = partial_paths(dest, session_id)
    # with delete_remote it is fetched and checked again: the robot's copy goes only
    # after a full digest check, not after a stat of the local files
    if not (force or delete_remote) and pulled.unchanged(dest / session_id, info.sha256):
        return _skipped(info, dest)
    part.parent.mkdir(parents=True, exist_ok=True)

    t0 = time.monotonic()
    with _locked_part(part) as fd:
        hasher, resumed = _resume_or_start(fd, sidecar_path, info, chunk_bytes)
        if progress is not None:
            progress(resumed, info.size)
        sent = _transfer(
            client,
            info,
            fd,
            hasher,
            resumed,
            chunk_bytes=chunk_bytes,
            window=window,
            progress=progress,
            part=part,
        )
        t1 = time.monotonic()
        _check_digest(hasher.hexdigest(), info, resumed, part, sidecar_path)
        # verified again by verify_and_unpack, reading the file back: what is unpacked
        # is what is on the disk, not what went through our hasher
        folder = verify_and_unpack(part, info.sha256, dest)
        _discard(part, sidecar_path)
    t2 = time.monotonic()
    if delete_remote:
        _delete_remote(client, session_id, folder)
    return PullResult(
        id=session_id,
        path=str(folder),
        bytes=info.size,
        sha256=info.sha256,
        resumed_from=resumed,
        sent_bytes=sent,
        deleted_remote=delete_remote,
        transfer_s=t1 - t0,
        verify_s=t2 - t1,
    )


def _skipped(info: ArchiveInfo, dest: Path) -> PullResult:
    """The result for a session already pulled from this archive, its files unchanged."""
    return PullResult(
        id=info.id,
        path=str(dest / info.id),
        bytes=info.size,
        sha256=info.sha256,
        resumed_from=0,
        sent_bytes=0,
        deleted_remote=False,
        transfer_s=0.0,
        verify_s=0.0,
        skipped=True,
    )


def _resume_or_start(
    fd: int, sidecar_path: Path, info: ArchiveInfo, chunk_bytes: int
) -> tuple[Any, int]:
    """(running SHA-256, bytes kept) of the part file: its prefix when it is one of this
    archive, else nothing (and a new sidecar)."""
    have = os.fstat(fd).st_size
    sc = _read_sidecar(sidecar_path)
    same = sc is not None and (sc.id, sc.size, sc.sha256) == (info.id, info.size, info.sha256)
    if same and have <= info.size:  # a longer one cannot be a prefix of this archive
        hasher, resumed = _hash_prefix(fd, have)
    else:
        hasher, resumed = hashlib.sha256(), 0
    if resumed == 0:
        # a fresh download: the sidecar goes to disk before the first byte
        os.ftruncate(fd, 0)
        sidecar = Sidecar(
            format=SIDECAR_FORMAT,
            id=info.id,
            size=info.size,
            sha256=info.sha256,
            chunk_bytes=chunk_bytes,
        )
        write_atomic(sidecar_path, msgspec.json.encode(sidecar) + b"\n")
    elif have != resumed:
        os.ftruncate(fd, resumed)
    return hasher, resumed


def _check_digest(
    digest: str, info: ArchiveInfo, resumed: int, part: Path, sidecar_path: Path
) -> None:
    """A download whose digest is not the robot's is discarded, to start afresh next time."""
    if digest == info.sha256:
        return
    _discard(part, sidecar_path)
    raise PullError(
        f"{info.id}: SHA-256 mismatch after download: expected {info.sha256}, got "
        f"{digest} (the part file"
        + (f", resumed at byte {resumed}," if resumed else "")
        + " was corrupt); the partial download was discarded: pull again to "
        "download it from scratch"
    )


def _delete_remote(client: RobotClient, session_id: str, folder: Path) -> None:
    """Delete the robot's copy of a session pulled and verified in ``folder``."""
    from station.client import RobotError

    try:
        client.call("session_delete", id=session_id)
    except RobotError as e:
        raise RobotError(
            e.code,
            f"{session_id} is pulled and verified in {folder}, but deleting it on "
            f"the robot failed: {e.message}",
        ) from None


def pullable_sessions(client: RobotClient) -> tuple[list[str], list[str]]:
    """Ids of the robot's closed or recovered sessions (never the one recording), and
    the refusals: one line for each row that is not a session summary or whose id
    the robot itself would not accept (``../../victim``: it would name a file outside
    the destination)."""
    rows = client.call("session_list")
    ids: list[str] = []
    refused: list[str] = []
    for row in rows if isinstance(rows, list) else [rows]:
        try:
            s = msgspec.convert(row, type=SessionSummary)
            validate_session_id(s.id)
        except (msgspec.ValidationError, SessionIdError) as e:
            refused.append(f"the robot listed a bad session: {str(e)[:200]}")
            continue
        if s.state in ("closed", "recovered"):
            ids.append(s.id)
    return ids, refused


def results_json(results: list[PullResult]) -> str:
    return json.dumps([r.to_json() for r in results], indent=2)
