"""station bridge: a client speaking the Foxglove WebSocket protocol (websockets, here).

It lists the channels, decodes a pose and a scan, drives the simulated robot
with Twist messages as Foxglove's Teleop panel does, and the robot stops
soon after the client goes away.
"""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np
from websockets.sync.client import ClientConnection, connect

from station.bridge.clock import measure
from station.bridge.command import LAYOUT
from station.bridge.live_map import PoseHistory
from station.bridge.server import TOPICS
from station.client import RobotError
from station.interop import messages as m
from tests.conftest import RobotLink, StallProbe, terminate

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def _start_bridge(link: RobotLink) -> tuple[subprocess.Popen[str], int]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "station.cli", "bridge", "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=link.env,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "ws://127.0.0.1:" in line, proc.stderr.read() if proc.stderr else line
    return proc, int(line.split("ws://127.0.0.1:")[1].split()[0])


def _json_until(ws: ClientConnection, op: str) -> dict[str, Any]:
    while True:
        msg = ws.recv(timeout=10)
        if isinstance(msg, str) and json.loads(msg).get("op") == op:
            return dict(json.loads(msg))


def _first_message(ws: ClientConnection, sub_id: int, timeout: float = 15.0) -> bytes:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = ws.recv(timeout=timeout)
        if isinstance(msg, bytes) and msg[0] == 0x01:
            sid, _t = struct.unpack_from("<IQ", msg, 1)
            if sid == sub_id:
                return msg[13:]
    raise AssertionError(f"no message on subscription {sub_id}")


def _messages(ws: ClientConnection, sub_id: int, seconds: float) -> list[tuple[int, bytes]]:
    """(log time, payload) of every message on ``sub_id`` for ``seconds``."""
    out = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = ws.recv(timeout=10)
        if isinstance(msg, bytes) and msg[0] == 0x01:
            sid, t = struct.unpack_from("<IQ", msg, 1)
            if sid == sub_id:
                out.append((t, msg[13:]))
    return out


def _key(ranges: np.ndarray) -> bytes:
    """A revolution's ranges as a LaserScan carries them (noisy: one revolution's own)."""
    r = np.asarray(ranges, dtype=np.float64)
    return np.where(r > 0, r, np.inf).astype(np.float32).tobytes()


def _robot_scans(link: RobotLink, stop: threading.Event, out: dict[bytes, int]) -> None:
    """The robot's own ``scan`` op, polled: each revolution's first-beam time (monotonic)."""
    with link.client() as c:  # type: ignore[attr-defined]
        while not stop.wait(0.03):
            try:
                s = c.call("scan")
            except RobotError:  # no revolution yet
                continue
            out[_key(np.frombuffer(s["ranges"], dtype="<f4"))] = int(s["t_start_ns"])


def _leaves(node: Any) -> list[str]:
    return [node] if isinstance(node, str) else _leaves(node["first"]) + _leaves(node["second"])


def _topics(node: Any) -> set[str]:
    """Every string in the layout's panel configs that names a topic (or a field of one)."""
    if isinstance(node, dict):
        return set().union(*(_topics(v) for v in node.values())) if node else set()
    if isinstance(node, list):
        return set().union(*(_topics(v) for v in node)) if node else set()
    if isinstance(node, str) and node.startswith("/"):
        return {node.split(".")[0]}
    return set()


def test_the_layout_is_a_foxglove_layout_of_our_topics() -> None:
    """The shape Foxglove's (and Studio 1.48's, see bench/foxglove_studio) layout import takes."""
    layout = json.loads(LAYOUT.read_text())
    assert set(layout) == {"configById", "globalVariables", "userNodes", "playbackConfig", "layout"}
    panels = layout["configById"]
    assert sorted(_leaves(layout["layout"])) == sorted(panels)  # every panel placed, once
    assert {p.split("!")[0] for p in panels} == {
        "3D",
        "Image",
        "Teleop",
        "Plot",
        "DiagnosticSummary",
    }
    bag_only = {"/groundtruth/path", "/odometry/rotary_gyro/path"}  # station export's, with results
    teleop = panels["Teleop!odomlab"]["topic"]
    assert _topics(panels) - {teleop} <= set(TOPICS) | bag_only
    assert panels["3D!odomlab"]["followTf"] == m.BASE


def test_the_clock_offset_is_measured_at_the_fastest_round_trip() -> None:
    calls = iter([0.03, 0.0, 0.01])  # the middle exchange is the fastest

    def robot_now() -> int:
        time.sleep(next(calls))
        return time.monotonic_ns() + 123_456_789  # a robot booted at another time

    clock = measure(robot_now, tries=3)
    want = time.time_ns() - time.monotonic_ns() - 123_456_789
    assert clock.round_trip_ns < 0.01e9
    assert abs(clock.offset_ns - want) <= clock.round_trip_ns + 1e6  # (+ the clocks' drift)
    assert clock(1_000) == 1_000 + clock.offset_ns


def test_a_scan_is_placed_at_the_pose_of_its_own_time() -> None:
    h = PoseHistory()
    assert h.at(0) is None
    h.add(1_000_000_000, (1.0, 0.0, math.pi - 0.1))
    h.add(1_100_000_000, (2.0, 1.0, -math.pi + 0.1))  # across +-pi: the short way round
    h.add(1_050_000_000, (9.0, 9.0, 0.0))  # out of order: ignored
    x, y, th = h.at(1_025_000_000)  # type: ignore[misc]
    assert (x, y) == (1.25, 0.25) and math.isclose(th, math.pi - 0.05)
    assert h.at(1_300_000_000) == (2.0, 1.0, -math.pi + 0.1)  # held, within the gap
    assert h.at(1_500_000_000) is None and h.at(600_000_000) is None  # too far from any pose
    h.add(2_000_000_000, (3.0, 1.0, 0.0))  # after a long gap: the nearest, not a blend
    assert h.at(1_200_000_000) == (2.0, 1.0, -math.pi + 0.1)
    assert h.at(1_550_000_000) is None


