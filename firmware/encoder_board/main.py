"""Encoder board firmware for an RP2040 (Raspberry Pi Pico) running MicroPython.

Counts two KY-040 rotary encoders in full quadrature (x4: 20 detents -> 80
counts per revolution) and two MOCH22A optical slot sensors as single-channel
pulses (both edges: 20 slots -> 40 counts per revolution), latches all four
counts with the board's microsecond clock at a fixed rate, and streams them
over USB serial in the protocol of ``robot/devices/encoder_board/protocol.py``
(COBS frames, CRC-16/CCITT, sequence numbers, a HELLO at boot and every
second).

Why pin interrupts and not polling: an interrupt on every edge never misses
one as long as edges are further apart than the handler takes (tens of us),
far beyond what a drive shaft produces. The pure logic below (decoding table,
counters, packet building) imports nothing from ``machine``, so the host's
tests run it; the hardware part is behind ``if MICROPYTHON``.

This file is self-contained on purpose (the board has no ``robot`` package),
and the host tests check that its bytes equal the host protocol's.

Flash: ``mpremote connect /dev/ttyACM0 cp firmware/encoder_board/main.py :main.py``
then ``mpremote reset`` (see docs/hardware.md).
"""

import struct

try:
    import machine  # type: ignore[import-not-found]
    import micropython  # type: ignore[import-not-found]

    MICROPYTHON = True
except ImportError:
    MICROPYTHON = False

FIRMWARE = "odomlab-enc 1.0"
PROTOCOL_VERSION = 1
MSG_HELLO = 0x01
MSG_SAMPLE = 0x02
RATE_HZ = 200

# GPIO numbers (see docs/hardware.md): KY-040 CLK = A, DT = B; MOCH22A OUT
PIN_ROT_L_A, PIN_ROT_L_B = 2, 3
PIN_ROT_R_A, PIN_ROT_R_B = 4, 5
PIN_OPT_L, PIN_OPT_R = 6, 7

# Quadrature: index (previous AB << 2) | current AB -> step. Gray-code order
# 00 -> 01 -> 11 -> 10 is +1; the reverse is -1; no change or an impossible
# double step (both lines changed: an edge was missed) counts 0.
QUAD_TABLE = (0, +1, -1, 0, -1, 0, 0, +1, +1, 0, 0, -1, 0, -1, +1, 0)


class QuadratureCounter:
    """A KY-040: two lines in quadrature, every edge of either counted (x4)."""

    def __init__(self, a=0, b=0):
        self.state = (a << 1) | b
        self.count = 0
        self.invalid = 0  # double steps seen (missed edges)

    def update(self, a, b):
        new = (a << 1) | b
        idx = (self.state << 2) | new
        step = QUAD_TABLE[idx]
        if step == 0 and new != self.state:
            self.invalid += 1
        self.count += step
        self.state = new


class PulseCounter:
    """A MOCH22A: one line; every change of level (both edges of each slot) counts +1.

    Single-channel: it cannot tell direction, so the count only rises; the
    host takes the direction from the rotary encoder on the same track.
    """

    def __init__(self, level=0):
        self.level = level
        self.count = 0

    def update(self, level):
        if level != self.level:
            self.count += 1
            self.level = level


def crc16_ccitt(data, crc=0xFFFF):
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = (crc << 1 ^ 4129) & 65535 if crc & 32768 else crc << 1 & 65535
    return crc


def cobs_encode(data):
    out = bytearray()
    block = bytearray()
    for byte in data:
        if byte == 0:
            out.append(len(block) + 1)
            out.extend(block)
            block = bytearray()
        else:
            block.append(byte)
            if len(block) == 254:
                out.append(255)
                out.extend(block)
                block = bytearray()
    out.append(len(block) + 1)
    out.extend(block)
    return bytes(out)


def frame(payload):
    return cobs_encode(payload + struct.pack("<H", crc16_ccitt(payload))) + b"\x00"


