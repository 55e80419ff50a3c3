"""ROS 2 bags out and ROS bags in: read back with rosbags and with the mcap reader.

One short simulated session (camera, LiDAR, IMU, encoders) is processed,
exported as a bag, CSV and trajectories, and read back; a bag the test
writes itself, with its own topic names and raw images, is imported and
gives the native session's ground truth and odometry.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import subprocess
import sys
import warnings
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from ruamel.yaml import YAML

from shared.session import SessionReader
from shared.trajectory import read_tum
from station.interop import messages as m
from station.interop.timebase import Timebase
from station.odometry import calibrated
from station.odometry.methods import METHODS
from station.odometry.source import load_session
from station.odometry.tracks import OdometryWarning
from tests.conftest import cli_env, robotd, station

PROCESSED = ("rotary", "rotary+gyro")  # cheap ones: the bag's content is what is tested
ROBOT_TOML = """\
[drive]
track_width = 0.36
[sim.robot]
track_width = 0.36
sprocket_radius = 0.03
motor_time_constant = 0.12
[sim.encoders]
rotary_counts_per_rev = 80
optical_counts_per_rev = 40
[sim.imu]
gyro_noise = 0.0015
"""


@pytest.fixture(scope="module")
def native(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("ros")
    cfg = root / "small.toml"
    cfg.write_text("[devices.camera]\nwidth = 1280\nheight = 720\n")
    script = root / "arc.drive.toml"  # forward, then an arc, back and forth (the optical sign)
    script.write_text(
        "".join(
            f"[[segments]]\nlinear = {v}\nangular = {w}\nduration = {d}\n"
            for v, w, d in ((0.3, 0.0, 1.2), (0.25, 0.9, 1.3), (-0.25, -0.5, 1.0))
        )
    )
    session = root / "native"
    r = robotd(
        "simulate",
        "--duration",
        "3.5",
        "--seed",
        "4",
        "--config",
        str(cfg),
        "--drive-script",
        str(script),
        "--out",
        str(session),
        "-q",
    )
    assert r.returncode == 0, r.stderr
    results = root / "results"
    p = station("process", str(session), "-o", str(results), "--methods", ",".join(PROCESSED))
    assert p.returncode == 0, p.stderr
    bag = root / "bag"
    e = station("export", str(session), "-o", str(bag), "--results", str(results), "--json")
    assert e.returncode == 0, e.stderr
    return {"root": root, "session": session, "results": results, "bag": bag}


def _session_counts(folder: Path) -> dict[str, int]:
    n: dict[str, int] = defaultdict(int)
    last_drive = None
    for r in SessionReader(folder):
        n["/camera/image/compressed"] += r.camera is not None
        n["/imu/data_raw"] += len(r.raw_imu.as_arrays()[0]) if r.raw_imu else 0
        n["/joint_states"] += len(r.raw_encoders.as_arrays()[0]) if r.raw_encoders else 0
        n["/scan"] += len(r.lidar)
        n["/diagnostics"] += bool(r.health)
        if r.drive is not None and (last_drive is None or r.drive.t_ns > last_drive):
            last_drive = r.drive.t_ns
            n["/cmd_vel"] += 1
            n["/cmd_vel_limited"] += 1
    return dict(n)


def test_bag_reads_back_with_rosbags_and_mcap(native: dict[str, Path]) -> None:
    session, bag = native["session"], native["bag"]
    records = SessionReader(session).records()
    clock = Timebase(SessionReader(session).manifest)
    expected = _session_counts(session)
    truth_poses = len(read_tum(native["results"] / "native" / "groundtruth.tum"))
    expected |= {"/groundtruth/odom": truth_poses, "/groundtruth/path": 1, "/tf_static": 1}
    expected |= {"/map": 1, "/tf": len(records)}
    for name in ("rotary", "rotary_gyro"):
        expected |= {f"/odometry/{name}/odom": len(records), f"/odometry/{name}/path": 1}
        expected |= {f"/map/{name}": 1}

    # rosbags: counts, header stamps strictly increasing, the payloads equal the record's
    stamps: dict[str, list[int]] = defaultdict(list)
    jpegs: list[bytes] = []
    imu_msgs, scans = [], []
    with AnyReader([bag]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        for conn, log_t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if hasattr(msg, "header"):
                assert m.stamp_ns(msg) == log_t, conn.topic  # log time = capture time
            stamps[conn.topic].append(log_t)
            if conn.topic == "/camera/image/compressed":
                assert msg.format == "jpeg" and msg.header.frame_id == "camera"
                jpegs.append(bytes(msg.data))
            elif conn.topic == "/imu/data_raw":
                imu_msgs.append(msg)
            elif conn.topic == "/scan":
                scans.append(msg)
            elif conn.topic == "/tf_static":
                frames = {(t.header.frame_id, t.child_frame_id) for t in msg.transforms}
                assert {("base_link", "laser"), ("map", "odom"), ("map", "camera")} <= frames
    assert counts == expected
    for topic, ts in stamps.items():
        assert np.all(np.diff(ts) > 0), topic
    assert jpegs == [r.camera.data for r in records if r.camera is not None]
    # an IMU sample: the 7th raw one of record 5
    t, g, a = records[5].raw_imu.as_arrays()  # type: ignore[union-attr]
    before = sum(len(r.raw_imu.as_arrays()[0]) for r in records[:5])  # type: ignore[union-attr]
    msg = imu_msgs[before + 6]
    assert m.stamp_ns(msg) == clock(t[6])
    got = msg.angular_velocity
    assert [got.x, got.y, got.z] == g[6].tolist()
    got = msg.linear_acceleration
    assert [got.x, got.y, got.z] == a[6].tolist()
    assert msg.header.frame_id == "base_link" and msg.orientation_covariance[0] == -1
    # a scan: the first one, ranges with no return as +inf, beam times kept
    first = next(s for r in records for s in r.lidar)
    angles, ranges = first.as_arrays()
    sm = scans[0]
    assert m.stamp_ns(sm) == clock(first.t_start_ns)
    assert sm.time_increment == pytest.approx(
        (first.t_end_ns - first.t_start_ns) / 1e9 / (len(ranges) - 1), rel=1e-6
    )
    want = np.where(ranges > 0, ranges, np.inf).astype(np.float32)
    assert np.array_equal(np.asarray(sm.ranges), want)
    got_a = sm.angle_min + sm.angle_increment * np.arange(len(ranges))
    assert np.allclose(got_a, angles, atol=1e-5)
    assert np.isinf(want).any()  # the scan has a dropout to check
    # read as the import reads it: the recorded float32 angles and ranges, exactly
    back_a, back_r = m.scan_arrays(sm)
    assert np.array_equal(back_a.astype(np.float32), angles.astype(np.float32))
    assert np.array_equal(back_r, ranges)

    # the mcap reader (no rosbags): the same counts and times, the same JPEG bytes
    per_topic: dict[str, list[int]] = defaultdict(list)
    mcap_jpegs = []
    (mcap_file,) = bag.glob("*.mcap")
    with open(mcap_file, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert channel.message_encoding == "cdr" and schema is not None
            assert schema.encoding == "ros2msg"
            per_topic[channel.topic].append(message.log_time)
            if channel.topic == "/camera/image/compressed":
                mcap_jpegs.append(
                    bytes(m.deserialize(message.data, "sensor_msgs/msg/CompressedImage").data)
                )
    assert {k: len(v) for k, v in per_topic.items()} == expected
    assert per_topic == stamps
    assert mcap_jpegs == jpegs

    meta = YAML(typ="safe").load((bag / "metadata.yaml").read_text())
    info = meta["rosbag2_bagfile_information"]
    listed = {
        t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]
    }
    assert listed == expected
    assert info["storage_identifier"] == "mcap"
    qos = {
        t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
        for t in info["topics_with_message_count"]
    }
    for latched in ("/tf_static", "/map"):  # a late subscriber to a replay still gets them
        assert [q["durability"] for q in qos[latched]] == ["transient_local"], latched
    assert qos["/imu/data_raw"] == []
    assert info["relative_file_paths"] == [mcap_file.name]


def test_csv_and_trajectory_exports(native: dict[str, Path]) -> None:
    root, session, results = native["root"], native["session"], native["results"]
    out = root / "csv"
    p = station(
        "export", str(session), "--format", "csv", "-o", str(out), "--results", str(results)
    )
    assert p.returncode == 0, p.stderr
    expected = _session_counts(session)

    def rows(name: str) -> list[dict[str, str]]:
        with open(out / name, newline="") as f:
            return list(csv.DictReader(f))

    imu = rows("imu.csv")
    assert len(imu) == expected["/imu/data_raw"]
    assert len(rows("encoders.csv")) == expected["/joint_states"]
    assert len(rows("frames.csv")) == expected["/camera/image/compressed"]
    assert len(rows("drive.csv")) == expected["/cmd_vel"]
    lidar = rows("lidar.csv")
    assert len({r["scan"] for r in lidar}) == expected["/scan"]
    rec0 = SessionReader(session).records()[0]
    t, g, _a = rec0.raw_imu.as_arrays()  # type: ignore[union-attr]
    assert int(imu[0]["t_ns"]) == t[0] and float(imu[0]["gyro_z"]) == g[0, 2]
    poses = rows("poses.csv")
    assert {r["source"] for r in poses} == {"groundtruth", "rotary", "rotary_gyro"}

    for fmt in ("tum", "kitti"):
        d = root / fmt
        p = station(
            "export", str(session), "--format", fmt, "-o", str(d), "--results", str(results)
        )
        assert p.returncode == 0, p.stderr
    gt = read_tum(results / "native" / "groundtruth.tum")
    back = read_tum(root / "tum" / "groundtruth.tum")
    assert np.array_equal(back.t_ns, gt.t_ns) and np.array_equal(back.x, gt.x)
    kitti = np.loadtxt(root / "kitti" / "groundtruth.txt")
    assert kitti.shape == (len(gt), 12)
    assert np.allclose(kitti[:, 3], gt.x) and np.allclose(kitti[:, 7], gt.y)
    assert np.allclose(
        np.arctan2(kitti[:, 4], kitti[:, 0]), np.arctan2(np.sin(gt.theta), np.cos(gt.theta))
    )


def test_export_refuses_bad_input_in_one_line(native: dict[str, Path], tmp_path: Path) -> None:
    session = native["session"]
    keep = tmp_path / "taken"
    keep.mkdir()
    (keep / "precious.txt").write_text("mine")
    p = station("export", str(session), "-o", str(keep))
    assert p.returncode == 2 and "already exists" in p.stderr and len(p.stderr.splitlines()) == 1
    assert (keep / "precious.txt").read_text() == "mine"
    p = station("export", str(tmp_path), "-o", str(tmp_path / "x"))
    assert p.returncode == 2 and "no manifest" in p.stderr and not (tmp_path / "x").exists()
    bad = tmp_path / "results"
    bad.mkdir()
    (bad / "results.json").write_text('{"sessions": [')
    p = station("export", str(session), "-o", str(tmp_path / "y"), "--results", str(bad))
    assert p.returncode == 2 and "results.json: not valid JSON" in p.stderr
    assert not list(tmp_path.glob(".y*")) and not (tmp_path / "y").exists()


def test_beam_step_takes_back_a_full_revolution_only() -> None:
    n = 360
    full = 2 * math.pi / n
    for inc in (np.float32(full), np.float32(2 * np.float32(math.pi) / np.float32(n))):
        assert m.beam_step(float(inc), n) == full  # a float32 field, or a float32 driver's
    partial = float(np.float32(math.radians(270) / (n - 1)))  # a 270 degree scanner
    assert m.beam_step(partial, n) == partial
    off = float(np.float32(full * (1 + 1e-5)))  # 360 beams over a little more than a turn
    assert m.beam_step(off, n) == off
    assert m.beam_step(0.0, 1) == 0.0 and m.beam_step(0.5, 0) == 0.5


def _write_foreign_bag(session: Path, bag: Path) -> None:
    """Another robot's recording: its own topic names, raw BGR images, sqlite3 storage."""
    records = SessionReader(session).records()
    channels = SessionReader(session).manifest.encoder_channels
    ts = m.typestore()
    with Writer(bag, version=8, storage_plugin=StoragePlugin.SQLITE3) as w:
        conns = {
            name: w.add_connection(name, msgtype, typestore=ts)
            for name, msgtype in (
                ("/overhead/image_raw", "sensor_msgs/msg/Image"),
                ("/front/image_raw", "sensor_msgs/msg/Image"),  # a decoy the option overrides
                ("/mpu/imu", "sensor_msgs/msg/Imu"),
                ("/wheels/ticks", "sensor_msgs/msg/JointState"),
                ("/rplidar/scan", "sensor_msgs/msg/LaserScan"),
                ("/teleop/cmd", "geometry_msgs/msg/TwistStamped"),
            )
        }
        Image = ts.types["sensor_msgs/msg/Image"]

        def put(topic: str, t: int, msg: object) -> None:
            w.write(conns[topic], t, m.serialize(msg))

        for r in records:
            if r.raw_imu is not None:
                for t, g, a in zip(*r.raw_imu.as_arrays(), strict=True):
                    put("/mpu/imu", int(t), m.imu(int(t), g, a))
            if r.raw_encoders is not None:
                for t, c in zip(*r.raw_encoders.as_arrays(), strict=True):
                    put("/wheels/ticks", int(t), m.joint_state(int(t), list(channels), c))
            for s in r.lidar:
                a, rng = s.as_arrays()
                put(
                    "/rplidar/scan",
                    s.t_start_ns,
                    m.laser_scan(s.t_start_ns, s.t_end_ns, a, rng, 0.15, 8.0),
                )
            if r.drive is not None:
                # this robot logs the command in effect with each frame (as odomlab's records do)
                put("/teleop/cmd", r.t_ns, m.twist_stamped(r.t_ns, r.drive.linear, r.drive.angular))
            assert r.camera is not None
            bgr = cv2.imdecode(np.frombuffer(r.camera.data, np.uint8), cv2.IMREAD_COLOR)
            h, wd = bgr.shape[:2]
            img = Image(
                header=m.header(r.camera.t_ns, "overhead"),
                height=h,
                width=wd,
                encoding="bgr8",
                is_bigendian=0,
                step=wd * 3,
                data=bgr.reshape(-1),
            )
            put("/overhead/image_raw", r.camera.t_ns, img)
            put("/front/image_raw", r.camera.t_ns + 1, img)


