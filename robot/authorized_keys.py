"""The authorized station keys, as the CurveZMQ handshake consults them.

Each ``*.key`` file in the folder is read on its own: a malformed file, or one
holding a secret key, is reported (once per change) and ignored, and never
stops the other files from being read, so a removed key is gone at the next
reload whatever else the folder holds. A missing folder means nobody. The
handshake asks ``callback``; every refused key is logged with its fingerprint,
at most once a minute per key.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import zmq.auth

from shared.keys import fingerprint

log = logging.getLogger("robotd.keys")

#: A refused key is logged at most this often (a peer may retry many times a second).
REJECT_LOG_S = 60.0
#: At most this many different refused keys are remembered for the rate limit.
REJECT_MEMORY = 1024


def _signature(folder: Path) -> tuple[tuple[str, int, int], ...] | None:
    if not folder.is_dir():
        return None
    out = []
    for p in folder.glob("*.key"):
        try:
            st = p.stat()
        except OSError:
            continue
        out.append((p.name, st.st_mtime_ns, st.st_size))
    return tuple(sorted(out))


class AuthorizedKeys:
    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.keys: dict[bytes, str] = {}  # z85 public key -> file name
        self._sig: tuple[tuple[str, int, int], ...] | bool | None = False  # False: never read
        self._rejected: dict[bytes, float] = {}

    def reload(self) -> bool:
        """Re-read the folder if it changed; True when a key that was authorized no longer is."""
        sig = _signature(self.folder)
        if sig == self._sig:
            return False
        self._sig = sig
        keys: dict[bytes, str] = {}
        for name, _mtime, _size in sig or ():
            path = self.folder / name
            try:
                public, secret = zmq.auth.load_certificate(str(path))
            except (OSError, ValueError) as e:
                log.warning("%s: ignored, not a public key file (%s)", path, e)
                continue
            if secret is not None:
                log.warning("%s: ignored, it holds a SECRET key (authorize the .key file)", path)
                continue
            keys[public] = name
        removed = set(self.keys) - set(keys)
        self.keys = keys
        if sig is None:
            log.warning("no authorized-keys folder %s: nobody can connect", self.folder)
        elif not keys:
            log.warning("no valid authorized station keys in %s: nobody can connect", self.folder)
        else:
            log.info("%d authorized station key(s) in %s", len(keys), self.folder)
        for key in removed:
            log.warning("station key %s is no longer authorized", fingerprint(key))
        return bool(removed)

    def callback(self, _domain: str, client_key: bytes) -> bool:
        """pyzmq's credentials-provider hook: is this z85 key authorized?"""
        if client_key in self.keys:
            return True
        now = time.monotonic()
        last = self._rejected.get(client_key)
        if last is None or now - last >= REJECT_LOG_S:
            if len(self._rejected) >= REJECT_MEMORY:
                self._rejected.clear()
            self._rejected[client_key] = now
            log.warning(
                "refused station key %s: not in %s (authorize it with robotd keys authorize)",
                fingerprint(client_key),
                self.folder,
            )
        return False
