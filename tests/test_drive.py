"""``station drive``: the key state machine, and teleop / scripted runs against a real robotd.

The end-to-end tests run the real ``station`` and ``robotd`` processes on
loopback (``RobotLink`` from conftest, with the camera left out so the robot
starts in about a second) and judge the robot by what it reports itself:
its ``status`` op and telemetry. ``drive.motors_set_ns`` is the robot's
monotonic time of its last motor set-point; robotd runs on this machine, so
it is on the same clock as ``time.monotonic_ns()`` here.
"""

from __future__ import annotations

import fcntl
import itertools
import os
import pty
import select
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from station.teleop_keys import (
    FIRST_HOLD_S,
    LINEAR_SPEED,
    REPEAT_HOLD_S,
    SEND_HZ,
    Command,
    KeyDecoder,
    TeleopMachine,
)
from tests.conftest import REPO, RobotLink, StallProbe, cli_env, free_port, station

PERIOD = 1.0 / SEND_HZ

# -- the key state machine (pure, on a fake clock) ----------------------------------------


def _simulate(
    machine: TeleopMachine, presses: list[tuple[float, str]], until: float, dt: float = 0.002
) -> list[tuple[float, Command]]:
    """Run the machine as the terminal loop does: presses at their times, tick every dt."""
    sent: list[tuple[float, Command]] = []
    queue = sorted(presses)
    t = 0.0
    while t <= until:
        while queue and queue[0][0] <= t:
            cmd = machine.key(queue.pop(0)[1], t)
            if cmd is not None:
                sent.append((t, cmd))
        cmd = machine.tick(t)
        if cmd is not None:
            sent.append((t, cmd))
        t = round(t + dt, 9)
    return sent


def _held(
    key: str, start: float, end: float, delay: float = 0.5, interval: float = 0.033
) -> list[tuple[float, str]]:
    """A key held from start to end as a terminal reports it: press, delay, then repeats."""
    presses = [(start, key)]
    t = start + delay
    while t <= end:
        presses.append((t, key))
        t += interval
    return presses


def test_held_key_sends_at_20hz_then_one_stop_then_silence() -> None:
    m = TeleopMachine()
    presses = _held("i", 0.0, 1.5)  # a 500 ms initial repeat delay, then 30 Hz repeats
    last_repeat = presses[-1][0]
    sent = _simulate(m, presses, until=3.0)
    drives = [(t, c) for t, c in sent if c.op == "drive"]
    stops = [(t, c) for t, c in sent if c.op == "stop"]
    # sent at once on the press, then every 50 ms, through the initial repeat delay too
    assert drives[0][0] == 0.0
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(drives)]
    assert all(abs(g - PERIOD) < 0.003 for g in gaps), gaps
    assert all(c == Command("drive", LINEAR_SPEED, 0.0) for _t, c in drives)
    assert drives[-1][0] <= last_repeat + REPEAT_HOLD_S
    assert len(drives) == pytest.approx((last_repeat + REPEAT_HOLD_S) / PERIOD, abs=2)
    # released: exactly one stop, REPEAT_HOLD_S after the last repeat, and nothing after it
    assert len(stops) == 1
    assert stops[0][0] == pytest.approx(last_repeat + REPEAT_HOLD_S, abs=0.005)
    assert sent[-1] == stops[0]
    assert m.next_deadline() is None  # idle: the loop has nothing to wake up for


def test_tap_drives_for_the_first_hold_then_stops() -> None:
    sent = _simulate(TeleopMachine(), [(0.0, "w")], until=2.0)
    stop_t = [t for t, c in sent if c.op == "stop"]
    assert stop_t == [pytest.approx(FIRST_HOLD_S, abs=0.005)]
    drives = [c for _t, c in sent if c.op == "drive"]
    assert len(drives) == pytest.approx(FIRST_HOLD_S / PERIOD + 1, abs=1)  # 0, 50 ms, ...


def test_stop_key_stops_at_once_and_other_key_switches_at_once() -> None:
    m = TeleopMachine()
    sent = _simulate(m, [*_held("i", 0.0, 0.8), (0.9, "j"), (1.0, " ")], until=2.0)
    assert (pytest.approx(0.9), Command("drive", 0.0, 1.0)) in sent  # switched on the press
    assert Command("stop") not in [c for t, c in sent if t < 1.0]  # no stop in between
    assert [c for t, c in sent if t >= 1.0] == [Command("stop")]  # space: one stop, at once
    assert [t for t, c in sent if c.op == "stop"] == [pytest.approx(1.0)]


