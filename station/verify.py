"""``station verify``: is a pulled session still what the robot sent?

The robot's archive is a fixed function of the session's files
(``shared.archive``), so the station lays out the files the pull brought
(``shared.pulled``) as the robot did and hashes them: the same SHA-256 as the
robot's means the same bytes. Files the station made beside them do not count.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from shared import pulled
from shared.archive import ArchiveError, archive_layout, archive_sha256
from shared.errors import InputError
from shared.session import SessionReader, session_dir


@dataclass(frozen=True)
class Verified:
    folder: Path
    ok: bool
    expected: str
    got: str
    problems: tuple[str, ...]  # what differs, file by file, when it can tell

    def line(self) -> str:
        if self.ok:
            return f"{self.folder}: OK: the robot's SHA-256 {self.expected}"
        why = "; ".join(self.problems) or "contents differ"
        return f"{self.folder}: DIFFERS from what the robot sent ({why})"


def verify_session(folder: Path) -> Verified:
    folder = session_dir(folder)
    rec = pulled.read_record(folder)
    if rec is None:
        raise InputError(
            f"{folder}: no readable {pulled.PULLED}: not a session pulled by this station "
            "(pull it again to get the robot's digest)"
        )
    problems = []
    for name, f in sorted(rec.files.items()):
        path = folder / name
        if not path.is_file() or path.is_symlink():
            problems.append(f"{name} is missing")
        elif path.stat().st_size != f.size:
            problems.append(f"{name} is {path.stat().st_size} bytes, was {f.size}")
    try:
        layout = archive_layout(folder, only=set(rec.files))
        got = archive_sha256(layout, cache=False)
    except ArchiveError as e:
        got = hashlib.sha256(b"").hexdigest()
        problems.append(str(e))
    if (folder / "records.log").is_file():
        SessionReader(folder).index()  # a damaged log gets its one warning line
    ok = got == rec.sha256 and not problems
    return Verified(folder, ok, rec.sha256, got, tuple(problems))
