"""The console's web server (aiohttp): one page, three static files, one WebSocket per page.

Security, as Jupyter does it: a random token is made at start and printed in
the console's URL; every request must carry it (``?token=`` or the cookie the
page gets on first load), else 403. The WebSocket must also come from the
page's own origin (its ``Origin`` equals the ``Host`` it was served from), so
another site open in the same browser cannot drive the robot through it.
Only the files named in ``STATIC`` are served, from this package's folder:
no path from a request ever reaches the file system, so no key can leak.
"""

from __future__ import annotations

import asyncio
import json
import secrets
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from station.console.hub import Hub, Page

STATIC_DIR = Path(__file__).parent / "static"
STATIC = {
    "console.js": "application/javascript",
    "console.css": "text/css",
}
COOKIE = "odomlab_console"
#: Pages send small JSON messages; anything larger is not one of ours.
MAX_MESSAGE = 16 * 1024
#: WebSocket pings: a page whose laptop sleeps is dropped after about this long.
HEARTBEAT_S = 2.0
#: Handled at once, in arrival order; the rest run as tasks so a slow session
#: request never delays the drive stream.
INLINE = {"drive", "stop", "estop"}


def _authorized(request: web.Request, token: str) -> bool:
    given = request.query.get("token") or request.cookies.get(COOKIE) or ""
    return secrets.compare_digest(given.encode(), token.encode())


def _same_origin(request: web.Request) -> bool:
    origin = request.headers.get("Origin")
    if not origin:
        return False
    o = urlsplit(origin)
    return o.scheme in ("http", "https") and o.netloc == request.host


def make_app(hub: Hub, token: str) -> web.Application:
    app = web.Application()

    def refuse(what: str) -> web.Response:
        return web.Response(
            status=403, text=f"{what}: open the URL that station console printed (with its token)\n"
        )

    async def index(request: web.Request) -> web.StreamResponse:
        if not _authorized(request, token):
            return refuse("token required")
        resp = web.FileResponse(STATIC_DIR / "index.html")
        resp.set_cookie(COOKIE, token, httponly=True, samesite="Strict")
        resp.headers["Cache-Control"] = "no-store"
        return resp

    async def static(request: web.Request) -> web.StreamResponse:
        name = request.match_info["name"]
        if name not in STATIC:
            raise web.HTTPNotFound()
        if not _authorized(request, token):
            return refuse("token required")
        return web.FileResponse(
            STATIC_DIR / name, headers={"Content-Type": STATIC[name], "Cache-Control": "no-store"}
        )

    async def websocket(request: web.Request) -> web.StreamResponse:
        if not _authorized(request, token):
            return refuse("token required")
        if not _same_origin(request):
            return refuse("cross-origin WebSocket refused")
        ws = web.WebSocketResponse(heartbeat=HEARTBEAT_S, max_msg_size=MAX_MESSAGE)
        await ws.prepare(request)
        page = Page(id="page-" + secrets.token_hex(3))
        hub.join(page)
        writer = asyncio.create_task(_write(ws, page))
        tasks: set[asyncio.Task[None]] = set()
        try:
            async for m in ws:
                if m.type != WSMsgType.TEXT:
                    continue
                try:
                    msg: Any = json.loads(m.data)
                except ValueError:
                    continue
                if not isinstance(msg, dict):
                    continue
                if msg.get("type") in INLINE:
                    await hub.handle(page, msg)
                else:
                    t = asyncio.create_task(hub.handle(page, msg))
                    tasks.add(t)
                    t.add_done_callback(tasks.discard)
        finally:
            writer.cancel()
            await hub.leave(page)
        return ws

    app.router.add_get("/", index)
    app.router.add_get("/static/{name}", static)
    app.router.add_get("/ws", websocket)
    return app


async def _write(ws: web.WebSocketResponse, page: Page) -> None:
    try:
        while True:
            msg = await page.queue.get()
            await ws.send_str(json.dumps(msg, separators=(",", ":")))
    except (ConnectionError, RuntimeError):
        pass  # the page went away; the reader side ends the handler
