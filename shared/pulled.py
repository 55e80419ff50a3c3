"""What a pull leaves in a session folder on the station, and how it lands there.

A pulled session folder holds the robot's files (the archive's members) and
whatever the station made in it since (``groundtruth/``, reports, ...). A pull
must never delete the latter, so a verified archive is *merged* in: each of
its files replaces the file of the same name, a file that the previous pull
brought and this archive no longer has is removed, and everything else stays.

``.pulled.json`` (a dotfile: never part of an archive) records what the
robot sent: the session id, the archive's SHA-256 and size, and each pulled
file's name, size, mtime and inode as it was installed. ``station verify``
re-lays out those files as the robot's archive and checks the digest;
``station pull`` skips a session whose record matches the robot's digest and
whose files still stat the same (``--force`` fetches it again).

A merge is not one rename, so the record is removed before the first file is
replaced and written again after the last: after a crash in between the folder
has no record, is not "pulled and verified", and the next pull fetches it.
"""

from __future__ import annotations

import os
from pathlib import Path

import msgspec

from shared.atomic import fsync_dir, write_atomic
from shared.errors import UserError

PULLED = ".pulled.json"
PULLED_FORMAT = 1


class PulledFile(msgspec.Struct, array_like=True):
    size: int
    mtime_ns: int
    ino: int


class PulledRecord(msgspec.Struct, forbid_unknown_fields=True):
    format: int
    id: str
    sha256: str
    size: int  # archive bytes
    files: dict[str, PulledFile]


class MergeError(UserError, ValueError):
    """The archive cannot be merged into the folder (a name clash with a station folder)."""


def read_record(folder: Path) -> PulledRecord | None:
    try:
        return msgspec.json.decode((Path(folder) / PULLED).read_bytes(), type=PulledRecord)
    except (OSError, msgspec.DecodeError):
        return None  # never pulled, or a record we cannot trust: not verified


def _stat(path: Path) -> PulledFile:
    st = os.stat(path, follow_symlinks=False)
    return PulledFile(st.st_size, st.st_mtime_ns, st.st_ino)


def unchanged(folder: Path, sha256: str) -> bool:
    """Pulled from an archive with this digest, and every pulled file still stats the same."""
    rec = read_record(folder)
    if rec is None or rec.sha256 != sha256:
        return False
    try:
        return all(_stat(Path(folder) / n) == f for n, f in rec.files.items())
    except OSError:
        return False


def install(new: Path, target: Path, *, session_id: str, sha256: str, size: int) -> None:
    """Put the unpacked, verified folder ``new`` in place as ``target``, keeping the
    station's own files in an existing ``target``. ``new`` is consumed."""
    names = sorted(p.name for p in new.iterdir())
    if not target.exists() and not target.is_symlink():
        _write_record(new, session_id, sha256, size, names)
        os.rename(new, target)
        fsync_dir(target.parent)
        return
    if target.is_symlink() or not target.is_dir():
        raise MergeError(f"{target}: exists and is not a folder")
    clash = [n for n in names if (target / n).is_dir() or (target / n).is_symlink()]
    if clash:
        raise MergeError(f"{target}: {', '.join(clash)} would replace a folder or link there")
    old = read_record(target)
    (target / PULLED).unlink(missing_ok=True)
    fsync_dir(target)
    for n in names:
        os.replace(new / n, target / n)
    if old is not None:
        for n in set(old.files) - set(names):
            path = target / n
            if path.is_file() and not path.is_symlink() and _stat(path) == old.files[n]:
                path.unlink()  # ours, unchanged, and gone from the robot's copy
    fsync_dir(target)
    _write_record(target, session_id, sha256, size, names)


def _write_record(folder: Path, session_id: str, sha256: str, size: int, names: list[str]) -> None:
    rec = PulledRecord(
        format=PULLED_FORMAT,
        id=session_id,
        sha256=sha256,
        size=size,
        files={n: _stat(folder / n) for n in names},
    )
    write_atomic(folder / PULLED, msgspec.json.encode(rec) + b"\n")
