"""The Foxglove WebSocket bridge: the robot's telemetry out, Foxglove's Teleop in.

Topics carry the same standard ROS 2 messages (CDR, ``ros2msg`` schemas) as
``station export``'s bags, so one layout shows a recording and the live robot:

- ``/groundtruth/odom`` (nav_msgs/Odometry in ``map``) and ``/tf`` (``map ->
  base_link``): the robot's live pose from the overhead camera;
- ``/cmd_vel``, ``/cmd_vel_limited`` (geometry_msgs/TwistStamped): drive state;
- ``/diagnostics`` (diagnostic_msgs/DiagnosticArray): each device's health;
- ``/scan`` (sensor_msgs/LaserScan): the newest revolution (the robot's ``scan`` op);
- ``/camera/image/compressed`` (sensor_msgs/CompressedImage): the robot's
  ``preview`` op, which serves at most 5 new pictures a second off the
  sampler's path;
- ``/map`` (nav_msgs/OccupancyGrid): a map built here from the scans at the
  live pose, once a second; ``/tf_static``: ``base_link -> laser``.

One thread talks to the robot (ZeroMQ sockets are not thread-safe): it sends
drive commands at the teleop rate, reads telemetry, and asks for scans and
previews in between. A Twist published by a client (Foxglove's Teleop panel,
JSON or CDR) is the command while it is fresh: it is re-sent at ``SEND_HZ``
(as ``station drive`` does) and dropped ``FRESH_S`` after the last one, or at
once when the client leaves, with a ``stop``; the robot's own deadman stops
the motors if the bridge itself dies.

Header stamps are the robot's capture times (a pose's camera frame, a
revolution's first beam, the arbiter's last motor set-point, a preview's
frame) on one clock, the robot's monotonic clock moved onto the station's
wall clock by one offset (:mod:`station.bridge.clock`); a message's log time
is when the bridge received it. Each pose, revolution, set-point and
preview is sent once.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import foxglove
import numpy as np
from foxglove import Capability, Channel, Schema
from foxglove.websocket import Client, ClientChannel, ServerListener

from station.bridge.clock import measure
from station.bridge.live_map import LiveMap, PoseHistory
from station.client import RobotClient, RobotError, RobotTimeout
from station.interop import messages as m
from station.teleop_keys import SEND_HZ

#: a Twist older than this is no command any more (Foxglove's Teleop sends at 5-10 Hz)
FRESH_S = 0.35
PREVIEW_HZ = 5.0  # the robot serves no more new pictures than this
SCAN_HZ = 10.0
MAP_HZ = 1.0
TELEOP_SCHEMAS = {"geometry_msgs/msg/Twist", "geometry_msgs/Twist"}

TOPICS = {
    "/groundtruth/odom": "nav_msgs/msg/Odometry",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/cmd_vel": "geometry_msgs/msg/TwistStamped",
    "/cmd_vel_limited": "geometry_msgs/msg/TwistStamped",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    "/scan": "sensor_msgs/msg/LaserScan",
    "/camera/image/compressed": "sensor_msgs/msg/CompressedImage",
    "/map": "nav_msgs/msg/OccupancyGrid",
}


@dataclass
class _Twist:
    linear: float
    angular: float
    at: float  # time.monotonic() when it came
    client: int
    channel: int


def decode_twist(data: bytes, encoding: str) -> tuple[float, float]:
    """(linear.x, angular.z) of a Twist in JSON (Foxglove's Teleop) or CDR."""
    if encoding == "json":
        d = json.loads(data)
        return float(d["linear"]["x"]), float(d["angular"]["z"])
    msg = m.deserialize(data, "geometry_msgs/msg/Twist")
    return float(msg.linear.x), float(msg.angular.z)


class _Teleop(ServerListener):
    """Keeps the newest Twist a client published (other client topics are ignored)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.channels: dict[tuple[int, int], str] = {}  # (client, channel) -> encoding
        self.twist: _Twist | None = None
        self.left = threading.Event()  # a publishing client went away: stop now

    def on_client_advertise(self, client: Client, channel: ClientChannel) -> None:
        if channel.schema_name in TELEOP_SCHEMAS:
            with self.lock:
                self.channels[(client.id, channel.id)] = channel.encoding

    def on_client_unadvertise(self, client: Client, client_channel_id: int) -> None:
        with self.lock:
            self.channels.pop((client.id, client_channel_id), None)
            t = self.twist
            if t is not None and (t.client, t.channel) == (client.id, client_channel_id):
                self.twist = None
                self.left.set()

    def on_message_data(self, client: Client, client_channel_id: int, data: bytes) -> None:
        with self.lock:
            enc = self.channels.get((client.id, client_channel_id))
        if enc is None:
            return
        try:
            v, w = decode_twist(data, enc)
        except (ValueError, KeyError, TypeError):
            return  # a malformed Twist moves nothing
        with self.lock:
            self.twist = _Twist(v, w, time.monotonic(), client.id, client_channel_id)

    def command(self, now: float) -> tuple[float, float] | None:
        with self.lock:
            t = self.twist
            if t is None:
                return None
            if now - t.at > FRESH_S:
                self.twist = None
                self.left.set()
                return None
            return t.linear, t.angular


def _channels() -> dict[str, Channel]:
    ts = m.typestore()
    out = {}
    for topic, msgtype in TOPICS.items():
        text, _ = ts.generate_msgdef(msgtype, ros_version=2)
        schema = Schema(name=msgtype, encoding="ros2msg", data=text.encode())
        out[topic] = Channel(topic, schema=schema, message_encoding="cdr")
    return out


class Bridge:
    def __init__(self, client: RobotClient, host: str = "127.0.0.1", port: int = 8765) -> None:
        self.client = client
        # before serving: a robot that does not answer leaves no server behind
        self.clock = measure(lambda: int(client.call("status")["t_ns"]))
        self.teleop = _Teleop()
        self.server = foxglove.start_server(
            name="odomlab",
            host=host,
            port=port,
            capabilities=[Capability.ClientPublish],
            supported_encodings=["json", "cdr"],
            server_listener=self.teleop,
        )
        self.port = self.server.port
        self.ch = _channels()
        self.map = LiveMap()
        self.poses = PoseHistory()
        # revolutions waiting for a pose after their middle: (middle, angles, ranges)
        self.unplaced: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=8)
        self.seen: dict[str, int] = {}  # the robot time of what was last sent, per kind
        self.stop_event = threading.Event()
        self.sent_drive = False

    def publish(self, topic: str, msg: Any) -> None:
        self.ch[topic].log(m.serialize(msg), log_time=time.time_ns())

    def _new(self, kind: str, robot_ns: int) -> bool:
        """Whether ``robot_ns`` is a newer capture of ``kind`` than the last one sent."""
        if self.seen.get(kind) == robot_ns:
            return False
        self.seen[kind] = robot_ns
        return True

    def run(self) -> None:
        """Until ``stop_event``: drive at SEND_HZ, then telemetry, scans, previews, the map."""
        period = 1.0 / SEND_HZ
        due = {"preview": 0.0, "scan": 0.0, "map": 0.0, "static": 0.0}
        try:
            while not self.stop_event.is_set():
                start = time.monotonic()
                self._drive(start)
                self._telemetry()
                if start >= due["scan"]:
                    due["scan"] = start + 1 / SCAN_HZ
                    self._scan()
                if start >= due["preview"]:
                    due["preview"] = start + 1 / PREVIEW_HZ
                    self._preview()
                if start >= due["map"]:
                    due["map"] = start + 1 / MAP_HZ
                    self._map()
                if start >= due["static"]:  # WebSocket has no latching: repeat it
                    due["static"] = start + 1.0
                    # (the station's wall clock is the one the robot's times are put on)
                    tf = m.planar_transform(time.time_ns(), m.BASE, m.LASER, 0.0, 0.0, 0.0)
                    self.publish("/tf_static", m.tf_message([tf]))
                self.stop_event.wait(max(0.0, period - (time.monotonic() - start)))
        finally:
            if self.sent_drive:
                self._call("stop")
            self.server.stop()

    def _call(self, op: str, **args: Any) -> Any:
        try:
            return self.client.call(op, **args)
        except (RobotError, RobotTimeout):
            return None  # (no camera yet, no LiDAR, a busy robot: try again next time)

    def _drive(self, now: float) -> None:
        cmd = self.teleop.command(now)
        if cmd is not None:
            self._call("drive", linear=cmd[0], angular=cmd[1])
            self.sent_drive = True
        elif self.teleop.left.is_set():
            self.teleop.left.clear()
            self._call("stop")

    def _telemetry(self) -> None:
        try:
            t = self.client.telemetry(timeout_s=0.0)
        except RobotTimeout:
            return
        d = t.drive
        if self._new("drive", d.motors_set_ns):
            at = self.clock(d.motors_set_ns)
            self.publish("/cmd_vel", m.twist_stamped(at, d.cmd_linear, d.cmd_angular))
            self.publish("/cmd_vel_limited", m.twist_stamped(at, d.linear, d.angular))
        health = {name: s.health for name, s in t.sensors.items()}
        self.publish("/diagnostics", m.diagnostics(self.clock(t.t_ns), health))
        if t.pose is not None:
            p = t.pose
            self.poses.add(p.t_ns, (p.x, p.y, p.theta))
            self._place_scans()
            if self._new("pose", p.t_ns):
                at = self.clock(p.t_ns)
                self.publish("/groundtruth/odom", m.odometry(at, m.MAP, p.x, p.y, p.theta))
                tf = m.planar_transform(at, m.MAP, m.BASE, p.x, p.y, p.theta)
                self.publish("/tf", m.tf_message([tf]))

    def _scan(self) -> None:
        s = self._call("scan")
        if s is None or not self._new("scan", s["t_start_ns"]):
            return
        a = np.frombuffer(s["angles"], dtype="<f4").astype(np.float64)
        r = np.frombuffer(s["ranges"], dtype="<f4").astype(np.float64)
        start, end = self.clock(s["t_start_ns"]), self.clock(s["t_end_ns"])
        self.publish("/scan", m.laser_scan(start, end, a, r, 0.15, 12.0))
        self.unplaced.append(((s["t_start_ns"] + s["t_end_ns"]) // 2, a, r))
        self._place_scans()

    def _place_scans(self) -> None:
        """Into the live map: each revolution once a pose after its middle has come."""
        newest = self.poses.newest_ns()
        while self.unplaced and newest is not None and self.unplaced[0][0] <= newest:
            mid, a, r = self.unplaced.popleft()
            pose = self.poses.at(mid)
            if pose is not None:
                self.map.add(a, r, pose)
                self.seen["placed"] = mid

    def _preview(self) -> None:
        p = self._call("preview", max_width=640)
        if p is not None and self._new("preview", p["t_ns"]):
            msg = m.compressed_image(self.clock(p["t_ns"]), p["jpeg"])
            self.publish("/camera/image/compressed", msg)

    def _map(self) -> None:
        g = self.map.grid
        if g is not None:  # as of the newest revolution in it
            at = self.clock(self.seen["placed"])
            msg = m.occupancy_grid(at, g.resolution, g.origin, g.probabilities(), g.known())
            self.publish("/map", msg)
