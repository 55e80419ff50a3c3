"""The operator's console in a real browser (Playwright on Debian's Chromium) against robotd.

One robotd on the simulated rig, one ``station console`` and one browser for the module;
each test opens its own pages and leaves the robot stopped and released.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest

from shared.session import SessionReader
from station.console.command import parse_listen
from station.console.headless import CHROMIUM, launch
from station.console.hub import PATTERN_LOST_S
from station.console.livemap import PoseHistory
from station.console.seat import Relay, Seat
from tests.conftest import RobotLink, StallProbe, terminate, wait_for

needs_browser = pytest.mark.skipif(
    not CHROMIUM.exists(), reason="needs Debian's chromium (make test installs it)"
)


# -- the seat and the relay (pure logic) ---------------------------------------------------


def test_seat_one_driver_and_hand_over() -> None:
    seat = Seat()
    assert seat.take("a") and seat.driver == "a"
    assert not seat.take("b") and seat.driver == "a"
    assert seat.ask("b") and seat.asked_by == "b"
    assert not seat.hand_over("b", "b")  # only the driver hands over
    assert seat.hand_over("a", "b") and seat.driver == "b" and seat.asked_by is None
    assert not seat.leave("a")
    assert seat.leave("b") and seat.driver is None
    assert seat.take("a")


def test_relay_owes_one_stop_when_the_stream_goes_quiet() -> None:
    r = Relay()
    r.command(0.2, 0.0, now=10.0)
    assert not r.owes_stop(10.1)  # within the gap: the page is still sending
    assert r.owes_stop(10.2)
    assert not r.owes_stop(10.3)  # once, then quiet: the station never keeps it alive
    r.command(0.0, 0.0, now=11.0)
    assert not r.owes_stop(12.0)  # a zero command is not a motion


def test_listen_address_is_checked() -> None:
    assert parse_listen("0.0.0.0:8765") == ("0.0.0.0", 8765)
    assert parse_listen("[::1]:0") == ("::1", 0)
    for bad in ("8765", "localhost:8765", "127.0.0.1:", "127.0.0.1:70000", ":8765"):
        with pytest.raises(ValueError, match="--listen"):
            parse_listen(bad)


def test_scans_are_drawn_at_the_pose_of_their_own_time() -> None:
    h = PoseHistory()
    h.add(1_000_000_000, 1.0, 0.5, 3.1)
    h.add(1_100_000_000, 1.1, 0.5, -3.1)  # across the +-pi seam
    h.add(1_100_000_000, 9.0, 9.0, 0.0)  # a repeat of the same time is ignored
    x, y, theta = h.at(1_050_000_000) or (0.0, 0.0, 0.0)
    assert abs(x - 1.05) < 1e-9 and y == 0.5
    assert abs(abs(theta) - math.pi) < 1e-6  # the short way round, not through 0
    assert h.at(1_200_000_000) is None  # newer than the newest pose: wait for one
    h.add(2_000_000_000, 2.0, 0.5, 0.0)  # the marker was lost for 0.9 s
    assert h.at(1_500_000_000) is None


# -- fixtures ------------------------------------------------------------------------------


class Console:
    def __init__(self, link: RobotLink) -> None:
        self.log = open(link.root / "console.log", "w")  # noqa: SIM115 (closed by terminate)
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "station.cli",
                "console",
                "--listen",
                "127.0.0.1:0",
                "--no-browser",
            ],
            stdout=subprocess.PIPE,
            stderr=self.log,
            text=True,
            env=link.env,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        m = re.search(r"(http://\S+)/\?token=(\S+)", line)
        if m is None:
            terminate(self.proc, self.log)
            log = (link.root / "console.log").read_text()
            raise AssertionError(f"no URL from station console: {line!r}\n{log}")
        self.base, self.token = m.group(1), m.group(2)
        self.url = f"{self.base}/?token={self.token}"


@pytest.fixture(scope="module")
def console(module_link: RobotLink) -> Iterator[Console]:
    c = Console(module_link)
    try:
        yield c
    finally:
        terminate(c.proc, c.log)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not CHROMIUM.exists():
        pytest.skip("needs Debian's chromium (make test installs it)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = launch(pw)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def robot(module_link: RobotLink) -> Iterator[Any]:
    client = module_link.client()
    try:
        yield client
    finally:
        client.close()  # type: ignore[attr-defined]


@pytest.fixture
def fresh(browser: Any, robot: Any) -> Iterator[None]:
    """Each test starts and ends with the robot stopped and the e-stop released, and with
    no page left open (a failed test's page would keep the driver's seat from the next)."""
    yield
    for context in list(browser.contexts):
        context.close()
    robot.call("release")
    robot.call("stop")


def drive(robot: Any) -> dict[str, Any]:
    d: dict[str, Any] = robot.call("status")["drive"]
    return d


def open_page(browser: Any, console: Console, *, gamepad: bool = False) -> Any:
    page = browser.new_page(viewport={"width": 1366, "height": 768})
    if gamepad:  # the Gamepad API, faked in the page: the test moves its sticks and buttons
        page.add_init_script(
            """
            window.__pad = {connected: true, id: "fake", index: 0, mapping: "standard",
              axes: [0, 0, 0, 0],
              buttons: Array.from({length: 17}, () => ({pressed: false, value: 0}))};
            navigator.getGamepads = () => [window.__pad];
            """
        )
    page.goto(console.url)
    page.wait_for_function("document.body.dataset.ws === 'open'", timeout=15000)
    page.wait_for_function("document.querySelector('#pattern').options.length > 0")
    return page


def take_control(page: Any) -> None:
    page.click("#take")
    page.wait_for_function("document.body.dataset.seat === 'driver'")


def wait_moving(robot: Any, timeout: float = 5.0) -> bool:
    return wait_for(lambda: drive(robot)["linear"] > 0.01, timeout)


def wait_stopped(robot: Any, timeout: float = 5.0) -> bool:
    return wait_for(lambda: drive(robot)["linear"] == 0.0 and drive(robot)["left"] == 0.0, timeout)


def driving_page(browser: Any, console: Console, robot: Any) -> Any:
    """A page in the driver's seat, holding w, with the robot moving."""
    page = open_page(browser, console)
    take_control(page)
    page.keyboard.down("w")
    assert wait_moving(robot), drive(robot)
    return page


