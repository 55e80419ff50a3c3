"""A real robotd over loopback against hostile peers: it keeps serving, nothing is lost.

Nested and fuzzed requests, a descriptor flood under a low ``ulimit -n``, a
revoked key, a latched e-stop across kill -9, the deadman's new sequence; and
a fake robot sending hostile replies to the real station.
"""

from __future__ import annotations

import contextlib
import json
import random
import resource
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import msgspec
import pytest

from odomlab_testkit import fake_robot as testkit_fake_robot
from odomlab_testkit.robotd import fresh_keys
from shared.protocol import OPS, PROTOCOL_VERSION, request
from station.client import RobotError, RobotTimeout, RobotUnreachable
from tests.conftest import REPO, RobotLink, StallProbe, cli_env, free_port, wait_for
from tests.test_link import RawPeer


def _nested(depth: int) -> bytes:
    """A request whose args nest ``depth`` one-element arrays deep (about 1 kB for 1,000)."""
    inner = b"\x91" * depth + b"\x00"
    head = msgspec.msgpack.encode({"v": PROTOCOL_VERSION, "id": 5, "op": "drive"})
    # a fixmap of 3 entries becomes 4: ..., "args": {"x": [[[...]]]}
    return bytes([head[0] + 1]) + head[1:] + b"\xa4args\x81\xa1x" + inner


def _fuzz(rng: random.Random) -> bytes:
    """One hostile request: random bytes, a mutated valid one, or odd values for real ops."""
    kind = rng.random()
    values: list[Any] = [
        None, True, -1, 2**63 - 1, -(2**63), 1e308, float("nan"), "", "x" * 70, "café",
        "../../x", "\x00", [], {}, [1, [2, [3]]], {"a": {"b": 1}}, b"\xff\xfe",
    ]  # fmt: skip
    if kind < 0.2:
        return rng.randbytes(rng.randint(0, 64))
    op = rng.choice([*OPS, "nope", "", 7])
    args: Any = {}
    for name in rng.sample(["linear", "angular", "id", "label", "offset", "length", "z"], 3):
        args[name] = rng.choice(values)
    if op == "session_start" and rng.random() < 0.5:
        args = {"label": rng.choice(["café", "日本", "a/b", "x" * 64, " ", "ok-1"])}
    msg: dict[str, Any] = {"v": rng.choice([1, 1, 1, 2]), "id": rng.randint(0, 2**31), "op": op}
    msg["args"] = args if rng.random() < 0.9 else rng.choice(values)
    data = msgspec.msgpack.encode(msg)
    if kind < 0.4:  # flip a byte of a valid-looking request
        i = rng.randrange(len(data))
        data = data[:i] + bytes([rng.randrange(256)]) + data[i + 1 :]
    return data


def _status_time(peer: RawPeer, rid: int) -> float:
    t = time.monotonic()
    reply = peer.ask(request(rid, "status"), timeout=5.0)
    assert reply is not None and reply["ok"] and reply["id"] == rid, reply
    return time.monotonic() - t


def _drain(peer: RawPeer, expect: int, timeout: float = 10.0) -> list[dict[str, Any]]:
    out = []
    deadline = time.monotonic() + timeout
    while len(out) < expect and peer.sock.poll(max(1, round((deadline - time.monotonic()) * 1000))):
        out.append(msgspec.to_builtins(msgspec.msgpack.decode(peer.sock.recv_multipart()[0])))
    return out


