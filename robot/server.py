"""The control server: ZeroMQ messages in, daemon calls out, nothing more.

ROUTER for requests (several stations, several requests in flight each), PUB
for telemetry. Both are CurveZMQ servers unless ``--insecure``: pyzmq's
authenticator admits only station public keys found in the authorized-keys
folder (``robot.authorized_keys``, re-read every ``AUTH_RELOAD_S``), so a
station without an authorized key gets no reply and no telemetry; when a key
is removed, both sockets are re-created, which cuts every connection (the
authorized stations reconnect at once, the revoked one cannot). Each socket
holds at most ``server.max_peers`` connections (``robot.peer_limit``).

Every request is bounded (shared.msgpack_bounds), decoded and validated
against its schema before anything acts on it; whatever a peer sends, it gets
an error reply or is dropped, and the daemon stays up. Should the serving
loop fail anyway, the failure is logged and the sockets re-created; if that
keeps failing, the daemon is put in fault (the systemd watchdog is no longer
fed, so systemd restarts it and it recovers the session).
"""

from __future__ import annotations

import asyncio
import errno
import logging
import time
from collections import deque
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import msgspec
import zmq
import zmq.asyncio
from zmq.auth.asyncio import AsyncioAuthenticator

from robot import session_store
from robot.arbiter import DeadmanStopped, EStopped
from robot.authorized_keys import AuthorizedKeys
from robot.config import Config, config_to_dict
from robot.facade import DaemonControl
from robot.peer_limit import PeerLimit
from robot.recorder import DiskFull, SessionError
from robot.telemetry import build_telemetry, drive_telemetry
from shared import archive
from shared.defaults import HEARTBEAT_MISSES
from shared.keys import init_keys, load_secret
from shared.protocol import (
    MAX_CHUNK_BYTES,
    MAX_REQUEST_BYTES,
    TELEMETRY_TOPIC,
    ArchiveInfo,
    ErrorCode,
    Preview,
    ProtocolError,
    Request,
    decode_request,
    encode,
    error_reply,
    ok_reply,
    parse_args,
)
from shared.session import SessionIdError, read_manifest

log = logging.getLogger("robotd.server")

#: Ops answered at once on the event loop (drive commands must never queue
#: behind a slow request); everything else runs as its own task.
INLINE_OPS = {"status", "drive", "stop", "estop", "release", "config", "session_list"}
AUTH_RELOAD_S = 2.0
#: Unauthenticated connections must finish their handshake within this (ZeroMQ's default: 30 s).
HANDSHAKE_S = 5.0
#: More serving-loop failures than this within FAILURE_WINDOW_S: the daemon goes in fault.
MAX_FAILURES = 5
FAILURE_WINDOW_S = 60.0


def robot_keys(cfg: Config) -> tuple[bytes, bytes]:
    """The robot's key pair, created on first start (as sshd makes its host keys)."""
    secret = cfg.keys_dir / "robot.key_secret"
    if not secret.exists():
        init_keys(cfg.keys_dir, "robot")
        log.warning("created the robot's key pair in %s", cfg.keys_dir)
    return load_secret(secret)


