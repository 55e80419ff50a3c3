"""A corpus of damaged session logs made here: every record the damage did not touch is
read, reported and kept by a real robotd's recovery; nothing raises a traceback.

One real session (``robotd simulate``, 60 records) is damaged 60 ways (bit flips,
overwrites, truncation, zero and garbage tails, duplicated and reordered frames,
a frame that is no record, a bad magic, and the old ODOMLOG1 format's own
damage); for each, the test knows from the byte ranges it touched which
records must survive, and checks the reader, ``station inspect`` and a real
robotd start's recovery against exactly that set.
"""

from __future__ import annotations

import json
import random
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from shared import recordlog
from shared.session import RECORDS, SessionReader, read_manifest, write_manifest
from station.cli import main as station_main
from station.commands.inspect import EXIT_DAMAGED, EXIT_RECORDS_MISSING
from tests.conftest import robotd, station

DATA = Path(__file__).parent / "data"


@dataclass(frozen=True)
class Variant:
    name: str
    log: bytes
    survivors: frozenset[int]  # seqs of the records the damage did not touch
    duplicates: int = 0
    reordered: bool = False
    undecodable: int = 0


@dataclass(frozen=True)
class Clean:
    folder: Path
    log: bytes
    frames: tuple[recordlog.FrameRef, ...]
    seqs: tuple[int, ...]  # seq of each frame, in file order


def _clean(folder: Path) -> Clean:
    log = (folder / RECORDS).read_bytes()
    scan = recordlog.scan(folder / RECORDS)
    assert not scan.damaged and scan.torn_bytes == 0
    seqs = tuple(r.seq for r in SessionReader(folder))
    assert list(seqs) == list(range(len(seqs)))
    return Clean(folder, log, scan.index, seqs)


def _untouched(c: Clean, ranges: list[tuple[int, int]]) -> frozenset[int]:
    """Seqs of the frames that no byte range [a, b) overlaps."""
    return frozenset(
        s
        for ref, s in zip(c.frames, c.seqs, strict=True)
        if not any(a < ref.end and ref.offset < b for a, b in ranges)
    )


def _frame(c: Clean, i: int) -> bytes:
    ref = c.frames[i]
    return c.log[ref.offset : ref.end]


def _corpus(c: Clean, rng: random.Random, prefix: str) -> list[Variant]:
    out: list[Variant] = []
    data, n = c.log, len(c.log)
    everyone = frozenset(c.seqs)
    first, last = c.frames[0].offset, c.frames[-1].end

    def add(name: str, log: bytes, ranges: list[tuple[int, int]], **kw: object) -> None:
        out.append(Variant(f"{prefix}{name}", log, _untouched(c, ranges), **kw))  # type: ignore[arg-type]

    for k in range(14):  # 1 to 3 flipped bits anywhere past the magic
        log = bytearray(data)
        spots = [rng.randrange(8, n) for _ in range(1 + k % 3)]
        for p in spots:
            log[p] ^= 1 << rng.randrange(8)
        add(f"flip{k}", bytes(log), [(p, p + 1) for p in spots])
    for k, fill in enumerate([b"\xff", b"\x00", b"rand", b"\xff", b"\x00", b"rand"] * 2):
        p, length = rng.randrange(first, last - 64), rng.choice((1, 16, 64, 3000))
        chunk = bytearray(rng.randbytes(length) if fill == b"rand" else fill * length)
        if chunk == data[p : p + length]:
            chunk[0] ^= 0x5A  # an overwrite that changes nothing is no damage
        log = data[:p] + bytes(chunk) + data[p + length :]
        add(f"overwrite{k}", log[:n], [(p, p + length)])
    for k in range(7):  # a power cut: the file ends anywhere
        cut = rng.randrange(first + 1, last - 1)
        add(f"truncate{k}", data[:cut], [(cut, n)])
    for k, size in enumerate((8, 16, 100, 4096)):  # zeros a power cut left behind
        add(f"zero-tail{k}", data + bytes(size), [])
    for k, size in enumerate((3, 17, 5000)):
        add(f"garbage-tail{k}", data + rng.randbytes(size), [])
    for k in range(4):  # a frame written twice: beside itself, or far away
        i = rng.randrange(len(c.frames))
        at = c.frames[i].end if k % 2 == 0 else n
        log = data[:at] + _frame(c, i) + data[at:]
        out.append(Variant(f"{prefix}duplicate{k}", log, everyone, duplicates=1))
    for k in range(4):  # two frames swapped
        i = rng.randrange(len(c.frames) - 1)
        a, b = c.frames[i], c.frames[i + 1]
        log = data[: a.offset] + _frame(c, i + 1) + _frame(c, i) + data[b.end :]
        out.append(Variant(f"{prefix}reorder{k}", log, everyone, reordered=True))
    for k in range(2):  # a frame whose bytes check out but that is no record
        at = c.frames[rng.randrange(len(c.frames))].end
        frame = (
            recordlog.encode_frame(b"\x81\xa3not\xa6record")
            if data.startswith(recordlog.MAGIC)
            else recordlog.encode_frame_v1(b"\x81\xa3not\xa6record")
        )
        out.append(
            Variant(
                f"{prefix}not-a-record{k}", data[:at] + frame + data[at:], everyone, undecodable=1
            )
        )
    for k, magic in enumerate((b"XXXXXXXX", bytes(8), b"ODOMLOG9")):
        add(f"bad-magic{k}", magic + data[8:], [])
    return out