def test_nested_and_fuzzed_requests_leave_status_and_estop_working(nocam_link: RobotLink) -> None:
    peer = RawPeer(nocam_link)
    try:
        for k in range(10):  # the message: 7 of 10 ended the link for good
            frame = _nested(1000)
            assert len(frame) < 1100
            reply = peer.ask(frame)
            assert reply is not None and reply["error"]["code"] == "bad_message", reply
            assert "nested deeper" in reply["error"]["message"]
            _status_time(peer, 100 + k)
        rng = random.Random(12)
        codes: dict[str, int] = {}
        for batch in range(4):
            frames = [_fuzz(rng) for _ in range(500)]
            for f in frames:
                peer.sock.send(f)
            for r in _drain(peer, len(frames)):
                code = r["error"]["code"] if not r["ok"] else "ok"
                codes[code] = codes.get(code, 0) + 1
            with StallProbe() as probe:
                took = _status_time(peer, 1000 + batch)
            # within 100 ms of the batch, give or take this VM's measured stalls
            assert took <= 0.1 + probe.max_late_s, (batch, took, probe.max_late_s)
        assert "internal" not in codes, codes
        assert codes.get("bad_message", 0) > 100 and codes.get("invalid_args", 0) > 100, codes
        with nocam_link.client() as c:  # type: ignore[attr-defined]
            c.call("session_stop") if c.call("status")["session"]["state"] == "recording" else None
            c.call("release")
            c.call("stop")
            # a non-ASCII label works: slugged in the id, kept as given
            s = c.call("session_start", label="café 日本")
            assert "cafe" in s["id"] and s["label"] == "café 日本", s
            c.call("session_stop")
            c.call("drive", linear=0.2, angular=0.0)
            assert c.call("estop")["left"] == 0.0
            with pytest.raises(RobotError) as err:
                c.call("drive", linear=0.2, angular=0.0)
            assert err.value.code == "estopped"
            c.call("release")
            c.call("stop")
    finally:
        peer.close()
    assert nocam_link.proc.poll() is None
    log = (nocam_link.root / "robotd.log").read_text()
    assert "Traceback" not in log, log[-3000:]


def test_deadman_stop_needs_a_new_command_sequence(nocam_link: RobotLink) -> None:
    with nocam_link.client() as c:  # type: ignore[attr-defined]
        c.call("release")
        c.call("stop")
        c.call("drive", linear=0.3, angular=0.0)
        assert wait_for(lambda: c.call("status")["drive"]["deadman"], 3.0)
        with pytest.raises(RobotError) as err:  # the stale command stream does not restart it
            c.call("drive", linear=0.3, angular=0.0)
        assert err.value.code == "deadman"
        assert c.call("status")["drive"]["left"] == 0.0
        c.call("stop")  # a new sequence
        assert c.call("drive", linear=0.3, angular=0.0)["cmd_linear"] == 0.3
        c.call("stop")


def test_track_limit_holds_at_every_corner(nocam_link: RobotLink) -> None:
    with nocam_link.client() as c:  # type: ignore[attr-defined]
        cfg = c.call("config")
        limit = cfg["devices"]["motors"]["max_track_speed"]
        lin, ang = cfg["drive"]["max_linear"], cfg["drive"]["max_angular"]
        c.call("release")
        c.call("stop")
        for v, w in [(lin, ang), (lin, -ang), (-lin, ang), (-lin, -ang), (0, ang), (lin, 0)]:
            peak = 0.0
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:  # through the whole ramp
                d = c.call("drive", linear=v, angular=w)
                peak = max(peak, abs(d["left"]), abs(d["right"]))
                time.sleep(0.03)
            assert peak <= limit + 1e-9, (v, w, peak)
            assert peak > 0.5 * limit
            c.call("stop")
            assert wait_for(lambda: c.call("status")["drive"]["left"] == 0.0, 3.0)


def test_revoked_key_is_cut_off_and_malformed_files_are_ignored(nocam_link: RobotLink) -> None:
    lk = nocam_link
    authorized = lk.state / "authorized_keys"
    (authorized / "broken.key").write_text("this is not a key\n")
    (authorized / "secret.key").write_bytes((lk.station_keys / "station.key_secret").read_bytes())
    with lk.client() as c:  # type: ignore[attr-defined]
        assert c.call("status")["v"] == PROTOCOL_VERSION
        c.telemetry(timeout_s=3.0)
        (authorized / "station.key").unlink()
        revoked = time.monotonic()

        def cut() -> bool:
            try:
                c.call("status", timeout_s=1.0)
                return False
            except RobotTimeout:
                return True

        assert wait_for(cut, 10.0), "the revoked station still gets answers"
        assert time.monotonic() - revoked < 2.0 + 1.0 + 5.0  # reload period + one call

        def no_telemetry() -> bool:  # once what was buffered before the cut is read
            try:
                c.telemetry(timeout_s=1.5)
                return False
            except RobotTimeout:
                return True

        assert wait_for(no_telemetry, 10.0), "the revoked station still gets telemetry"
    with lk.client() as c, pytest.raises(RobotUnreachable) as err:  # type: ignore[attr-defined]
        c.call("status", timeout_s=3.0)
    assert "refused this station's key" in str(err.value)
    log = (lk.root / "robotd.log").read_text()
    assert "broken.key: ignored" in log and "secret.key: ignored" in log
    assert "is no longer authorized" in log
    assert "refused station key SHA256:" in log
    # authorized again: the station gets in again (the module's later tests need it)
    for name in ("broken.key", "secret.key"):
        (authorized / name).unlink()
    (authorized / "station.key").write_bytes((lk.station_keys / "station.key").read_bytes())

    def answers() -> bool:  # a fresh station each time: one refused before the reload stays so
        with lk.client() as c:  # type: ignore[attr-defined]
            return _answers(c)

    assert wait_for(answers, 20)