class ControlServer:
    def __init__(self, daemon: DaemonControl, *, insecure: bool = False) -> None:
        self.daemon = daemon
        self.insecure = insecure
        self.ctx = zmq.asyncio.Context()
        self._files = ThreadPoolExecutor(max_workers=1, thread_name_prefix="archive")
        # its own thread: a preview must never wait behind a pull or hold up the sampler
        self._previews = ThreadPoolExecutor(max_workers=1, thread_name_prefix="preview")
        self._layouts: dict[str, archive.ArchiveLayout] = {}
        self._tasks: set[asyncio.Task[None]] = set()
        self.handlers: dict[str, Callable[[Any], Awaitable[Any]]] = {
            "status": self._status,
            "drive": self._drive,
            "stop": self._stop,
            "estop": self._estop,
            "release": self._release,
            "session_start": self._session_start,
            "session_stop": self._session_stop,
            "session_list": self._session_list,
            "session_info": self._session_info,
            "session_delete": self._session_delete,
            "config": self._config,
            "pull_open": self._pull_open,
            "pull_chunk": self._pull_chunk,
            "preview": self._preview,
            "scan": self._scan,
        }
        self._telemetry_seq = 0
        self._rebind = asyncio.Event()
        self.limits: list[PeerLimit] = []

    # -- sockets ---------------------------------------------------------------------

    def _secure(self, sock: zmq.Socket[Any], public: bytes, secret: bytes) -> None:
        sock.curve_server = True
        sock.curve_publickey = public
        sock.curve_secretkey = secret

    async def _sockets(self) -> tuple[zmq.asyncio.Socket, zmq.asyncio.Socket]:
        srv = self.daemon.cfg.server
        router = self.ctx.socket(zmq.ROUTER)
        pub = self.ctx.socket(zmq.PUB)
        if not self.insecure:
            public, secret = robot_keys(self.daemon.cfg)
            self._secure(router, public, secret)
            self._secure(pub, public, secret)
        ivl = round(srv.heartbeat_s * 1000)
        for sock in (router, pub):
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.HANDSHAKE_IVL, round(HANDSHAKE_S * 1000))
            sock.setsockopt(zmq.HEARTBEAT_IVL, ivl)
            sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, HEARTBEAT_MISSES * ivl)
            sock.setsockopt(zmq.HEARTBEAT_TTL, HEARTBEAT_MISSES * ivl)
        # a peer that sends more than this is disconnected by ZeroMQ itself
        router.setsockopt(zmq.MAXMSGSIZE, MAX_REQUEST_BYTES)
        router.setsockopt(zmq.ROUTER_MANDATORY, 1)
        router.setsockopt(zmq.SNDHWM, 64)
        pub.setsockopt(zmq.SNDHWM, 16)
        pub.setsockopt(zmq.MAXMSGSIZE, 1024)  # subscribers send only subscriptions
        try:
            self.limits = [
                PeerLimit(router, "control", srv.control_port, srv.max_peers),
                PeerLimit(pub, "telemetry", srv.telemetry_port, srv.max_peers),
            ]
            await _bind(router, f"tcp://{srv.bind}:{srv.control_port}")
            await _bind(pub, f"tcp://{srv.bind}:{srv.telemetry_port}")
        except BaseException:
            self._close_sockets(router, pub)
            raise
        return router, pub

    def _close_sockets(self, *socks: zmq.asyncio.Socket) -> None:
        for lim in self.limits:
            lim.close()
        self.limits = []
        for sock in socks:
            sock.close(0)

    async def _auth_loop(self, keys: AuthorizedKeys) -> None:
        while True:
            if keys.reload():  # a key was revoked: cut every connection, it cannot come back
                log.warning("re-creating the control sockets to cut the revoked key's connections")
                self._rebind.set()
            await asyncio.sleep(AUTH_RELOAD_S)

    async def serve(self) -> None:
        auth: AsyncioAuthenticator | None = None
        auth_task: asyncio.Task[None] | None = None
        if self.insecure:
            log.warning("--insecure: the control link is NOT encrypted or authenticated")
        else:
            self.daemon.cfg.authorized_keys_dir.mkdir(parents=True, exist_ok=True)
            keys = AuthorizedKeys(self.daemon.cfg.authorized_keys_dir)
            keys.reload()
            auth = AsyncioAuthenticator(self.ctx)
            auth.start()
            auth.configure_curve_callback(domain="*", credentials_provider=keys)
            auth_task = asyncio.create_task(self._auth_loop(keys))
        failures: deque[float] = deque()
        try:
            while True:
                try:
                    await self._serve_once()
                    continue  # asked to re-create the sockets (a key was revoked)
                except Exception:
                    log.exception("the control link failed; re-creating its sockets")
                now = time.monotonic()
                failures.append(now)
                while failures and now - failures[0] > FAILURE_WINDOW_S:
                    failures.popleft()
                if len(failures) > MAX_FAILURES:
                    self.daemon.set_fault(
                        f"the control link failed {len(failures)} times in {FAILURE_WINDOW_S:g} s"
                    )
                    return
                await asyncio.sleep(0.2 * len(failures))
        finally:
            if auth_task is not None:
                auth_task.cancel()
                await asyncio.gather(auth_task, return_exceptions=True)
            if auth is not None:
                auth.stop()
            self._files.shutdown(wait=False, cancel_futures=True)
            self._previews.shutdown(wait=False, cancel_futures=True)
            self.ctx.term()

    async def _serve_once(self) -> None:
        """Serve on fresh sockets until a task fails (raised) or a re-bind is asked (returns)."""
        self._rebind.clear()
        router, pub = await self._sockets()
        srv = self.daemon.cfg.server
        log.info(
            "control link on tcp://%s:%d (telemetry :%d)",
            srv.bind,
            srv.control_port,
            srv.telemetry_port,
        )
        tasks = [
            asyncio.create_task(self._request_loop(router)),
            asyncio.create_task(self._telemetry_loop(pub)),
            asyncio.create_task(self._rebind.wait()),
            *(asyncio.create_task(lim.run()) for lim in self.limits),
        ]
        try:
            done, _pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in done:
                if not t.cancelled() and t.exception() is not None:
                    raise t.exception()  # type: ignore[misc]
        finally:
            for t in tasks + list(self._tasks):
                t.cancel()
            await asyncio.gather(*tasks, *self._tasks, return_exceptions=True)
            self._close_sockets(router, pub)

    async def _telemetry_loop(self, pub: zmq.asyncio.Socket) -> None:
        period = 1.0 / self.daemon.cfg.server.telemetry_hz
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            self._telemetry_seq += 1
            msg = encode(build_telemetry(self.daemon.snapshot(), self._telemetry_seq))
            await pub.send_multipart([TELEMETRY_TOPIC, msg])
            next_t += period
            await asyncio.sleep(max(0.0, next_t - loop.time()))

    # -- requests ---------------------------------------------------------------------

    async def _request_loop(self, router: zmq.asyncio.Socket) -> None:
        while True:
            frames = await router.recv_multipart(copy=True)
            if len(frames) < 2:
                continue  # no peer identity: nothing to answer to
            peer, body = frames[0], frames[1:]
            if len(body) != 1:
                await self._send(
                    router, [peer, error_reply(0, ErrorCode.BAD_MESSAGE, "a request is one frame")]
                )
                continue
            try:
                req = decode_request(body[0])
            except ProtocolError as e:
                await self._send(router, [peer, error_reply(0, e.code, e.message)])
                continue
            if req.op in INLINE_OPS:
                await self._handle(router, peer, req)
            else:
                task = asyncio.create_task(self._handle(router, peer, req))
                self._tasks.add(task)
                task.add_done_callback(self._tasks.discard)

    async def _send(self, router: zmq.asyncio.Socket, frames: list[bytes]) -> None:
        try:
            await router.send_multipart(frames, copy=False)
        except zmq.ZMQError as e:
            # the peer went away (ROUTER_MANDATORY) or its queue is full: drop the reply
            log.debug("reply dropped: %s", e)

    async def _handle(self, router: zmq.asyncio.Socket, peer: bytes, req: Request) -> None:
        extra: list[bytes] = []
        try:
            args = parse_args(req)
            result = await self.handlers[req.op](args)
            if req.op == "pull_chunk":
                result, data = result
                extra = [data]
            reply = ok_reply(req.id, result)
        except ProtocolError as e:
            reply = error_reply(req.id, e.code, e.message)
        except EStopped as e:
            reply = error_reply(req.id, ErrorCode.ESTOPPED, str(e))
        except DiskFull as e:
            reply = error_reply(req.id, ErrorCode.DISK_FULL, str(e))
        except (SessionError, archive.ArchiveError) as e:
            reply = error_reply(req.id, ErrorCode.CONFLICT, str(e))
        except SessionIdError as e:
            reply = error_reply(req.id, ErrorCode.INVALID_ARGS, str(e))
        except DeadmanStopped as e:
            reply = error_reply(req.id, ErrorCode.DEADMAN, str(e))
        except OSError as e:  # the robot's own trouble (EMFILE, EIO): say so, not "internal"
            log.error("%s failed: %s", req.op, e)
            code = ErrorCode.DISK_FULL if e.errno == errno.ENOSPC else ErrorCode.IO_ERROR
            reply = error_reply(req.id, code, f"{req.op}: {e}")
        except Exception as e:  # a bug must not take the daemon down: answer and log it
            log.exception("internal error handling %s", req.op)
            reply = error_reply(req.id, ErrorCode.INTERNAL, f"{type(e).__name__}: {e}")
        await self._send(router, [peer, reply, *extra])

    # -- handlers: each translates one op into daemon calls ------------------------------

    async def _status(self, _args: Any) -> Any:
        return msgspec.to_builtins(build_telemetry(self.daemon.snapshot(), self._telemetry_seq))

    async def _drive(self, args: Any) -> Any:
        return drive_telemetry(self.daemon.drive(args.linear, args.angular))

    async def _stop(self, _args: Any) -> Any:
        return drive_telemetry(self.daemon.stop_drive())

    async def _estop(self, _args: Any) -> Any:
        return drive_telemetry(self.daemon.latch_estop())

    async def _release(self, _args: Any) -> Any:
        return drive_telemetry(self.daemon.release_estop())

    async def _session_start(self, args: Any) -> Any:
        sid = self.daemon.start_session(args.label)
        return session_store.summary(read_manifest(self.daemon.sessions_dir / sid))

    async def _session_stop(self, _args: Any) -> Any:
        sid = await self.daemon.stop_session("requested")
        if sid is None:
            raise ProtocolError(ErrorCode.CONFLICT, "no session is recording")
        return session_store.summary(read_manifest(self.daemon.sessions_dir / sid))

    async def _session_list(self, _args: Any) -> Any:
        return session_store.list_sessions(self.daemon.sessions_dir)

    async def _session_info(self, args: Any) -> Any:
        folder = session_store.session_folder(self.daemon.sessions_dir, args.id)
        return msgspec.to_builtins(read_manifest(folder))

    async def _session_delete(self, args: Any) -> Any:
        session_store.delete_session(self.daemon.sessions_dir, args.id, self.daemon.recording_id())
        self._layouts.pop(args.id, None)
        return {"deleted": args.id}

    async def _config(self, _args: Any) -> Any:
        return config_to_dict(self.daemon.cfg)

    async def _preview(self, args: Any) -> Any:
        loop = asyncio.get_running_loop()
        pic = await loop.run_in_executor(self._previews, self.daemon.preview, args.max_width)
        if pic is None:
            raise ProtocolError(ErrorCode.NO_FRAME, "no camera frame to preview")
        return Preview(pic.jpeg, pic.t_ns, pic.seq, pic.width, pic.height)

    async def _scan(self, _args: Any) -> Any:
        scan = self.daemon.latest_scan()
        if scan is None:
            raise ProtocolError(ErrorCode.NO_SCAN, "no LiDAR revolution yet")
        return scan

    def _servable(self, session_id: str) -> Path:
        folder = session_store.session_folder(self.daemon.sessions_dir, session_id)
        if session_id == self.daemon.recording_id():
            raise ProtocolError(ErrorCode.CONFLICT, f"session {session_id} is still recording")
        return folder

    async def _pull_open(self, args: Any) -> Any:
        folder = self._servable(args.id)
        loop = asyncio.get_running_loop()
        layout = await loop.run_in_executor(self._files, archive.archive_layout, folder)
        digest = await loop.run_in_executor(self._files, archive.archive_sha256, layout)
        self._layouts[args.id] = layout
        return ArchiveInfo(id=args.id, size=layout.size, sha256=digest, name=f"{args.id}.tar")

    async def _pull_chunk(self, args: Any) -> tuple[Any, bytes]:
        layout = self._layouts.get(args.id)
        loop = asyncio.get_running_loop()
        if layout is None:  # e.g. the robot restarted since pull_open: the layout is stateless
            folder = self._servable(args.id)
            layout = await loop.run_in_executor(self._files, archive.archive_layout, folder)
            self._layouts[args.id] = layout
        if args.offset > layout.size:
            raise ProtocolError(
                ErrorCode.INVALID_ARGS, f"offset {args.offset} > size {layout.size}"
            )
        length = min(args.length, MAX_CHUNK_BYTES, layout.size - args.offset)
        data = await loop.run_in_executor(self._files, layout.read, args.offset, length)
        return {"offset": args.offset, "length": len(data)}, data


async def _bind(sock: zmq.asyncio.Socket, endpoint: str) -> None:
    """Bind, waiting briefly for a just-closed socket's listener to let go of the port."""
    for attempt in range(50):
        try:
            sock.bind(endpoint)
            return
        except zmq.ZMQError as e:
            if e.errno != errno.EADDRINUSE or attempt == 49:
                raise
            await asyncio.sleep(0.02)