def _session_with(c: Clean, root: Path, v: Variant, *, state: str | None = None) -> Path:
    folder = root / v.name
    shutil.copytree(c.folder, folder)
    (folder / RECORDS).write_bytes(v.log)
    if state is not None:
        m = read_manifest(folder)
        m.state = state
        write_manifest(folder, m)
    return folder


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> tuple[Clean, Clean]:
    root = tmp_path_factory.mktemp("clean")
    out = root / "20240501T100000Z-0001-clean"
    r = robotd("simulate", "--duration", "6", "--no-camera", "--out", str(out), "-q", "--seed", "4")
    assert r.returncode == 0, r.stderr
    v1 = root / "20240501T100000Z-0002-v1"
    shutil.copytree(DATA / "v1_session", v1)
    return _clean(out), _clean(v1)


@pytest.fixture(scope="module")
def corpus(clean: tuple[Clean, Clean]) -> list[tuple[Clean, Variant]]:
    rng = random.Random(12)
    v2, v1 = clean
    variants = [(v2, v) for v in _corpus(v2, rng, "")]
    variants += [(v1, v) for v in _corpus(v1, rng, "v1-")[::5]]  # the old format, thinner
    assert len(variants) >= 50
    return variants


def test_the_old_format_fixture_reads_as_its_writer_wrote_it() -> None:
    expected = json.loads((DATA / "v1_session.expected.json").read_text())["records"]
    reader = SessionReader(DATA / "v1_session")
    assert [[r.seq, r.t_ns, len(r.lidar)] for r in reader] == expected
    assert not reader.damage.any
    assert (DATA / "v1_session" / RECORDS).read_bytes().startswith(recordlog.MAGIC_V1)


def test_every_record_the_damage_did_not_touch_is_read(
    corpus: list[tuple[Clean, Variant]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for c, v in corpus:
        folder = _session_with(c, tmp_path, v)
        reader = SessionReader(folder)
        seqs = [r.seq for r in reader]
        assert seqs == sorted(seqs), v.name  # put back in order, one each
        assert set(seqs) == v.survivors, v.name
        d = reader.damage
        assert d.any, v.name
        assert d.missing == len(c.seqs) - len(v.survivors), v.name
        assert d.duplicates == v.duplicates and d.undecodable == v.undecodable, v.name
        assert (d.reordered > 0) == v.reordered, v.name
        # station inspect, as the command line runs it: damage reported, a distinct exit
        code = station_main(["inspect", str(folder), "--json"])
        out, err = capsys.readouterr()
        info = json.loads(out)
        assert info["records"] == len(v.survivors), v.name
        assert info["damage"]["missing"] == d.missing, v.name
        assert code == (EXIT_RECORDS_MISSING if d.missing else EXIT_DAMAGED), v.name
        assert err.count("damaged log") == 1 and "Traceback" not in err, (v.name, err)


def test_inspect_as_a_process_says_what_is_missing(
    clean: tuple[Clean, Clean], tmp_path: Path
) -> None:
    c = clean[0]
    p = c.frames[20].offset + 40
    log = c.log[:p] + b"\xff" * 64 + c.log[p + 64 :]  # the 64 overwritten bytes
    folder = _session_with(c, tmp_path, Variant("overwritten", log, frozenset()))
    r = station("inspect", str(folder))
    assert r.returncode == EXIT_RECORDS_MISSING, r.stderr
    assert f"{len(c.seqs) - 1} readable (manifest {len(c.seqs)})" in r.stdout
    assert "missing" in r.stdout and "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1 and "1 missing" in r.stderr  # the one warning line


def test_a_real_robotd_start_recovers_every_damaged_session_keeping_every_survivor(
    corpus: list[tuple[Clean, Variant]], tmp_path: Path, nocam_config: Path
) -> None:
    state = tmp_path / "state"
    sessions = state / "sessions"
    sessions.mkdir(parents=True)
    made = [(c, v, _session_with(c, sessions, v, state="recording")) for c, v in corpus]
    r = robotd("run", "--config", str(nocam_config), "--state-dir", str(state), "--duration", "0.2")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    for _c, v, folder in made:
        m = read_manifest(folder)
        assert m.state == "recovered" and m.recovery is not None, v.name
        assert m.counts.records == m.recovery.records_kept == len(v.survivors), v.name
        assert {rec.seq for rec in SessionReader(folder)} == v.survivors, v.name
        log = (folder / RECORDS).read_bytes()
        # only a tail was cut: what is left is the damaged log's own beginning ...
        assert v.log.startswith(log), v.name
        cut = folder / (RECORDS + recordlog.CUT_SUFFIX)
        if m.recovery.bytes_cut:  # ... and what was cut is kept beside it
            assert m.recovery.cut_copy == cut.name, v.name
            assert log + cut.read_bytes() == v.log, v.name
        else:
            assert not cut.exists() and log == v.log, v.name
        truth = SessionReader(folder).sim_truth()
        assert truth is not None and set(truth.seq.tolist()) == v.survivors, v.name


def test_scanning_never_mistakes_zeros_or_an_empty_body_for_a_frame(tmp_path: Path) -> None:
    for magic, encode in (
        (recordlog.MAGIC, recordlog.encode_frame),
        (recordlog.MAGIC_V1, recordlog.encode_frame_v1),
    ):
        p = tmp_path / "z.log"
        p.write_bytes(magic + encode(b"\x80") + bytes(64))
        scan = recordlog.scan(p)
        assert scan.frames == 1 and scan.torn_bytes == 64, magic
