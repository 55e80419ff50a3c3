"""The record: one synchronized sample of every sensor, taken at a camera frame.

Records are msgpack maps (encoded with msgspec, which validates the schema on
decode). Times are monotonic-clock nanoseconds. The record's time ``t_ns`` is
the capture time of its camera frame (or of the tick, with no camera); the
``encoders`` and ``imu`` readings are interpolated to that time from the raw
high-rate streams, and the raw samples since the previous record are kept in
``raw_encoders`` and ``raw_imu`` so that nothing the sensors saw is lost:
record k holds the raw samples captured in (t_{k-1}, t_k].

Raw streams are stored as packed little-endian arrays (bytes), which keeps a
record small and decoding fast; ``as_arrays`` turns them into numpy arrays.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from typing import Any

import msgspec
import numpy as np
import numpy.typing as npt

#: Encoder channels, in the order of every counts vector.
ENCODER_CHANNELS: tuple[str, ...] = ("rotary_left", "rotary_right", "optical_left", "optical_right")

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


class CameraFrame(msgspec.Struct, frozen=True):
    t_ns: int
    seq: int  # the camera's own frame counter
    width: int
    height: int
    encoding: str  # "jpeg"
    data: bytes


class EncoderReading(msgspec.Struct, frozen=True):
    """Counts at the record time, interpolated between the two nearest raw samples."""

    t_ns: int  # capture time of the raw sample nearest to the record time
    counts: list[float]


class ImuReading(msgspec.Struct, frozen=True):
    """Gyro (rad/s) and accelerometer (m/s^2) in the robot frame (x forward, z up)."""

    t_ns: int  # capture time of the raw sample nearest to the record time
    gyro: list[float]
    accel: list[float]


class RawEncoder(msgspec.Struct, frozen=True):
    """Raw samples since the previous record: t_ns (n) int64, counts (n x channels) int64."""

    t_ns: bytes
    counts: bytes

    def as_arrays(self) -> tuple[IntArray, IntArray]:
        t = np.frombuffer(self.t_ns, dtype="<i8")
        c = np.frombuffer(self.counts, dtype="<i8")
        # no samples in the interval (a device lost): the channel count is not in the bytes
        return t, c.reshape(len(t), -1) if len(t) else c.reshape(0, 0)


class RawImu(msgspec.Struct, frozen=True):
    """Raw samples since the previous record: t_ns (n) int64, gyro and accel (n x 3) float32."""

    t_ns: bytes
    gyro: bytes
    accel: bytes

    def as_arrays(self) -> tuple[IntArray, FloatArray, FloatArray]:
        t = np.frombuffer(self.t_ns, dtype="<i8")
        g = np.frombuffer(self.gyro, dtype="<f4").reshape(len(t), 3).astype(np.float64)
        a = np.frombuffer(self.accel, dtype="<f4").reshape(len(t), 3).astype(np.float64)
        return t, g, a


class LidarScan(msgspec.Struct, frozen=True):
    """One whole revolution. Beam i was measured at t_start + i/(n-1) * (t_end - t_start).

    Angles (rad, counter-clockwise from the robot's x axis) and ranges (m) are
    float32 arrays; a range of 0 means no return.
    """

    t_start_ns: int
    t_end_ns: int
    angles: bytes
    ranges: bytes

    def as_arrays(self) -> tuple[FloatArray, FloatArray]:
        a = np.frombuffer(self.angles, dtype="<f4").astype(np.float64)
        r = np.frombuffer(self.ranges, dtype="<f4").astype(np.float64)
        return a, r


class DeviceSamples(msgspec.Struct, frozen=True):
    """Raw samples since the previous record of a device kind without a field of its own
    (one added through the robot's backend table): t_ns (n) int64, values (n x fields) float64."""

    fields: list[str]
    t_ns: bytes
    values: bytes

    def as_arrays(self) -> tuple[IntArray, FloatArray]:
        t = np.frombuffer(self.t_ns, dtype="<i8")
        v = np.frombuffer(self.values, dtype="<f8").reshape(len(t), len(self.fields))
        return t, v


class DriveState(msgspec.Struct, frozen=True):
    """The drive arbiter's state in effect at the record time."""

    t_ns: int  # when the arbiter last set the motors
    cmd_linear: float  # requested, m/s
    cmd_angular: float  # requested, rad/s
    linear: float  # after limits, m/s
    angular: float  # after limits, rad/s
    left: float  # track speed set-points, m/s
    right: float
    estop: bool
    deadman: bool  # True when the deadman has stopped the robot


class Record(msgspec.Struct, frozen=True):
    seq: int
    t_ns: int
    tick_ns: int  # the absolute deadline of this tick
    wake_ns: int  # when the sampler actually woke for it
    late: bool
    camera: CameraFrame | None = None
    encoders: EncoderReading | None = None
    imu: ImuReading | None = None
    raw_encoders: RawEncoder | None = None
    raw_imu: RawImu | None = None
    lidar: list[LidarScan] = []  # revolutions completed since the previous record
    drive: DriveState | None = None
    #: device name -> "ok" | "degraded: why" | "lost: why"
    health: dict[str, str] = {}
    #: device kind -> its raw samples, for kinds beyond the five (absent in older logs)
    extras: dict[str, DeviceSamples] = {}


_encoder = msgspec.msgpack.Encoder()
_decoder = msgspec.msgpack.Decoder(Record)


def encode_record(record: Record) -> bytes:
    return _encoder.encode(record)


def decode_record(body: bytes | memoryview) -> Record:
    return _decoder.decode(body)


#: A record's fields, in order.
FIELDS: tuple[str, ...] = Record.__struct_fields__


class FieldError(ValueError):
    """A field asked for that records do not have."""


def partial_decoder(fields: Iterable[str]) -> msgspec.msgpack.Decoder[Any]:
    """A decoder of only ``fields`` of a record (and ``seq``, always).

    It decodes into a struct with just those fields, of the same types and
    defaults as ``Record``'s, so msgspec skips every other field of the map
    unread (a skipped byte string costs a length, not a copy) and validates
    the asked ones exactly as a whole record's.
    """
    wanted = set(fields) | {"seq"}
    unknown = wanted - set(FIELDS)
    if unknown:
        raise FieldError(f"records have no field {', '.join(sorted(unknown))} (fields: {FIELDS})")
    return _partial(tuple(f for f in FIELDS if f in wanted))


@functools.lru_cache(maxsize=32)
def _partial(names: tuple[str, ...]) -> msgspec.msgpack.Decoder[Any]:
    if names == FIELDS:
        return _decoder
    spec: list[Any] = []
    for f in msgspec.structs.fields(Record):
        if f.name not in names:
            continue
        if f.required:
            spec.append((f.name, f.type))
        elif f.default_factory is not msgspec.NODEFAULT:
            spec.append((f.name, f.type, msgspec.field(default_factory=f.default_factory)))
        else:
            spec.append((f.name, f.type, f.default))
    cls = msgspec.defstruct("PartialRecord_" + "_".join(names), spec, frozen=True)
    return msgspec.msgpack.Decoder(cls)


def pack_i8(values: npt.ArrayLike) -> bytes:
    return np.ascontiguousarray(values, dtype="<i8").tobytes()


def pack_f8(values: npt.ArrayLike) -> bytes:
    return np.ascontiguousarray(values, dtype="<f8").tobytes()


def pack_f4(values: npt.ArrayLike) -> bytes:
    return np.ascontiguousarray(values, dtype="<f4").tobytes()
