"""``station keys pin HOST``: fetch the robot's public key, show its fingerprint, pin it.

Trust on first use, as ssh does: the key comes over plain TCP (robotd's
``server.key_port``), so the operator compares the fingerprint shown with the
one ``robotd keys show`` prints on the robot before saying yes. A pinned key
that differs from the one fetched is never replaced without ``--force``.
"""

from __future__ import annotations

import re
import socket
from pathlib import Path

from shared.atomic import write_atomic
from shared.errors import UserError
from shared.keys import KeyFileError, fingerprint, load_public, public_key_file

MAX_KEY_FILE_BYTES = 4096
_PUBLIC = re.compile(rb'^\s*public-key\s*=\s*"([0-9A-Za-z.\-:+=^!/*?&<>()\[\]{}@%$#]{40})"', re.M)


class PinError(UserError, ValueError):
    """A one-line reason the key could not be fetched or pinned."""


def fetch_robot_key(host: str, port: int, timeout_s: float = 5.0) -> bytes:
    """The robot's z85 public key from its key port; PinError saying what failed."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as s:
            data = b""
            while len(data) <= MAX_KEY_FILE_BYTES:
                chunk = s.recv(MAX_KEY_FILE_BYTES + 1 - len(data))
                if not chunk:
                    break
                data += chunk
    except socket.gaierror as e:
        raise PinError(f"cannot resolve the robot's name {host!r}: {e}") from None
    except ConnectionRefusedError:
        raise PinError(
            f"{host}:{port}: connection refused (robotd not running, or server.key_port is off)"
        ) from None
    except OSError as e:
        raise PinError(f"{host}:{port}: {e}") from None
    m = _PUBLIC.search(data[:MAX_KEY_FILE_BYTES])
    if m is None or len(data) > MAX_KEY_FILE_BYTES:
        raise PinError(f"{host}:{port}: did not send a robot public key")
    return m.group(1)


def pinned_key(path: Path) -> bytes | None:
    if not path.exists():
        return None
    try:
        return load_public(path)
    except KeyFileError:
        return None


def pin(path: Path, key: bytes, *, force: bool) -> str:
    """Write the key to ``path``; what happened, in words. PinError if a different one is there."""
    old = pinned_key(path)
    if old == key:
        return f"{path}: already pinned ({fingerprint(key)})"
    if old is not None and not force:
        raise PinError(
            f"{path}: a DIFFERENT robot key is pinned ({fingerprint(old)}); the robot now "
            f"shows {fingerprint(key)}. If the robot's key was really replaced, pin again "
            "with --force"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, public_key_file(key))
    return f"pinned {fingerprint(key)} in {path}"
