"""The one session reader: its index built once and cached beside the log (a hostile cache
is rebuilt, never trusted), random access, field-selective decoding, and ``station
process`` decoding each session's log once.

Sessions are made here by ``robotd simulate``; caches are damaged here.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from shared import index_cache, recordlog
from shared.log_index import Entry, LogDamage, build_index
from shared.records import FIELDS, FieldError
from shared.session import (
    RECORDS,
    STATS,
    SessionReader,
    open_session,
    report_damage_with,
    standard_counts,
)
from station.cli import main as station_main
from tests.conftest import robotd


def _simulate(out: Path, seconds: int, seed: int, *extra: str) -> Path:
    r = robotd("simulate", "--duration", str(seconds), "--out", str(out), "-q", "--seed", str(seed),
               *extra)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("sessions")
    return {
        "cam": _simulate(root / "20240501T100000Z-0001-cam", 3, 2),
        "nocam": _simulate(root / "20240501T100000Z-0002-nocam", 8, 3, "--no-camera"),
        "other": _simulate(root / "20240501T100000Z-0003-other", 3, 4, "--no-camera"),
    }


def _copy(src: Path, root: Path, name: str | None = None) -> Path:
    dst = root / (name or src.name)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(index_cache.CACHE_NAME))
    return dst


def _fresh(folder: Path) -> tuple[list[Entry], LogDamage]:
    """The index as a full scan of the log finds it (no cache involved)."""
    return build_index(folder / RECORDS, SessionReader(folder).manifest.counts.records)


def _builds(folder: Path) -> int:
    return STATS.index_builds[str((folder / RECORDS).resolve())]


def test_the_index_is_built_once_and_then_read_from_beside_the_log(
    made: dict[str, Path], tmp_path: Path
) -> None:
    folder = _copy(made["cam"], tmp_path)
    cache = index_cache.cache_path(folder / RECORDS)
    before = _builds(folder)
    first = SessionReader(folder)
    assert len(first) > 0 and cache.is_file()
    assert _builds(folder) == before + 1
    second = SessionReader(folder)
    assert second.index() == first.index() == _fresh(folder)[0]
    assert second.damage == first.damage and not second.damage.any
    assert _builds(folder) == before + 1  # the second reader loaded it
    assert cache.name.startswith(".")  # a dotfile: never in the robot's archive


def _hostile(folder: Path, other: Path) -> dict[str, bytes]:
    good = index_cache.cache_path(folder / RECORDS).read_bytes()
    other_cache = index_cache.cache_path(other / RECORDS).read_bytes()
    out = {
        "empty": b"",
        "truncated": good[: len(good) // 2],
        "magic only": good[:8],
        "garbage": bytes(range(256)) * 8,
        "from another log": other_cache,
        "longer": good + b"\x00" * 16,
    }
    for k, at in enumerate((3, 12, 30, len(good) // 2, len(good) - 1)):
        flipped = bytearray(good)
        flipped[at] ^= 0x10
        out[f"bit flip {k} at {at}"] = bytes(flipped)
    return out


def test_a_hostile_cache_is_ignored_and_rebuilt(made: dict[str, Path], tmp_path: Path) -> None:
    folder = _copy(made["nocam"], tmp_path)
    other = _copy(made["other"], tmp_path)
    SessionReader(folder).index()
    SessionReader(other).index()
    expected = _fresh(folder)
    cache = index_cache.cache_path(folder / RECORDS)
    for name, data in _hostile(folder, other).items():
        cache.write_bytes(data)
        assert index_cache.load(folder / RECORDS, 0) is None, name
        before = _builds(folder)
        reader = SessionReader(folder)
        assert (reader.index(), reader.damage) == expected, name
        assert _builds(folder) == before + 1, name
        assert index_cache.load(folder / RECORDS, reader.manifest.counts.records) == expected


def test_a_cache_older_than_its_log_is_rebuilt(made: dict[str, Path], tmp_path: Path) -> None:
    folder = _copy(made["nocam"], tmp_path)
    n = len(SessionReader(folder))
    log = folder / RECORDS
    last = SessionReader(folder).frame(n - 1)
    with open(log, "ab") as f:  # the same record again: a duplicate the cache does not know
        f.write(recordlog.encode_frame(last))
    reader = SessionReader(folder)
    assert reader.damage.duplicates == 1 and len(reader) == n
    assert (reader.index(), reader.damage) == _fresh(folder)


def test_a_cache_with_good_sums_but_wrong_places_is_not_trusted(
    made: dict[str, Path], tmp_path: Path
) -> None:
    folder = _copy(made["nocam"], tmp_path)
    reader = SessionReader(folder)
    entries, damage = reader.index(), reader.damage
    # a cache that checks out (sum, fingerprint) but points records 3 and 4 at each other
    lie = [*entries]
    lie[3] = Entry(entries[3].seq, entries[3].t_ns, entries[3].camera, entries[4].ref)
    lie[4] = Entry(entries[4].seq, entries[4].t_ns, entries[4].camera, entries[3].ref)
    assert index_cache.save(folder / RECORDS, lie, damage)
    fooled = SessionReader(folder)
    assert fooled.index() == lie  # loaded: everything it can check holds
    seqs = [r.seq for r in fooled.iter_records(fields=("t_ns",))]
    assert seqs == [e.seq for e in entries if e.seq not in (entries[3].seq, entries[4].seq)]
    with pytest.raises(recordlog.LogFormatError, match="is not record"):
        fooled.record(3)


def test_damage_is_reported_the_same_from_the_cache(made: dict[str, Path], tmp_path: Path) -> None:
    folder = _copy(made["nocam"], tmp_path)
    log = folder / RECORDS
    scan = recordlog.scan(log)
    data = bytearray(log.read_bytes())
    data[scan.index[5].body_offset + 3] ^= 0xFF  # one record's body damaged
    dup = bytes(data[scan.index[9].offset : scan.index[9].end])
    not_a_record = recordlog.encode_frame(b"\x81\xa3not\xa6record")
    log.write_bytes(bytes(data) + dup + not_a_record)
    lines: list[str] = []
    report_damage_with(lambda f, d: lines.append(f"{f}: {d.summary()}"))
    try:
        built = SessionReader(folder)
        assert built.damage.any and built.damage.missing == 1
        assert built.damage.duplicates == 1 and built.damage.undecodable == 1
        cached = SessionReader(folder)
        assert index_cache.load(log, cached.manifest.counts.records) is not None
        assert cached.damage == built.damage == _fresh(folder)[1]
        assert cached.damage.to_json() == built.damage.to_json()
        assert len(lines) == 1  # one warning line per folder, built or loaded
        shared = open_session(folder)
        shared.index()
        report_damage_with(lambda f, d: lines.append(f"{f}: {d.summary()}"))  # a 2nd command
        open_session(folder).index()
        open_session(folder).index()
        assert open_session(folder) is shared and len(lines) == 2  # its own one line
    finally:
        report_damage_with(None)


def test_random_access_and_field_selective_records_equal_the_whole_ones(
    made: dict[str, Path],
) -> None:
    reader = SessionReader(made["cam"])
    whole = list(reader)
    assert len(whole) == len(reader) > 0
    bodies = list(reader.bodies())
    for i in (0, 1, len(whole) // 2, len(whole) - 1):
        assert reader.record(i) == whole[i]
        assert reader.frame(i) == bodies[i]
        assert reader.record(i, fields=("camera",)).camera == whole[i].camera
    for fields in (("lidar",), ("t_ns", "encoders", "raw_imu", "drive"), ("camera", "health")):
        part = list(reader.iter_records(fields=fields))
        assert len(part) == len(whole)
        for p, w in zip(part, whole, strict=True):
            assert p.seq == w.seq
            for f in fields:
                assert getattr(p, f) == getattr(w, f)
            for f in set(FIELDS) - set(fields) - {"seq"}:
                assert not hasattr(p, f)  # not decoded at all: not in the struct
    with pytest.raises(FieldError, match="no field lidars"):
        reader.iter_records(fields=("lidars",)).__next__()


def test_only_the_fields_asked_for_are_decoded(made: dict[str, Path]) -> None:
    reader = SessionReader(made["cam"])
    n = len(reader)
    key = str(reader.log_path.resolve())
    before = STATS.decoded.copy()
    list(reader.iter_records(fields=("lidar",)))
    got = {f: STATS.decoded[key, f] - before[key, f] for f in FIELDS}
    assert got == {f: n if f in ("seq", "lidar") else 0 for f in FIELDS}


def test_standard_counts_is_the_one_channel_remapping() -> None:
    channels = ("optical_right", "rotary_left", "optical_left")  # a session's own order
    counts = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    out = standard_counts(counts, channels)  # rotary_left, rotary_right, optical_left, ..._right
    assert np.array_equal(out[:, [0, 2, 3]], [[2.0, 3.0, 1.0], [5.0, 6.0, 4.0]])
    assert np.isnan(out[:, 1]).all()


def test_station_process_decodes_each_session_once(
    made: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = _copy(made["nocam"], tmp_path)
    key = str((folder / RECORDS).resolve())
    n = len(_fresh(folder)[0])
    STATS.reset()
    methods = "rotary,imu,ekf,icp"  # encoders, IMU, drive set-points and LiDAR scans
    out = tmp_path / "serial"
    code = station_main(["process", str(folder), "-o", str(out), "--workers", "1",
                         "--methods", methods])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    assert STATS.index_builds[key] == 1 and STATS.decoded[key, "*"] == n
    for f in FIELDS:
        if f != "seq":  # every field's partial struct has seq
            assert STATS.decoded[key, f] <= n, f  # no field of a record decoded twice
    assert STATS.decoded[key, "lidar"] == n and STATS.decoded[key, "camera"] == 0
    # a pool: the index this process built is what the workers use (none rewrites it)
    cache = index_cache.cache_path(folder / RECORDS)
    inode = cache.stat().st_ino
    STATS.reset()
    code = station_main(["process", str(folder), "-o", str(tmp_path / "pool"), "--workers", "2",
                         "--methods", methods])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    assert STATS.index_builds[key] == 0 and cache.stat().st_ino == inode
    serial = json.loads((out / "results.json").read_text())
    assert set(serial["sessions"][0]["methods"]) == set(methods.split(","))
    assert json.loads((tmp_path / "pool" / "results.json").read_text()) == serial


def test_open_session_shares_one_reader_until_the_log_changes(
    made: dict[str, Path], tmp_path: Path
) -> None:
    folder = _copy(made["nocam"], tmp_path)
    a = open_session(folder)
    assert open_session(folder) is a
    with open(folder / RECORDS, "ab") as f:
        f.write(recordlog.encode_frame(a.frame(0)))
    b = open_session(folder)
    assert b is not a and b.damage.duplicates == 1