def test_a_foreign_bag_imports_into_the_same_results(native: dict[str, Path]) -> None:
    root, session = native["root"], native["session"]
    bag = root / "foreign"
    _write_foreign_bag(session, bag)
    survey = root / "survey.toml"
    survey.write_text((Path(__file__).parents[1] / "shared/data/arena_sim.toml").read_text())
    robot_cfg = root / "robot.toml"
    robot_cfg.write_text(ROBOT_TOML)
    out = root / "imported"
    p = station(
        "import",
        "rosbag",
        str(out),
        str(bag),
        "--survey",
        str(survey),
        "--robot-config",
        str(robot_cfg),
        "--camera-topic",
        "/overhead/image_raw",
        "--json",
    )
    assert p.returncode == 0, p.stderr
    info = json.loads(p.stdout)
    assert info["topics"] == {
        "camera": "/overhead/image_raw",
        "imu": "/mpu/imu",
        "scan": "/rplidar/scan",
        "joint": "/wheels/ticks",
        "cmd": "/teleop/cmd",
    }
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "station.cli",
                "groundtruth",
                str(s),
                "-o",
                str(root / f"gt-{s.name}"),
            ],
            env=cli_env(),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for s in (session, out)
    ]
    for proc in procs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    a = read_tum(root / "gt-native" / "groundtruth.tum")
    b = read_tum(root / "gt-imported" / "groundtruth.tum")
    assert len(a) == len(b) == len(SessionReader(session).records())
    assert np.array_equal(a.t_ns, b.t_ns)
    assert np.hypot(a.x - b.x, a.y - b.y).max() < 1e-3
    # odometry: every method, as station odometry SESSION --method NAME runs it (in this process:
    # quicker); calibrated fitted to each session's own camera ground truth, as
    # station odometry --calibration-gt does
    native_in, imported_in = load_session(session), load_session(out)
    fits = [
        calibrated.fit(d, t, METHODS["calibrated"].params_for(d), "ground truth").params
        for d, t in ((native_in, a), (imported_in, b))
    ]
    assert dataclasses.replace(fits[0], calibrated_from="") == dataclasses.replace(
        fits[1], calibrated_from=""
    )
    for method, meth in METHODS.items():
        pa, pb = meth.params_for(native_in), meth.params_for(imported_in)
        assert pa == pb, method
        if method == "calibrated":
            pa, pb = fits
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OdometryWarning)  # a short run: no standstill
            ta, tb = meth.run(native_in, pa), meth.run(imported_in, pb)
        assert np.array_equal(ta.t_ns, tb.t_ns), method
        assert np.hypot(ta.x - tb.x, ta.y - tb.y).max() < 1e-3, method
        # the heading but at the last record: the robot interpolated its last reading with a
        # sample captured after the last frame, which the recording (and so the bag) ends before
        dth = np.remainder(ta.theta - tb.theta + math.pi, math.tau) - math.pi
        assert np.abs(dth[:-1]).max() < 1e-3, method


