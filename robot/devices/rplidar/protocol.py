"""The RPLIDAR A1/A2 serial protocol (standard scan), shared by the driver, emulator and tests.

What this relies on (checked against public sources, not copied):

- Slamtec's SDK headers ``sl_lidar_protocol.h`` and ``sl_lidar_cmd.h`` (rplidar_sdk, also
  vendored in Slamtec/rplidar_ros): the request and descriptor layouts, the command and
  answer-type codes, ``sl_lidar_response_device_info_t`` / ``_device_health_t`` (packed,
  little-endian: firmware u16 = minor | major << 8, error_code u16) and
  ``sl_lidar_response_measurement_node_t`` (sync_quality, angle_q6_checkbit, distance_q2).
- The SDK's standard-scan reader (``_waitScanData``): a node's byte 0 must have S != !S and
  byte 1 must have C = 1, otherwise the byte is skipped.
- The ``rplidar`` Python package (Roboticia/RPLidar ``rplidar.py``): the payload checksum
  (XOR of every byte of the request before it) and the SCAN descriptor ``A5 5A 05 00 00 40 81``.
  (It reads the health error code big-endian; the SDK's packed struct is little-endian,
  which is what this module follows.)

Wire format::

    request    = A5 cmd                                 cmd < 0x80: no payload
               | A5 cmd size payload[size] checksum     cmd & 0x80; checksum = XOR of the rest
    descriptor = A5 5A size_mode:u32le type:u8          size: low 30 bits; mode: top 2 bits
                                                        (0 one answer, 1 a stream of them)
    GET_INFO   0x50 -> type 0x04, 20 bytes: model u8, firmware u16le, hardware u8, serial[16]
    GET_HEALTH 0x52 -> type 0x06, 3 bytes: status u8 (0 good, 1 warning, 2 error), error u16le
    SCAN       0x20 -> A5 5A 05 00 00 40 81, then 5-byte nodes until STOP:
                       byte 0   quality << 2 | !S << 1 | S      S = 1: first node of a revolution
                       byte 1-2 angle_q6 << 1 | C  (u16le)      C = 1; angle in 1/64 deg, clockwise
                       byte 3-4 distance_q2 (u16le)             1/4 mm; 0 = no measurement
    STOP 0x25, RESET 0x40: no answer (after RESET the unit reboots and prints a text banner)
    SET_MOTOR_PWM 0xF0 + u16le pwm: no answer (A2 accessory board; an A1's motor runs from DTR)
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from shared.errors import DeviceError

SYNC = 0xA5
SYNC2 = 0x5A
CMD_HAS_PAYLOAD = 0x80

CMD_STOP = 0x25
CMD_SCAN = 0x20
CMD_FORCE_SCAN = 0x21
CMD_RESET = 0x40
CMD_GET_INFO = 0x50
CMD_GET_HEALTH = 0x52
CMD_SET_MOTOR_PWM = 0xF0

ANS_DEVINFO = 0x04
ANS_DEVHEALTH = 0x06
ANS_MEASUREMENT = 0x81

MODE_SINGLE = 0
MODE_MULTI = 1

INFO_LEN = 20
HEALTH_LEN = 3
NODE_LEN = 5
DESCRIPTOR_LEN = 7

STATUS_GOOD = 0
STATUS_WARNING = 1
STATUS_ERROR = 2
STATUS_NAMES = {STATUS_GOOD: "good", STATUS_WARNING: "warning", STATUS_ERROR: "error"}

#: model >> 4 is the family (the SDK's A2A3_LIDAR_MINUM_MAJOR_ID is 2)
A2_MIN_MAJOR_ID = 2
DEFAULT_MOTOR_PWM = 660  # the SDK's and the rplidar package's default for an A2

ANGLE_FULL_Q6 = 360 * 64
#: resynchronising: this many consecutive nodes must pass their checks ...
RESYNC_NODES = 3
#: ... each a small step from the previous one (an A1 at 2 kHz and 5-10 Hz steps 1-2 deg,
#: give or take its per-sample angle correction; random bytes almost never line up so)
MAX_RESYNC_STEP_Q6 = 15 * 64
#: a run of at most this many bad nodes followed by aligned ones is a burst of bit errors
MAX_BAD_RUN = 4

_DESC = struct.Struct("<BBIB")
_NODE = struct.Struct("<BHH")
_INFO = struct.Struct("<BHB16s")
_HEALTH = struct.Struct("<BH")

SCAN_DESCRIPTOR = b"\xa5\x5a\x05\x00\x00\x40\x81"


class RplidarProtocolError(DeviceError, ValueError):
    """An answer that does not fit the request (wrong type, size or mode)."""


def request(cmd: int, payload: bytes = b"") -> bytes:
    """A request packet; commands with bit 7 set carry a payload and a checksum."""
    if not cmd & CMD_HAS_PAYLOAD:
        if payload:
            raise ValueError(f"command 0x{cmd:02x} takes no payload")
        return bytes((SYNC, cmd))
    body = bytes((SYNC, cmd, len(payload))) + payload
    checksum = 0
    for b in body:
        checksum ^= b
    return body + bytes((checksum,))


def motor_pwm_request(pwm: int) -> bytes:
    return request(CMD_SET_MOTOR_PWM, struct.pack("<H", pwm))


@dataclass(frozen=True)
class Descriptor:
    size: int
    mode: int
    type: int

    def encode(self) -> bytes:
        return _DESC.pack(SYNC, SYNC2, (self.size & 0x3FFFFFFF) | (self.mode << 30), self.type)

    @classmethod
    def decode(cls, raw: bytes) -> Descriptor:
        s1, s2, size_mode, typ = _DESC.unpack(raw[:DESCRIPTOR_LEN])
        if (s1, s2) != (SYNC, SYNC2):
            raise RplidarProtocolError(f"not a descriptor: {raw[:DESCRIPTOR_LEN].hex(' ')}")
        return cls(size_mode & 0x3FFFFFFF, size_mode >> 30, typ)


def find_descriptor(buf: bytes | bytearray) -> int:
    """Index of the first ``A5 5A`` in buf, or -1 (bytes before it are not an answer)."""
    return bytes(buf).find(bytes((SYNC, SYNC2)))


@dataclass(frozen=True)
class DeviceInfo:
    model: int
    firmware_major: int
    firmware_minor: int
    hardware: int
    serial: bytes  # 16 bytes

    @property
    def firmware(self) -> str:
        return f"{self.firmware_major}.{self.firmware_minor:02d}"

    @property
    def family(self) -> str:
        major = self.model >> 4
        return f"A{major}" if 1 <= major <= 3 else f"model 0x{self.model:02x}"

    @property
    def has_motor_pwm(self) -> bool:
        """A2/A3 take SET_MOTOR_PWM; an A1's motor is switched by the adapter's DTR line."""
        return self.model >> 4 >= A2_MIN_MAJOR_ID

    def __str__(self) -> str:
        return (
            f"RPLIDAR {self.family} (model 0x{self.model:02x}), firmware {self.firmware}, "
            f"hardware {self.hardware}, serial {self.serial.hex().upper()}"
        )

    def encode(self) -> bytes:
        fw = self.firmware_minor | (self.firmware_major << 8)
        return _INFO.pack(self.model, fw, self.hardware, self.serial)

    @classmethod
    def decode(cls, raw: bytes) -> DeviceInfo:
        model, fw, hw, serial = _INFO.unpack(raw[:INFO_LEN])
        return cls(model, fw >> 8, fw & 0xFF, hw, serial)


@dataclass(frozen=True)
class DeviceHealth:
    status: int
    error_code: int

    @property
    def name(self) -> str:
        return STATUS_NAMES.get(self.status, f"status {self.status}")

    def encode(self) -> bytes:
        return _HEALTH.pack(self.status, self.error_code)

    @classmethod
    def decode(cls, raw: bytes) -> DeviceHealth:
        status, code = _HEALTH.unpack(raw[:HEALTH_LEN])
        return cls(status, code)


@dataclass(frozen=True)
class Node:
    """One standard-scan measurement, as the device reports it."""

    start: bool  # S: the first node of a new revolution
    quality: int  # 0-63
    angle_q6: int  # 1/64 deg, clockwise seen from above, from the unit's 0 mark
    distance_q2: int  # 1/4 mm; 0: no valid measurement

    @property
    def angle_deg(self) -> float:
        return self.angle_q6 / 64.0

    @property
    def distance_m(self) -> float:
        return self.distance_q2 / 4000.0

    def encode(self, *, check_bit: int = 1, inverse_ok: bool = True) -> bytes:
        """The 5 wire bytes; ``check_bit=0`` or ``inverse_ok=False`` make a corrupted node."""
        s = int(self.start)
        inv = (1 - s) if inverse_ok else s
        b0 = ((self.quality & 0x3F) << 2) | (inv << 1) | s
        return _NODE.pack(b0, ((self.angle_q6 & 0x7FFF) << 1) | check_bit, self.distance_q2)


def node_error(buf: bytes | bytearray, i: int = 0) -> str | None:
    """Why the 5 bytes at buf[i:] are not a node ("sync", "check", "angle"), or None."""
    b0 = buf[i]
    if (b0 ^ (b0 >> 1)) & 1 == 0:  # S and !S must differ
        return "sync"
    if buf[i + 1] & 1 != 1:  # the check bit C is always 1
        return "check"
    if (buf[i + 1] >> 1 | buf[i + 2] << 7) >= ANGLE_FULL_Q6:
        return "angle"
    return None


def signed_step_q6(a: int, b: int) -> int:
    """The clockwise step from angle a to angle b (q6), in [-180, 180) deg."""
    half = ANGLE_FULL_Q6 // 2
    return (b - a + half) % ANGLE_FULL_Q6 - half


def decode_node(buf: bytes | bytearray, i: int = 0) -> Node:
    b0, angle_c, dist = _NODE.unpack_from(buf, i)
    return Node(bool(b0 & 1), b0 >> 2, angle_c >> 1, dist)


class NodeStream:
    """Splits the SCAN byte stream into nodes and resynchronises after garbage.

    Locked (the state right after the SCAN descriptor) it takes 5 bytes at a
    time. A node failing its checks is looked past: if the stream is aligned
    again within ``MAX_BAD_RUN`` nodes, those were corrupted nodes (bit errors
    on the line), counted in ``bad_nodes`` and skipped with alignment kept.
    Otherwise alignment is lost (bytes inserted or dropped): the stream slides
    one byte at a time, counting ``garbage_bytes``, until it is aligned again.
    Aligned means ``RESYNC_NODES`` consecutive candidates pass their checks
    and step by small angles. The SDK simply skips a byte per failed check;
    the look-ahead keeps a stray match in garbage (about 1 in 6 per offset
    passes the check bits and the angle range) from locking onto the wrong
    alignment.

    ``feed`` returns each node with the index, in the bytes just fed, of the
    node's last byte (negative if it arrived in an earlier chunk), from which
    the driver works out its capture time.
    """

    def __init__(self, *, locked: bool = True) -> None:
        self._buf = bytearray()
        self.locked = locked
        self.garbage_bytes = 0
        self.bad_nodes = 0
        self.resyncs = 0  # times alignment was lost
        self.partial_nodes = 0

    @property
    def pending(self) -> int:
        """Bytes held back: an incomplete node, or candidates waiting for look-ahead."""
        return len(self._buf)

    def reset(self, *, locked: bool) -> None:
        """Forget held bytes (a new SCAN, or a reconnect) without counting them."""
        self._buf.clear()
        self.locked = locked

    def flush(self) -> int:
        """The stream went quiet: held bytes will never complete a node. Returns their count."""
        n = len(self._buf)
        if n:
            if self.locked and n < NODE_LEN:
                self.partial_nodes += 1
            self.garbage_bytes += n
            self._buf.clear()
        return n

    def feed(self, data: bytes) -> list[tuple[Node, int]]:
        buf = self._buf
        offset = len(buf)  # buf index of data[0]
        buf += data
        out: list[tuple[Node, int]] = []
        i = 0
        n = len(buf)
        while True:
            if self.locked:
                if n - i < NODE_LEN:
                    break
                if node_error(buf, i) is None:
                    out.append((decode_node(buf, i), i + NODE_LEN - 1 - offset))
                    i += NODE_LEN
                    continue
                bad = self._bad_run(buf, i)
                if bad is None:
                    break  # wait for more bytes: corrupted nodes, or lost alignment?
                if bad:
                    self.bad_nodes += bad
                    i += bad * NODE_LEN
                    continue
                self.locked = False
                self.resyncs += 1
            aligned = self._aligned(buf, i)
            if aligned is None:
                break
            if aligned:
                self.locked = True
                continue
            self.garbage_bytes += 1
            i += 1
        del buf[:i]
        return out

    @classmethod
    def _bad_run(cls, buf: bytearray, i: int) -> int | None:
        """How many nodes from i on are corrupted before the stream is aligned again
        (0: it is not, within MAX_BAD_RUN; None: not enough bytes yet to tell)."""
        for k in range(1, MAX_BAD_RUN + 1):
            aligned = cls._aligned(buf, i + k * NODE_LEN)
            if aligned is None:
                return None
            if aligned:
                return k
        return 0

    @staticmethod
    def _aligned(buf: bytearray, i: int) -> bool | None:
        """Whether RESYNC_NODES nodes from i on pass (None: they do so far, more bytes needed)."""
        prev: int | None = None
        for k in range(RESYNC_NODES):
            j = i + k * NODE_LEN
            if len(buf) - j < NODE_LEN:
                return None
            if node_error(buf, j) is not None:
                return False
            angle = (buf[j + 1] >> 1) | (buf[j + 2] << 7)
            if prev is not None and abs(signed_step_q6(prev, angle)) > MAX_RESYNC_STEP_Q6:
                return False
            prev = angle
        return True


@dataclass(frozen=True)
class Command:
    cmd: int
    payload: bytes = b""


class CommandParser:
    """The device's side: requests from the host, byte by byte (used by the emulator).

    Bytes outside a request (before an ``A5``) and payload requests with a
    wrong checksum are counted in ``bad_bytes`` / ``bad_checksums`` and
    dropped, as a real unit ignores them.
    """

    def __init__(self) -> None:
        self._pkt = bytearray()
        self.bad_bytes = 0
        self.bad_checksums = 0

    def feed(self, data: bytes) -> list[Command]:
        out: list[Command] = []
        for b in data:
            pkt = self._pkt
            if not pkt:
                if b == SYNC:
                    pkt.append(b)
                else:
                    self.bad_bytes += 1
                continue
            pkt.append(b)
            cmd = pkt[1]
            if not cmd & CMD_HAS_PAYLOAD:
                out.append(Command(cmd))
                pkt.clear()
                continue
            if len(pkt) < 3 or len(pkt) < 3 + pkt[2] + 1:
                continue
            size = pkt[2]
            checksum = 0
            for v in pkt[:-1]:
                checksum ^= v
            if checksum == pkt[-1]:
                out.append(Command(cmd, bytes(pkt[3 : 3 + size])))
            else:
                self.bad_checksums += 1
            pkt.clear()
        return out
