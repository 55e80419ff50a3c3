"""Virtual session archives with real files: tar compatibility, ranges, digests, unpacking."""

from __future__ import annotations

import hashlib
import io
import os
import random
import shutil
import subprocess
import sys
import tarfile
import time
import tracemalloc
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from shared.archive import (
    DIGEST_CACHE,
    ArchiveError,
    archive_layout,
    archive_sha256,
    verify_and_unpack,
)
from shared.session import Manifest, write_manifest

SID = "2024-05-01T10-00-00_test"
FILES = ("manifest.json", "records.log", "sim_truth.csv")


def make_session(root: Path, *, log_size: int = 70_001, seed: int = 1) -> Path:
    folder = root / SID
    folder.mkdir(parents=True)
    write_manifest(
        folder,
        Manifest(
            id=SID,
            label="archive test",
            state="closed",
            software_version="0.1.0",
            wall_clock_start="2024-05-01T10:00:00.000+00:00",
            start_ns=1,
            stop_ns=2,
            wall_clock_stop="2024-05-01T10:05:00.000+00:00",
            stop_reason="requested",
        ),
    )
    (folder / "records.log").write_bytes(b"ODOMLOG1" + random.Random(seed).randbytes(log_size - 8))
    rows = "".join(f"{i},{i * 100_000_000},{i * 0.01:.3f},0.0,0.0,0.1,0.0\n" for i in range(37))
    (folder / "sim_truth.csv").write_text("# SIMULATION TRUTH\nseq,t_ns,x,y,theta,v,w\n" + rows)
    (folder / ".reserve").write_bytes(b"\0" * 4096)
    return folder


@pytest.fixture
def session(tmp_path: Path) -> Path:
    return make_session(tmp_path / "robot")


def whole(folder: Path) -> bytes:
    layout = archive_layout(folder)
    return layout.read(0, layout.size)


def test_layout_reads_back_with_tarfile_and_matches_its_writer(session: Path) -> None:
    layout = archive_layout(session)
    data = layout.read(0, layout.size)
    assert len(data) == layout.size and layout.size % tarfile.RECORDSIZE == 0
    assert [m.name for m in layout.members] == [f"{SID}/{n}" for n in FILES]
    assert all(n % 512 != 0 for n in (m.size for m in layout.members))  # padding exercised

    with tarfile.open(fileobj=io.BytesIO(data)) as tf:
        infos = tf.getmembers()
        assert [i.name for i in infos] == [SID] + [f"{SID}/{n}" for n in FILES]
        assert infos[0].isdir() and all(i.isfile() for i in infos[1:])
        for info in infos[1:]:
            f = tf.extractfile(info)
            assert f is not None
            assert f.read() == (session / info.name.split("/", 1)[1]).read_bytes()
        assert {i.mode for i in infos[1:]} == {0o644} and {i.uid for i in infos} == {0}

        # Written again by tarfile's own writer from what it read back: the same bytes.
        out = io.BytesIO()
        with tarfile.open(fileobj=out, mode="w", format=tarfile.PAX_FORMAT) as w:
            for info in infos:
                w.addfile(info, tf.extractfile(info) if info.isfile() else None)
    assert out.getvalue() == data


@pytest.mark.skipif(shutil.which("tar") is None, reason="no tar program")
def test_system_tar_extracts_it(session: Path, tmp_path: Path) -> None:
    (tmp_path / "a.tar").write_bytes(whole(session))
    (tmp_path / "x").mkdir()
    r = subprocess.run(["tar", "-xf", str(tmp_path / "a.tar"), "-C", str(tmp_path / "x")])
    assert r.returncode == 0
    assert sorted(p.name for p in (tmp_path / "x" / SID).iterdir()) == sorted(FILES)
    for name in FILES:
        assert (tmp_path / "x" / SID / name).read_bytes() == (session / name).read_bytes()


def test_random_ranges_concatenate_to_the_whole(session: Path) -> None:
    layout = archive_layout(session)
    data = layout.read(0, layout.size)
    rng = random.Random(7)
    for _ in range(200):  # arbitrary ranges, including ones running past the end
        off = rng.randrange(0, layout.size + 100)
        n = rng.choice([0, 1, 7, 511, 512, 513, rng.randrange(0, 40_000)])
        assert layout.read(off, n) == data[off : off + n]
    for _ in range(5):  # a download in chunks of random sizes
        parts, off = [], 0
        while off < layout.size:
            chunk = layout.read(off, rng.randrange(1, 9000))
            parts.append(chunk)
            off += len(chunk)
        assert b"".join(parts) == data
    assert layout.read(layout.size, 10) == b"" and layout.read(layout.size + 5, 10) == b""
    with pytest.raises(ValueError):
        layout.read(-1, 10)


