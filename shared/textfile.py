"""Read a user's text file (config, survey, script, parameters) with errors that name it."""

from __future__ import annotations

from pathlib import Path


def read_user_text(path: Path, what: str, error: type[Exception]) -> str:
    """The file's text; a missing file, a folder or a binary file raises ``error`` naming it."""
    try:
        return Path(path).read_text()
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise error(f"{path}: is a folder, not a {what}") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file") from None
