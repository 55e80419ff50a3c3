"""Bounds on a msgpack message, checked without recursion before anything decodes it.

A decoder that builds nested containers recurses once per level, so a 1 kB
message of 1,000 nested one-element arrays raises ``RecursionError`` deep in
the decoder (not a decode error), and a few bytes announcing a 4-billion
element array make it allocate for them. This scanner walks the message's
type headers with an explicit stack and refuses it, with a ``ValueError``
naming the bound, when it nests deeper than ``max_depth``, holds more than
``max_items`` values in all, announces more than the bytes left could hold,
or does not end where its last value ends. It allocates nothing per value.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from shared.errors import LinkError


@dataclass(frozen=True)
class Bounds:
    max_depth: int
    max_items: int


class BoundsError(LinkError, ValueError):
    pass


# type byte -> (kind, size of the length/payload field); kinds:
#   "fix": fixed payload of n bytes; "raw": a length field of n bytes then that many bytes;
#   "ext": a length field of n bytes, a type byte, then the data; "arr"/"map": a count of n bytes
_FIXED = {
    0xC0: ("fix", 0), 0xC2: ("fix", 0), 0xC3: ("fix", 0),  # nil, false, true
    0xC4: ("raw", 1), 0xC5: ("raw", 2), 0xC6: ("raw", 4),  # bin 8/16/32
    0xC7: ("ext", 1), 0xC8: ("ext", 2), 0xC9: ("ext", 4),  # ext 8/16/32
    0xCA: ("fix", 4), 0xCB: ("fix", 8),  # float 32/64
    0xCC: ("fix", 1), 0xCD: ("fix", 2), 0xCE: ("fix", 4), 0xCF: ("fix", 8),  # uint
    0xD0: ("fix", 1), 0xD1: ("fix", 2), 0xD2: ("fix", 4), 0xD3: ("fix", 8),  # int
    0xD4: ("fix", 2), 0xD5: ("fix", 3), 0xD6: ("fix", 5), 0xD7: ("fix", 9), 0xD8: ("fix", 17),
    0xD9: ("raw", 1), 0xDA: ("raw", 2), 0xDB: ("raw", 4),  # str 8/16/32
    0xDC: ("arr", 2), 0xDD: ("arr", 4),
    0xDE: ("map", 2), 0xDF: ("map", 4),
}  # fmt: skip
_UINT = {1: struct.Struct(">B"), 2: struct.Struct(">H"), 4: struct.Struct(">I")}


def check(data: bytes, bounds: Bounds) -> None:
    """Raise BoundsError unless ``data`` is one msgpack value within ``bounds``."""
    n = len(data)
    pos = 0
    items = 0
    # values still to read at each open level (a map of k pairs needs 2k values)
    stack: list[int] = [1]
    while stack:
        if stack[-1] == 0:
            stack.pop()
            continue
        stack[-1] -= 1
        if pos >= n:
            raise BoundsError("message ends inside a value")
        items += 1
        if items > bounds.max_items:
            raise BoundsError(f"more than {bounds.max_items} values")
        b = data[pos]
        pos += 1
        count = -1
        if b <= 0x7F or b >= 0xE0:  # positive / negative fixint
            continue
        if 0x80 <= b <= 0x8F:
            count = 2 * (b & 0x0F)
        elif 0x90 <= b <= 0x9F:
            count = b & 0x0F
        elif 0xA0 <= b <= 0xBF:
            pos += b & 0x1F
        else:
            kind, size = _FIXED.get(b, ("bad", 0))
            if kind == "bad":
                raise BoundsError(f"byte 0x{b:02x} at {pos - 1} starts no msgpack value")
            if kind == "fix":
                pos += size
            else:
                if pos + size > n:
                    raise BoundsError("message ends inside a length field")
                length = _UINT[size].unpack_from(data, pos)[0]
                pos += size
                if kind == "raw":
                    pos += length
                elif kind == "ext":
                    pos += 1 + length
                else:
                    count = length * (2 if kind == "map" else 1)
        if pos > n:
            raise BoundsError("message ends inside a value")
        if count > 0:
            if count > n - pos:  # every value takes at least one byte
                raise BoundsError(f"a container announces {count} values in {n - pos} bytes")
            if len(stack) > bounds.max_depth:
                raise BoundsError(f"nested deeper than {bounds.max_depth} levels")
            stack.append(count)
    if pos != n:
        raise BoundsError(f"{n - pos} bytes after the message")
