"""The robot's public key, served in plain text so that a station can pin it (as ssh does).

CurveZMQ gives a client no way to learn the server's key: it must know it
before the handshake. ``station keys pin HOST`` fetches it from this port and
shows its fingerprint, which the operator compares with ``robotd keys show``
on the robot before accepting; nothing secret is served, and a peer gets the
key and the end of the stream, nothing else. Connections are capped like
the control link's (``server.max_peers``) and each lasts at most a second.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

from shared.keys import public_key_file

log = logging.getLogger("robotd.keys")

WRITE_TIMEOUT_S = 1.0


class KeyServer:
    def __init__(self, public: bytes, bind: str, port: int, max_peers: int) -> None:
        self.text = public_key_file(public)
        self.bind = bind
        self.port = port
        self.max_peers = max_peers
        self.active = 0

    async def _serve_one(self, _r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        self.active += 1
        try:
            if self.active <= self.max_peers:
                w.write(self.text)
                with contextlib.suppress(OSError, TimeoutError):
                    await asyncio.wait_for(w.drain(), WRITE_TIMEOUT_S)
        finally:
            self.active -= 1
            w.close()

    async def serve(self) -> None:
        try:
            server = await asyncio.start_server(self._serve_one, self.bind, self.port)
        except OSError as e:  # the control link does not need this: say so and go on
            log.error("cannot offer the public key on port %d (server.key_port): %s", self.port, e)
            return
        log.info(
            "robot public key offered on tcp://%s:%d (for station keys pin)", self.bind, self.port
        )
        async with server:
            await server.serve_forever()