def test_key_map_directions_and_caps_lock() -> None:
    m = TeleopMachine()
    expect = {
        "i": (1, 0), "up": (1, 0), ",": (-1, 0), "down": (-1, 0), "s": (-1, 0),
        "a": (0, 1), "left": (0, 1), "d": (0, -1), "right": (0, -1),
        "u": (1, 1), "o": (1, -1), "m": (-1, -1), ".": (-1, 1), "I": (1, 0),
    }  # fmt: skip
    for t, (key, (lin, ang)) in enumerate(expect.items()):
        cmd = m.key(key, float(t))
        assert cmd == Command("drive", lin * m.linear, ang * m.angular), key


def test_speed_scaling_all_linear_angular_and_the_robot_limit() -> None:
    m = TeleopMachine(max_linear=0.5, max_angular=2.5)
    for k in "qqq":
        assert m.key(k, 0.0) is None
    assert m.linear_scale == pytest.approx(1.1**3) and m.angular_scale == pytest.approx(1.1**3)
    m.key("z", 0.0)
    assert m.linear == pytest.approx(LINEAR_SPEED * 1.1**2)
    m.key("t", 0.0)
    m.key("n", 0.0)
    assert m.linear_scale == pytest.approx(1.1**3)
    assert m.angular_scale == pytest.approx(1.1)
    for _ in range(30):
        m.key("Q", 0.0)  # Caps Lock: the same key
    assert m.linear == pytest.approx(0.5) and m.angular == pytest.approx(2.5)
    # a held key picks the new speed up at its next periodic send
    m = TeleopMachine()
    sent = _simulate(m, [*_held("i", 0.0, 1.0), (0.52, "q")], until=0.6)
    assert sent[0][1].linear == pytest.approx(LINEAR_SPEED)
    assert sent[-1][1].linear == pytest.approx(LINEAR_SPEED * 1.1)
    assert TeleopMachine(scale=0.01).linear_scale == pytest.approx(0.1)  # never to zero


def test_estop_key_latches_ignores_motion_until_release() -> None:
    m = TeleopMachine()
    sent = _simulate(m, [*_held("i", 0.0, 1.0), (0.7, "e")], until=2.0)
    assert sent[-1] == (pytest.approx(0.7), Command("estop"))  # no drive or stop after it
    assert m.estopped
    assert m.key("i", 2.0) is None and m.tick(2.1) is None
    assert m.key("g", 2.2) == Command("release")
    assert m.key("i", 2.3) == Command("drive", LINEAR_SPEED, 0.0)
    m.note_estopped()  # the robot says so (another station): the held key is dropped
    assert m.held is None and m.tick(2.4) is None
    assert m.key("E", 2.5) == Command("estop")  # Caps Lock does not turn e into a release


def test_record_and_quit_keys() -> None:
    m = TeleopMachine()
    assert m.key("r", 0.0) == Command("record")
    m.key("i", 0.1)
    assert m.key("esc", 0.2) == Command("quit") and m.held is None
    assert m.key("ctrl-c", 0.3) == Command("quit")
    assert m.key("x", 0.4) is None and m.key("F", 0.5) is None  # not in the map: nothing


def test_key_decoder_arrows_esc_ctrl_c_split_sequences() -> None:
    d = KeyDecoder()
    keys = d.feed(b"i\x1b[A\x1bOD\x1b[1;5C,\x03", 0.0)
    assert keys == ["i", "up", "left", "right", ",", "ctrl-c"]
    assert d.feed(b"\x1b", 1.0) == []  # maybe the start of an arrow: wait
    assert d.flush(1.01) == [] and d.deadline() == pytest.approx(1.05)
    assert d.feed(b"[B", 1.02) == ["down"]  # the rest arrived (split over ssh)
    assert d.feed(b"\x1b", 2.0) == []
    assert d.flush(2.06) == ["esc"]  # nothing followed: the Esc key
    assert d.feed(b"\x1b\x1b[3~q\x1bx\xc3\xa9", 3.0) == ["esc", "q"]  # Delete, Alt+x, é dropped
    assert d.deadline() is None


