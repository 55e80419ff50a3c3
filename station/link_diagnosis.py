"""Why the robot does not answer: the station's view of its own link.

ZeroMQ hides connection trouble (it just keeps retrying), so a dead robot, a
wrong address, an unauthorized station and a wrong pinned robot key would
all look like the same timeout. The socket's monitor events tell them apart:

- no name resolution: found before connecting (``resolve``);
- refused: the TCP connect is refused (nobody listens on that port);
- no route / timeout: connects neither succeed nor get refused;
- connected, handshake refused by the robot (our key is not authorized);
- connected, handshake failed: the robot's key is not the one we pinned
  (or the peer is not robotd / speaks plaintext);
- up, then dropped while a reply was due, and ZeroMQ does not even try to
  reconnect: it gives a connection up for good only on a protocol error, which
  from a peer holding the pinned key means a message above this socket's
  ZMQ_MAXMSGSIZE (a robot that closes or dies is reconnected to at once, and
  the monitor says so in the same instant).
"""

from __future__ import annotations

import socket
import time
from typing import Any

import zmq
from zmq.utils.monitor import parse_monitor_message

from shared.errors import LinkError

#: The fix to suggest for each finding.
FIX_AUTH = (
    "the robot refused this station's key: authorize it on the robot with "
    "`robotd keys authorize station.key` (see `station doctor`)"
)
FIX_HANDSHAKE = (
    "connected, but the CurveZMQ handshake failed: the robot's key is not the one pinned "
    "here (robot_key), or robotd runs --insecure; re-pin it with `station keys pin HOST`"
)
FIX_REFUSED = "connection refused: robotd is not running there, or the port is wrong"
#: A drop with no reconnect attempt this long after it was a protocol error (libzmq
#: schedules the reconnect, and reports it, as it reports the drop).
GIVEN_UP_AFTER_S = 0.5
FIX_TIMEOUT = (
    "no route or no answer to the connection (timed out): wrong address, or the robot is "
    "off the network"
)


class NameNotResolved(LinkError, OSError):
    pass


def resolve(host: str, port: int) -> str:
    """The first address of ``host``; NameNotResolved (one line) if it has none."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise NameNotResolved(f"cannot resolve the robot's name {host!r}: {e}") from None
    return str(infos[0][4][0])


class LinkWatch:
    """The monitor events of one connecting socket, read when a diagnosis is wanted."""

    def __init__(self, sock: zmq.Socket[Any], host: str, port: int) -> None:
        self.host = host
        self.port = port
        self.sock = sock
        self.monitor = sock.get_monitor_socket()
        self.connected = False
        self.handshake_ok = False
        self.auth_refused = False
        self.handshake_failed = False
        self.retries = 0
        self.drops = 0  # established links that went down
        self._dropped_at: float | None = None  # when the last one did, while no reconnect follows

    def _drain(self) -> None:
        while self.monitor.poll(0):
            ev = parse_monitor_message(self.monitor.recv_multipart())
            e = ev["event"]
            if e == zmq.EVENT_CONNECTED:
                self.connected = True
            elif e == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                self.handshake_ok = True
                self.auth_refused = self.handshake_failed = False
            elif e == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
                self.auth_refused = True
            elif e in (zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL, zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL):
                self.handshake_failed = True
            elif e == zmq.EVENT_DISCONNECTED:
                if self.connected and not self.handshake_ok:
                    self.handshake_failed = True  # the robot hung up during the handshake
                if self.handshake_ok:
                    self.drops += 1
                    self._dropped_at = time.monotonic()
                self.connected = self.handshake_ok = False  # down: what follows says why
            elif e == zmq.EVENT_CONNECT_RETRIED:
                self.retries += 1
            if e in (zmq.EVENT_CONNECT_RETRIED, zmq.EVENT_CONNECT_DELAYED, zmq.EVENT_CONNECTED):
                self._dropped_at = None  # ZeroMQ is reconnecting: not given up

    def _probe(self) -> str | None:
        """One plain TCP connect: refused or timed out (None if it connects)."""
        try:
            with socket.create_connection((self.host, self.port), timeout=1.0):
                return None
        except ConnectionRefusedError:
            return FIX_REFUSED
        except TimeoutError:
            return FIX_TIMEOUT
        except OSError as e:  # e.g. no route to host, network unreachable
            return f"cannot connect ({e.strerror or e}): wrong address, or no network route"

    def diagnose(self, *, final: bool) -> str | None:
        """Why no answer came, if known; ``final``: the caller gives up now, so say something."""
        self._drain()
        if self.handshake_ok:
            return None  # the link is up: the robot is just slow (a plain timeout)
        if self.auth_refused:
            return FIX_AUTH
        if self.handshake_failed:
            return FIX_HANDSHAKE
        if not self.connected and (self.retries or final):
            return self._probe() or (FIX_TIMEOUT if final else None)
        return None

    def mark(self) -> int:
        """A mark to give ``given_up_since`` (take it just before sending a request)."""
        self._drain()
        return self.drops

    def given_up_since(self, mark: int) -> bool:
        """The link dropped after ``mark`` and ZeroMQ gave it up (no reconnect): a protocol
        error, i.e. a message above ZMQ_MAXMSGSIZE."""
        self._drain()
        dropped = self._dropped_at
        return (
            self.drops > mark
            and dropped is not None
            and time.monotonic() - dropped >= GIVEN_UP_AFTER_S
        )

    def close(self) -> None:
        # without disable_monitor first, the socket's close never completes (nor frees its port)
        self.sock.disable_monitor()
        self.monitor.close(0)
