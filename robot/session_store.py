"""The robot's sessions folder as the control link sees it: list, look up, delete.

Session ids arrive from the network, so every lookup validates the id and
checks that the resolved folder is inside the sessions folder.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from shared.protocol import ErrorCode, ProtocolError, SessionSummary
from shared.session import MANIFEST, Manifest, SessionIdError, read_manifest, validate_session_id


def session_folder(sessions_dir: Path, session_id: str) -> Path:
    """The folder of an existing session; ProtocolError(NOT_FOUND / INVALID_ARGS) otherwise."""
    try:
        validate_session_id(session_id)
    except SessionIdError as e:
        raise ProtocolError(ErrorCode.INVALID_ARGS, str(e)) from None
    root = sessions_dir.resolve()
    folder = (root / session_id).resolve()
    if folder.parent != root or not (folder / MANIFEST).is_file():
        raise ProtocolError(ErrorCode.NOT_FOUND, f"no session {session_id!r}")
    return folder


def summary(m: Manifest) -> SessionSummary:
    end = m.stop_ns if m.stop_ns is not None else m.start_ns
    return SessionSummary(
        id=m.id,
        label=m.label,
        state=m.state,
        records=m.counts.records,
        bytes=m.counts.bytes,
        wall_clock_start=m.wall_clock_start,
        duration_s=max(0.0, (end - m.start_ns) / 1e9),
    )


def list_sessions(sessions_dir: Path) -> list[SessionSummary]:
    out = []
    if sessions_dir.is_dir():
        for folder in sorted(sessions_dir.iterdir()):
            if (folder / MANIFEST).is_file():
                try:
                    out.append(summary(read_manifest(folder)))
                except ValueError:
                    continue  # a broken manifest is reported by session_info, not here
    return out


def delete_session(sessions_dir: Path, session_id: str, recording_id: str | None) -> None:
    folder = session_folder(sessions_dir, session_id)
    if session_id == recording_id:
        raise ProtocolError(ErrorCode.CONFLICT, f"session {session_id} is recording: stop it first")
    shutil.rmtree(folder)
