"""Reading a session: the old path beside the session reader's (prints, asserts nothing).

For each session (simulated here, or given with --session): the time to

- build the index (a validating decode of every record; what every reader did
  on opening a session) and to load it from its cache beside the log;
- decode every record whole, and only some fields (``iter_records(fields=...)``:
  the odometry streams, the LiDAR scans alone, the learned models' fields),
  reading the log (each frame read and its CRC checked again) and, to see the
  decoding alone, from bodies already in memory;
- what ``station process`` read per session before (``load_session`` and
  ``session_scans`` each built the index and decoded every record whole) and
  what it reads now (the cached index, the streams' fields, the scans' field).

Each figure is the process's CPU time (the reading is single-threaded, and on a
shared machine the wall time is mostly waiting for a core), the best of
--repeat runs, in one process, in the same run.

    python bench/session_read.py [--minutes 10] [--camera-seconds 30] [--session DIR]...
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shared import index_cache  # noqa: E402
from shared.log_index import build_index, read_bodies  # noqa: E402
from shared.records import FIELDS, decode_record, partial_decoder  # noqa: E402
from shared.session import RECORDS, SessionReader  # noqa: E402
from station.odometry.source import STREAM_FIELDS  # noqa: E402


def simulate(out: Path, seconds: float, seed: int, camera: bool) -> Path:
    if not (out / "manifest.json").exists():
        cmd = [sys.executable, "-m", "robot.cli", "simulate", "--duration", f"{seconds:g}",
               "--seed", str(seed), "--out", str(out), "-q"]  # fmt: skip
        subprocess.run([*cmd, *([] if camera else ["--no-camera"])], check=True, cwd=REPO)
    return out


def best(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return min(times)


def old_full(folder: Path) -> None:
    """The old SessionReader: build the index, then decode every record whole."""
    log = folder / RECORDS
    entries, _damage = build_index(log, 0)
    for _e, body in read_bodies(log, entries):
        decode_record(body)


def cold_index(folder: Path) -> None:
    index_cache.cache_path(folder / RECORDS).unlink(missing_ok=True)
    SessionReader(folder).index()


def fields(folder: Path, which: tuple[str, ...] | None) -> Callable[[], None]:
    reader = SessionReader(folder)
    reader.index()

    def run() -> None:
        for _r in reader.iter_records(fields=which):
            pass

    return run


def in_memory(folder: Path, which: tuple[str, ...] | None) -> Callable[[], None]:
    """Decoding alone: the bodies read beforehand (what field selection saves)."""
    decoder = partial_decoder(FIELDS if which is None else which)
    bodies = list(SessionReader(folder).bodies())

    def run() -> None:
        for body in bodies:
            decoder.decode(body)

    return run


def now(folder: Path) -> None:
    """What station process reads of a session now (its index cached)."""
    reader = SessionReader(folder)  # index from the cache
    for _r in reader.iter_records(fields=STREAM_FIELDS):
        pass
    for _r in reader.iter_records(fields=("lidar",)):
        pass


def rows(folder: Path, repeat: int) -> list[tuple[str, float, float]]:
    """(what, seconds, the seconds it is compared with: the same read of whole records)."""
    learned, streams = ("t_ns", "encoders", "imu"), STREAM_FIELDS

    def t(fn: Callable[[], object]) -> float:
        return best(fn, repeat)

    whole, mem, old = (
        t(fields(folder, None)),
        t(in_memory(folder, None)),
        t(lambda: old_full(folder)),
    )
    return [
        ("index: built (a validating decode)", t(lambda: cold_index(folder)), whole),
        ("index: loaded from its cache", t(lambda: SessionReader(folder).index()), whole),
        ("read the log, decode whole records", whole, whole),
        ("read the log, decode: odometry streams", t(fields(folder, streams)), whole),
        ("read the log, decode: lidar", t(fields(folder, ("lidar",))), whole),
        ("read the log, decode: t_ns, encoders, imu", t(fields(folder, learned)), whole),
        ("bodies in memory, decode whole records", mem, mem),
        ("bodies in memory, decode: odometry streams", t(in_memory(folder, streams)), mem),
        ("bodies in memory, decode: lidar", t(in_memory(folder, ("lidar",))), mem),
        ("bodies in memory, decode: t_ns, encoders, imu", t(in_memory(folder, learned)), mem),
        ("old reader: build the index, decode whole", old, whole),
        ("station process, old: the old reader twice", 2 * old, whole),
        ("station process, now: cache, streams, lidar", t(lambda: now(folder)), whole),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="simulated no-camera session")
    ap.add_argument("--camera-seconds", type=float, default=30.0, help="simulated camera session")
    ap.add_argument("--session", type=Path, action="append", default=[], help="read these instead")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    console = Console(width=120)
    with tempfile.TemporaryDirectory(prefix="bench-session-read-") as tmp:
        sessions = list(args.session) or [
            simulate(Path(tmp) / "20240501T100000Z-0001-lidar", args.minutes * 60, 1, False),
            simulate(Path(tmp) / "20240501T100000Z-0002-camera", args.camera_seconds, 2, True),
        ]
        for folder in sessions:
            reader = SessionReader(folder)
            mb = reader.log_path.stat().st_size / 2**20
            m = reader.manifest.counts
            title = f"{folder.name}: {len(reader)} records, {m.frames} frames, {mb:.1f} MB"
            table = Table(title=title)
            table.add_column("read")
            table.add_column("CPU ms", justify="right")
            table.add_column("vs the same read, whole records", justify="right")
            for name, sec, base in rows(folder, args.repeat):
                table.add_row(name, f"{sec * 1e3:.1f}", f"{sec / base:.2f}x")
            console.print(table)


if __name__ == "__main__":
    main()
