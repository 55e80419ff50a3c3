"""The console's state between the robot link and the pages.

One ``Hub`` per ``station console``: it owns the robot link, fans the
robot's telemetry, camera preview and LiDAR scans (with the live occupancy
map) out to every page, and carries out what pages ask for. Only the page
in the driver's seat (``seat.Seat``) may drive, release the e-stop, start
or stop a session or run a pattern; any page may press the e-stop, list
sessions and pull one.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec

from shared.defaults import DEADMAN_S
from shared.drive_patterns import PATTERNS, SegmentPlayer, pattern
from shared.protocol import ErrorCode, Telemetry
from shared.survey import DEFAULT_SURVEY, Survey, load_survey
from station.client import RobotError, RobotTimeout
from station.config import StationConfig
from station.console.fov import field_of_view
from station.console.link import AsyncLink
from station.console.livemap import LiveMap, PoseHistory
from station.console.seat import Relay, Seat
from station.teleop_keys import SEND_HZ

log = logging.getLogger("station.console")

#: The robot serves at most 5 previews a second; this is the width asked for.
PREVIEW_HZ = 5.0
PREVIEW_WIDTH = 480
#: The LiDAR turns at 5-10 Hz; asking faster only repeats the same revolution.
SCAN_HZ = 8.0
#: A scan waits at most this long for a camera pose after its time (see livemap.py).
POSE_WAIT_S = 1.0
#: When the robot lacks an op (an older robotd), ask again this seldom.
RETRY_S = 5.0
#: A pattern stops as failed when the robot has answered none of its drives this long.
PATTERN_LOST_S = 3.0
#: Messages a slow page may have queued before it misses some (previews, telemetry).
PAGE_QUEUE = 32

Send = Callable[[dict[str, Any]], Awaitable[None]]


@dataclass
class Page:
    id: str
    queue: asyncio.Queue[dict[str, Any]] = field(
        default_factory=lambda: asyncio.Queue(maxsize=PAGE_QUEUE)
    )

    def post(self, msg: dict[str, Any]) -> None:
        # a page that cannot keep up misses updates; the station's loop never waits for it
        with contextlib.suppress(asyncio.QueueFull):
            self.queue.put_nowait(msg)


def arena_description(survey: Survey) -> dict[str, Any]:
    r = survey.robot_marker
    return {
        "width": survey.arena.width,
        "height": survey.arena.height,
        "markers": [
            {"id": m.id, "corners": m.corners.round(4).tolist()} for m in survey.floor_markers
        ],
        "robot_marker": {"id": r.id, "size": r.size, "height": r.height},
    }


def robot_survey(config: dict[str, Any]) -> Survey:
    """The robot's survey when its file is readable here (the same machine), else the sim's."""
    path = config.get("survey") or ""
    if isinstance(path, str) and path and Path(path).is_file():
        return load_survey(Path(path))
    return load_survey(DEFAULT_SURVEY)


class Hub:
    def __init__(
        self, cfg: StationConfig, survey: Survey | None, *, insecure: bool = False
    ) -> None:
        self.cfg = cfg
        self._survey = survey
        self.link = AsyncLink(cfg, insecure=insecure)
        self.pages: dict[str, Page] = {}
        self.seat = Seat()
        self.relay = Relay()
        self.telemetry: Telemetry | None = None
        self.hello: dict[str, Any] = {}
        self.livemap = LiveMap(3.0, 1.5)  # replaced once the survey is known (start)
        self.poses = PoseHistory()
        self.pattern_task: asyncio.Task[None] | None = None
        self.pull_task: asyncio.Task[None] | None = None
        self._tasks: list[asyncio.Task[None]] = []

    # -- life -------------------------------------------------------------------------

    async def start(self) -> None:
        """Connect and read the robot's config; RobotTimeout if it does not answer."""
        self.link.start(self._on_telemetry)
        config = await self.link.call("config")
        survey = self._survey or robot_survey(config)
        self.livemap = LiveMap(survey.arena.width, survey.arena.height)
        drive = config.get("drive", {})
        body = config.get("sim", {}).get("robot", {}) if isinstance(config.get("sim"), dict) else {}
        self.hello = {
            "type": "hello",
            "arena": arena_description(survey),
            "fov": field_of_view(config, survey.robot_marker.height),
            "limits": {
                "linear": float(drive.get("max_linear", 0.5)),
                "angular": float(drive.get("max_angular", 2.5)),
                "deadman_s": float(drive.get("deadman_s", DEADMAN_S)),
            },
            "robot_size": [float(body.get("length", 0.3)), float(body.get("width", 0.42))],
            "patterns": sorted(PATTERNS),
            "send_hz": SEND_HZ,
        }
        self._tasks = [
            asyncio.create_task(self._watchdog()),
            asyncio.create_task(self._preview_loop()),
            asyncio.create_task(self._scan_loop()),
        ]

    async def close(self) -> None:
        if self.relay.moving or self.pattern_task is not None:
            await self._stop_robot()
        for t in [*self._tasks, self.pattern_task, self.pull_task]:
            if t is not None:
                t.cancel()
        await asyncio.gather(*[t for t in self._tasks if t is not None], return_exceptions=True)
        await self.link.close()

    def join(self, page: Page) -> None:
        self.pages[page.id] = page
        page.post({**self.hello, "page": page.id})
        self.broadcast(self._seat_message())
        if self.telemetry is not None:
            page.post(self._telemetry_message(self.telemetry))
        page.post(self.livemap.message())

    async def leave(self, page: Page) -> None:
        """A page closed (or its link died): if it drove, the robot stops now."""
        self.pages.pop(page.id, None)
        if self.seat.leave(page.id):
            await self._stop_robot()
        self.broadcast(self._seat_message())

    def broadcast(self, msg: dict[str, Any]) -> None:
        for p in list(self.pages.values()):
            p.post(msg)

    # -- robot to pages -----------------------------------------------------------------

    def _telemetry_message(self, t: Telemetry) -> dict[str, Any]:
        return {"type": "telemetry", "t": msgspec.to_builtins(t)}

    def _on_telemetry(self, t: Telemetry) -> None:
        self.telemetry = t
        if t.pose is not None:
            self.poses.add(t.pose.t_ns, t.pose.x, t.pose.y, t.pose.theta)
        if self.pages:
            self.broadcast(self._telemetry_message(t))

    async def _preview_loop(self) -> None:
        last_seq = -1
        period = 1.0 / PREVIEW_HZ
        while True:
            await asyncio.sleep(period)
            if not self.pages:
                continue
            try:
                p = await self.link.call("preview", timeout_s=2.0, max_width=PREVIEW_WIDTH)
            except RobotError as e:
                if e.code == ErrorCode.UNKNOWN_OP:
                    self.broadcast({"type": "preview_off", "why": "this robotd has no preview"})
                    await asyncio.sleep(RETRY_S)
                continue  # no_frame: the camera has nothing yet
            except RobotTimeout:
                continue
            if p["seq"] == last_seq:
                continue
            last_seq = p["seq"]
            self.broadcast(
                {
                    "type": "preview",
                    "jpeg": base64.b64encode(p["jpeg"]).decode(),
                    "seq": p["seq"],
                    "t_ns": p["t_ns"],
                    "width": p["width"],
                    "height": p["height"],
                }
            )

    async def _scan_loop(self) -> None:
        last_t = -1
        next_map = 0.0
        pending: list[dict[str, Any]] = []  # scans waiting for a pose after their time
        while True:
            await asyncio.sleep(1.0 / SCAN_HZ)
            if not self.pages:
                continue
            try:
                s = await self.link.call("scan", timeout_s=2.0)
            except RobotError as e:
                if e.code == ErrorCode.UNKNOWN_OP:
                    await asyncio.sleep(RETRY_S)
                continue  # not_found: no LiDAR, or none yet
            except RobotTimeout:
                continue
            if s["t_end_ns"] != last_t:
                last_t = s["t_end_ns"]
                pending.append(s)
            newest = self.poses.newest_t()
            keep = []
            for scan in pending:
                mid = (scan["t_start_ns"] + scan["t_end_ns"]) // 2
                if newest is not None and mid <= newest:
                    pose = self.poses.at(mid)
                    if pose is not None:
                        self.broadcast(self.livemap.add(scan, pose))
                elif newest is None or (mid - newest) / 1e9 < POSE_WAIT_S:
                    keep.append(scan)
            pending = keep
            now = time.monotonic()
            if now >= next_map:
                next_map = now + 1.0
                self.broadcast(self.livemap.message())

    # -- driving -----------------------------------------------------------------------

    def _seat_message(self) -> dict[str, Any]:
        return {
            "type": "seat",
            "driver": self.seat.driver,
            "asked_by": self.seat.asked_by,
            "pages": sorted(self.pages),
        }

    async def _stop_robot(self) -> None:
        self.relay.stopped()
        if self.pattern_task is not None:
            self.pattern_task.cancel()
            self.pattern_task = None
        try:
            await self.link.call("stop", timeout_s=1.0)
        except (RobotError, RobotTimeout) as e:
            self.broadcast({"type": "note", "level": "error", "text": f"stop: {e}"})

    async def _watchdog(self) -> None:
        """The driver's page stopped sending motions: one stop, then quiet (see seat.py)."""
        while True:
            await asyncio.sleep(0.025)
            if self.pattern_task is None and self.relay.owes_stop(time.monotonic()):
                self.link.send("stop")

    def _drive(self, page: Page, linear: float, angular: float) -> None:
        if self.pattern_task is not None:
            self.pattern_task.cancel()  # a hand on the controls takes over from a pattern
            self.pattern_task = None
        lim = self.hello["limits"]
        linear = max(-lim["linear"], min(lim["linear"], linear))
        angular = max(-lim["angular"], min(lim["angular"], angular))
        self.relay.command(linear, angular, time.monotonic())
        fut = self.link.send("drive", linear=linear, angular=angular)
        fut.add_done_callback(lambda f: self._drive_answered(page, f))

    def _drive_answered(self, page: Page, fut: asyncio.Future[Any]) -> None:
        if fut.cancelled():
            return
        e = fut.exception()
        if isinstance(e, RobotError) and e.code == ErrorCode.ESTOPPED:
            self.relay.stopped()
            page.post({"type": "refused", "why": "estopped"})

    async def _run_pattern(self, name: str) -> None:
        segments = pattern(name)
        player = SegmentPlayer(segments, loop=False)
        period = 1.0 / SEND_HZ
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        k = 0
        outcome = "done"
        unanswered_since: float | None = None
        try:
            while True:
                t = loop.time() - t0
                cmd = player.command(t)
                if cmd is None:
                    break
                try:
                    await self.link.call("drive", timeout_s=1.0, linear=cmd[0], angular=cmd[1])
                    unanswered_since = None
                except RobotTimeout:
                    # one late reply (a loaded robot computer) is not a lost robot: the
                    # robot's deadman holds it still meanwhile; give up after PATTERN_LOST_S
                    now = loop.time()
                    unanswered_since = unanswered_since or now - 1.0
                    if now - unanswered_since >= PATTERN_LOST_S:
                        raise
                if k % 4 == 0:
                    self.broadcast({"type": "pattern", "name": name, "t": t, "total": player.total})
                k = max(k + 1, math.ceil(t / period))
                await asyncio.sleep(max(0.0, t0 + k * period - loop.time()))
        except asyncio.CancelledError:
            outcome = "interrupted"
            raise
        except (RobotError, RobotTimeout) as e:
            outcome = f"failed: {e}"
        finally:
            self.link.send("stop")
            if self.pattern_task is asyncio.current_task():
                self.pattern_task = None
            self.broadcast(
                {
                    "type": "pattern",
                    "name": name,
                    "t": player.total,
                    "total": player.total,
                    "end": outcome,
                }
            )

    # -- page requests ---------------------------------------------------------------

    async def handle(self, page: Page, msg: dict[str, Any]) -> None:
        kind = msg.get("type")
        driver = self.seat.driver == page.id
        if kind == "estop":  # any page, always
            self.relay.stopped()
            if self.pattern_task is not None:
                self.pattern_task.cancel()
                self.pattern_task = None
            await self._reply(page, "estop", self.link.call("estop", timeout_s=1.0))
        elif kind == "take":
            if not self.seat.take(page.id):
                if self.seat.ask(page.id):
                    self.broadcast(self._seat_message())
                page.post({"type": "note", "level": "warn", "text": "another page drives"})
            self.broadcast(self._seat_message())
        elif kind == "hand_over":
            to = msg.get("to")
            if self.seat.hand_over(
                page.id, to if isinstance(to, str) and to in self.pages else None
            ):
                await self._stop_robot()
            self.broadcast(self._seat_message())
        elif kind in ("sessions", "pull"):
            await self._anyone(page, kind, msg)
        elif not driver:
            page.post({"type": "refused", "why": "not the driver", "what": kind})
        else:
            await self._driver(page, kind, msg)

    async def _anyone(self, page: Page, kind: str, msg: dict[str, Any]) -> None:
        if kind == "sessions":
            await self._reply(page, "sessions", self.link.call("session_list"))
        elif self.pull_task is not None:
            page.post({"type": "note", "level": "warn", "text": "a pull is already running"})
        else:
            sid = str(msg.get("id", ""))
            self.pull_task = asyncio.create_task(self._pull(sid))

    async def _driver(self, page: Page, kind: Any, msg: dict[str, Any]) -> None:
        if kind == "drive":
            lin, ang = msg.get("linear"), msg.get("angular")
            if not all(isinstance(v, int | float) and math.isfinite(v) for v in (lin, ang)):
                page.post({"type": "note", "level": "error", "text": "drive: bad speeds"})
                return
            self._drive(page, float(lin), float(ang))  # type: ignore[arg-type]
        elif kind == "stop":
            await self._stop_robot()
        elif kind == "release":
            await self._reply(page, "release", self.link.call("release", timeout_s=1.0))
        elif kind == "session_start":
            label = str(msg.get("label", ""))[:64]
            await self._reply(page, "session_start", self.link.call("session_start", label=label))
            self.broadcast(
                {"type": "sessions", "result": await self._quiet(self.link.call("session_list"))}
            )
        elif kind == "session_stop":
            await self._reply(page, "session_stop", self.link.call("session_stop"))
            self.broadcast(
                {"type": "sessions", "result": await self._quiet(self.link.call("session_list"))}
            )
        elif kind == "pattern":
            name = msg.get("name")
            if name not in PATTERNS:
                page.post({"type": "note", "level": "error", "text": f"no pattern {name!r}"})
                return
            if self.pattern_task is not None:
                self.pattern_task.cancel()
            self.pattern_task = asyncio.create_task(self._run_pattern(str(name)))
        else:
            page.post({"type": "note", "level": "error", "text": f"unknown request {kind!r}"})

    async def _quiet(self, call: Awaitable[Any]) -> Any:
        try:
            return await call
        except (RobotError, RobotTimeout):
            return None

    async def _reply(self, page: Page, what: str, call: Awaitable[Any]) -> None:
        """Await a robot call; the page gets {"type": what, "result"} or a note."""
        try:
            result = await call
        except (RobotError, RobotTimeout) as e:
            page.post({"type": "note", "level": "error", "text": f"{what}: {e}"})
            return
        page.post({"type": what, "result": result})

    async def _pull(self, sid: str) -> None:
        from station.console.pulling import pull_in_thread

        def progress(done: int, total: int) -> None:
            self.broadcast({"type": "pull", "id": sid, "done": done, "total": total})

        try:
            result = await pull_in_thread(self.cfg, self.link.insecure, sid, progress)
            self.broadcast(
                {
                    "type": "pull",
                    "id": sid,
                    "done": result.bytes,
                    "total": result.bytes,
                    "end": "verified",
                    "path": result.path,
                    "sha256": result.sha256,
                }
            )
        except Exception as e:  # any failure is the page's to show; the console keeps serving
            self.broadcast({"type": "pull", "id": sid, "end": "failed", "error": str(e)})
        finally:
            self.pull_task = None