def sample_packet(seq, t_us, counts):
    c = [((x + 0x80000000) & 0xFFFFFFFF) - 0x80000000 for x in counts]  # i32 wrap
    payload = struct.pack("<BHI4i", MSG_SAMPLE, seq & 0xFFFF, t_us & 0xFFFFFFFF, *c)
    return frame(payload)


def hello_packet(seq, t_us, rate_hz=RATE_HZ, firmware=FIRMWARE):
    payload = struct.pack(
        "<BHIBBH", MSG_HELLO, seq & 0xFFFF, t_us & 0xFFFFFFFF, PROTOCOL_VERSION, 4, rate_hz
    )
    return frame(payload + firmware.encode()[:32])


class Clock32:
    """MicroPython's ticks_us wraps at 2**30; the protocol's t_us at 2**32. Extend it."""

    def __init__(self, ticks, ticks_diff):
        self._ticks = ticks
        self._diff = ticks_diff
        self._last = ticks()
        self.us = 0

    def now(self):
        t = self._ticks()
        self.us = (self.us + self._diff(t, self._last)) & 0xFFFFFFFF
        self._last = t
        return self.us


class Board:
    """The counters and the packet stream, independent of how edges and bytes arrive."""

    def __init__(self):
        self.rot_l = QuadratureCounter()
        self.rot_r = QuadratureCounter()
        self.opt_l = PulseCounter()
        self.opt_r = PulseCounter()
        self.seq = 0

    def counts(self):
        return (self.rot_l.count, self.rot_r.count, self.opt_l.count, self.opt_r.count)

    def _next_seq(self):
        s = self.seq
        self.seq = (self.seq + 1) & 0xFFFF
        return s

    def sample(self, t_us, counts=None):
        return sample_packet(self._next_seq(), t_us, self.counts() if counts is None else counts)

    def hello(self, t_us):
        return hello_packet(self._next_seq(), t_us)


def run():  # pragma: no cover - runs on the board only
    import sys
    import time

    micropython.kbd_intr(-1)  # a 0x03 byte from the host must not stop the firmware
    board = Board()
    pins = {}

    def quad(counter, pa, pb):
        def handler(_pin):
            counter.update(pa.value(), pb.value())

        return handler

    def pulse(counter, p):
        def handler(_pin):
            counter.update(p.value())

        return handler

    edges = machine.Pin.IRQ_RISING | machine.Pin.IRQ_FALLING
    for name, a, b, counter in (
        ("rl", PIN_ROT_L_A, PIN_ROT_L_B, board.rot_l),
        ("rr", PIN_ROT_R_A, PIN_ROT_R_B, board.rot_r),
    ):
        pa = machine.Pin(a, machine.Pin.IN, machine.Pin.PULL_UP)
        pb = machine.Pin(b, machine.Pin.IN, machine.Pin.PULL_UP)
        counter.state = (pa.value() << 1) | pb.value()
        h = quad(counter, pa, pb)
        pa.irq(trigger=edges, handler=h, hard=True)
        pb.irq(trigger=edges, handler=h, hard=True)
        pins[name] = (pa, pb)
    for name, n, counter in (("ol", PIN_OPT_L, board.opt_l), ("or", PIN_OPT_R, board.opt_r)):
        p = machine.Pin(n, machine.Pin.IN)
        counter.level = p.value()
        p.irq(trigger=edges, handler=pulse(counter, p), hard=True)
        pins[name] = (p,)

    out = sys.stdout.buffer
    clock = Clock32(time.ticks_us, time.ticks_diff)
    period = 1_000_000 // RATE_HZ
    out.write(board.hello(clock.now()))
    next_t = time.ticks_add(time.ticks_us(), period)
    last_hello = clock.now()
    while True:
        while time.ticks_diff(next_t, time.ticks_us()) > 0:
            pass
        next_t = time.ticks_add(next_t, period)
        state = machine.disable_irq()  # latch the four counts at one instant
        counts = board.counts()
        t = clock.now()
        machine.enable_irq(state)
        out.write(board.sample(t, counts))
        if (t - last_hello) & 0xFFFFFFFF >= 1_000_000:
            out.write(board.hello(clock.now()))
            last_hello = t


if MICROPYTHON:  # pragma: no cover
    run()