def page_pose_m(page: Any) -> tuple[float, float]:
    """The robot's place as the page draws it: canvas pixels back to metres."""
    d = page.eval_on_selector("#arena", "e => ({...e.dataset})")
    scale, ox, oy = float(d["scale"]), float(d["ox"]), float(d["oy"])
    return (float(d["posePx"]) - ox) / scale, (oy - float(d["posePy"])) / scale


# -- browser tests ---------------------------------------------------------------------


@needs_browser
def test_page_shows_the_robot_where_the_simulator_has_it(
    browser: Any, console: Console, robot: Any, module_link: RobotLink, fresh: None
) -> None:
    page = open_page(browser, console)
    page.wait_for_function("document.querySelector('#arena').dataset.pose === 'live'")
    # the simulator's own pose: a short session writes it to sim_truth.csv
    sid = robot.call("session_start", label="truth")["id"]
    time.sleep(1.0)
    robot.call("session_stop")
    truth = SessionReader(module_link.state / "sessions" / sid).sim_truth()
    assert truth is not None and len(truth.x) > 0
    page.wait_for_timeout(300)
    x, y = page_pose_m(page)
    err = ((x - truth.x[-1]) ** 2 + (y - truth.y[-1]) ** 2) ** 0.5
    assert err < 0.02, (x, y, truth.x[-1], truth.y[-1])
    # the LiDAR (the robot's scan op) over the live map, and the camera preview (<= 5/s)
    page.wait_for_function("state.scan && state.scan.points.length > 100 && state.map.scans > 0")
    page.wait_for_function("Number(document.querySelector('#preview').dataset.frames) > 0")
    assert page.eval_on_selector("#preview", "e => e.naturalWidth") == 480
    # the markers and the camera's view are drawn from the survey and the robot's config
    hello_fov = page.evaluate("state.hello.fov")
    assert hello_fov is not None and len(hello_fov) >= 4
    assert page.evaluate("state.hello.arena.markers.length") == 15
    page.close()


