"""A session folder served as one tar archive that never exists on the robot's disk.

The station downloads a session as a single file, in chunks at any offset (so a
broken transfer resumes where it stopped), and checks it with SHA-256 end to
end. Writing that archive on the robot would need as much free space again as
the session itself, on an SD card that recording may have just filled, so the
archive is *virtual*: ``ArchiveLayout`` knows where every tar header, every
file's data, every padding block and the end-of-archive blocks sit, and
``read(offset, length)`` assembles any byte range from the headers (kept in
memory, a few hundred bytes per file) and the needed ranges of the files.

The byte stream is a fixed function of the session: members in sorted name
order under a top directory named after the session id, headers made by
``tarfile.TarInfo.tobuf`` (POSIX pax/ustar) with owner, group, mode and mtime
set to constants or taken from the manifest, never from the filesystem. So a
second layout of the same session, by this or a restarted daemon, yields the
same bytes and the same digest, and a download can resume across a restart.

Included: every regular file directly in the folder except dotfiles (the
``.reserve`` placeholder, temporaries of ``write_atomic``, and this module's
digest cache). Symlinks, subfolders and special files are left out, so nothing
outside the folder can be served.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
import hashlib
import json
import os
import shutil
import stat
import sys
import tarfile
import tempfile
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import msgspec

from shared import pulled
from shared.atomic import fsync_dir, write_atomic
from shared.errors import UserError
from shared.session import MANIFEST, Manifest, SessionIdError, validate_session_id

# Bump when anything that shapes the bytes changes: cached digests then stop matching.
ARCHIVE_FORMAT_VERSION = 1
DIGEST_CACHE = ".archive-sha256.json"
CHUNK = 1 << 20  # what archive_sha256 reads at a time: memory stays at about this much

_BLOCK = tarfile.BLOCKSIZE
_RECORD = tarfile.RECORDSIZE  # tarfile pads the end to this; so do we, to match its output
_FILE_MODE = 0o644
_DIR_MODE = 0o755
_MAX_USTAR_MTIME = 8**11 - 1  # beyond this tobuf would add a pax mtime record
_OPEN_FLAGS = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)


class ArchiveError(UserError, ValueError):
    pass


@dataclass(frozen=True)
class Member:
    """One file of the archive: where its header and data sit, and what the file was."""

    name: str  # name in the archive: "<session id>/<file name>"
    path: Path  # the file on disk
    size: int
    header_offset: int
    data_offset: int
    header: bytes  # tar header block(s), pax extended header included when needed
    # The file as it was when the layout was made; a read checks it still is.
    dev: int
    ino: int
    mtime_ns: int
    ctime_ns: int


@dataclass(frozen=True)
class ArchiveLayout:
    session_id: str
    folder: Path
    size: int  # total archive bytes
    dir_header: bytes  # the "<session id>/" directory entry at offset 0
    members: tuple[Member, ...]

    def read(self, offset: int, length: int) -> bytes:
        """Bytes [offset, offset + length) of the archive, short at the end like a file read.

        Only the overlapping ranges of the overlapping files are read; headers come
        from memory; padding and end blocks are the zeros the buffer starts with.
        """
        if offset < 0 or length < 0:
            raise ValueError(f"bad range: offset {offset}, length {length}")
        start = min(offset, self.size)
        end = min(offset + length, self.size)
        buf = bytearray(end - start)
        view = memoryview(buf)
        _copy_bytes(view, start, end, self.dir_header, 0)
        for m in self.members:
            if m.data_offset + m.size <= start:
                continue
            if m.header_offset >= end:
                break
            _copy_bytes(view, start, end, m.header, m.header_offset)
            lo = max(start, m.data_offset)
            hi = min(end, m.data_offset + m.size)
            if lo < hi:
                _read_member(m, lo - m.data_offset, view[lo - start : hi - start])
        return bytes(buf)


def _copy_bytes(view: memoryview, start: int, end: int, data: bytes, at: int) -> None:
    lo = max(start, at)
    hi = min(end, at + len(data))
    if lo < hi:
        view[lo - start : hi - start] = data[lo - at : hi - at]


def _changed(path: Path, why: str) -> ArchiveError:
    return ArchiveError(f"session changed while being served: {path}: {why}")


def _open_checked(m: Member) -> int:
    """Open a member's file, refusing one that is no longer the file the layout saw."""
    try:
        fd = os.open(m.path, _OPEN_FLAGS)
    except FileNotFoundError:
        raise _changed(m.path, "file is gone") from None
    except OSError as e:
        if e.errno == errno.ELOOP:  # a symlink put in its place: never followed
            raise _changed(m.path, "replaced by a symlink") from None
        raise
    st = os.fstat(fd)
    why = None
    if not stat.S_ISREG(st.st_mode) or (st.st_dev, st.st_ino) != (m.dev, m.ino):
        why = "replaced by another file"
    elif st.st_size != m.size:
        why = f"size {m.size} -> {st.st_size}"
    elif st.st_mtime_ns != m.mtime_ns:
        why = "modified"
    if why is not None:
        os.close(fd)
        raise _changed(m.path, why)
    return fd


