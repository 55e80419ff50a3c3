"""The station's end of the control link: requests on a DEALER, telemetry on a SUB.

CurveZMQ client on both sockets: our key pair, and the robot's public key
pinned from the config (a robot with another key cannot answer). Requests
carry ids, so several may be in flight (``send`` / ``recv``), which the
pipelined archive download uses; ``call`` is the one-request convenience,
and each op has a typed method over it (``status() -> Telemetry``,
``session_list() -> list[SessionSummary]``, ...) whose result is checked
against the op's reply schema (a robot whose reply does not match gets a
one-line ``bad_reply`` error naming the op and the field).

Every limit is set before the socket connects, so it holds from the first
reply: a frame larger than the protocol allows makes ZeroMQ drop the link,
and a reply is bounded (depth, values) before it is decoded, so a hostile
robot gets a one-line error, not a traceback or the station's memory. When no
answer comes, the socket's own events (and, if need be, one plain TCP probe)
say why: name not resolved, connection refused, no route or timeout, or
connected but the handshake was refused (``station.link_diagnosis``).
"""

from __future__ import annotations

import itertools
import time
from typing import Any, TypeVar

import msgspec
import zmq

from shared.defaults import HEARTBEAT_MISSES, HEARTBEAT_S
from shared.errors import LinkError
from shared.keys import load_public, load_secret
from shared.protocol import (
    MAX_CHUNK_BYTES,
    MAX_REPLY_BYTES,
    TELEMETRY_TOPIC,
    ArchiveInfo,
    DriveTelemetry,
    ErrorCode,
    Preview,
    ProtocolError,
    Reply,
    SessionSummary,
    Telemetry,
    decode_reply,
    decode_telemetry,
    request,
)
from shared.records import LidarScan
from shared.session import Manifest
from station.config import StationConfig
from station.link_diagnosis import LinkWatch, NameNotResolved, resolve


class RobotError(LinkError, RuntimeError):
    """The robot answered with an error."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class ReplyTooLarge(RobotError):
    """ZeroMQ dropped the link because the robot's reply was above our size limit."""


class RobotTimeout(LinkError, TimeoutError):
    """No answer in time: the robot is down, unreachable, or does not accept our key."""


class RobotUnreachable(RobotTimeout):
    """We know why there is no answer (refused, name not resolved, handshake refused)."""


#: After this long without an answer the link's events are looked at to say why.
DIAGNOSE_AFTER_S = 1.0
#: Telemetry frames larger than this make ZeroMQ drop the link (a message is a few kB).
MAX_TELEMETRY_BYTES = 1 << 20

Keys = tuple[bytes, bytes, bytes]  # (our public, our secret, the robot's public)
T = TypeVar("T")


class Deleted(msgspec.Struct):
    """session_delete's reply."""

    deleted: str  # the id


def link_keys(cfg: StationConfig, insecure: bool) -> Keys | None:
    """The CurveZMQ keys for the link, or None with ``--insecure``."""
    if insecure:
        return None
    public, secret = load_secret(cfg.keys_path / "station.key_secret")
    return public, secret, load_public(cfg.robot_key_path)


def connect_socket(
    sock: zmq.Socket[Any],
    cfg: StationConfig,
    port: int,
    keys: Keys | None,
    options: dict[int, int] | None = None,
) -> None:
    """``options`` (limits: set before connect, so they hold from the robot's first
    message), heartbeats, the Curve keys (the robot's pinned), and connect to ``port``."""
    for opt, value in (options or {}).items():
        sock.setsockopt(opt, value)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.HEARTBEAT_IVL, round(HEARTBEAT_S * 1000))
    sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, round(HEARTBEAT_MISSES * HEARTBEAT_S * 1000))
    if keys is not None:
        public, secret, server = keys
        sock.curve_publickey = public
        sock.curve_secretkey = secret
        sock.curve_serverkey = server
    sock.connect(f"tcp://{cfg.robot}:{port}")