def test_same_session_same_bytes_whatever_the_file_times(session: Path, tmp_path: Path) -> None:
    first = archive_sha256(archive_layout(session), cache=False)
    for name in FILES:
        os.utime(session / name, (1_000_000_000, 1_000_000_000 + hash(name) % 1000))
    layout = archive_layout(session)
    assert archive_sha256(layout, cache=False) == first
    assert hashlib.sha256(layout.read(0, layout.size)).hexdigest() == first
    # A copy of the folder elsewhere (new inodes, new times, new mode): still the same bytes.
    copy = tmp_path / "elsewhere" / SID
    shutil.copytree(session, copy)
    os.chmod(copy / "records.log", 0o600)
    assert archive_sha256(archive_layout(copy)) == first


def test_dotfiles_symlinks_and_subfolders_are_left_out(session: Path, tmp_path: Path) -> None:
    (tmp_path / "secret").write_text("outside the session")
    (session / "link.txt").symlink_to(tmp_path / "secret")
    (session / "sub").mkdir()
    (session / "sub" / "x").write_text("x")
    (session / ".hidden").write_text("x")
    layout = archive_layout(session)
    assert [m.name for m in layout.members] == [f"{SID}/{n}" for n in FILES]
    archive_sha256(layout)  # writes the cache, a dotfile: not a member of the next layout
    assert (session / DIGEST_CACHE).exists()
    assert [m.name for m in archive_layout(session).members] == [f"{SID}/{n}" for n in FILES]


_opened: list[str] | None = None


def _audit(event: str, args: tuple[Any, ...]) -> None:
    if event == "open" and _opened is not None and isinstance(args[0], str | bytes | os.PathLike):
        _opened.append(os.fsdecode(args[0]))


sys.addaudithook(_audit)  # sees every open, however it is made (open, os.open, Path.read_bytes)


@contextmanager
def opens() -> Iterator[list[str]]:
    global _opened
    _opened = []
    try:
        yield _opened
    finally:
        _opened = None


def test_digest_cache_spares_the_second_pull_and_a_change_invalidates_it(session: Path) -> None:
    log = str(session / "records.log")
    with opens() as seen:
        first = archive_sha256(archive_layout(session))
    assert log in seen and (session / DIGEST_CACHE).exists()

    with opens() as seen:
        again = archive_sha256(archive_layout(session))
    assert again == first
    assert log not in seen and str(session / "sim_truth.csv") not in seen

    # The same size, one byte different, and a new mtime: the cache must not answer.
    data = bytearray((session / "records.log").read_bytes())
    data[1000] ^= 0xFF
    (session / "records.log").write_bytes(bytes(data))
    st = os.stat(log)
    os.utime(log, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    with opens() as seen:
        changed = archive_sha256(archive_layout(session))
    assert log in seen
    assert changed != first
    assert changed == archive_sha256(archive_layout(session), cache=False)

    # A corrupt cache file is ignored, not believed.
    (session / DIGEST_CACHE).write_text("{not json")
    assert archive_sha256(archive_layout(session)) == changed


def test_a_file_changing_after_the_layout_is_refused(session: Path) -> None:
    layout = archive_layout(session)
    log = next(m for m in layout.members if m.name.endswith("records.log"))
    with open(session / "records.log", "ab") as f:
        f.write(b"more")
    with pytest.raises(ArchiveError, match="session changed while being served"):
        layout.read(log.data_offset, 10)
    with pytest.raises(ArchiveError, match="session changed while being served"):
        archive_sha256(layout)
    layout.read(0, 512)  # the directory header alone needs no file
    (session / "records.log").unlink()
    with pytest.raises(ArchiveError, match="session changed while being served"):
        layout.read(log.data_offset, 10)


def _write(tmp_path: Path, name: str, data: bytes) -> tuple[Path, str]:
    path = tmp_path / name
    path.write_bytes(data)
    return path, hashlib.sha256(data).hexdigest()


def test_verify_and_unpack_round_trip_and_replace(session: Path, tmp_path: Path) -> None:
    station = tmp_path / "station" / "sessions"
    archive, digest = _write(tmp_path, "a.tar", whole(session))
    out = verify_and_unpack(archive, digest.upper(), station)
    assert out == station / SID
    assert sorted(p.name for p in out.iterdir()) == sorted([*FILES, ".pulled.json"])  # no .reserve
    for name in FILES:
        assert (out / name).read_bytes() == (session / name).read_bytes()

    # A newer verified copy replaces the pulled files; what the station made there stays.
    (out / "notes.txt").write_text("made on the station")
    (out / "groundtruth").mkdir()
    (out / "groundtruth" / "track.csv").write_text("t,x,y\n")
    (out / FILES[0]).write_bytes(b"damaged on the station")
    assert verify_and_unpack(archive, digest, station) == out
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [*FILES, ".pulled.json", "notes.txt", "groundtruth"]
    )
    assert (out / FILES[0]).read_bytes() == (session / FILES[0]).read_bytes()
    assert (out / "groundtruth" / "track.csv").read_text() == "t,x,y\n"
    assert sorted(p.name for p in station.iterdir()) == [SID]


