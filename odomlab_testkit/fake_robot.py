"""A fake robot for the station's tests: a CurveZMQ ROUTER holding a robot's key pair.

The station connects to it as to robotd (the handshake succeeds: it has the
pinned key), and a subclass says what it answers, however hostile.
"""

from __future__ import annotations

import contextlib
import threading
from pathlib import Path

import zmq

from odomlab_testkit.robotd import free_port
from shared.keys import load_secret


class FakeRobot:
    """Serves ``answer`` on a free loopback port from a thread until ``close()``.

    A subclass sets what ``answer`` needs first, then calls ``super().__init__``
    (which starts serving).
    """

    def __init__(self, secret_file: Path) -> None:
        public, secret = load_secret(secret_file)
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.ROUTER)
        self.sock.curve_server = True
        self.sock.curve_publickey = public
        self.sock.curve_secretkey = secret
        self.sock.setsockopt(zmq.LINGER, 0)
        self.port = free_port()
        self.sock.bind(f"tcp://127.0.0.1:{self.port}")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def answer(self, frames: list[bytes]) -> list[bytes] | None:
        """The reply frames to a request's frames (None: no reply)."""
        raise NotImplementedError

    def _serve(self) -> None:
        while not self._stop.is_set():
            if not self.sock.poll(50):
                continue
            peer, *frames = self.sock.recv_multipart()
            reply = self.answer(frames)
            if reply is not None:
                with contextlib.suppress(zmq.ZMQError):  # the station went away meanwhile
                    self.sock.send_multipart([peer, *reply])

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close(0)
        self.ctx.term()