def _read_member(m: Member, pos: int, into: memoryview) -> None:
    with open(_open_checked(m), "rb", buffering=0) as f:
        f.seek(pos)
        done = 0
        while done < len(into):
            n = f.readinto(into[done:])
            if not n:
                raise _changed(m.path, f"ends before its size {m.size}")
            done += n


def _tar_mtime(manifest: Manifest) -> int:
    """The time stamped on every member: when the session stopped (or started), per its manifest.

    Taken from the manifest, not from the files, so that touching a file does not
    change the archive; it is the robot's wall clock, which may be wrong.
    """
    for text in (manifest.wall_clock_stop, manifest.wall_clock_start):
        if not text:
            continue
        try:
            when = dt.datetime.fromisoformat(text)
        except ValueError:
            continue
        if when.tzinfo is None:  # never the local zone: the bytes must not depend on it
            when = when.replace(tzinfo=dt.UTC)
        return min(max(int(when.timestamp()), 0), _MAX_USTAR_MTIME)
    return 0


def _header(name: str, size: int, mtime: int, *, directory: bool = False) -> bytes:
    info = tarfile.TarInfo(name)
    info.size = size
    info.mtime = mtime
    info.type = tarfile.DIRTYPE if directory else tarfile.REGTYPE
    info.mode = _DIR_MODE if directory else _FILE_MODE
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info.tobuf(tarfile.PAX_FORMAT, "utf-8", "surrogateescape")


def _read_manifest(path: Path, seen: os.stat_result) -> Manifest:
    """The manifest, from the very file the folder scan saw (not a replacement of it)."""
    try:
        fd = os.open(path, _OPEN_FLAGS)
    except FileNotFoundError:
        raise _changed(path, "file is gone") from None
    with open(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns) != (
            seen.st_dev,
            seen.st_ino,
            seen.st_size,
            seen.st_mtime_ns,
        ):
            raise _changed(path, "replaced while the layout was made")
        data = f.read()
    try:
        return msgspec.json.decode(data, type=Manifest)
    except msgspec.DecodeError as e:  # ValidationError included
        raise ArchiveError(f"{path}: bad manifest: {e}") from None


