"""A cap on the TCP connections one ZeroMQ listening socket holds.

ZeroMQ accepts every connection it is offered and has no option to limit
how many; each one holds a file descriptor until its handshake fails or times
out (``HANDSHAKE_IVL``), so a peer that opens connections faster than that
(no key needed) can take every descriptor the daemon has. This watches the
socket's monitor events: an accepted connection beyond ``max_peers`` is shut
down at once (``shutdown(2)`` on its descriptor: ZeroMQ then sees the end of
the stream and closes it itself, so the descriptor is never closed behind its
back), and handshake failures are logged, rate-limited, because they are what
a station with the wrong pinned robot key, or a plaintext peer, looks like.
"""

from __future__ import annotations

import logging
import socket
import time

import zmq
import zmq.asyncio
from zmq.utils.monitor import recv_monitor_message

log = logging.getLogger("robotd.server")

LOG_EVERY_S = 10.0
_EVENTS = (
    zmq.EVENT_ACCEPTED
    | zmq.EVENT_DISCONNECTED
    | zmq.EVENT_CLOSED
    | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
    | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
    | zmq.EVENT_HANDSHAKE_FAILED_AUTH
)
_FAILED: dict[int, str] = {
    zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL: "handshake failed",
    zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: "handshake failed (not CurveZMQ with this robot's key: "
    "a plaintext peer, or a station that pinned another robot key)",
    zmq.EVENT_HANDSHAKE_FAILED_AUTH: "handshake refused (station key not authorized)",
}


def _shut_down(fd: int, port: int) -> bool:
    """Shut down the TCP connection on ``fd`` if it is one on our ``port``; True if done."""
    try:
        s = socket.socket(fileno=fd)
    except OSError:
        return False  # closed meanwhile, or not a socket
    try:
        if s.type != socket.SOCK_STREAM or s.getsockname()[1] != port:
            return False  # the number was reused for something else meanwhile
        s.shutdown(socket.SHUT_RDWR)
        return True
    except OSError:
        return False
    finally:
        s.detach()  # the descriptor stays ZeroMQ's to close


class PeerLimit:
    def __init__(self, sock: zmq.asyncio.Socket, name: str, port: int, max_peers: int) -> None:
        self.name = name
        self.port = port
        self.max_peers = max_peers
        self.sock = sock
        self.monitor = sock.get_monitor_socket(_EVENTS)
        self.open: set[int] = set()
        self.refused = 0
        self.failed = 0
        self._last_log: dict[str, float] = {}

    def _log(self, what: str, text: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last_log.get(what, -LOG_EVERY_S) >= LOG_EVERY_S:
            self._last_log[what] = now
            log.warning(text, *args)

    async def run(self) -> None:
        while True:
            ev = await recv_monitor_message(self.monitor)
            event, fd = ev["event"], int(ev["value"])
            if event == zmq.EVENT_ACCEPTED:
                if len(self.open) >= self.max_peers and _shut_down(fd, self.port):
                    self.refused += 1
                    self._log(
                        "full",
                        "%s: %d connections already (server.max_peers): refusing more "
                        "(%d refused so far)",
                        self.name,
                        self.max_peers,
                        self.refused,
                    )
                else:
                    self.open.add(fd)
            elif event in (zmq.EVENT_DISCONNECTED, zmq.EVENT_CLOSED):
                self.open.discard(fd)
            elif event in _FAILED:
                self.failed += 1
                self._log(str(event), "%s: %s (%d so far)", self.name, _FAILED[event], self.failed)

    def close(self) -> None:
        # without disable_monitor first, the socket's close never completes (nor frees its port)
        self.sock.disable_monitor()
        self.monitor.close(0)
