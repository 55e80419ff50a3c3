"""``station import rosbag SESSION_OUT BAG``: any robot's ROS recording as an odomlab session.

rosbags reads ROS 2 bags (MCAP or sqlite3 storage) and ROS 1 bags alike.
Topics are guessed by message type when not given. One record is made per
overhead camera frame (the ground truth comes from it, so a camera topic is
required), and each record gets what the robot's own sampler would have
given it: the raw IMU and encoder samples captured since the previous
frame, the readings interpolated at the frame's time (nil when no sample is
within 0.25 s, as on the robot), the LiDAR revolutions completed, and the
drive command in effect. Times are the messages' header stamps (the capture
times; the bag's log time where a header stamp is zero), taken as the
session's clock as they are. Raw images (``sensor_msgs/Image``) are stored
as lossless PNG (``encoding: png``); compressed ones keep their bytes.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from shared import __version__
from shared.errors import MissingFileError, UserError
from shared.reading_at import reading_at
from shared.recordlog import LogWriter
from shared.records import (
    ENCODER_CHANNELS,
    CameraFrame,
    DriveState,
    EncoderReading,
    ImuReading,
    LidarScan,
    RawEncoder,
    RawImu,
    Record,
    encode_record,
    pack_f4,
    pack_i8,
)
from shared.session import RECORDS, Counts, Manifest, validate_session_id, write_manifest
from shared.survey import load_survey
from shared.textfile import read_user_text
from station.interop import messages as m

BASE_NS = 1_000_000_000  # the imported session's clock at the bag's first stamp
DEFAULT_TRACK_WIDTH = 0.36  # the robot config's default, for the track speeds of a command

#: what each role accepts, in order of preference
ROLE_TYPES: dict[str, tuple[str, ...]] = {
    "camera": ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image"),
    "imu": ("sensor_msgs/msg/Imu",),
    "scan": ("sensor_msgs/msg/LaserScan",),
    "joint": ("sensor_msgs/msg/JointState",),
    "cmd": ("geometry_msgs/msg/TwistStamped", "geometry_msgs/msg/Twist"),
}

Progress = Callable[[int, int], None]


class RosbagImportError(UserError, ValueError):
    """A bag that cannot become a session (one line, exit 2)."""


@dataclass
class _Streams:
    frames: list[tuple[int, CameraFrame]] = field(default_factory=list)
    imu_t: list[int] = field(default_factory=list)
    imu_v: list[list[float]] = field(default_factory=list)
    enc_t: list[int] = field(default_factory=list)
    enc_v: list[list[float]] = field(default_factory=list)
    enc_names: list[str] = field(default_factory=list)
    scans: list[LidarScan] = field(default_factory=list)
    cmd: list[tuple[int, float, float]] = field(default_factory=list)


def _stamp(msg: Any, log_ns: int) -> int:
    h = getattr(msg, "header", None)
    t = m.stamp_ns(msg) if h is not None else 0
    return t if t > 0 else int(log_ns)


def choose_topics(available: dict[str, str], given: dict[str, str | None]) -> dict[str, str]:
    """Role -> topic: the given one (checked), else the only (or first) topic of a fitting type."""
    chosen: dict[str, str] = {}
    for role, types in ROLE_TYPES.items():
        topic = given.get(role)
        if topic:
            if topic not in available:
                raise RosbagImportError(f"--{role}-topic {topic}: not in the bag")
            if available[topic] not in types:
                raise RosbagImportError(
                    f"--{role}-topic {topic}: is {available[topic]}, expected {' or '.join(types)}"
                )
            chosen[role] = topic
            continue
        for t in types:
            fits = sorted(k for k, v in available.items() if v == t)
            if fits:
                chosen[role] = fits[0]
                break
    if "camera" not in chosen:
        raise RosbagImportError(
            "the bag has no image topic (the ground truth needs the overhead camera)"
        )
    return chosen


def _image(msg: Any, msgtype: str) -> tuple[str, bytes, int, int]:
    if msgtype.endswith("CompressedImage"):
        data = bytes(msg.data)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise RosbagImportError(f"a compressed image ({msg.format!r}) does not decode")
        fmt = "png" if "png" in msg.format.lower() else "jpeg"
        return fmt, data, int(img.shape[1]), int(img.shape[0])
    enc = msg.encoding.lower()
    channels = {"mono8": 1, "8uc1": 1, "bgr8": 3, "rgb8": 3, "8uc3": 3, "bgra8": 4, "rgba8": 4}
    if enc not in channels:
        raise RosbagImportError(
            f"raw image encoding {msg.encoding!r} is not supported (8-bit only)"
        )
    n = channels[enc]
    rows = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)
    img = rows[:, : msg.width * n].reshape(msg.height, msg.width, n)
    if enc.startswith("rgb"):
        img = img[:, :, ::-1] if n == 3 else img[:, :, [2, 1, 0, 3]]
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise RosbagImportError("a raw image could not be stored as PNG")
    return "png", png.tobytes(), int(msg.width), int(msg.height)


def read_bag(bag: Path, topics: dict[str, str], joint_scale: float) -> _Streams:
    from rosbags.highlevel import AnyReader

    st = _Streams()
    with AnyReader([bag], default_typestore=m.typestore()) as reader:
        wanted = [c for c in reader.connections if c.topic in topics.values()]
        role_of = {v: k for k, v in topics.items()}
        for conn, log_ns, raw in reader.messages(connections=wanted):
            msg: Any = reader.deserialize(raw, conn.msgtype)
            role = role_of[conn.topic]
            t = _stamp(msg, log_ns)
            if role == "camera":
                fmt, data, w, h = _image(msg, conn.msgtype)
                st.frames.append((t, CameraFrame(t, len(st.frames), w, h, fmt, data)))
            elif role == "imu":
                g, a = msg.angular_velocity, msg.linear_acceleration
                st.imu_t.append(t)
                st.imu_v.append([g.x, g.y, g.z, a.x, a.y, a.z])
            elif role == "joint":
                if not st.enc_names:
                    st.enc_names = list(msg.name)
                st.enc_t.append(t)
                st.enc_v.append([float(p) * joint_scale for p in msg.position])
            elif role == "scan":
                a, r = m.scan_arrays(msg)
                end = t + round(msg.time_increment * max(len(r) - 1, 0) * 1e9)
                st.scans.append(LidarScan(t, end, pack_f4(a), pack_f4(r)))
            else:
                tw = getattr(msg, "twist", msg)
                st.cmd.append((t, float(tw.linear.x), float(tw.angular.z)))
    return st


def _rebase(st: _Streams) -> int:
    """Move every time to ``t - first + 1 s``; returns the first stamp (ns since the epoch).

    A bag's stamps are ns since 1970 (1.8e18): as float64 seconds, which the
    odometry methods compute in, they keep only a quarter microsecond, so
    the session's clock starts near zero instead, as a robot's monotonic clock does.
    """
    times = [t for t, _ in st.frames] + st.imu_t + st.enc_t + [s.t_start_ns for s in st.scans]
    times += [c[0] for c in st.cmd]
    first = min(times)
    d = first - BASE_NS
    st.frames = [
        (t - d, CameraFrame(f.t_ns - d, f.seq, f.width, f.height, f.encoding, f.data))
        for t, f in st.frames
    ]
    st.imu_t = [t - d for t in st.imu_t]
    st.enc_t = [t - d for t in st.enc_t]
    st.scans = [LidarScan(s.t_start_ns - d, s.t_end_ns - d, s.angles, s.ranges) for s in st.scans]
    st.cmd = [(t - d, v, w) for t, v, w in st.cmd]
    return first


def _sorted(t: list[int], v: list[list[float]], width: int) -> tuple[Any, Any]:
    ta = np.asarray(t, dtype=np.int64)
    va = np.asarray(v, dtype=np.float64).reshape(len(t), width)
    order = np.argsort(ta, kind="stable")
    return ta[order], va[order]


def _channels(names: list[str], width: int) -> list[str]:
    """The bag's joint names when they are odomlab's, else odomlab's names in the bag's order."""
    if names and all(n in ENCODER_CHANNELS for n in names):
        return names
    return list(ENCODER_CHANNELS[:width])


def build_records(st: _Streams, track_width: float) -> tuple[list[Record], list[str]]:
    st.frames.sort(key=lambda f: f[0])
    it, iv = _sorted(st.imu_t, st.imu_v, 6)
    width = len(st.enc_v[0]) if st.enc_v else 0
    et, ev = _sorted(st.enc_t, st.enc_v, width)
    scans = sorted(st.scans, key=lambda s: s.t_end_ns)
    cmd = sorted(st.cmd)
    cmd_t = np.array([c[0] for c in cmd], dtype=np.int64)
    records: list[Record] = []
    prev: int | None = None
    i_imu = i_enc = i_scan = 0
    for t, frame in st.frames:
        if prev is not None and t <= prev:
            continue  # a repeated frame time: one record per instant
        j_imu = int(np.searchsorted(it, t, side="right"))
        j_enc = int(np.searchsorted(et, t, side="right"))
        imu_at, enc_at = reading_at(it, iv, t), reading_at(et, ev, t)
        lidar = []
        while i_scan < len(scans) and scans[i_scan].t_end_ns <= t:
            lidar.append(scans[i_scan])
            i_scan += 1
        drive = None
        k = int(np.searchsorted(cmd_t, t, side="right")) - 1
        if k >= 0:
            ct, v, w = cmd[k]
            half = 0.5 * track_width * w
            drive = DriveState(ct, v, w, v, w, v - half, v + half, False, False)
        records.append(
            Record(
                seq=len(records),
                t_ns=t,
                tick_ns=t,
                wake_ns=t,
                late=False,
                camera=frame,
                encoders=EncoderReading(enc_at[0], enc_at[1]) if enc_at else None,
                imu=ImuReading(imu_at[0], imu_at[1][:3], imu_at[1][3:]) if imu_at else None,
                raw_encoders=RawEncoder(pack_i8(et[i_enc:j_enc]), pack_i8(np.rint(ev[i_enc:j_enc])))
                if width
                else None,
                raw_imu=RawImu(
                    pack_i8(it[i_imu:j_imu]),
                    pack_f4(iv[i_imu:j_imu, :3]),
                    pack_f4(iv[i_imu:j_imu, 3:]),
                )
                if len(it)
                else None,
                lidar=lidar,
                drive=drive,
                health={},
            )
        )
        i_imu, i_enc, prev = j_imu, j_enc, t
    return records, _channels(st.enc_names, width)


def import_rosbag(
    bag: Path,
    out: Path,
    *,
    survey: Path,
    robot_config: Path | None = None,
    topics: dict[str, str | None] | None = None,
    joint_scale: float = 1.0,
    label: str = "",
) -> tuple[Manifest, dict[str, str]]:
    """Write the session folder ``out`` (new; built beside it, renamed when whole)."""
    validate_session_id(out.name)
    if out.exists():
        raise RosbagImportError(f"{out}: already exists")
    if not bag.exists():
        raise MissingFileError(f"{bag}: no such bag")
    if not math.isfinite(joint_scale) or joint_scale <= 0:
        raise RosbagImportError(f"--joint-scale must be > 0, got {joint_scale}")
    survey_raw = load_survey(survey).raw  # a bad survey: one line naming the file
    config: dict[str, Any] = {}
    if robot_config is not None:
        text = read_user_text(robot_config, "robot config", RosbagImportError)
        try:
            config = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise RosbagImportError(f"{robot_config}: not valid TOML: {e}") from None
    tw = config.get("drive", {}).get("track_width", DEFAULT_TRACK_WIDTH)
    chosen = choose_topics(bag_topics(bag), topics or {})
    st = read_bag(bag, chosen, joint_scale)
    if not st.frames:
        raise RosbagImportError(f"{bag}: no camera frames on {chosen['camera']}")
    first = _rebase(st)
    records, channels = build_records(st, float(tw))
    if not records:
        raise RosbagImportError(f"{bag}: no camera frames on {chosen['camera']}")
    start, stop = records[0].t_ns, records[-1].t_ns
    rate = (len(records) - 1) / ((stop - start) / 1e9) if stop > start else 0.0
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".partial"))
    try:
        log = LogWriter(tmp / RECORDS)
        size = 0
        for r in records:
            size += log.append(encode_record(r))
        log.close()
        iso = (
            datetime.fromtimestamp((first + start - BASE_NS) / 1e9, UTC)
            .isoformat()
            .replace("+00:00", "Z")
        )
        manifest = Manifest(
            id=out.name,
            label=label or f"imported from {bag.name}",
            state="closed",
            software_version=__version__,
            wall_clock_start=iso,
            start_ns=start,
            stop_ns=stop,
            stop_reason="imported",
            rate_hz=round(rate, 3),
            simulated=False,
            encoder_channels=channels,
            counts=Counts(
                records=len(records),
                bytes=size,
                frames=len(records),
                lidar_scans=sum(len(r.lidar) for r in records),
            ),
            durable_records=len(records),
            config=config,
            survey=survey_raw,
        )
        write_manifest(tmp, manifest)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest, chosen


def bag_topics(bag: Path) -> dict[str, str]:
    from rosbags.highlevel import AnyReader

    try:
        with AnyReader([bag], default_typestore=m.typestore()) as reader:
            return {c.topic: c.msgtype for c in reader.connections}
    except Exception as e:  # rosbags' errors have no common root: name the bag
        raise RosbagImportError(f"{bag}: not a readable ROS bag ({e})") from None
