"""The console's end of the robot link, on asyncio: the same DEALER/SUB pair as ``RobotClient``.

One DEALER carries every page's requests (replies are matched to their
request by id, so drive commands, previews and session requests share it
without waiting on one another); one SUB receives the telemetry. The keys,
heartbeats and the pinned robot key are ``station.client``'s own.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
from collections.abc import Callable
from typing import Any

import zmq
import zmq.asyncio

from shared.protocol import (
    MAX_REPLY_BYTES,
    TELEMETRY_TOPIC,
    ProtocolError,
    Telemetry,
    decode_reply,
    decode_telemetry,
    request,
)
from station.client import (
    MAX_TELEMETRY_BYTES,
    RobotError,
    RobotTimeout,
    connect_socket,
    link_keys,
)
from station.config import StationConfig

log = logging.getLogger("station.console")

#: Requests kept waiting for a reply at most (drives go at 20 Hz; ~50 s of a dead link).
MAX_WAITING = 1000


class AsyncLink:
    def __init__(self, cfg: StationConfig, *, insecure: bool = False) -> None:
        self.cfg = cfg
        self.insecure = insecure
        keys = link_keys(cfg, insecure)
        self.ctx = zmq.asyncio.Context()
        self.sock = self.ctx.socket(zmq.DEALER)
        limits: dict[int, int] = {zmq.MAXMSGSIZE: MAX_REPLY_BYTES, zmq.RCVHWM: 0}
        connect_socket(self.sock, cfg, cfg.control_port, keys, limits)
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.SUBSCRIBE, TELEMETRY_TOPIC)
        limits = {zmq.MAXMSGSIZE: MAX_TELEMETRY_BYTES, zmq.RCVHWM: 4}
        connect_socket(self.sub, cfg, cfg.telemetry_port, keys, limits)
        self._ids = itertools.count(1)
        self._waiting: dict[int, asyncio.Future[Any]] = {}
        self._tasks: list[asyncio.Task[None]] = []

    def start(self, on_telemetry: Callable[[Telemetry], None]) -> None:
        self._tasks = [
            asyncio.create_task(self._replies()),
            asyncio.create_task(self._telemetry(on_telemetry)),
        ]

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for fut in self._waiting.values():
            fut.cancel()
        self.sock.close(0)
        self.sub.close(0)
        self.ctx.term()

    async def _replies(self) -> None:
        while True:
            frames = await self.sock.recv_multipart()
            try:
                reply = decode_reply(frames[0])
            except ProtocolError as e:  # a hostile or broken reply: dropped, the link goes on
                log.warning("robot: %s", e.message)
                continue
            fut = self._waiting.pop(reply.id, None)
            if fut is None or fut.done():
                continue  # answered after its caller gave up
            if reply.ok:
                fut.set_result(reply.result)
            else:
                assert reply.error is not None
                fut.set_exception(RobotError(reply.error.code, reply.error.message))

    async def _telemetry(self, on_telemetry: Callable[[Telemetry], None]) -> None:
        while True:
            frames = await self.sub.recv_multipart()
            try:
                telemetry = decode_telemetry(frames[-1])
            except ProtocolError as e:  # dropped, as a bad reply is
                log.warning("robot: %s", e.message)
                continue
            on_telemetry(telemetry)

    def send(self, op: str, **args: Any) -> asyncio.Future[Any]:
        """Send now; the future gets the result (or RobotError). Nobody has to await it."""
        req_id = next(self._ids)
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        # a request nobody awaits must not log "exception never retrieved"
        fut.add_done_callback(lambda f: f.cancelled() or f.exception())
        self._waiting[req_id] = fut
        if len(self._waiting) > MAX_WAITING:  # a robot that stopped answering: forget the oldest
            oldest = next(iter(self._waiting))
            self._waiting.pop(oldest).cancel()
        self.sock.send(request(req_id, op, **args))
        return fut

    async def call(self, op: str, timeout_s: float | None = None, **args: Any) -> Any:
        fut = self.send(op, **args)
        timeout = self.cfg.timeout_s if timeout_s is None else timeout_s
        try:
            return await asyncio.wait_for(asyncio.shield(fut), timeout)
        except TimeoutError:
            fut.cancel()
            for rid in [r for r, f in self._waiting.items() if f is fut]:
                del self._waiting[rid]
            raise RobotTimeout(
                f"no reply to {op} from {self.cfg.robot}:{self.cfg.control_port} within "
                f"{timeout:g} s"
            ) from None