def test_import_refuses_what_it_cannot_use(native: dict[str, Path], tmp_path: Path) -> None:
    survey = Path(__file__).parents[1] / "shared/data/arena_sim.toml"
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    p = station("import", "rosbag", str(tmp_path / "s"), str(junk), "--survey", str(survey))
    assert p.returncode == 2 and "not a readable ROS bag" in p.stderr
    assert not (tmp_path / "s").exists()
    p = station(
        "import",
        "rosbag",
        str(tmp_path / "s"),
        str(native["bag"]),
        "--survey",
        str(survey),
        "--imu-topic",
        "/scan",
    )
    assert p.returncode == 2 and "--imu-topic /scan: is sensor_msgs/msg/LaserScan" in p.stderr
    assert not list(tmp_path.glob("*s*partial"))


def test_a_ros1_bag_with_raw_images_unstamped_twists_and_wheel_angles(tmp_path: Path) -> None:
    """ROS 1 (rosbags): mono8 frames, Twist at its log time, JointState in radians scaled."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types

    def hdr(t: int) -> object:
        return T["std_msgs/msg/Header"](
            seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9),
            frame_id="",
        )  # fmt: skip

    bag = tmp_path / "old.bag"
    t0 = 1_700_000_000 * 10**9  # stamps since 1970, as a ROS 1 robot writes them
    vec = T["geometry_msgs/msg/Vector3"]
    with Writer1(bag) as w:
        cam = w.add_connection("/cam", "sensor_msgs/msg/Image", typestore=ts)
        imu = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ts)
        joints = w.add_connection("/joints", "sensor_msgs/msg/JointState", typestore=ts)
        cmd = w.add_connection("/cmd_vel", "geometry_msgs/msg/Twist", typestore=ts)
        for k in range(30):  # 300 Hz of IMU and wheels over 0.1 s, a frame every 33 ms
            t = t0 + k * 3_333_333
            q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
            m9 = np.zeros(9)
            msg = T["sensor_msgs/msg/Imu"](
                header=hdr(t), orientation=q, orientation_covariance=m9,
                angular_velocity=vec(x=0.0, y=0.0, z=0.01 * k), angular_velocity_covariance=m9,
                linear_acceleration=vec(x=0.0, y=0.0, z=9.81), linear_acceleration_covariance=m9,
            )  # fmt: skip
            w.write(imu, t, ts.serialize_ros1(msg, msg.__msgtype__))
            js = T["sensor_msgs/msg/JointState"](
                header=hdr(t), name=["wheel_l", "wheel_r"], position=np.array([0.1 * k, 0.2 * k]),
                velocity=np.zeros(0), effort=np.zeros(0),
            )  # fmt: skip
            w.write(joints, t, ts.serialize_ros1(js, js.__msgtype__))
            if k % 10 == 5:
                img = T["sensor_msgs/msg/Image"](
                    header=hdr(t), height=4, width=6, encoding="mono8", is_bigendian=0, step=6,
                    data=np.full(24, 10 * k, np.uint8),
                )  # fmt: skip
                w.write(cam, t, ts.serialize_ros1(img, img.__msgtype__))
            if k == 2:
                tw = T["geometry_msgs/msg/Twist"](
                    linear=vec(x=0.3, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=1.0)
                )
                w.write(cmd, t, ts.serialize_ros1(tw, tw.__msgtype__))
    survey = Path(__file__).parents[1] / "shared/data/arena_sim.toml"
    out = tmp_path / "from-ros1"
    p = station(
        "import", "rosbag", str(out), str(bag), "--survey", str(survey), "--joint-scale", "10"
    )
    assert p.returncode == 0, p.stderr
    records = SessionReader(out).records()
    assert len(records) == 3 and SessionReader(out).manifest.encoder_channels == [
        "rotary_left", "rotary_right",
    ]  # fmt: skip
    assert [r.t_ns for r in records] == [10**9 + k * 3_333_333 for k in (5, 15, 25)]
    img = cv2.imdecode(np.frombuffer(records[1].camera.data, np.uint8), cv2.IMREAD_UNCHANGED)  # type: ignore[union-attr]
    assert records[1].camera.encoding == "png" and img.shape == (4, 6) and (img == 150).all()  # type: ignore[union-attr]
    t, counts = records[1].raw_encoders.as_arrays()  # type: ignore[union-attr]
    assert len(t) == 10 and counts[-1].tolist() == [15, 30]  # k = 15: 1.5 rad x 10 and 3.0 x 10
    assert records[0].drive is not None and records[0].drive.linear == 0.3
    assert records[0].drive.left == pytest.approx(0.3 - 0.18) and records[
        0
    ].drive.right == pytest.approx(0.3 + 0.18)
