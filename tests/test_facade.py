"""The daemon facade and the station's typed replies, over real loopback sockets.

The control server is given a stand-in that has only ``robot.facade.DaemonControl``
(no sampler, recorder or clock fields), which shows that the facade is all the
server needs; the station talks to it through ``RobotClient``'s typed methods.
A fake robot whose replies do not match their op's schema gets a one-line
``bad_reply`` naming the op and the field.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

import pytest
import zmq

from robot.arbiter import DriveArbiter
from robot.config import Config, load_config
from robot.facade import DaemonSnapshot, DriveSnapshot, SensorSnapshot, SessionSnapshot
from robot.preview import Preview
from robot.server import ControlServer
from robot.telemetry import build_telemetry
from shared.protocol import DriveTelemetry, ErrorCode, Telemetry, decode_request, ok_reply
from shared.records import LidarScan
from station.client import RobotClient, RobotError
from station.config import StationConfig
from tests.conftest import free_port
from tests.test_arbiter import RecordingMotors


class StandIn:
    """Only what DaemonControl names, on a real drive arbiter."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.sessions_dir = Path(cfg.state_dir) / "sessions"
        self.sessions_dir.mkdir(parents=True)
        self.arbiter = DriveArbiter(cfg.drive, RecordingMotors(), time.monotonic_ns())
        self.faults: list[str] = []

    def drive_snapshot(self) -> DriveSnapshot:
        return DriveSnapshot(self.arbiter.state(), time.monotonic_ns(), None)

    def snapshot(self) -> DaemonSnapshot:
        return DaemonSnapshot(
            t_ns=time.monotonic_ns(),
            drive=self.drive_snapshot(),
            session=None,
            last_error="",
            durability_error="",
            sensors={"imu": SensorSnapshot("lost: unplugged", 0.0)},
            disk_free_mb=1e6,
        )

    def recording_id(self) -> str | None:
        return None

    def drive(self, linear: float, angular: float) -> DriveSnapshot:
        self.arbiter.command(linear, angular, time.monotonic_ns())
        return self.drive_snapshot()

    def stop_drive(self) -> DriveSnapshot:
        self.arbiter.stop(time.monotonic_ns())
        return self.drive_snapshot()

    def latch_estop(self) -> DriveSnapshot:
        self.arbiter.estop(time.monotonic_ns())
        return self.drive_snapshot()

    def release_estop(self) -> DriveSnapshot:
        self.arbiter.release(time.monotonic_ns())
        return self.drive_snapshot()

    def start_session(self, label: str) -> str:
        raise NotImplementedError

    async def stop_session(self, reason: str = "requested") -> str | None:
        return None

    def preview(self, max_width: int) -> Preview | None:
        return None

    def latest_scan(self) -> LidarScan | None:
        return None

    def set_fault(self, why: str) -> None:
        self.faults.append(why)


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[StandIn, StationConfig]]:
    ports = {"control_port": free_port(), "telemetry_port": free_port()}
    cfg = load_config(None, overrides={"state_dir": str(tmp_path), "server": ports})
    stand = StandIn(cfg)
    server = ControlServer(stand, insecure=True)
    loop = asyncio.new_event_loop()
    task = loop.create_task(server.serve())

    def run() -> None:
        with contextlib.suppress(asyncio.CancelledError):
            loop.run_until_complete(task)
        loop.close()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    station = StationConfig(
        robot="127.0.0.1",
        control_port=ports["control_port"],
        telemetry_port=ports["telemetry_port"],
        timeout_s=10.0,
    )
    try:
        yield stand, station
    finally:
        loop.call_soon_threadsafe(task.cancel)
        thread.join(30)


