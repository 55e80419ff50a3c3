"""The encoder board's wire protocol (version 1), shared by the host driver and the tests.

Why a board at all: counting quadrature edges from Python on a Pi's GPIO
loses pulses under load, so a small microcontroller counts and timestamps,
and the host only has to parse packets.

Wire format (all integers little-endian)::

    frame   = COBS(payload || crc16) 0x00
    payload = type:u8 seq:u16 t_us:u32 body
    SAMPLE  (type 0x02) body = counts:i32 x 4
              (rotary_left, rotary_right, optical_left, optical_right)
    HELLO   (type 0x01) body = protocol:u8 channels:u8 rate_hz:u16 firmware:utf-8

``crc16`` is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over the payload.
COBS removes every 0x00 from the frame, so 0x00 only ever marks a frame's
end: after garbage or a reconnect mid-frame the reader resynchronises at the
next 0x00, losing at most one frame. ``seq`` counts every packet the board
sends (HELLO included) modulo 2**16, so the host can count dropped and
duplicated packets. ``t_us`` is the board's microsecond clock modulo 2**32
(it wraps every 71.6 minutes; the host unwraps it) taken when the counts
were latched, not when the packet was sent, so USB latency does not enter
the sample's time.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from shared.errors import DeviceError

PROTOCOL_VERSION = 1
MSG_HELLO = 0x01
MSG_SAMPLE = 0x02
N_CHANNELS = 4

HEADER = struct.Struct("<BHI")
SAMPLE_BODY = struct.Struct("<4i")
HELLO_BODY = struct.Struct("<BBH")
CRC = struct.Struct("<H")
#: the longest frame the board sends (a HELLO with a 32-byte firmware string), COBS-encoded
MAX_FRAME = 64


class FrameError(DeviceError, ValueError):
    """A frame that cannot be used; ``kind`` is the counter it goes to."""

    def __init__(self, kind: str, msg: str) -> None:
        super().__init__(msg)
        self.kind = kind  # "cobs", "crc", "short", "type"


@dataclass(frozen=True)
class Packet:
    type: int
    seq: int
    t_us: int
    counts: tuple[int, int, int, int] | None = None  # SAMPLE
    protocol: int = 0  # HELLO
    channels: int = 0
    rate_hz: int = 0
    firmware: str = ""


def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE; check value for b"123456789" is 0x29B1."""
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: the result has no 0x00 bytes."""
    out = bytearray()
    block = bytearray()
    for byte in data:
        if byte == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(byte)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise FrameError("cobs", "0x00 inside a COBS frame")
        end = i + code
        if end > n:
            raise FrameError("cobs", "COBS block runs past the frame's end")
        out += data[i + 1 : end]
        i = end
        if code != 255 and i < n:
            out.append(0)
    return bytes(out)


def encode_payload(payload: bytes) -> bytes:
    """A whole frame on the wire: COBS(payload + CRC) and the 0x00 delimiter."""
    return cobs_encode(payload + CRC.pack(crc16_ccitt(payload))) + b"\x00"


def encode_sample(seq: int, t_us: int, counts: tuple[int, int, int, int] | list[int]) -> bytes:
    payload = HEADER.pack(MSG_SAMPLE, seq & 0xFFFF, t_us & 0xFFFFFFFF) + SAMPLE_BODY.pack(*counts)
    return encode_payload(payload)


def encode_hello(
    seq: int, t_us: int, firmware: str, rate_hz: int, protocol: int = PROTOCOL_VERSION
) -> bytes:
    payload = (
        HEADER.pack(MSG_HELLO, seq & 0xFFFF, t_us & 0xFFFFFFFF)
        + HELLO_BODY.pack(protocol, N_CHANNELS, rate_hz)
        + firmware.encode()[:32]
    )
    return encode_payload(payload)


def decode_frame(frame: bytes) -> Packet:
    """One frame without its 0x00 delimiter -> a checked Packet (or FrameError)."""
    raw = cobs_decode(frame)
    if len(raw) < HEADER.size + CRC.size:
        raise FrameError("short", f"frame of {len(raw)} bytes is too short")
    payload, (crc,) = raw[:-2], CRC.unpack(raw[-2:])
    if crc16_ccitt(payload) != crc:
        raise FrameError("crc", "CRC mismatch")
    kind, seq, t_us = HEADER.unpack_from(payload)
    body = payload[HEADER.size :]
    if kind == MSG_SAMPLE:
        if len(body) != SAMPLE_BODY.size:
            raise FrameError("short", f"SAMPLE body of {len(body)} bytes")
        c = SAMPLE_BODY.unpack(body)
        return Packet(kind, seq, t_us, counts=(c[0], c[1], c[2], c[3]))
    if kind == MSG_HELLO:
        if len(body) < HELLO_BODY.size:
            raise FrameError("short", f"HELLO body of {len(body)} bytes")
        protocol, channels, rate = HELLO_BODY.unpack_from(body)
        fw = body[HELLO_BODY.size :].decode("utf-8", "replace")
        return Packet(
            kind, seq, t_us, protocol=protocol, channels=channels, rate_hz=rate, firmware=fw
        )
    raise FrameError("type", f"unknown packet type 0x{kind:02x}")


class FrameSplitter:
    """Cuts a byte stream at 0x00 delimiters; keeps a partial frame for the next feed.

    A run longer than MAX_FRAME without a delimiter cannot be a frame: it is
    thrown away (counted in ``overflow_bytes``) and the splitter waits for the
    next delimiter. After ``resync()`` (a fresh connection, possibly joined
    mid-frame) the bytes before the first delimiter are dropped and counted in
    ``resync_bytes``, not as errors.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._syncing = True
        self._overflowed = False
        self.resync_bytes = 0
        self.overflow_bytes = 0

    def resync(self) -> None:
        self._buf.clear()
        self._syncing = True
        self._overflowed = False

    @property
    def pending(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[bytes]:
        frames: list[bytes] = []
        start = 0
        while True:
            end = data.find(b"\x00", start)
            if end < 0:
                self._append(data[start:])
                return frames
            self._append(data[start:end])
            if self._syncing:
                self.resync_bytes += len(self._buf)
                self._syncing = False
            elif self._overflowed:
                self.overflow_bytes += len(self._buf)
            elif self._buf:
                frames.append(bytes(self._buf))
            self._buf.clear()
            self._overflowed = False
            start = end + 1

    def _append(self, chunk: bytes) -> None:
        self._buf += chunk
        if len(self._buf) > MAX_FRAME:
            if self._syncing:
                self.resync_bytes += len(self._buf)
            else:
                self._overflowed = True
                self.overflow_bytes += len(self._buf)
            self._buf.clear()
