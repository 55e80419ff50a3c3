"""Which records a session's log holds: the good frames, by seq, and what was damaged.

``shared.recordlog`` finds the frames whose bytes check out; this module decodes
them and decides what a reader gets: one record per ``seq`` (a duplicated frame
is dropped and counted), in ``seq`` order (frames found out of order are
counted and put back in order), and nothing that does not decode as a record
(counted as undecodable, with its byte range). ``LogDamage`` says what is
missing against the manifest's count, which every station command that reads
a session reports in one line.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import msgspec

from shared import recordlog
from shared.records import decode_record


@dataclass(frozen=True)
class Entry:
    """One record of the log: its seq, time, whether it has a camera frame, where it is."""

    seq: int
    t_ns: int
    camera: bool
    ref: recordlog.FrameRef


@dataclass(frozen=True)
class LogDamage:
    """What a log lacks or holds twice, against what its manifest says it should hold."""

    records: int  # distinct records readable
    expected: int  # max(the manifest's count, the highest seq + 1)
    damaged: tuple[tuple[int, int], ...]  # byte ranges that are no readable record
    duplicates: int  # frames dropped because their seq was already read
    reordered: int  # frames found after a record with a higher seq
    undecodable: int  # frames whose bytes check out but which are not records
    bad_magic: bool

    @property
    def missing(self) -> int:
        return max(0, self.expected - self.records)

    @property
    def damaged_bytes(self) -> int:
        return sum(b - a for a, b in self.damaged)

    @property
    def any(self) -> bool:
        return bool(self.missing or self.damaged or self.duplicates or self.reordered)

    def ranges_text(self, limit: int = 3) -> str:
        shown = ", ".join(f"{a}-{b}" for a, b in self.damaged[:limit])
        more = f" and {len(self.damaged) - limit} more" if len(self.damaged) > limit else ""
        return shown + more

    def summary(self) -> str:
        """One line: what is readable, what is missing, where the damage is."""
        parts = [f"{self.records} of {self.expected} records readable"]
        if self.missing:
            parts[0] += f" ({self.missing} missing)"
        if self.damaged:
            parts.append(
                f"{len(self.damaged)} damaged ranges ({self.damaged_bytes} bytes at "
                f"{self.ranges_text()})"
            )
        if self.undecodable:
            parts.append(f"{self.undecodable} frames that are not records")
        if self.duplicates:
            parts.append(f"{self.duplicates} duplicated frames dropped")
        if self.reordered:
            parts.append(f"{self.reordered} frames out of order (put back in order)")
        if self.bad_magic:
            parts.append("bad magic")
        return "; ".join(parts)

    def to_json(self) -> dict[str, object]:
        return {
            "records_readable": self.records,
            "records_expected": self.expected,
            "missing": self.missing,
            "damaged_ranges": [list(r) for r in self.damaged],
            "damaged_bytes": self.damaged_bytes,
            "duplicates_dropped": self.duplicates,
            "reordered": self.reordered,
            "undecodable_frames": self.undecodable,
            "bad_magic": self.bad_magic,
        }


def build_index(log: Path, manifest_records: int) -> tuple[list[Entry], LogDamage]:
    """The log's records by seq (one each), and its damage report: one pass over the file."""
    seen: set[int] = set()
    entries: list[Entry] = []
    undecodable: list[tuple[int, int]] = []
    count = {"duplicates": 0, "reordered": 0, "top": -1}

    def take(ref: recordlog.FrameRef, body: memoryview) -> None:
        try:
            r = decode_record(body)
        except (msgspec.DecodeError, msgspec.ValidationError):
            undecodable.append((ref.offset, ref.end))
            return
        if r.seq in seen:
            count["duplicates"] += 1
            return
        seen.add(r.seq)
        count["reordered"] += int(r.seq < count["top"])
        count["top"] = max(count["top"], r.seq)
        entries.append(Entry(r.seq, r.t_ns, r.camera is not None, ref))

    scan = recordlog.scan(log, take)
    entries.sort(key=lambda e: e.seq)
    damage = LogDamage(
        records=len(entries),
        expected=max(manifest_records, count["top"] + 1),
        damaged=tuple(sorted([*scan.damaged, *undecodable])),
        duplicates=count["duplicates"],
        reordered=count["reordered"],
        undecodable=len(undecodable),
        bad_magic=scan.bad_magic,
    )
    return entries, damage


def read_bodies(log: Path, entries: list[Entry]) -> Iterator[tuple[Entry, bytes]]:
    """Each entry's body, read at its place and checked again (the file may have changed)."""
    with open(log, "rb") as f:
        for e in entries:
            try:
                yield e, recordlog.read_body(f.fileno(), e.ref)
            except recordlog.LogFormatError:
                continue  # not the frame that was indexed: not a record we can vouch for