def test_latched_estop_survives_kill_and_restart(nocam_link: RobotLink) -> None:
    lk = nocam_link  # the last test of the module's robotd: it kills and restarts it
    r = lk.station("estop")
    assert r.returncode == 0 and "E-STOP latched" in r.stdout, r.stderr
    lk.proc.kill()
    lk.restart()
    with lk.client() as c:  # type: ignore[attr-defined]
        assert c.call("status")["drive"]["estop"] is True
        with pytest.raises(RobotError) as err:
            c.call("drive", linear=0.2, angular=0.0)
        assert err.value.code == "estopped"
        r = lk.station("estop", "release")
        assert r.returncode == 0, r.stderr
        assert c.call("drive", linear=0.2, angular=0.0)["estop"] is False
        c.call("stop")


def _limit_fds(n: int) -> None:
    resource.setrlimit(resource.RLIMIT_NOFILE, (n, n))


def _manifest(folder: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((folder / "manifest.json").read_text())
    return data


def test_descriptor_flood_under_a_low_ulimit(tmp_path: Path) -> None:
    """600 plain TCP connections against robotd at ``ulimit -n 192``, while it records."""
    lk = RobotLink.__new__(RobotLink)
    # as RobotLink, but robotd under a low descriptor limit and a small peer cap
    cfg = tmp_path / "flood.toml"
    cfg.write_text('[devices.camera]\nbackend = "none"\n[server]\nmax_peers = 48\n')
    _start_limited(lk, tmp_path, ("--config", str(cfg)), 192)
    flood: list[socket.socket] = []
    try:
        with lk.client() as c:  # type: ignore[attr-defined]
            sid = c.call("session_start", label="flood")["id"]
            folder = lk.state / "sessions" / sid
            assert wait_for(lambda: _manifest(folder)["durable_records"] > 5, 10)
            for _ in range(600):
                s = socket.socket()
                s.settimeout(2.0)
                try:
                    s.connect(("127.0.0.1", lk.control_port))
                except OSError:
                    s.close()
                    continue
                flood.append(s)
            before = _manifest(folder)["durable_records"]
            # the recorder stays durable during the flood (the 1 s durability loop goes on)
            assert wait_for(lambda: _manifest(folder)["durable_records"] >= before + 15, 15), (
                before,
                _manifest(folder)["durable_records"],
            )
            stopped = c.call("session_stop", timeout_s=10.0)  # the existing link still works
            assert stopped["state"] == "closed"
        m = _manifest(folder)
        assert m["state"] == "closed" and m["durable_records"] == m["counts"]["records"]
    finally:
        for s in flood:
            s.close()
    try:
        # once the flood stops, a new station connects
        with lk.client() as c:  # type: ignore[attr-defined]
            assert wait_for(lambda: _answers(c), 15), "no new station could connect"
        log = (lk.root / "robotd.log").read_text()
        assert "server.max_peers" in log and "Traceback" not in log, log[-3000:]
        assert lk.proc.poll() is None
    finally:
        lk.stop()


def _answers(c: Any) -> bool:
    try:
        return bool(c.call("status", timeout_s=1.0)["v"] == PROTOCOL_VERSION)
    except RobotTimeout:  # (RobotUnreachable too)
        return False


def _start_limited(lk: RobotLink, root: Path, extra: tuple[str, ...], nofile: int) -> None:
    """RobotLink's set-up with robotd started under RLIMIT_NOFILE = ``nofile``."""
    real_popen = subprocess.Popen

    def popen(*a: Any, **kw: Any) -> Any:
        kw["preexec_fn"] = lambda: _limit_fds(nofile)
        return real_popen(*a, **kw)

    subprocess.Popen = popen  # type: ignore[misc,assignment]
    try:
        RobotLink.__init__(lk, root, extra)
    finally:
        subprocess.Popen = real_popen  # type: ignore[misc]


# -- a fake robot holding the pinned key, against the real station ------------------------


class FakeRobot(testkit_fake_robot.FakeRobot):
    """A fake robot with the robot's key that answers every request with ``frames``."""

    def __init__(self, lk: RobotLink, frames: list[bytes]) -> None:
        self.frames = frames
        super().__init__(lk.state / "keys" / "robot.key_secret")

    def answer(self, frames: list[bytes]) -> list[bytes]:
        return self.frames


def test_fake_robot_nested_and_oversized_replies(tmp_path: Path) -> None:
    lk = RobotLink.__new__(RobotLink)
    _keys_only(lk, tmp_path)
    head = b"\x84\xa1v\x01\xa2id\x01\xa2ok\xc3\xa6result"  # {"v": 1, "id": 1, "ok": true, ...
    nested = head + b"\x91" * 5000 + b"\x00"
    bomb = head + b"\xdd\xff\xff\xff\xff"  # an announced 4-billion-element array, in 20 bytes
    huge = head + b"\xc6" + (100 << 20).to_bytes(4, "big") + b"\x00" * (100 << 20)
    runs = {}
    for name, frames in (("empty", [head + b"\x90"]), ("nested", [nested]), ("bomb", [bomb]),
                         ("huge", [huge])):  # fmt: skip
        robot = FakeRobot(lk, frames)
        try:
            # the fake robot takes a while to encrypt 100 MiB on a busy machine: the station
            # must still be waiting when the reply (and the drop) comes
            wait = "60" if name == "huge" else "3"
            runs[name] = _run_station(lk, robot.port, "session", "list", timeout=wait)
        finally:
            robot.close()
    assert runs["empty"][0] == 0, runs["empty"]
    base_kb = runs["empty"][2]
    # larger than the station accepts: ZeroMQ drops the link, from the first reply on, and
    # the station tells that from a timeout (the link came straight back up)
    too_large = "the robot's reply was larger than the station's limit of 8 MiB"
    for name, text in (("nested", "nested deeper"), ("bomb", "announces"), ("huge", too_large)):
        code, err, rss_kb = runs[name]
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and "Traceback" not in err, err
        assert code == 1 and text in err and "bad_reply" in err, err
        # memory stays bounded: the 100 MiB reply would add at least its own size
        assert rss_kb < base_kb + 32_000, (name, rss_kb, base_kb)


class HangUpRobot(FakeRobot):
    """Reads the first request, then closes its socket (a robot that dies mid-request)."""

    def _serve(self) -> None:
        while not self._stop.is_set() and not self.sock.poll(50):
            pass
        self.sock.close(0)
        self._stop.wait()

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close(0)  # closing twice is harmless; the context cannot end with it open
        self.ctx.term()


def test_a_robot_that_hangs_up_is_not_taken_for_an_oversized_reply(tmp_path: Path) -> None:
    lk = RobotLink.__new__(RobotLink)
    _keys_only(lk, tmp_path)
    robot = HangUpRobot(lk, [])
    try:
        code, err, _ = _run_station(lk, robot.port, "session", "list")
    finally:
        robot.close()
    # ZeroMQ reconnects (and is refused): a link down, not a reply above the limit
    assert code == 3 and "connection refused" in err and "larger" not in err, err


def _keys_only(lk: RobotLink, root: Path) -> None:
    """A RobotLink's keys and station config, with no robotd (the fake robot stands in)."""
    keys = fresh_keys(root)
    lk.root, lk.state, lk.station_keys, lk.data = root, keys.state, keys.station_keys, root / "data"
    lk.config = root / "station.toml"
    lk.config.write_text(
        f'robot = "127.0.0.1"\nrobot_key = "{lk.state / "keys" / "robot.key"}"\n'
        f'keys_dir = "{lk.station_keys}"\ndata_dir = "{lk.data}"\n'
    )
    lk.env = cli_env()
    lk.env["ODOMLAB_STATION_CONFIG"] = str(lk.config)


def _run_station(lk: RobotLink, port: int, *args: str, timeout: str = "3") -> tuple[int, str, int]:
    """(exit code, stderr, peak RSS in kB) of one station command against ``port``.

    The peak is the station's own (VmHWM of its address space, which exec made new);
    a fork's rusage would count this test's memory too.
    """
    proc = subprocess.Popen(
        [sys.executable, "-m", "station.cli", *args, "--control-port", str(port),
         "--timeout", timeout],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=lk.env, cwd=REPO,
    )  # fmt: skip
    peak = 0
    status = Path(f"/proc/{proc.pid}/status")
    while proc.poll() is None:
        with contextlib.suppress(OSError):
            for line in status.read_text().splitlines():
                if line.startswith("VmHWM:"):
                    peak = max(peak, int(line.split()[1]))
        time.sleep(0.02)
    assert proc.stderr is not None
    return proc.returncode, proc.stderr.read().decode(), peak


def test_link_errors_say_what_failed(tmp_path: Path) -> None:
    lk = RobotLink.__new__(RobotLink)
    _keys_only(lk, tmp_path)
    port = free_port()  # nobody listens there
    code, err, _ = _run_station(lk, port, "status")
    assert code == 3 and "connection refused" in err and len(err.splitlines()) == 1, err
    r = subprocess.run(
        [sys.executable, "-m", "station.cli", "status", "--robot", "no-such-robot.invalid"],
        capture_output=True, text=True, env=lk.env, timeout=60,
    )  # fmt: skip
    assert r.returncode == 3 and "cannot resolve" in r.stderr, r.stderr
    assert len(r.stderr.splitlines()) == 1
    # a robot with another key than the one pinned: connected, but the handshake fails
    other = tmp_path / "other"
    from shared.keys import init_keys

    init_keys(other, "robot")
    impostor = RobotLink.__new__(RobotLink)
    impostor.state = other.parent / "impostor-state"
    (impostor.state / "keys").mkdir(parents=True)
    for name in ("robot.key", "robot.key_secret"):
        (impostor.state / "keys" / name).write_bytes((other / name).read_bytes())
    robot = FakeRobot(impostor, [b""])
    try:
        code, err, _ = _run_station(lk, robot.port, "session", "list")
    finally:
        robot.close()
    assert code == 3 and "handshake failed" in err, err


def test_serving_loop_failures_recreate_the_sockets_then_fault(tmp_path: Path) -> None:
    """A failing serving loop is logged and retried on fresh sockets; then the daemon faults."""
    import asyncio

    from robot.config import load_config
    from robot.server import MAX_FAILURES, ControlServer

    ports = {"control_port": free_port(), "telemetry_port": free_port()}
    cfg = load_config(None, overrides={"state_dir": str(tmp_path), "server": ports})

    class Daemon:  # what the server asks of the daemon here: its config and set_fault
        def __init__(self) -> None:
            self.cfg = cfg
            self.faults: list[str] = []

        def set_fault(self, why: str) -> None:
            self.faults.append(why)

    daemon = Daemon()
    server = ControlServer(daemon, insecure=True)  # type: ignore[arg-type]
    bound: list[bool] = []

    async def broken(router: Any) -> None:
        # the sockets are really bound again each time (the old ones let go of the port)
        with socket.socket() as s:
            bound.append(s.connect_ex(("127.0.0.1", ports["control_port"])) == 0)
        raise RuntimeError("a bug in the serving loop")

    async def idle(_pub: Any) -> None:
        await asyncio.sleep(3600)

    server._request_loop = broken  # type: ignore[method-assign]
    server._telemetry_loop = idle  # type: ignore[method-assign]
    asyncio.run(asyncio.wait_for(server.serve(), 60))
    assert len(bound) == MAX_FAILURES + 1 and all(bound), bound
    assert daemon.faults and "failed" in daemon.faults[0]
