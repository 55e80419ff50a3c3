"""The robot's configuration: one TOML file, validated before anything starts.

The schema is a tree of msgspec Structs: msgspec rejects unknown keys, wrong
types and out-of-range values, and says where; ``load_config`` turns that into
one line naming the file, the key and the problem. Every field has a default,
so an empty file (or none, with ``--sim``) is the simulated rig.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec

from shared.defaults import CONTROL_PORT, DEADMAN_S, HEARTBEAT_S, KEY_PORT, TELEMETRY_PORT
from shared.errors import UserError
from shared.textfile import read_user_text

Pos = Annotated[float, msgspec.Meta(gt=0)]
NonNeg = Annotated[float, msgspec.Meta(ge=0)]
Fraction = Annotated[float, msgspec.Meta(ge=0, le=1)]


class _Strict(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    pass


class SessionConfig(_Strict):
    rate_hz: Annotated[float, msgspec.Meta(gt=0, le=30)] = 10.0
    durable_interval_s: Annotated[float, msgspec.Meta(gt=0, le=10)] = 1.0
    min_free_mb: NonNeg = 200.0  # a session will not start below this much free disk
    stop_free_mb: NonNeg = 20.0  # a running session is closed when free disk falls below this
    late_fraction: Annotated[float, msgspec.Meta(gt=0, lt=1)] = 0.5  # of a period
    group_readable: bool = False  # session data 0750/0640 (the daemon's group) instead of 0700/0600


class DriveConfig(_Strict):
    max_linear: Pos = 0.5  # m/s
    max_angular: Pos = 2.5  # rad/s
    max_linear_accel: Pos = 1.5  # m/s^2
    max_angular_accel: Pos = 8.0  # rad/s^2
    deadman_s: Annotated[float, msgspec.Meta(gt=0, le=5)] = DEADMAN_S
    track_width: Pos = 0.36  # m, for mixing (linear, angular) into track speeds
    update_hz: Annotated[float, msgspec.Meta(ge=10, le=500)] = 50.0


class EncodersConfig(_Strict):
    rate_hz: Annotated[float, msgspec.Meta(ge=50, le=1000)] = 200.0
    backend: Literal["sim", "board"] = "sim"  # board: the encoder board on a serial port
    port: str = "/dev/ttyACM0"
    baudrate: Annotated[int, msgspec.Meta(gt=0)] = 115200


class ImuConfig(_Strict):
    backend: Literal["sim", "mpu6050"] = "sim"
    bus: Annotated[int, msgspec.Meta(ge=0)] = 1
    address: Annotated[int, msgspec.Meta(ge=0, le=127)] = 0x68
    rate_hz: Annotated[float, msgspec.Meta(ge=100, le=1000)] = 200.0
    gyro_range_dps: Literal[250, 500, 1000, 2000] = 500  # mpu6050
    accel_range_g: Literal[2, 4, 8, 16] = 4  # mpu6050
    dlpf_hz: Literal[260, 184, 94, 44, 21, 10, 5] = 94  # mpu6050 digital low-pass filter
    calibrate_s: NonNeg = 2.0  # standstill gyro-bias calibration at start; 0: none


class CameraConfig(_Strict):
    backend: Literal["sim", "v4l2", "none"] = "sim"  # v4l2: a USB camera through OpenCV
    device: str = "/dev/video0"
    width: Annotated[int, msgspec.Meta(gt=0)] = 1920
    height: Annotated[int, msgspec.Meta(gt=0)] = 1080
    fps: Annotated[float, msgspec.Meta(gt=0, le=120)] = 30.0
    jpeg_quality: Annotated[int, msgspec.Meta(ge=10, le=100)] = 90  # when frames are re-encoded
    fourcc: Annotated[str, msgspec.Meta(min_length=4, max_length=4)] = "MJPG"  # v4l2
    exposure_ms: NonNeg = 0.0  # v4l2 manual exposure (short: little motion blur); 0: auto
    focus: Annotated[int, msgspec.Meta(ge=-1, le=1023)] = -1  # v4l2 focus_absolute; -1: auto
    live_pose: bool = True  # find the robot's marker in each frame and publish its pose


class MotorsConfig(_Strict):
    backend: Literal["sim", "pca9685"] = "sim"
    bus: Annotated[int, msgspec.Meta(ge=0)] = 1
    address: Annotated[int, msgspec.Meta(ge=0, le=127)] = 0x40
    max_track_speed: Pos = 0.8  # m/s at full throttle
    oscillator_hz: Annotated[float, msgspec.Meta(ge=20e6, le=30e6)] = 25e6  # pca9685, calibrated
    neutral_us: Annotated[float, msgspec.Meta(ge=1000, le=2000)] = 1500.0
    left_channel: Annotated[int, msgspec.Meta(ge=0, le=15)] = 0
    right_channel: Annotated[int, msgspec.Meta(ge=0, le=15)] = 1
    left_trim_us: Annotated[float, msgspec.Meta(ge=-200, le=200)] = 0.0
    right_trim_us: Annotated[float, msgspec.Meta(ge=-200, le=200)] = 0.0
    left_reversed: bool = False
    right_reversed: bool = False
    arm_s: NonNeg = 2.0  # neutral held this long at start so the ESCs arm


class LidarConfig(_Strict):
    backend: Literal["sim", "rplidar", "none"] = "sim"  # rplidar: an RPLIDAR A1/A2 on serial
    port: str = "/dev/ttyUSB0"
    baudrate: Annotated[int, msgspec.Meta(gt=0)] = 115200  # A1 and A2M8; 256000 for A2M12
    rate_hz: Annotated[float, msgspec.Meta(ge=1, le=20)] = 7.0


class DevicesConfig(_Strict):
    encoders: EncodersConfig = msgspec.field(default_factory=EncodersConfig)
    imu: ImuConfig = msgspec.field(default_factory=ImuConfig)
    camera: CameraConfig = msgspec.field(default_factory=CameraConfig)
    motors: MotorsConfig = msgspec.field(default_factory=MotorsConfig)
    lidar: LidarConfig = msgspec.field(default_factory=LidarConfig)
    #: kinds beyond the five, by kind: ``[devices.<kind>]`` sections that the backend table
    #: (``robot.devices.backends``) knows, each validated by its backend's own ``Config``
    extra: dict[str, Any] = msgspec.field(default_factory=dict)


class SimRobotConfig(_Strict):
    """The simulated tracked robot (the paper's: 42 x 30 x 18 cm)."""

    width: Pos = 0.42
    length: Pos = 0.30
    height: Pos = 0.18
    track_width: Pos = 0.36  # physical distance between track centre lines, m
    sprocket_radius: Pos = 0.03  # m; the encoders sit on the sprocket shafts
    motor_time_constant: Pos = 0.12  # s, first-order lag of track speed
    # Skid-steer slip: the instantaneous centres of rotation of the tracks lie
    # outside them, so the robot turns slower than (v_r - v_l) / track_width:
    # effective track width = track_width * (icr_base + icr_per_rad_s * |turn rate|).
    icr_base: Annotated[float, msgspec.Meta(ge=1, le=3)] = 1.15
    icr_per_rad_s: Annotated[float, msgspec.Meta(ge=0, le=2)] = 0.12
    longitudinal_slip: Fraction = 0.02  # share of track speed lost to the ground
    slip_noise: NonNeg = 0.01  # random variation of the slip, per sqrt(s)
    start_pose: tuple[float, float, float] = (1.5, 0.75, 0.0)  # x, y (m), theta (rad)


class SimEncodersConfig(_Strict):
    rotary_counts_per_rev: Annotated[int, msgspec.Meta(gt=0)] = 80  # KY-040: 20 detents x 4 edges
    optical_counts_per_rev: Annotated[int, msgspec.Meta(gt=0)] = 40  # 20 slots, both edges


class SimImuConfig(_Strict):
    """MPU-6050-like noise; defaults near its data sheet at a 98 Hz low-pass filter."""

    gyro_noise: NonNeg = 0.0015  # rad/s, white, per sample
    gyro_bias_sigma: NonNeg = 0.01  # rad/s, constant bias drawn once per axis
    gyro_bias_walk: NonNeg = 0.0002  # rad/s per sqrt(s)
    accel_noise: NonNeg = 0.04  # m/s^2
    accel_bias_sigma: NonNeg = 0.05  # m/s^2
    accel_bias_walk: NonNeg = 0.001  # m/s^2 per sqrt(s)


class SimCameraConfig(_Strict):
    """The overhead camera: pinhole with radial distortion, looking down."""

    position: tuple[float, float, float] = (1.5, 0.75, 2.6)  # m, floor coordinates
    tilt_deg: Annotated[float, msgspec.Meta(ge=0, le=30)] = 3.0  # away from straight down
    tilt_azimuth_deg: float = 30.0  # direction of the tilt on the floor
    yaw_deg: float = 0.0  # rotation of the image about the optical axis
    focal_px: Pos = 1400.0
    k1: float = -0.12
    k2: float = 0.03
    noise_sigma: NonNeg = 2.0  # grey levels
    exposure_ms: NonNeg = 8.0  # motion blur: the robot moves this long during a frame
    supersample: Annotated[int, msgspec.Meta(ge=1, le=8)] = 3


class SimLidarConfig(_Strict):
    beams: Annotated[int, msgspec.Meta(ge=8, le=4096)] = 360
    range_noise: NonNeg = 0.01  # m
    max_range: Pos = 8.0
    min_range: NonNeg = 0.15
    dropout: Fraction = 0.01  # share of beams with no return
    # a ROS map_server YAML: the LiDAR sees its occupied cells instead of the arena's walls
    # (a floor bigger than the arena; the camera still sees only the arena)
    world_map: str = ""


class SimConfig(_Strict):
    seed: int = 1
    physics_hz: Annotated[float, msgspec.Meta(ge=100, le=2000)] = 200.0
    robot: SimRobotConfig = msgspec.field(default_factory=SimRobotConfig)
    encoders: SimEncodersConfig = msgspec.field(default_factory=SimEncodersConfig)
    imu: SimImuConfig = msgspec.field(default_factory=SimImuConfig)
    camera: SimCameraConfig = msgspec.field(default_factory=SimCameraConfig)
    lidar: SimLidarConfig = msgspec.field(default_factory=SimLidarConfig)


Port = Annotated[int, msgspec.Meta(ge=1, le=65535)]


class ServerConfig(_Strict):
    """The control link (ZeroMQ): requests on a ROUTER, telemetry on a PUB."""

    bind: str = "127.0.0.1"  # a robot on Wi-Fi sets its address or 0.0.0.0
    control_port: Port = CONTROL_PORT
    telemetry_port: Port = TELEMETRY_PORT
    telemetry_hz: Annotated[float, msgspec.Meta(ge=5, le=50)] = 10.0
    keys_dir: str = ""  # the robot's key pair; empty: <state_dir>/keys
    authorized_keys_dir: str = ""  # station public keys; empty: <state_dir>/authorized_keys
    heartbeat_s: Annotated[float, msgspec.Meta(gt=0, le=60)] = HEARTBEAT_S
    max_peers: Annotated[int, msgspec.Meta(ge=1, le=10_000)] = 64  # connections per socket
    key_port: Annotated[int, msgspec.Meta(ge=0, le=65535)] = (
        KEY_PORT  # public key for pinning; 0: off
    )


class Config(_Strict):
    state_dir: str = "/var/lib/robotd"
    survey: str = ""  # arena survey file; empty: the simulated arena's built-in survey
    session: SessionConfig = msgspec.field(default_factory=SessionConfig)
    drive: DriveConfig = msgspec.field(default_factory=DriveConfig)
    devices: DevicesConfig = msgspec.field(default_factory=DevicesConfig)
    sim: SimConfig = msgspec.field(default_factory=SimConfig)
    server: ServerConfig = msgspec.field(default_factory=ServerConfig)

    @property
    def keys_dir(self) -> Path:
        return Path(self.server.keys_dir or Path(self.state_dir) / "keys")

    @property
    def authorized_keys_dir(self) -> Path:
        return Path(self.server.authorized_keys_dir or Path(self.state_dir) / "authorized_keys")


class ConfigError(UserError, ValueError):
    """A config that cannot be used. ``str()`` is the one line to show the user."""


_PATH_RE = re.compile(r" - at `\$\.?(.*)`$")


def _explain(source: str, err: msgspec.ValidationError, prefix: str = "") -> str:
    """One line: the file, the dotted key (under ``prefix``) and msgspec's complaint."""
    msg = str(err)
    key = ""
    m = _PATH_RE.search(msg)
    if m:
        key = m.group(1)
        msg = msg[: m.start()]
    unknown = re.match(r"Object contains unknown field `(.+)`", msg)
    if unknown:
        key = f"{key}.{unknown.group(1)}" if key else unknown.group(1)
        msg = "unknown key"
    if prefix:
        key = f"{prefix}.{key}" if key else prefix
    return f"{source}: {key or '(top level)'}: {msg}"


def _extra_devices(data: dict[str, Any], source: str) -> dict[str, Any]:
    """Take the ``[devices.<kind>]`` sections of kinds beyond the five out of ``data`` and
    validate each with its backend's config type from the backend table."""
    from robot.devices import backends

    devices = data.get("devices")
    if not isinstance(devices, dict):
        return {}
    out: dict[str, Any] = {}
    for kind in [k for k in devices if k not in backends.BUILTIN_KINDS]:
        raw = devices.pop(kind)
        where = f"{source}: devices.{kind}"
        if kind not in backends.kinds():
            raise ConfigError(f"{where}: unknown key")
        if not isinstance(raw, dict) or not isinstance(raw.get("backend"), str):
            raise ConfigError(f"{where}: a table with a `backend` key (a name) is needed")
        try:
            cfg_type = backends.extra_config_type(kind, raw["backend"])
        except KeyError as e:
            raise ConfigError(f"{where}.backend: {e.args[0]}") from None
        try:
            out[kind] = msgspec.convert(raw, type=cfg_type)
        except msgspec.ValidationError as e:
            raise ConfigError(_explain(source, e, f"devices.{kind}")) from None
    return out


def config_from_dict(data: dict[str, Any], source: str = "<config>") -> Config:
    data = {**data}
    if isinstance(data.get("devices"), dict):
        data["devices"] = {**data["devices"]}
    extra = _extra_devices(data, source)
    try:
        cfg = msgspec.convert(data, type=Config)
    except msgspec.ValidationError as e:
        raise ConfigError(_explain(source, e)) from None
    cfg.devices.extra = extra
    if cfg.session.rate_hz > cfg.devices.camera.fps and cfg.devices.camera.backend != "none":
        raise ConfigError(
            f"{source}: session.rate_hz: {cfg.session.rate_hz} Hz is faster than the camera's "
            f"{cfg.devices.camera.fps} fps (one record per camera frame)"
        )
    if cfg.sim.lidar.world_map:
        from shared.occupancy_map import read_map_server

        try:  # read once here, so a bad map stops start-up in one line, not mid-run
            read_map_server(cfg.sim.lidar.world_map)
        except (OSError, ValueError) as e:
            raise ConfigError(f"{source}: sim.lidar.world_map: {e}") from None
    return cfg


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> None:
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = value


def load_config(path: Path | None, *, overrides: dict[str, Any] | None = None) -> Config:
    """Load a config file (None: the built-in simulated rig), then apply command-line overrides."""
    if path is None:
        data: dict[str, Any] = {}
        source = "<built-in sim config>"
    else:
        source = str(path)
        text = read_user_text(Path(path), "config file", ConfigError)
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{source}: not valid TOML: {e}") from None
    _merge(data, overrides or {})
    return config_from_dict(data, source)


def config_to_dict(cfg: Config) -> dict[str, Any]:
    out: dict[str, Any] = msgspec.to_builtins(cfg)
    out["devices"].update(out["devices"].pop("extra"))  # back where the file has them
    return out
