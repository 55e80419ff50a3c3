"""The station's end of the control link: requests on a DEALER, telemetry on a SUB.

CurveZMQ client on both sockets: our key pair, and the robot's public key
pinned from the config (a robot with another key cannot answer). Requests
carry ids, so several may be in flight (``send`` / ``recv``), which the
pipelined archive download uses; ``call`` is the one-request convenience.
"""

from __future__ import annotations

import itertools
import time
from typing import Any

import zmq

from shared.keys import load_public, load_secret
from shared.protocol import (
    MAX_CHUNK_BYTES,
    TELEMETRY_TOPIC,
    Reply,
    Telemetry,
    decode_reply,
    decode_telemetry,
    request,
)
from station.config import StationConfig


class RobotError(RuntimeError):
    """The robot answered with an error."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class RobotTimeout(TimeoutError):
    """No answer in time: the robot is down, unreachable, or does not accept our key."""


Keys = tuple[bytes, bytes, bytes]  # (our public, our secret, the robot's public)


def link_keys(cfg: StationConfig, insecure: bool) -> Keys | None:
    """The CurveZMQ keys for the link, or None with ``--insecure``."""
    if insecure:
        return None
    public, secret = load_secret(cfg.keys_path / "station.key_secret")
    return public, secret, load_public(cfg.robot_key_path)


def connect_socket(sock: zmq.Socket[Any], cfg: StationConfig, port: int, keys: Keys | None) -> None:
    """Heartbeats, the Curve keys (the robot's pinned), and connect to the robot's ``port``."""
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.HEARTBEAT_IVL, 1000)
    sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, 3000)
    if keys is not None:
        public, secret, server = keys
        sock.curve_publickey = public
        sock.curve_secretkey = secret
        sock.curve_serverkey = server
    sock.connect(f"tcp://{cfg.robot}:{port}")


class RobotClient:
    def __init__(self, cfg: StationConfig, *, insecure: bool = False) -> None:
        self.cfg = cfg
        self.ctx = zmq.Context()
        self._keys = link_keys(cfg, insecure)
        self.sock = self._socket(zmq.DEALER, cfg.control_port)
        self.sock.setsockopt(zmq.MAXMSGSIZE, MAX_CHUNK_BYTES + 64 * 1024)
        self.sock.setsockopt(zmq.RCVHWM, 0)
        self._ids = itertools.count(1)
        self._sub: zmq.Socket[Any] | None = None

    def _socket(self, kind: int, port: int) -> zmq.Socket[Any]:
        sock = self.ctx.socket(kind)
        connect_socket(sock, self.cfg, port, self._keys)
        return sock

    def close(self) -> None:
        self.sock.close(0)
        if self._sub is not None:
            self._sub.close(0)
        self.ctx.term()

    def __enter__(self) -> RobotClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- requests ---------------------------------------------------------------------

    def send(self, op: str, **args: Any) -> int:
        req_id = next(self._ids)
        self.sock.send(request(req_id, op, **args))
        return req_id

    def recv(self, timeout_s: float | None = None) -> tuple[Reply, list[bytes]]:
        """The next reply (and any extra frames), whatever request it answers."""
        timeout = self.cfg.timeout_s if timeout_s is None else timeout_s
        if not self.sock.poll(round(timeout * 1000)):
            raise RobotTimeout(
                f"no reply from {self.cfg.robot}:{self.cfg.control_port} within {timeout:g} s "
                "(is robotd running, and is this station's key authorized?)"
            )
        frames = self.sock.recv_multipart(copy=True)
        return decode_reply(frames[0]), frames[1:]

    def call(self, op: str, timeout_s: float | None = None, **args: Any) -> Any:
        req_id = self.send(op, **args)
        deadline = time.monotonic() + (self.cfg.timeout_s if timeout_s is None else timeout_s)
        while True:
            reply, _extra = self.recv(max(0.0, deadline - time.monotonic()))
            if reply.id != req_id:
                continue  # a late answer to an earlier request
            if not reply.ok:
                assert reply.error is not None
                raise RobotError(reply.error.code, reply.error.message)
            return reply.result

    # -- telemetry -------------------------------------------------------------------

    def telemetry(self, timeout_s: float = 2.0) -> Telemetry:
        if self._sub is None:
            self._sub = self._socket(zmq.SUB, self.cfg.telemetry_port)
            self._sub.setsockopt(zmq.SUBSCRIBE, TELEMETRY_TOPIC)
            self._sub.setsockopt(zmq.RCVHWM, 4)
        if not self._sub.poll(round(timeout_s * 1000)):
            raise RobotTimeout(
                f"no telemetry from {self.cfg.robot}:{self.cfg.telemetry_port} within "
                f"{timeout_s:g} s (is robotd running, and is this station's key authorized?)"
            )
        _topic, body = self._sub.recv_multipart()
        while self._sub.poll(0):  # only the newest matters
            _topic, body = self._sub.recv_multipart()
        return decode_telemetry(body)