# -- against the real robot ----------------------------------------------------------------


@pytest.fixture
def link(tmp_path: Path, nocam_config: Path) -> Iterator[RobotLink]:
    """``robot_link`` without the camera: robotd starts in ~1 s instead of ~4 s."""
    lk = RobotLink(tmp_path, ("--config", str(nocam_config)))
    try:
        yield lk
    finally:
        lk.stop()


def _status(client: Any) -> dict[str, Any]:
    result: dict[str, Any] = client.call("status")
    return result


def _wait(pred: Callable[[], bool], timeout: float, step: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return pred()


def _station_popen(link: RobotLink, *args: str, **kw: Any) -> subprocess.Popen[bytes]:
    kw.setdefault("env", link.env)
    return subprocess.Popen([sys.executable, "-m", "station.cli", *args], cwd=REPO, **kw)


def _stopped(d: dict[str, Any]) -> bool:
    return d["left"] == 0.0 and d["right"] == 0.0 and d["cmd_linear"] == 0.0


def test_pattern_square_drives_the_robot_and_ends_stopped(link: RobotLink) -> None:
    client: Any = link.client()
    with client:
        proc = _station_popen(
            link,
            "drive", "--pattern", "square", "--speed-scale", "1.6", "--record", "sq",
            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        straight = turning = 0
        while proc.poll() is None:
            d = client.telemetry(timeout_s=2.0).drive  # the robot's own telemetry stream
            straight += d.left > 0.3 and abs(d.left - d.right) < 0.01
            turning += d.left < -0.1 < 0.1 < d.right  # counter-clockwise, on the spot
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert straight >= 10 and turning >= 5, (straight, turning)  # at 10 Hz
        assert "square: done; robot stopped; session" in out.decode()
        d = _status(client)["drive"]
        assert _stopped(d) and not d["deadman"], d  # stopped by the station, not the deadman
        sessions = client.call("session_list")
        assert [(s["label"], s["state"] != "recording") for s in sessions] == [("sq", True)]


def test_sigkill_of_the_station_stops_the_motors_within_half_a_second(link: RobotLink) -> None:
    client: Any = link.client()
    with client:
        proc = _station_popen(
            link, "drive", "--pattern", "square",
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        with StallProbe() as probe:
            try:
                # the first segment drives straight for 2.7 s; kill in the middle of it
                assert _wait(lambda: _status(client)["drive"]["left"] > 0.25, 10), "never drove"
                time.sleep(0.3)
                before = _status(client)["drive"]
                kill_ns = time.monotonic_ns()
                proc.kill()
            finally:
                proc.kill()
                proc.wait()
            assert before["left"] > 0.25 and not before["deadman"]
            # poll as fast as the link allows, so the first zero seen is the zero set-point
            # (motors_set_ns moves on with each later 50 Hz update: that only makes it stricter)
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                d = _status(client)["drive"]
                if d["left"] == 0.0 and d["right"] == 0.0:
                    break
            else:
                raise AssertionError("the motors never stopped")
        delay_s = (d["motors_set_ns"] - kill_ns) / 1e9
        # within 0.5 s, give or take only how late this VM woke processes meanwhile (measured)
        late = probe.max_late_s
        assert 0 < delay_s <= 0.5 + late, f"motors stopped {delay_s:.3f} s after the kill ({late=})"
        assert d["deadman"]  # the robot's own deadman did it: nothing else could


def test_ctrl_c_of_a_scripted_run_stops_the_robot_and_its_session(link: RobotLink) -> None:
    client: Any = link.client()
    with client:
        proc = _station_popen(
            link, "drive", "--pattern", "figure8", "--record", "f8",
            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        try:
            assert _wait(lambda: _status(client)["drive"]["left"] > 0.1, 10), "never drove"
            assert _status(client)["session"]["state"] == "recording"
            proc.send_signal(signal.SIGINT)  # what Ctrl-C in its terminal sends
            _out, err = proc.communicate(timeout=5)
        finally:
            proc.kill()
            proc.wait()
        assert proc.returncode == 130
        assert "figure8: interrupted; robot stopped; session" in err.decode()
        assert "Traceback" not in err.decode()
        s = _status(client)
        assert s["drive"]["cmd_linear"] == 0.0 and not s["drive"]["deadman"]  # its stop
        assert s["session"]["state"] == "idle"
        assert [x["label"] for x in client.call("session_list")] == ["f8"]


class PtyStation:
    """``station drive`` on a pseudo-terminal, as a person at a terminal would run it."""

    def __init__(self, link: RobotLink, *args: str) -> None:
        self.master, self.slave = pty.openpty()
        fcntl.ioctl(self.slave, termios.TIOCSWINSZ, struct.pack("HHHH", 60, 140, 0, 0))
        self.cooked = termios.tcgetattr(self.slave)
        env = dict(link.env, TERM="xterm-256color")
        self.proc = _station_popen(
            link,
            "drive",
            *args,
            stdin=self.slave,
            stdout=self.slave,
            stderr=self.slave,
            start_new_session=True,
            env=env,
        )
        self.output = bytearray()
        self._done = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:  # drain the screen, or the station blocks writing to it
        while not self._done.is_set():
            if select.select([self.master], [], [], 0.05)[0]:
                try:
                    self.output += os.read(self.master, 65536)
                except OSError:
                    return

    def wait_for(self, text: bytes, timeout: float = 10.0) -> None:
        if not _wait(lambda: text in self.output, timeout, 0.02):
            raise AssertionError(f"{text!r} never shown: {bytes(self.output[-2000:])!r}")

    def type(self, keys: bytes) -> None:
        os.write(self.master, keys)

    def hold(self, key: bytes, seconds: float, every: float = 0.03) -> None:
        """A held key as a terminal sends it: the key, then its auto-repeats."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.type(key)
            time.sleep(every)

    def lflag(self) -> int:
        return int(termios.tcgetattr(self.slave)[3])

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self._done.set()
        self._reader.join()
        os.close(self.master)
        os.close(self.slave)


@pytest.fixture
def pty_station(link: RobotLink) -> Iterator[Callable[..., PtyStation]]:
    made: list[PtyStation] = []

    def make(*args: str) -> PtyStation:
        made.append(PtyStation(link, *args))
        return made[-1]

    yield make
    for p in made:
        p.close()


@pytest.fixture
def teleop(
    link: RobotLink, pty_station: Callable[..., PtyStation]
) -> Iterator[tuple[Any, PtyStation]]:
    """A client of the robot and ``station drive`` on a pty, its key map on screen."""
    client: Any = link.client()
    with client:
        st = pty_station()
        st.wait_for(b"release e-stop")
        yield client, st


def test_teleop_on_a_pty_drives_stops_on_release_estops_and_quits(
    link: RobotLink, teleop: tuple[Any, PtyStation]
) -> None:
    client, st = teleop  # the key map is on screen: raw mode is on
    assert not st.lflag() & (termios.ICANON | termios.ECHO | termios.ISIG)
    st.wait_for(b"encoders")  # telemetry arrived and is shown

    st.hold(b"i", 1.0)
    d = _status(client)["drive"]
    assert d["left"] > 0.2 and d["left"] == pytest.approx(d["right"]), d  # straight ahead
    released = time.monotonic()
    assert _wait(lambda: _stopped(_status(client)["drive"]), 2.0), "did not stop on release"
    # repeat hold (0.2 s) + ramp down from 0.25 m/s at 1.5 m/s² (0.17 s), with slack
    assert time.monotonic() - released < 0.8
    d = _status(client)["drive"]
    assert not d["deadman"] and not d["estop"]  # the station's stop did it

    st.type(b"e")
    assert _wait(lambda: _status(client)["drive"]["estop"], 2.0), "e did not e-stop"
    st.wait_for(b"LATCHED")
    st.hold(b"i", 0.3)
    assert _stopped(_status(client)["drive"])  # motion keys are ignored while e-stopped
    # a scripted run refuses an e-stopped robot, before opening its session
    _one_line_error(link.station("drive", "--pattern", "square", "--record", "x"), 1, "e-stop")
    assert client.call("session_list") == []
    st.type(b"g")
    assert _wait(lambda: not _status(client)["drive"]["estop"], 2.0), "g did not release"

    st.hold(b"w", 0.5)
    assert _status(client)["drive"]["left"] > 0.2
    st.type(b"\x03")  # Ctrl-C while driving
    assert st.proc.wait(timeout=5) == 0
    d = _status(client)["drive"]
    assert d["cmd_linear"] == 0.0 and not d["deadman"], d  # stop sent on the way out
    assert _wait(lambda: _stopped(_status(client)["drive"]), 1.0)
    assert st.lflag() & termios.ICANON and st.lflag() & termios.ECHO  # terminal restored
    assert termios.tcgetattr(st.slave) == st.cooked


def test_teleop_sigterm_stops_the_robot_and_restores_the_terminal(
    teleop: tuple[Any, PtyStation],
) -> None:
    client, st = teleop
    st.hold(b"i", 0.5)
    assert _status(client)["drive"]["left"] > 0.2
    st.proc.send_signal(signal.SIGTERM)
    assert st.proc.wait(timeout=5) == 128 + signal.SIGTERM
    d = _status(client)["drive"]
    assert d["cmd_linear"] == 0.0 and not d["deadman"], d
    assert termios.tcgetattr(st.slave) == st.cooked


def _one_line_error(r: subprocess.CompletedProcess[str], code: int, text: str) -> None:
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("station: ") and text in lines[0], r.stderr
    assert "Traceback" not in r.stderr + r.stdout


def _stations(*runs: tuple[str, ...]) -> list[subprocess.CompletedProcess[str]]:
    """Several short ``station`` runs at once (each is mostly interpreter start-up)."""
    env = cli_env()
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "station.cli", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=REPO,
        )
        for args in runs
    ]
    done = []
    for p in procs:
        out, err = p.communicate(timeout=30)
        done.append(subprocess.CompletedProcess(p.args, p.returncode, out, err))
    return done


def test_bad_pattern_script_scale_and_dead_link_are_one_line_errors(tmp_path: Path) -> None:
    # patterns, scripts and flags are checked before connecting: no robot needed
    toml_error = tmp_path / "bad.toml"
    toml_error.write_text("[[segments]]\nlinear = 0.2\nangular = \n")
    bad_value = tmp_path / "neg.toml"
    bad_value.write_text("[[segments]]\nlinear = 0.2\nduration = -1\n")
    keys = tmp_path / "keys"
    assert station("keys", "init", "--keys-dir", str(keys)).returncode == 0
    nobody = (
        "--keys-dir", str(keys), "--robot-key", str(keys / "station.key"),
        "--control-port", str(free_port()), "--timeout", "0.5",
    )  # fmt: skip
    runs = _stations(
        ("drive", "--pattern", "circle"),
        ("drive", "--script", str(toml_error)),
        ("drive", "--script", str(bad_value)),
        ("drive", "--pattern", "square", "--speed-scale", "0"),
        ("drive", "--pattern", "square", *nobody),
    )
    _one_line_error(runs[0], 2, "unknown drive pattern 'circle' (one of square, figure8")
    _one_line_error(runs[1], 2, "bad.toml: not valid TOML")
    _one_line_error(runs[2], 2, "segments[0].duration: must be > 0")
    _one_line_error(runs[3], 2, "--speed-scale must be > 0")
    _one_line_error(runs[4], 3, "connection refused")


def test_sigstop_and_sigcont_of_teleop_do_not_resume_motion(teleop: tuple[Any, PtyStation]) -> None:
    client, st = teleop
    st.hold(b"i", 0.6)
    assert _status(client)["drive"]["left"] > 0.2
    st.proc.send_signal(signal.SIGSTOP)
    try:
        st.hold(b"i", 0.8)  # the key is still held: its repeats queue up in the terminal
        assert _wait(lambda: _status(client)["drive"]["deadman"], 3.0), "no deadman stop"
    finally:
        st.proc.send_signal(signal.SIGCONT)
    # no operator action after SIGCONT: neither the queued keys nor the old key state move it
    end = time.monotonic() + 1.5
    while time.monotonic() < end:
        d = _status(client)["drive"]
        assert d["left"] == 0.0 and d["right"] == 0.0, d
        time.sleep(0.02)
    st.wait_for(b"paused")
    st.hold(b"i", 0.6)  # a fresh key press drives again (the station re-arms with a stop)
    assert _status(client)["drive"]["left"] > 0.1
    st.type(b"\x03")
    assert st.proc.wait(timeout=5) == 0
