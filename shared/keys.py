"""CurveZMQ key pairs, stored like SSH keys: ``NAME.key`` (public) and ``NAME.key_secret``.

The robot keeps its own pair and a folder of authorized station public keys;
the station keeps its own pair and pins the robot's public key. The files are
pyzmq's ``zmq.auth`` certificate format.
"""

from __future__ import annotations

import os
from pathlib import Path

import zmq.auth


class KeyFileError(ValueError):
    """A key file that is missing or unreadable; the message says which and what to do."""


def init_keys(folder: Path, name: str, *, force: bool = False) -> tuple[Path, Path]:
    """Create NAME.key and NAME.key_secret in folder (0700); refuse to overwrite unless forced."""
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    public, secret = folder / f"{name}.key", folder / f"{name}.key_secret"
    if (public.exists() or secret.exists()) and not force:
        raise KeyFileError(f"{secret}: a key pair exists already (use --force to replace it)")
    pub_path, sec_path = zmq.auth.create_certificates(str(folder), name)
    os.chmod(sec_path, 0o600)
    return Path(pub_path), Path(sec_path)


def load_secret(path: Path) -> tuple[bytes, bytes]:
    """(public, secret) from a NAME.key_secret file."""
    try:
        public, secret = zmq.auth.load_certificate(str(path))
    except (OSError, ValueError) as e:
        raise KeyFileError(f"{path}: cannot read the key pair ({e})") from None
    if secret is None:
        raise KeyFileError(f"{path}: holds no secret key (is it the public .key file?)")
    return public, secret


def load_public(path: Path) -> bytes:
    try:
        public, _ = zmq.auth.load_certificate(str(path))
    except (OSError, ValueError) as e:
        raise KeyFileError(f"{path}: cannot read the public key ({e})") from None
    return public