def test_the_server_needs_only_the_facade(served: tuple[StandIn, StationConfig]) -> None:
    stand, station = served
    with RobotClient(station, insecure=True) as c:
        status = c.status()
        assert isinstance(status, Telemetry) and status.session.state == "idle"
        assert status.sensors["imu"].health == "lost: unplugged"
        assert "imu: lost: unplugged" in status.warnings
        d = c.drive(0.2, 0.0)
        assert isinstance(d, DriveTelemetry) and d.cmd_linear == 0.2
        assert c.estop().estop is True
        with pytest.raises(RobotError) as e:
            c.drive(0.2, 0.0)
        assert e.value.code == ErrorCode.ESTOPPED
        assert c.release().estop is False
        assert c.stop().cmd_linear == 0.0
        assert c.session_list() == []
        assert c.config()["server"]["control_port"] == station.control_port
        with pytest.raises(RobotError) as e:
            c.session_stop()
        assert e.value.code == ErrorCode.CONFLICT
        with pytest.raises(RobotError) as e:
            c.scan()
        assert e.value.code == ErrorCode.NO_SCAN
    assert stand.faults == []


def test_telemetry_from_a_snapshot() -> None:
    """The snapshot's session, warnings in their order, and the pose's age."""
    from shared.protocol import PoseTelemetry
    from shared.records import DriveState

    state = DriveState(5, 0.1, 0.0, 0.1, 0.0, 0.1, 0.1, estop=True, deadman=False)
    snap = DaemonSnapshot(
        t_ns=3_000_000_000,
        drive=DriveSnapshot(state, 3_000_000_000, 2_500_000_000),
        session=SessionSnapshot("20240501T100000Z-0001-x", "x", 1_000_000_000, 20, 2),
        last_error="",
        durability_error="EMFILE",
        sensors={"camera": SensorSnapshot("ok", 30.0)},
        disk_free_mb=100.0,
        pose=PoseTelemetry(t_ns=2_000_000_000, x=1.0, y=2.0, theta=0.0, source="camera"),
        pose_warnings=("robot near the edge of the camera's view",),
    )
    t = build_telemetry(snap, 7)
    assert (t.seq, t.session.state, t.session.records, t.session.late_ticks) == (
        7,
        "recording",
        20,
        2,
    )
    assert t.session.duration_s == 2.0 and t.drive.last_command_age_s == 0.5
    assert t.pose is not None and t.pose.age_s == 1.0
    assert t.warnings == [
        "e-stop latched: release it to drive",
        "disk low: 100 MB free",
        "robot near the edge of the camera's view",
        "durability step failing (retrying): EMFILE",
    ]


class WrongShapes:
    """A ROUTER (no Curve) answering each op with a result of the wrong shape."""

    RESULTS: ClassVar[dict[str, Any]] = {
        "status": {"v": 1},  # no seq, no session, ...
        "session_list": [{"id": "a", "label": "", "state": "closed"}],  # rows lack fields
        "drive": {"cmd_linear": "fast"},
    }

    def __init__(self) -> None:
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.ROUTER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.port = free_port()
        self.sock.bind(f"tcp://127.0.0.1:{self.port}")
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.sock.poll(50):
                peer, frame = self.sock.recv_multipart()
                req = decode_request(frame)
                self.sock.send_multipart([peer, ok_reply(req.id, self.RESULTS[req.op])])

    def close(self) -> None:
        self._stop.set()
        self.thread.join()
        self.sock.close(0)
        self.ctx.term()


def test_a_reply_of_the_wrong_shape_is_a_bad_reply_naming_op_and_field() -> None:
    robot = WrongShapes()
    cfg = StationConfig(robot="127.0.0.1", control_port=robot.port, telemetry_port=free_port())
    try:
        with RobotClient(cfg, insecure=True) as c:
            for call, op, field in (
                (c.status, "status", "seq"),
                (c.session_list, "session_list", "records"),
                (lambda: c.drive(0.1, 0.0), "drive", "cmd_linear"),
            ):
                with pytest.raises(RobotError) as e:
                    call()
                assert e.value.code == ErrorCode.BAD_REPLY
                msg = str(e.value)
                assert f"reply to {op} does not match" in msg and field in msg, msg
                assert "\n" not in msg
    finally:
        robot.close()