class RobotClient:
    def __init__(self, cfg: StationConfig, *, insecure: bool = False) -> None:
        self.cfg = cfg
        try:  # an unknown name: one line, at once (ZeroMQ would retry it for ever)
            resolve(cfg.robot, cfg.control_port)
        except NameNotResolved as e:
            raise RobotUnreachable(str(e)) from None
        self.ctx = zmq.Context()
        self._keys = link_keys(cfg, insecure)
        # a pull chunk is the largest frame; the reply beside it is bounded on its own
        self.max_reply_bytes = max(MAX_CHUNK_BYTES, MAX_REPLY_BYTES)
        self.sock = self._socket(
            zmq.DEALER,
            cfg.control_port,
            {zmq.MAXMSGSIZE: self.max_reply_bytes, zmq.RCVHWM: 0},
        )
        self.watch = LinkWatch(self.sock, cfg.robot, cfg.control_port)
        self._drop_mark: int | None = None  # the link's drop count when the last request left
        self._ids = itertools.count(1)
        self._sub: zmq.Socket[Any] | None = None
        self._sub_watch: LinkWatch | None = None

    def _socket(self, kind: int, port: int, options: dict[int, int]) -> zmq.Socket[Any]:
        sock = self.ctx.socket(kind)
        connect_socket(sock, self.cfg, port, self._keys, options)
        return sock

    def close(self) -> None:
        self.watch.close()
        self.sock.close(0)
        self.reset_telemetry()
        self.ctx.term()

    def reset_telemetry(self) -> None:
        """Drop the telemetry socket; the next ``telemetry()`` connects afresh."""
        if self._sub_watch is not None:
            self._sub_watch.close()
            self._sub_watch = None
        if self._sub is not None:
            self._sub.close(0)
            self._sub = None

    def __enter__(self) -> RobotClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- requests ---------------------------------------------------------------------

    def _wait(
        self,
        sock: zmq.Socket[Any],
        watch: LinkWatch,
        port: int,
        timeout: float,
        what: str,
        drop_mark: int | None = None,
    ) -> None:
        """Until ``sock`` has a message; RobotUnreachable as soon as the link says why not,
        ReplyTooLarge if the link dropped since ``drop_mark`` as an oversized reply drops it."""
        start = time.monotonic()
        while not sock.poll(round(min(timeout, DIAGNOSE_AFTER_S) * 1000)):
            waited = time.monotonic() - start
            if drop_mark is not None and watch.given_up_since(drop_mark):
                self._drop_mark = None  # said once: the requests still due are lost with it
                raise ReplyTooLarge(
                    ErrorCode.BAD_REPLY,
                    f"{self.cfg.robot}:{port}: the robot's reply was larger than the station's "
                    f"limit of {self.max_reply_bytes / (1 << 20):g} MiB "
                    "(ZeroMQ dropped the link for good)",
                )
            # (never for a poll without waiting, as teleop's loop does 20 times a second)
            if timeout > 0 and (waited >= DIAGNOSE_AFTER_S or waited >= timeout):
                why = watch.diagnose(final=waited >= timeout)
                if why is not None:
                    raise RobotUnreachable(f"{self.cfg.robot}:{port}: {why}")
            if waited >= timeout:
                raise RobotTimeout(
                    f"no {what} from {self.cfg.robot}:{port} within {timeout:g} s "
                    "(is robotd running, and is this station's key authorized?)"
                )

    def send(self, op: str, **args: Any) -> int:
        req_id = next(self._ids)
        self._drop_mark = self.watch.mark()
        try:  # never block: a DEALER whose handshake was refused has no peer to queue for
            self.sock.send(request(req_id, op, **args), flags=zmq.NOBLOCK)
        except zmq.Again:
            why = self.watch.diagnose(final=True) or "the request cannot be queued"
            raise RobotUnreachable(f"{self.cfg.robot}:{self.cfg.control_port}: {why}") from None
        return req_id

    def recv(self, timeout_s: float | None = None) -> tuple[Reply, list[bytes]]:
        """The next reply (and any extra frames), whatever request it answers."""
        timeout = self.cfg.timeout_s if timeout_s is None else timeout_s
        self._wait(self.sock, self.watch, self.cfg.control_port, timeout, "reply", self._drop_mark)
        frames = self.sock.recv_multipart(copy=True)
        try:
            return decode_reply(frames[0]), frames[1:]
        except ProtocolError as e:
            raise RobotError(
                ErrorCode.BAD_REPLY, f"{self.cfg.robot}:{self.cfg.control_port}: {e.message}"
            ) from None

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

    def typed(self, op: str, kind: type[T], timeout_s: float | None = None, **args: Any) -> T:
        """``call``, with the result converted to ``kind``; RobotError(BAD_REPLY) if it
        does not match (msgspec names the field)."""
        return self.result_as(op, self.call(op, timeout_s, **args), kind)

    def result_as(self, op: str, result: Any, kind: type[T]) -> T:
        """A reply's result (to ``op``) as ``kind``; RobotError(BAD_REPLY) if it does not match."""
        try:
            return msgspec.convert(result, type=kind)
        except msgspec.ValidationError as e:
            where = f"{self.cfg.robot}:{self.cfg.control_port}"
            raise RobotError(
                ErrorCode.BAD_REPLY, f"{where}: the reply to {op} does not match its schema: {e}"
            ) from None

    # -- one typed method per op (shared.protocol.OPS) ------------------------------------

    def status(self, timeout_s: float | None = None) -> Telemetry:
        return self.typed("status", Telemetry, timeout_s)

    def drive(
        self, linear: float, angular: float, timeout_s: float | None = None
    ) -> DriveTelemetry:
        return self.typed("drive", DriveTelemetry, timeout_s, linear=linear, angular=angular)

    def stop(self, timeout_s: float | None = None) -> DriveTelemetry:
        return self.typed("stop", DriveTelemetry, timeout_s)

    def estop(self, timeout_s: float | None = None) -> DriveTelemetry:
        return self.typed("estop", DriveTelemetry, timeout_s)

    def release(self, timeout_s: float | None = None) -> DriveTelemetry:
        return self.typed("release", DriveTelemetry, timeout_s)

    def session_start(self, label: str = "", timeout_s: float | None = None) -> SessionSummary:
        return self.typed("session_start", SessionSummary, timeout_s, label=label)

    def session_stop(self, timeout_s: float | None = None) -> SessionSummary:
        return self.typed("session_stop", SessionSummary, timeout_s)

    def session_list(self, timeout_s: float | None = None) -> list[SessionSummary]:
        return self.typed("session_list", list[SessionSummary], timeout_s)

    def session_info(self, session_id: str, timeout_s: float | None = None) -> Manifest:
        return self.typed("session_info", Manifest, timeout_s, id=session_id)

    def session_delete(self, session_id: str, timeout_s: float | None = None) -> str:
        return self.typed("session_delete", Deleted, timeout_s, id=session_id).deleted

    def config(self, timeout_s: float | None = None) -> dict[str, Any]:
        """The robot's config in effect (a map: the station does not know the robot's types)."""
        return self.typed("config", dict[str, Any], timeout_s)

    def pull_open(self, session_id: str, timeout_s: float | None = None) -> ArchiveInfo:
        return self.typed("pull_open", ArchiveInfo, timeout_s, id=session_id)

    def preview(self, max_width: int = 480, timeout_s: float | None = None) -> Preview:
        return self.typed("preview", Preview, timeout_s, max_width=max_width)

    def scan(self, timeout_s: float | None = None) -> LidarScan:
        return self.typed("scan", LidarScan, timeout_s)

    # -- telemetry -------------------------------------------------------------------

    def telemetry(self, timeout_s: float = 2.0) -> Telemetry:
        if self._sub is None:
            self._sub = self._socket(
                zmq.SUB,
                self.cfg.telemetry_port,
                {zmq.MAXMSGSIZE: MAX_TELEMETRY_BYTES, zmq.RCVHWM: 4},
            )
            self._sub.setsockopt(zmq.SUBSCRIBE, TELEMETRY_TOPIC)
            self._sub_watch = LinkWatch(self._sub, self.cfg.robot, self.cfg.telemetry_port)
        assert self._sub_watch is not None
        self._wait(self._sub, self._sub_watch, self.cfg.telemetry_port, timeout_s, "telemetry")
        frames = self._sub.recv_multipart()
        while self._sub.poll(0):  # only the newest matters
            frames = self._sub.recv_multipart()
        try:
            return decode_telemetry(frames[-1])
        except ProtocolError as e:
            raise RobotError(
                ErrorCode.BAD_REPLY, f"{self.cfg.robot}:{self.cfg.telemetry_port}: {e.message}"
            ) from None
