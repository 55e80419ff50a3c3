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