@needs_browser
def test_holding_w_drives_and_releasing_stops(
    browser: Any, console: Console, robot: Any, fresh: None
) -> None:
    page = driving_page(browser, console, robot)
    page.keyboard.up("w")
    assert wait_stopped(robot), drive(robot)
    assert drive(robot)["deadman"] is False  # the page's own stop did it, not the deadman
    page.close()


@needs_browser
def test_closing_the_tab_mid_drive_stops_within_half_a_second(
    browser: Any, console: Console, robot: Any, fresh: None
) -> None:
    page = driving_page(browser, console, robot)
    with StallProbe() as probe:
        t0 = time.monotonic()
        page.close()
        assert wait_stopped(robot, timeout=3.0)
        took = time.monotonic() - t0
    assert took < 0.5 + probe.max_late_s, (took, probe.max_late_s)


@needs_browser
def test_a_page_that_goes_quiet_is_not_kept_alive_by_the_station(
    browser: Any, console: Console, robot: Any, fresh: None
) -> None:
    page = driving_page(browser, console, robot)
    page.evaluate("window.send = () => {}")  # as a laptop asleep: its socket open, silent
    assert wait_stopped(robot, timeout=3.0)
    page.wait_for_timeout(300)
    assert drive(robot)["linear"] == 0.0  # and nothing restarts it
    page.keyboard.up("w")
    page.close()


@needs_browser
def test_estop_latches_refuses_drive_until_released_on_purpose(
    browser: Any, console: Console, robot: Any, fresh: None
) -> None:
    page = open_page(browser, console)
    take_control(page)
    page.click("#estop")
    page.wait_for_function("document.body.dataset.estop === 'true'")
    assert drive(robot)["estop"] is True
    page.keyboard.down("w")
    page.wait_for_timeout(600)
    assert drive(robot)["linear"] == 0.0
    page.keyboard.up("w")
    page.click("#release")  # a plain click is not a release
    page.wait_for_timeout(400)
    assert drive(robot)["estop"] is True
    box = page.locator("#release").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.wait_for_timeout(1300)
    page.mouse.up()
    page.wait_for_function("document.body.dataset.estop === 'false'")
    page.keyboard.down("w")
    assert wait_moving(robot)
    page.keyboard.up("w")
    assert wait_stopped(robot)
    page.close()


@needs_browser
def test_a_pattern_runs_from_the_page_and_the_estop_ends_it(
    browser: Any, console: Console, robot: Any, fresh: None
) -> None:
    page = open_page(browser, console)
    take_control(page)
    page.select_option("#pattern", "square")
    page.click("#run")
    page.wait_for_function("document.querySelector('#pattern-state').dataset.state === 'running'")
    assert wait_moving(robot)
    page.click("#estop")
    page.wait_for_function(
        "document.querySelector('#pattern-state').dataset.state === 'interrupted'"
    )
    assert wait_stopped(robot)
    page.close()


@needs_browser
def test_a_second_page_cannot_drive_until_handed_over(
    browser: Any, console: Console, robot: Any, fresh: None
) -> None:
    first = open_page(browser, console)
    take_control(first)
    second = open_page(browser, console)
    second.click("#take")  # asks; the seat stays with the first
    first.wait_for_function("!document.querySelector('#asked').hidden")
    assert second.evaluate("document.body.dataset.seat") == "watcher"
    second.keyboard.down("w")
    second.wait_for_timeout(600)
    assert drive(robot)["linear"] == 0.0
    second.keyboard.up("w")
    first.click("#handover")
    second.wait_for_function("document.body.dataset.seat === 'driver'")
    second.keyboard.down("w")
    assert wait_moving(robot)
    second.keyboard.up("w")
    assert wait_stopped(robot)
    first.close()
    second.close()