def test_bad_archives_leave_the_good_local_copy_alone(session: Path, tmp_path: Path) -> None:
    station = tmp_path / "station"
    data = whole(session)
    good, digest = _write(tmp_path, "good.tar", data)
    verify_and_unpack(good, digest, station)
    before = {p.name: p.read_bytes() for p in (station / SID).iterdir()}
    inode = (station / SID).stat().st_ino

    flipped = bytearray(data)
    flipped[len(flipped) // 2] ^= 0x01
    bad, _ = _write(tmp_path, "flipped.tar", bytes(flipped))
    with pytest.raises(ArchiveError, match=r"flipped\.tar.*SHA-256 mismatch"):
        verify_and_unpack(bad, digest, station)

    short, _ = _write(tmp_path, "short.tar", data[: len(data) // 2])
    with pytest.raises(ArchiveError, match=r"short\.tar.*SHA-256 mismatch"):
        verify_and_unpack(short, digest, station)

    # Cut cleanly between members, with the digest of what is left: still refused.
    layout = archive_layout(session)
    cut = layout.members[-1].header_offset
    cut_path, cut_digest = _write(tmp_path, "cut.tar", data[:cut])
    with pytest.raises(ArchiveError, match=r"cut\.tar.*truncated"):
        verify_and_unpack(cut_path, cut_digest, station)
    mid_path, mid_digest = _write(tmp_path, "mid.tar", data[: layout.members[1].data_offset + 700])
    with pytest.raises(ArchiveError, match=r"mid\.tar"):
        verify_and_unpack(mid_path, mid_digest, station)

    assert (station / SID).stat().st_ino == inode
    assert {p.name: p.read_bytes() for p in (station / SID).iterdir()} == before
    assert sorted(p.name for p in station.iterdir()) == [SID]  # no staging left behind


def _crafted(members: list[tuple[tarfile.TarInfo, bytes]]) -> bytes:
    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode="w", format=tarfile.PAX_FORMAT) as tf:
        for info, data in members:
            info.size = len(data) if info.isfile() else 0
            tf.addfile(info, io.BytesIO(data) if info.isfile() else None)
    return out.getvalue()


def _info(name: str, kind: bytes = tarfile.REGTYPE, link: str = "") -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type = kind
    info.linkname = link
    return info


@pytest.mark.parametrize(
    "evil",
    [
        _info(f"{SID}/../evil"),
        _info("../evil"),
        _info("/tmp/evil"),
        _info("other/evil"),
        _info(f"{SID}/evil", tarfile.SYMTYPE, "/etc/passwd"),
        _info(f"{SID}/evil", tarfile.LNKTYPE, f"{SID}/manifest.json"),
    ],
    ids=["dotdot-inside", "dotdot", "absolute", "other-top", "symlink", "hardlink"],
)
def test_unsafe_members_are_refused(tmp_path: Path, evil: tarfile.TarInfo) -> None:
    station = tmp_path / "station"
    data = _crafted([(_info(f"{SID}/manifest.json"), b"{}"), (evil, b"evil")])
    archive, digest = _write(tmp_path, "evil.tar", data)
    with pytest.raises(ArchiveError, match=r"evil\.tar.*unsafe member"):
        verify_and_unpack(archive, digest, station)
    assert not (tmp_path / "evil").exists() and not (station / SID).exists()
    assert not station.exists() or list(station.iterdir()) == []


def test_200_mb_session_streams_in_small_memory(tmp_path: Path) -> None:
    folder = make_session(tmp_path, log_size=1000)
    size = 200 * 1000 * 1000 + 123
    marks = {0: b"ODOMLOG1", 77 * 1024 * 1024 + 5: b"middle", size - 4: b"tail"}
    with open(folder / "records.log", "r+b") as f:
        f.truncate(size)  # sparse: fast to make, and the page cache serves zeros
        for pos, mark in marks.items():
            f.seek(pos)
            f.write(mark)
    layout = archive_layout(folder)
    log = next(m for m in layout.members if m.name.endswith("records.log"))
    chunk = 1 << 20
    h = hashlib.sha256()
    total = 0
    tracemalloc.start()
    t0 = time.perf_counter()
    for off in range(0, layout.size, chunk):
        data = layout.read(off, chunk)
        h.update(data)
        total += len(data)
    elapsed = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(
        f"\narchive read: {layout.size / 1e6:.0f} MB in {elapsed:.2f} s = "
        f"{layout.size / 1e6 / elapsed:.0f} MB/s (1 MiB chunks, sha256 included), "
        f"peak traced memory {peak / 1e6:.1f} MB"
    )
    assert total == layout.size > size
    for pos, mark in marks.items():
        assert layout.read(log.data_offset + pos, len(mark)) == mark
    assert peak < 8 * chunk
    assert archive_sha256(layout) == h.hexdigest()
