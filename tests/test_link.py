"""The control link over real loopback sockets with a real robotd: security and robustness."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import msgspec
import pytest
import zmq

from shared.keys import load_public, load_secret
from shared.protocol import PROTOCOL_VERSION, decode_reply, request
from station.client import RobotClient, RobotError, RobotTimeout
from station.config import StationConfig
from tests.conftest import RobotLink, station


def test_sessions_and_drive_through_the_cli(robot_link: RobotLink) -> None:
    r = robot_link.station("session", "start", "--label", "cli test", "--json")
    assert r.returncode == 0, r.stderr
    sid = json.loads(r.stdout)["id"]
    assert robot_link.station("session", "start").returncode == 1  # already recording
    with robot_link.client() as c:  # type: ignore[attr-defined]
        for _ in range(10):
            c.call("drive", linear=0.3, angular=0.0)
            time.sleep(0.05)
        t = c.telemetry()
        assert t.session.state == "recording" and t.session.id == sid
        assert t.drive.left > 0 and t.drive.right > 0
        assert set(t.sensors) == {"encoders", "imu", "camera", "lidar"}
    time.sleep(1.0)
    r = robot_link.station("session", "stop", "--json")
    assert r.returncode == 0, r.stderr
    stopped = json.loads(r.stdout)
    assert stopped["id"] == sid and stopped["state"] == "closed" and stopped["records"] >= 10
    listed = json.loads(robot_link.station("session", "list", "--json").stdout)
    assert [s["id"] for s in listed] == [sid]
    info = json.loads(robot_link.station("session", "info", sid, "--json").stdout)
    assert info["label"] == "cli test" and info["counts"]["records"] == stopped["records"]
    r = robot_link.station("session", "info", "no-such-session")
    assert (
        r.returncode == 2 and "no session on the robot" in r.stderr and "Traceback" not in r.stderr
    )


def test_estop_latches_over_the_link(module_link: RobotLink) -> None:
    with module_link.client() as c:  # type: ignore[attr-defined]
        c.call("drive", linear=0.2, angular=0.0)
        state = c.call("estop")
        assert state["estop"] and state["left"] == 0 and state["right"] == 0
        with pytest.raises(RobotError) as err:
            c.call("drive", linear=0.2, angular=0.0)
        assert err.value.code == "estopped"
        c.call("release")
        assert c.call("drive", linear=0.2, angular=0.0)["estop"] is False


def _stranger(link: RobotLink, tmp_path: Path) -> StationConfig:
    """A station with its own valid key pair that the robot has never authorized."""
    r = station("keys", "init", "--keys-dir", str(tmp_path / "stranger"))
    assert r.returncode == 0
    return StationConfig(
        robot="127.0.0.1",
        control_port=link.control_port,
        telemetry_port=link.telemetry_port,
        robot_key=str(link.state / "keys" / "robot.key"),
        keys_dir=str(tmp_path / "stranger"),
        timeout_s=2.0,
    )


def test_unauthorized_station_gets_nothing(module_link: RobotLink, tmp_path: Path) -> None:
    stranger = RobotClient(_stranger(module_link, tmp_path))
    try:
        with pytest.raises(RobotTimeout):
            stranger.call("drive", linear=0.5, angular=0.0)
        with pytest.raises(RobotTimeout):
            stranger.telemetry(timeout_s=2.0)
    finally:
        stranger.close()
    # ... and the robot did not move, and still serves the authorized station
    with module_link.client() as c:  # type: ignore[attr-defined]
        status = c.call("status")
        assert status["drive"]["cmd_linear"] == 0.0 and status["drive"]["left"] == 0.0
    # a plaintext peer gets nothing either
    insecure = RobotClient(_stranger(module_link, tmp_path / "x"), insecure=True)
    try:
        with pytest.raises(RobotTimeout):
            insecure.call("status", timeout_s=1.5)
    finally:
        insecure.close()


def test_station_with_the_wrong_robot_key_gets_nothing(module_link: RobotLink) -> None:
    from shared.keys import init_keys

    impostor_pub, _ = init_keys(module_link.root / "impostor", "robot")
    cfg = StationConfig(
        robot="127.0.0.1",
        control_port=module_link.control_port,
        telemetry_port=module_link.telemetry_port,
        robot_key=str(impostor_pub),
        keys_dir=str(module_link.station_keys),
        timeout_s=1.5,
    )
    with RobotClient(cfg) as c, pytest.raises(RobotTimeout):
        c.call("status")


class RawPeer:
    """An authorized DEALER that sends whatever bytes a test wants."""

    def __init__(self, link: RobotLink) -> None:
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        public, secret = load_secret(link.station_keys / "station.key_secret")
        self.sock.curve_publickey = public
        self.sock.curve_secretkey = secret
        self.sock.curve_serverkey = load_public(link.state / "keys" / "robot.key")
        self.sock.connect(f"tcp://127.0.0.1:{link.control_port}")

    def ask(self, *frames: bytes, timeout: float = 3.0) -> dict[str, Any] | None:
        self.sock.send_multipart(list(frames))
        if not self.sock.poll(round(timeout * 1000)):
            return None
        reply = decode_reply(self.sock.recv_multipart()[0])
        out: dict[str, Any] = msgspec.to_builtins(reply)
        return out

    def close(self) -> None:
        self.sock.close(0)
        self.ctx.term()


def _raw(op: str, req_id: int = 7, **fields: Any) -> bytes:
    msg = {"v": PROTOCOL_VERSION, "id": req_id, "op": op, **fields}
    return msgspec.msgpack.encode(msg)


BAD = [
    (b"\xc1\xc1 not msgpack", "bad_message"),
    (msgspec.msgpack.encode([1, 2, 3]), "bad_message"),
    (msgspec.msgpack.encode({"v": 1, "op": "status"}), "bad_message"),  # no id
    (msgspec.msgpack.encode({"v": 99, "id": 1, "op": "status", "args": {}}), "bad_version"),
    (_raw("teleport", args={}), "unknown_op"),
    (_raw("drive", args={"linear": "fast", "angular": 0.0}), "invalid_args"),
    (_raw("drive", args={"linear": 0.1}), "invalid_args"),  # missing field
    (_raw("drive", args={"linear": 0.1, "angular": 0.0, "boost": True}), "invalid_args"),
    (_raw("drive", args={"linear": float("nan"), "angular": 0.0}), "invalid_args"),
    (_raw("session_start", args={"label": "x" * 500}), "invalid_args"),
    (_raw("pull_chunk", args={"id": "a", "offset": -1, "length": 10}), "invalid_args"),
    (_raw("status", args=[1]), "bad_message"),
]


@pytest.mark.parametrize(("frame", "code"), BAD, ids=[c for _f, c in BAD])
def test_malformed_requests_get_error_replies(
    module_link: RobotLink, frame: bytes, code: str
) -> None:
    peer = RawPeer(module_link)
    try:
        reply = peer.ask(frame)
        assert reply is not None and reply["ok"] is False, reply
        assert reply["error"]["code"] == code, reply
        # the daemon is still up and serving on the same connection
        ok = peer.ask(request(8, "status"))
        assert ok is not None and ok["ok"] is True and ok["id"] == 8
    finally:
        peer.close()


def test_multi_frame_and_oversized_messages(robot_link: RobotLink) -> None:
    peer = RawPeer(robot_link)
    try:
        reply = peer.ask(request(1, "status"), b"extra frame")
        assert reply is not None and reply["error"]["code"] == "bad_message"
        # larger than ZMQ_MAXMSGSIZE: ZeroMQ drops the peer, nothing is answered
        assert peer.ask(_raw("status", args={"pad": "x" * 200_000}), timeout=2.0) is None
    finally:
        peer.close()
    with robot_link.client() as c:  # type: ignore[attr-defined]
        assert c.call("status")["v"] == PROTOCOL_VERSION
    assert robot_link.proc.poll() is None


HOSTILE = ["../../etc", "..", "../robot", "a/b", "/etc/passwd", ".", "sessions/../../x", "\x00"]


@pytest.mark.parametrize("sid", HOSTILE)
def test_hostile_session_ids(module_link: RobotLink, sid: str) -> None:
    canary = module_link.state / "canary"
    canary.mkdir(exist_ok=True)
    (canary / "manifest.json").write_text("{}")
    with module_link.client() as c:  # type: ignore[attr-defined]
        for op in ("session_info", "session_delete", "pull_open"):
            with pytest.raises(RobotError) as err:
                c.call(op, id=sid)
            assert err.value.code in ("invalid_args", "not_found"), (op, err.value)
        with pytest.raises(RobotError):
            c.call("pull_chunk", id=sid, offset=0, length=100)
    assert (canary / "manifest.json").exists()
    assert (module_link.state / "keys" / "robot.key").exists()


def test_insecure_is_explicit_and_warns(tmp_path: Path) -> None:
    from tests.conftest import free_port, robotd

    r = robotd(
        "run",
        "--sim",
        "--insecure",
        "--state-dir",
        str(tmp_path),
        "--control-port",
        str(free_port()),
        "--telemetry-port",
        str(free_port()),
        "--duration",
        "1",
    )
    assert r.returncode == 0, r.stderr
    assert "WARNING: --insecure" in r.stderr


def test_killing_the_daemon_is_noticed_by_the_station(robot_link: RobotLink) -> None:
    with robot_link.client() as c:  # type: ignore[attr-defined]
        c.call("status")
        robot_link.proc.kill()
        robot_link.proc.wait()
        with pytest.raises(RobotTimeout):
            c.call("status", timeout_s=1.0)
    r = robot_link.station("status", "--timeout", "1")
    # said as what it is: nothing listens there any more
    assert r.returncode == 3 and "connection refused" in r.stderr and "Traceback" not in r.stderr


def test_live_pose_in_the_telemetry(robot_link: RobotLink) -> None:
    """The daemon finds its own marker in the overhead frames: the simulated robot waits at
    its configured start pose (1.5, 0.75, 0) until driven."""
    from robot.config import load_config

    x0, y0, th0 = load_config(None).sim.robot.start_pose
    with robot_link.client() as c:  # type: ignore[attr-defined]
        deadline = time.monotonic() + 20
        pose = None
        while pose is None and time.monotonic() < deadline:
            pose = c.telemetry().pose
        assert pose is not None, "no live pose within 20 s"
        assert math.hypot(pose.x - x0, pose.y - y0) < 0.005
        assert abs(math.remainder(pose.theta - th0, math.tau)) < math.radians(0.5)
        assert pose.source == "overhead camera (live)"