@needs_browser
def test_session_from_the_page_is_listed_and_pulled_verified(
    browser: Any, console: Console, robot: Any, module_link: RobotLink, fresh: None
) -> None:
    page = open_page(browser, console)
    take_control(page)
    page.fill("#label", "from-the-page")
    page.click("#start")
    page.wait_for_function("document.querySelector('#rec').textContent.includes('recording')")
    page.wait_for_timeout(800)
    page.click("#stop-session")
    page.wait_for_function("!document.querySelector('#rec').textContent.includes('recording')")
    r = module_link.station("session", "list", "--json")
    assert r.returncode == 0, r.stderr
    rows = [row for row in json.loads(r.stdout) if row["label"] == "from-the-page"]
    assert len(rows) == 1 and rows[0]["records"] > 0
    sid = rows[0]["id"]
    page.click("#list")
    page.wait_for_selector(f"tr[data-session='{sid}'] button.pull")
    page.evaluate(
        """() => { window.__pulls = [];
        const bar = document.querySelector('#pull-progress');
        new MutationObserver(() => window.__pulls.push([bar.value, bar.max]))
          .observe(bar, {attributes: true}); }"""
    )
    page.click(f"tr[data-session='{sid}'] button.pull")
    page.wait_for_function(
        "document.querySelector('#pull-state').dataset.state !== 'running' && "
        "document.querySelector('#pull-state').dataset.state !== undefined",
        timeout=30000,
    )
    assert page.eval_on_selector("#pull-state", "e => e.dataset.state") == "verified"
    seen = page.evaluate("window.__pulls")
    assert any(v < m for v, m in seen), seen  # the bar showed the download under way
    value, top = page.evaluate(
        "[document.querySelector('#pull-progress').value, "
        "document.querySelector('#pull-progress').max]"
    )
    assert value == top > 0
    assert (module_link.data / sid / "manifest.json").exists()
    page.close()


@needs_browser
def test_gamepad_drives_and_letting_go_of_its_deadman_stops(
    browser: Any, console: Console, robot: Any, fresh: None
) -> None:
    page = open_page(browser, console, gamepad=True)
    take_control(page)
    page.evaluate("window.__pad.axes[1] = -0.8")  # stick forward, deadman not held
    page.wait_for_timeout(500)
    assert drive(robot)["linear"] == 0.0
    page.evaluate("window.__pad.buttons[4] = {pressed: true, value: 1}")
    assert wait_moving(robot)
    page.evaluate("window.__pad.buttons[4] = {pressed: false, value: 0}")  # stick still forward
    assert wait_stopped(robot)
    page.close()


def _ws_status(url: str, origin: str) -> int:
    import aiohttp

    async def go() -> int:
        async with aiohttp.ClientSession() as s:
            try:
                async with s.ws_connect(url, headers={"Origin": origin}) as ws:
                    await ws.close()
                    return 101
            except aiohttp.WSServerHandshakeError as e:
                return e.status

    return _off_loop(go)


def _off_loop(coro: Any) -> Any:
    """Run a coroutine in a thread of its own (Playwright's sync API holds this one's loop)."""
    with ThreadPoolExecutor(1) as pool:
        return pool.submit(lambda: asyncio.run(coro())).result()


def _http_status(url: str) -> int:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return int(r.status)
    except urllib.error.HTTPError as e:
        return e.code


