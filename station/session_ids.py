"""Session ids as people type them: the whole id, a unique prefix of it, or a label."""

from __future__ import annotations

from collections.abc import Sequence

from shared.errors import InputError
from shared.protocol import SessionSummary


def resolve_session(rows: Sequence[SessionSummary], text: str) -> str:
    """The one session ``text`` names in ``rows`` (session_list's); ValueError otherwise.

    An exact id wins, then a unique id prefix, then a unique label.
    """
    ids = [r.id for r in rows]
    if text in ids:
        return text
    by_prefix = [i for i in ids if i.startswith(text)]
    by_label = [r.id for r in rows if r.label == text]
    for found in (by_prefix, by_label):
        if len(found) == 1:
            return found[0]
        if len(found) > 1:
            raise InputError(
                f"{text!r} names {len(found)} sessions ({', '.join(found[:5])}"
                f"{', ...' if len(found) > 5 else ''}): give more of the id"
            )
    raise InputError(f"no session on the robot has the id, id prefix or label {text!r}")


def resolve_all(rows: Sequence[SessionSummary], texts: list[str]) -> list[str]:
    return [resolve_session(rows, t) for t in texts]
