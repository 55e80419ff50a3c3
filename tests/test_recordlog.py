"""The framed log: round trip, torn tails cut at every possible byte, nothing earlier lost."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from shared import recordlog


def _write(path: Path, bodies: list[bytes]) -> None:
    w = recordlog.LogWriter(path)
    for b in bodies:
        w.append(b)
    w.close()


def test_round_trip(tmp_path: Path) -> None:
    bodies = [os.urandom(n) for n in (0, 1, 100, 70_000)]
    p = tmp_path / "r.log"
    _write(p, bodies)
    assert [b for _o, b in recordlog.iter_frames(p)] == bodies
    scan = recordlog.scan(p)
    assert scan.frames == 4 and scan.torn_bytes == 0


def test_every_torn_tail_is_cut_and_earlier_frames_kept(tmp_path: Path) -> None:
    bodies = [b"alpha" * 10, b"beta" * 20, b"gamma" * 30]
    whole = tmp_path / "whole.log"
    _write(whole, bodies)
    data = whole.read_bytes()
    last_start = len(data) - (recordlog.HEADER.size + len(bodies[-1]))
    for cut in range(last_start + 1, len(data)):
        p = tmp_path / f"t{cut}.log"
        p.write_bytes(data[:cut])
        result = recordlog.repair(p)
        assert result.torn_bytes == cut - last_start
        assert [b for _o, b in recordlog.iter_frames(p)] == bodies[:2]
        assert p.stat().st_size == last_start


def test_a_corrupt_last_frame_is_the_tail_and_its_bytes_are_kept_aside(tmp_path: Path) -> None:
    p = tmp_path / "c.log"
    _write(p, [b"one", b"two", b"three"])
    data = bytearray(p.read_bytes())
    data[-1] ^= 0xFF  # flip a bit in the last body
    p.write_bytes(bytes(data))
    assert [b for _o, b in recordlog.iter_frames(p)] == [b"one", b"two"]
    assert recordlog.repair(p).torn_bytes == recordlog.HEADER.size + 5
    assert (tmp_path / "c.log.cut").read_bytes() == bytes(data[-(recordlog.HEADER.size + 5) :])


def test_huge_length_is_corruption_not_an_allocation(tmp_path: Path) -> None:
    p = tmp_path / "h.log"
    _write(p, [b"ok"])
    with open(p, "ab") as f:
        f.write(recordlog.HEADER.pack(recordlog.SYNC, 0xFFFFFFF0, 0, 0))
    assert recordlog.scan(p).frames == 1


def test_not_a_log(tmp_path: Path) -> None:
    p = tmp_path / "x.log"
    p.write_bytes(b"hello world, not a log")
    with pytest.raises(recordlog.LogFormatError, match="not an odomlab record log"):
        list(recordlog.iter_frames(p))


def test_appending_after_reopen_continues(tmp_path: Path) -> None:
    p = tmp_path / "a.log"
    _write(p, [b"first"])
    _write(p, [b"second"])
    assert [b for _o, b in recordlog.iter_frames(p)] == [b"first", b"second"]


def test_an_old_format_log_is_continued_in_its_own_format(tmp_path: Path) -> None:
    p = tmp_path / "v1.log"
    p.write_bytes(recordlog.MAGIC_V1 + recordlog.encode_frame_v1(b"\x80old"))
    _write(p, [b"\x80new"])
    scan = recordlog.scan(p)
    assert scan.version == 1 and not scan.damaged
    assert [b for _o, b in recordlog.iter_frames(p)] == [b"\x80old", b"\x80new"]


def test_a_log_cut_inside_its_magic_is_restarted_and_the_bytes_kept(tmp_path: Path) -> None:
    p = tmp_path / "m.log"
    p.write_bytes(recordlog.MAGIC[:5])
    assert recordlog.repair(p).torn_bytes == 5
    assert p.read_bytes() == recordlog.MAGIC
    assert (tmp_path / "m.log.cut").read_bytes() == recordlog.MAGIC[:5]
    assert recordlog.scan(p).frames == 0


def test_a_damaged_frame_in_the_middle_costs_only_that_frame(tmp_path: Path) -> None:
    p = tmp_path / "d.log"
    bodies = [bytes([i]) * 1000 for i in range(5)]
    _write(p, bodies)
    data = bytearray(p.read_bytes())
    second = recordlog.scan(p).index[1]
    data[second.offset + 2] ^= 0x10  # the sync word itself
    p.write_bytes(bytes(data))
    scan = recordlog.scan(p)
    assert [b for _o, b in recordlog.iter_frames(p)] == bodies[:1] + bodies[2:]
    assert scan.damaged == ((second.offset, second.end),) and scan.torn_bytes == 0
    assert recordlog.repair(p).torn_bytes == 0 and p.read_bytes() == bytes(data)  # left alone