def test_without_the_token_or_from_another_origin_it_is_refused(console: Console) -> None:
    base, token = console.base, console.token
    assert _http_status(f"{base}/") == 403
    assert _http_status(f"{base}/?token=wrong") == 403
    assert _http_status(console.url) == 200
    ws = base.replace("http://", "ws://") + "/ws"
    assert _ws_status(f"{ws}", base) == 403
    assert _ws_status(f"{ws}?token={token}", "http://evil.example") == 403
    assert _ws_status(f"{ws}?token={token}", base) == 101
    # only the page's own files: no path reaches the keys
    for path in ("station.key_secret", "..%2F..%2Fstation-keys%2Fstation.key_secret"):
        assert _http_status(f"{base}/static/{path}?token={token}") == 404


def test_hostile_messages_leave_the_console_serving(console: Console, robot: Any) -> None:
    import aiohttp

    ws_url = console.base.replace("http://", "ws://") + f"/ws?token={console.token}"

    async def go() -> list[str]:
        kinds: list[str] = []
        async with (
            aiohttp.ClientSession() as s,
            s.ws_connect(ws_url, headers={"Origin": console.base}) as ws,
        ):
            for junk in (
                "not json",
                "[1, 2]",
                '{"type": "drive", "linear": "fast", "angular": 0}',
                '{"type": "drive", "linear": 1e999, "angular": 0}',
                '{"type": "pull", "id": "../../etc"}',
                '{"type": 42}',
            ):
                await ws.send_str(junk)
            await ws.send_str('{"type": "take"}')
            await ws.send_str('{"type": "drive", "linear": NaN, "angular": 0}')
            await ws.send_str('{"type": "sessions"}')
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and "sessions" not in kinds:
                msg = await ws.receive_json(timeout=10)
                kinds.append(msg["type"])
        return kinds

    kinds = _off_loop(go)
    assert "sessions" in kinds and "hello" in kinds
    assert drive(robot)["linear"] == 0.0
    assert console.proc.poll() is None


def test_a_pattern_fails_when_the_robot_stops_answering(
    console: Console, robot: Any, module_link: RobotLink
) -> None:
    """The robot's process frozen mid-pattern (SIGSTOP: its sockets stay open, nothing
    answers): the pattern gives up after PATTERN_LOST_S with no drive answered, not at the
    first reply that is over a second late; once the robot runs again it ends stopped."""
    import aiohttp

    ws_url = console.base.replace("http://", "ws://") + f"/ws?token={console.token}"
    pid = module_link.proc.pid

    async def go() -> tuple[float, str]:
        async with (
            aiohttp.ClientSession() as s,
            s.ws_connect(ws_url, headers={"Origin": console.base}) as ws,
        ):
            await ws.send_str('{"type": "take"}')
            await ws.send_str('{"type": "pattern", "name": "square"}')
            deadline = time.monotonic() + 20
            frozen_at: float | None = None
            while time.monotonic() < deadline:
                msg = await ws.receive_json(timeout=20)
                if msg["type"] != "pattern":
                    continue
                if "end" in msg:
                    assert frozen_at is not None, msg  # it ended before the robot froze
                    return time.monotonic() - frozen_at, str(msg["end"])
                if frozen_at is None and msg["t"] > 0.5:  # driving its first side
                    os.kill(pid, signal.SIGSTOP)
                    frozen_at = time.monotonic()
            raise AssertionError("the pattern never ended")

    assert drive(robot)["linear"] == 0.0
    try:
        with StallProbe() as probe:
            took, end = _off_loop(go)
    finally:
        os.kill(pid, signal.SIGCONT)
    assert end.startswith("failed: "), end
    # one drive reply over 1 s late is ridden out: it fails only after ~3 s unanswered (a
    # call in flight when the robot froze may have been sent up to 1 s before; a stall of
    # the machine before the freeze may have made a reply late already)
    assert took > PATTERN_LOST_S - 1.1 - probe.max_late_s, (took, probe.max_late_s)
    assert wait_stopped(robot, timeout=10.0), drive(robot)
    assert console.proc.poll() is None
    assert _http_status(console.url) == 200