def archive_layout(folder: Path, only: Collection[str] | None = None) -> ArchiveLayout:
    """Lay out the archive of a session folder: every header and offset, no file data read.

    ``only``: the names of the files to include (the station checks the files a
    pull brought, not what it made beside them); default every file.

    The caller serves only closed sessions; a file that changes afterwards makes
    ``read`` raise ``ArchiveError`` rather than serve bytes the digest does not cover.
    """
    folder = Path(folder)
    found: list[tuple[bytes, str, os.stat_result]] = []
    with os.scandir(folder) as it:
        for entry in it:
            if entry.name.startswith(".") or not entry.is_file(follow_symlinks=False):
                continue
            if only is not None and entry.name not in only:
                continue
            found.append((os.fsencode(entry.name), entry.name, entry.stat(follow_symlinks=False)))
    found.sort()  # by the names' bytes: the same order whatever the locale
    stats = {name: st for _key, name, st in found}
    if MANIFEST not in stats:
        raise ArchiveError(f"{folder}: no {MANIFEST} (is this a session folder?)")
    manifest = _read_manifest(folder / MANIFEST, stats[MANIFEST])
    try:
        session_id = validate_session_id(manifest.id)
    except SessionIdError as e:
        raise ArchiveError(f"{folder / MANIFEST}: {e}") from None
    mtime = _tar_mtime(manifest)

    dir_header = _header(session_id, 0, mtime, directory=True)
    offset = len(dir_header)
    members = []
    for _key, name, st in found:
        header = _header(f"{session_id}/{name}", st.st_size, mtime)
        data_offset = offset + len(header)
        members.append(
            Member(
                name=f"{session_id}/{name}",
                path=folder / name,
                size=st.st_size,
                header_offset=offset,
                data_offset=data_offset,
                header=header,
                dev=st.st_dev,
                ino=st.st_ino,
                mtime_ns=st.st_mtime_ns,
                ctime_ns=st.st_ctime_ns,
            )
        )
        offset = data_offset + -(-st.st_size // _BLOCK) * _BLOCK
    offset += 2 * _BLOCK  # end-of-archive marker
    size = -(-offset // _RECORD) * _RECORD
    return ArchiveLayout(session_id, folder, size, dir_header, tuple(members))


def _cache_key(layout: ArchiveLayout, files: list[list[Any]]) -> dict[str, Any]:
    """What the digest is a function of, as far as a stat can tell.

    Names and sizes, plus mtime, ctime and inode as the proxy for contents (ctime
    catches a file rewritten with its old mtime put back); the format version and
    the Python version, since the headers come from the standard library's tarfile.
    """
    return {
        "format": ARCHIVE_FORMAT_VERSION,
        "python": list(sys.version_info[:2]),
        "session_id": layout.session_id,
        "size": layout.size,
        "files": files,
    }


def _files_then(layout: ArchiveLayout) -> list[list[Any]]:
    return [[m.name, m.size, m.mtime_ns, m.ctime_ns, m.ino] for m in layout.members]


def _files_now(layout: ArchiveLayout) -> list[list[Any]]:
    out: list[list[Any]] = []
    for m in layout.members:
        try:
            st = os.stat(m.path, follow_symlinks=False)
        except FileNotFoundError:
            raise _changed(m.path, "file is gone") from None
        out.append([m.name, st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino])
    return out


def archive_sha256(layout: ArchiveLayout, *, cache: bool = True) -> str:
    """SHA-256 of the whole archive, streamed once in ``CHUNK`` pieces.

    Reading a whole session off an SD card takes a while, so with ``cache`` the digest
    is kept in a dotfile in the session folder, keyed by the files' names, sizes and
    times: pulling an unchanged session again costs a few ``stat`` calls. The cache
    is written only if no file changed while it was being read, and a failure to
    write it (read-only or full disk) only costs the next pull a re-read.
    """
    key = _cache_key(layout, _files_then(layout))
    cache_path = layout.folder / DIGEST_CACHE
    if cache:
        try:
            entry = json.loads(cache_path.read_bytes())
            if entry.get("key") == key and isinstance(entry.get("sha256"), str):
                return str(entry["sha256"])
        except (OSError, ValueError, AttributeError):
            pass  # no cache, or not one we can trust: compute
    h = hashlib.sha256()
    for offset in range(0, layout.size, CHUNK):
        h.update(layout.read(offset, CHUNK))
    digest = h.hexdigest()
    if cache and _cache_key(layout, _files_now(layout)) == key:
        with contextlib.suppress(OSError):  # read-only or full disk: the next pull re-reads
            write_atomic(cache_path, json.dumps({"key": key, "sha256": digest}).encode() + b"\n")
    return digest


def _check_members(archive: Path, tf: tarfile.TarFile) -> tuple[str, list[tarfile.TarInfo]]:
    """The session id and the members, if every member is a plain file or folder inside it."""
    try:
        members = tf.getmembers()
    except (tarfile.TarError, EOFError) as e:
        raise ArchiveError(f"{archive}: unreadable or truncated archive: {e}") from None
    if not members:
        raise ArchiveError(f"{archive}: empty archive")
    top = PurePosixPath(members[0].name).parts[0] if members[0].name else ""
    try:
        validate_session_id(top)
    except SessionIdError:
        raise ArchiveError(f"{archive}: unsafe member {members[0].name!r}") from None
    seen: set[str] = set()
    for m in members:
        path = PurePosixPath(m.name)
        parts = path.parts
        if (
            path.is_absolute()
            or not parts
            or parts[0] != top
            or any(p in ("..", ".", "") for p in parts)
            or "\\" in m.name
            or not (m.isfile() or m.isdir())
            or (len(parts) == 1 and not m.isdir())
            or len(parts) > 2  # a session is one flat folder: nothing inside the station's
            or (len(parts) == 2 and not m.isfile())
        ):
            raise ArchiveError(
                f"{archive}: unsafe member {m.name!r} (only files and folders inside {top}/)"
            )
        if str(path) in seen:
            raise ArchiveError(f"{archive}: member {m.name!r} appears twice")
        seen.add(str(path))
    if f"{top}/{MANIFEST}" not in seen:
        raise ArchiveError(f"{archive}: no {top}/{MANIFEST}: not a session archive")
    return top, members


def _check_end(archive: Path, tf: tarfile.TarFile) -> None:
    """tarfile stops quietly at a cut between members; a whole archive ends in two zero blocks."""
    with open(archive, "rb") as f:
        f.seek(tf.offset)
        if f.read(2 * _BLOCK) != bytes(2 * _BLOCK):
            raise ArchiveError(f"{archive}: truncated archive (no end-of-archive marker)")


def _fsync_tree(root: Path) -> None:
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(Path(dirpath))


def _open_tar(archive: Path) -> tarfile.TarFile:
    try:
        return tarfile.open(archive, mode="r:", encoding="utf-8", errors="surrogateescape")
    except (tarfile.TarError, EOFError) as e:
        raise ArchiveError(f"{archive}: not a tar archive: {e}") from None


def verify_and_unpack(archive: Path, expected_sha256: str, dest_dir: Path) -> Path:
    """Check a downloaded session archive and unpack it to ``dest_dir/<session id>``.

    Nothing is unpacked unless the digest matches. The archive is extracted into a
    temporary folder beside the destination and flushed to disk; a new session
    folder is then renamed into place, and an existing one gets the archive's files
    merged in (``shared.pulled.install``): the station's own files there
    (``groundtruth/``, ...) stay. ``<id>/.pulled.json`` records the digest.
    Returns the session folder.
    """
    archive = Path(archive)
    dest_dir = Path(dest_dir)
    expected = expected_sha256.strip().lower()
    if len(expected) != 64 or any(c not in "0123456789abcdef" for c in expected):
        raise ArchiveError(f"{archive}: expected digest {expected_sha256!r} is not a SHA-256")
    with open(archive, "rb") as f:
        got = hashlib.file_digest(f, "sha256").hexdigest()
        size = f.tell()
    if got != expected:
        raise ArchiveError(
            f"{archive}: SHA-256 mismatch ({size} bytes): expected {expected}, got {got}"
            " (corrupt or incomplete download)"
        )

    with _open_tar(archive) as tf:
        session_id, members = _check_members(archive, tf)
        _check_end(archive, tf)
        dest_dir.mkdir(parents=True, exist_ok=True)
        target = dest_dir / session_id
        staging = Path(tempfile.mkdtemp(dir=dest_dir, prefix=f".{session_id}.unpack-"))
        try:
            try:
                tf.extractall(staging, members=members, filter="data")
            except (tarfile.TarError, EOFError) as e:
                raise ArchiveError(f"{archive}: cannot unpack: {e}") from None
            new = staging / session_id
            _fsync_tree(new)
            try:
                pulled.install(new, target, session_id=session_id, sha256=expected, size=size)
            except pulled.MergeError as e:
                raise ArchiveError(str(e)) from None
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    return target