def _robot_drive(link: RobotLink) -> Any:
    with link.client() as c:  # type: ignore[attr-defined]
        return c.call("status")["drive"]


def test_bridge_relays_telemetry_and_teleop_drives_and_stops(robot_link: RobotLink) -> None:
    layout = json.loads(LAYOUT.read_text())
    assert "Teleop!odomlab" in layout["configById"]
    bridge, port = _start_bridge(robot_link)
    try:
        with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS) as ws:  # type: ignore[arg-type]
            info = _json_until(ws, "serverInfo")
            assert "clientPublish" in info["capabilities"]
            channels = {c["topic"]: c for c in _json_until(ws, "advertise")["channels"]}
            assert set(channels) == set(TOPICS)
            for topic, c in channels.items():
                assert c["schemaName"] == TOPICS[topic] and c["encoding"] == "cdr"
            subs = {"/groundtruth/odom": 1, "/scan": 2, "/cmd_vel_limited": 3}
            ws.send(
                json.dumps(
                    {
                        "op": "subscribe",
                        "subscriptions": [
                            {"id": i, "channelId": channels[t]["id"]} for t, i in subs.items()
                        ],
                    }
                )
            )
            odom = m.deserialize(_first_message(ws, 1), "nav_msgs/msg/Odometry")
            assert odom.header.frame_id == "map" and odom.child_frame_id == "base_link"
            start = (odom.pose.pose.position.x, odom.pose.pose.position.y)
            assert 0 < start[0] < 3 and 0 < start[1] < 1.5  # in the simulated arena
            scan = m.deserialize(_first_message(ws, 2), "sensor_msgs/msg/LaserScan")
            assert len(scan.ranges) == 360 and scan.time_increment > 0
            assert 0.15 < float(min(r for r in scan.ranges if r < 1e9)) < 8.0  # a wall

            # stamps: the robot's capture times (a revolution's first beam) on one clock, the
            # robot's monotonic one plus a fixed offset onto the station's wall clock
            robot_t: dict[bytes, int] = {}
            stop = threading.Event()
            poller = threading.Thread(target=_robot_scans, args=(robot_link, stop, robot_t))
            poller.start()
            try:
                got = _messages(ws, 2, 2.5)
            finally:
                stop.set()
                poller.join()
            scans = [m.deserialize(p, "sensor_msgs/msg/LaserScan") for _, p in got]
            stamps = [m.stamp_ns(s) for s in scans]
            assert stamps == sorted(set(stamps))  # each revolution once, in order
            offsets = [
                st - robot_t[_key(np.asarray(s.ranges))]
                for st, s in zip(stamps, scans, strict=True)
                if _key(np.asarray(s.ranges)) in robot_t
            ]
            assert len(offsets) >= 2 and len(set(offsets)) == 1, offsets  # one offset, to the ns
            # on the station's wall clock (log time: when the bridge got it), not since boot
            for (log_t, _), st in zip(got, stamps, strict=True):
                assert abs(log_t - st) < 2e9
            poses = [m.deserialize(p, "nav_msgs/msg/Odometry") for _, p in _messages(ws, 1, 0.5)]
            assert abs(m.stamp_ns(poses[-1]) - stamps[-1]) < 2e9  # one clock for every topic

            # Foxglove's Teleop panel: a client channel of geometry_msgs/msg/Twist in JSON
            ws.send(
                json.dumps(
                    {
                        "op": "advertise",
                        "channels": [
                            {
                                "id": 7,
                                "topic": "/teleop/cmd_vel",
                                "encoding": "json",
                                "schemaName": "geometry_msgs/msg/Twist",
                            }
                        ],
                    }
                )
            )
            twist = json.dumps(
                {"linear": {"x": 0.2, "y": 0, "z": 0}, "angular": {"x": 0, "y": 0, "z": 0.5}}
            )
            moving = False
            for _ in range(40):  # 10 Hz for up to 4 s, as the panel publishes
                ws.send(b"\x01" + struct.pack("<I", 7) + twist.encode())
                time.sleep(0.1)
                d = _robot_drive(robot_link)
                if d["linear"] > 0.15 and d["angular"] > 0.3:
                    moving = True
                    break
            assert moving, d
            for _ in range(5):
                ws.send(b"\x01" + struct.pack("<I", 7) + twist.encode())
                time.sleep(0.1)
            with StallProbe() as probe:
                ws.close()  # the client goes away: no unadvertise, no more Twists
                left = time.monotonic()
                while True:
                    d = _robot_drive(robot_link)
                    if d["left"] == 0.0 and d["right"] == 0.0:
                        stopped = time.monotonic() - left
                        break
                    assert time.monotonic() - left < 5, d
                    time.sleep(0.02)
            assert stopped < 0.5 + probe.max_late_s, (stopped, probe.max_late_s)
        # the robot moved under the Twist: its live pose left where it started
        with robot_link.client() as c:  # type: ignore[attr-defined]
            pose = c.call("status")["pose"]
        assert abs(pose["x"] - start[0]) + abs(pose["y"] - start[1]) > 0.05
    finally:
        assert terminate(bridge) == 0
