"""``station pull`` against a real robotd on loopback: real sessions, real files, real kills.

One robotd serves the whole module (starting one costs seconds); every test
pulls into its own folder, and the tests that change the robot's sessions
record their own.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, cast

import msgspec
import pytest

from shared.archive import archive_layout, archive_sha256
from station.cli import main as station_main
from station.client import RobotClient
from station.pull import SIDECAR_FORMAT, Sidecar, partial_paths
from tests.conftest import RobotLink

#: Throttles a pull (4 KiB chunks, one at a time: a few MB/s) so that a kill or a
#: stopped robot lands mid-transfer; used only for that.
SLOW = ("--chunk-kib", "4", "--window", "1")


@pytest.fixture(scope="module")
def link(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RobotLink]:
    robot = RobotLink(tmp_path_factory.mktemp("pull"))
    try:
        yield robot
    finally:
        robot.stop()


def _client(link: RobotLink) -> RobotClient:
    return cast(RobotClient, link.client())


def _record(link: RobotLink, records: int, label: str) -> str:
    """A closed camera session of ``records`` records (about 0.24 MB each at 10 Hz)."""
    with _client(link) as c:
        sid: str = c.call("session_start", label=label)["id"]
        while c.telemetry(timeout_s=5).session.records < records:
            pass  # each telemetry message (10 Hz) is awaited, not slept for
        c.call("session_stop")
    return sid


@pytest.fixture(scope="module")
def session(link: RobotLink) -> str:
    """A ~10 MB session (4 s with the camera), pulled by several tests."""
    return _record(link, 40, "pull")


def _pull(link: RobotLink, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return link.station("pull", *args, timeout=timeout)


def _result(r: subprocess.CompletedProcess[str]) -> dict[str, Any]:
    assert r.returncode == 0, r.stderr
    results = json.loads(r.stdout)
    assert isinstance(results, list) and len(results) == 1
    out: dict[str, Any] = results[0]
    return out


def _files(folder: Path) -> dict[str, bytes]:
    """What the archive carries: the regular, non-dot files of a session folder."""
    return {
        p.name: p.read_bytes()
        for p in sorted(folder.iterdir())
        if p.is_file() and not p.is_symlink() and not p.name.startswith(".")
    }


def _assert_same_session(link: RobotLink, sid: str, local: Path) -> None:
    robot_folder = link.state / "sessions" / sid
    robot_files = _files(robot_folder)
    assert {"manifest.json", "records.log"} <= robot_files.keys()
    assert _files(local) == robot_files  # byte for byte, and no file more or less
    # the digest of the archive the robot serves, recomputed from both folders
    robot_digest = archive_sha256(archive_layout(robot_folder), cache=False)
    assert archive_sha256(archive_layout(local), cache=False) == robot_digest


def _wait_for(cond: Callable[[], bool], what: str, timeout: float = 20.0) -> None:
    """Poll another process's visible effect (a file's size): there is no event to await."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


def _part_size(part: Path) -> int:
    try:
        return part.stat().st_size
    except FileNotFoundError:
        return 0


def _popen_pull(link: RobotLink, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "station.cli", "pull", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=link.env,
    )


def _kill_mid_pull(link: RobotLink, sid: str, dest: Path) -> int:
    """Start a throttled ``station pull``, SIGKILL it once 2 MB are in; the part's size."""
    part, _sidecar = partial_paths(dest, sid)
    proc = _popen_pull(link, sid, "--dest", str(dest), "--force", *SLOW)
    try:
        _wait_for(lambda: _part_size(part) >= 2_000_000, "the part file to grow")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    return part.stat().st_size


def test_pull_gives_a_byte_identical_copy_in_the_data_folder(link: RobotLink, session: str) -> None:
    r = _result(_pull(link, session, "--json"))  # no --dest: the config's data_dir
    local = link.data / session
    assert r["id"] == session and Path(r["path"]) == local
    assert r["resumed_from"] == 0 and r["sent_bytes"] == r["bytes"] > 5_000_000
    _assert_same_session(link, session, local)
    assert r["sha256"] == archive_sha256(archive_layout(link.state / "sessions" / session))
    assert list((link.data / ".partial").iterdir()) == []  # part files removed


def test_kill9_mid_pull_then_resume_requests_only_the_rest(
    link: RobotLink, session: str, tmp_path: Path
) -> None:
    dest = tmp_path / "data"
    have = _kill_mid_pull(link, session, dest)
    part, sidecar = partial_paths(dest, session)
    size = json.loads(sidecar.read_text())["size"]
    assert 0 < have < size
    assert not (dest / session).exists()  # nothing unpacked from a partial download

    r = _result(_pull(link, session, "--dest", str(dest), "--json"))
    assert r["resumed_from"] == have
    assert r["sent_bytes"] == r["bytes"] - have  # what had arrived was not asked for again
    _assert_same_session(link, session, dest / session)
    assert not part.exists() and not sidecar.exists()


def test_corrupt_part_file_is_caught_and_a_good_copy_survives(
    link: RobotLink, session: str, tmp_path: Path
) -> None:
    dest = tmp_path / "data"
    assert _pull(link, session, "--dest", str(dest)).returncode == 0
    good = dest / session
    before = {p.name: (p.stat().st_ino, p.read_bytes()) for p in good.iterdir()}

    have = _kill_mid_pull(link, session, dest)
    part, sidecar = partial_paths(dest, session)
    with open(part, "r+b") as f:  # flip one byte of what had arrived
        f.seek(have // 2)
        byte = f.read(1)[0]
        f.seek(have // 2)
        f.write(bytes([byte ^ 0xFF]))

    r = _pull(link, session, "--dest", str(dest), "--force")
    assert r.returncode != 0
    assert "SHA-256 mismatch" in r.stderr and "Traceback" not in r.stderr
    assert not part.exists() and not sidecar.exists()  # the next pull starts from scratch
    # the good copy is untouched: same files (same inodes, same bytes)
    assert {p.name: (p.stat().st_ino, p.read_bytes()) for p in good.iterdir()} == before

    again = _result(_pull(link, session, "--dest", str(dest), "--force", "--json"))
    assert again["resumed_from"] == 0 and again["sent_bytes"] == again["bytes"]
    _assert_same_session(link, session, good)


def test_a_part_file_of_another_archive_is_not_resumed(
    link: RobotLink, session: str, tmp_path: Path
) -> None:
    """The robot's archive changed since the part was written (another digest): start over."""
    dest = tmp_path / "data"
    part, sidecar = partial_paths(dest, session)
    part.parent.mkdir(parents=True)
    part.write_bytes(b"x" * 1_000_000)
    old = Sidecar(format=SIDECAR_FORMAT, id=session, size=9_999_999, sha256="0" * 64, chunk_bytes=1)
    sidecar.write_bytes(msgspec.json.encode(old))
    r = _result(_pull(link, session, "--dest", str(dest), "--json"))
    assert r["resumed_from"] == 0 and r["sent_bytes"] == r["bytes"]
    _assert_same_session(link, session, dest / session)


def _robot_ids(link: RobotLink) -> set[str]:
    with _client(link) as c:
        return {s["id"] for s in c.call("session_list")}


def test_delete_remote_deletes_only_after_a_verified_copy(link: RobotLink, tmp_path: Path) -> None:
    sid = _record(link, 10, "delete")
    dest = tmp_path / "data"
    # a pull that fails verification (a part file of this very archive, one byte wrong)
    layout = archive_layout(link.state / "sessions" / sid)
    with _client(link) as c:
        info = c.call("pull_open", id=sid)
    part, sidecar = partial_paths(dest, sid)
    part.parent.mkdir(parents=True)
    prefix = bytearray(layout.read(0, layout.size // 2))
    prefix[100] ^= 0x01
    part.write_bytes(bytes(prefix))
    good = Sidecar(
        format=SIDECAR_FORMAT, id=sid, size=info["size"], sha256=info["sha256"], chunk_bytes=1
    )
    sidecar.write_bytes(msgspec.json.encode(good))
    r = _pull(link, sid, "--dest", str(dest), "--delete-remote")
    assert r.returncode != 0 and "SHA-256 mismatch" in r.stderr
    assert sid in _robot_ids(link)  # not deleted: there is no good local copy

    r2 = _result(_pull(link, sid, "--dest", str(dest), "--delete-remote", "--json"))
    assert r2["deleted_remote"] is True
    assert sid not in _robot_ids(link)
    assert not (link.state / "sessions" / sid).exists()
    assert (dest / sid / "records.log").stat().st_size > 0


def test_pulling_the_recording_session_is_refused(
    link: RobotLink, session: str, tmp_path: Path
) -> None:
    dest = tmp_path / "data"
    with _client(link) as c:
        sid = c.call("session_start", label="busy")["id"]
        try:
            r = _pull(link, sid, "--dest", str(dest))
            assert r.returncode != 0
            assert "still recording" in r.stderr and "Traceback" not in r.stderr
            assert not (dest / sid).exists()
            everything = json.loads(_pull(link, "--all", "--dest", str(dest), "--json").stdout)
            pulled = {e["id"] for e in everything}
            assert session in pulled and sid not in pulled  # --all skips the recording one
        finally:
            c.call("session_stop")


def test_a_silent_robot_times_out_and_the_pull_resumes_later(
    link: RobotLink, session: str, tmp_path: Path
) -> None:
    dest = tmp_path / "data"
    part, _sidecar = partial_paths(dest, session)
    proc = _popen_pull(link, session, "--dest", str(dest), "--timeout", "1", *SLOW)
    try:
        _wait_for(lambda: _part_size(part) >= 1_000_000, "the part file to grow")
        os.kill(link.proc.pid, signal.SIGSTOP)  # the robot goes silent mid-transfer
        try:
            _out, err = proc.communicate(timeout=20)
        finally:
            os.kill(link.proc.pid, signal.SIGCONT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 3  # station's exit status for "no reply"
    assert "no reply" in err and "pull again to resume" in err and "Traceback" not in err
    have = part.stat().st_size
    assert have >= 1_000_000
    r = _result(_pull(link, session, "--dest", str(dest), "--json"))
    assert r["resumed_from"] == have and r["sent_bytes"] == r["bytes"] - have
    _assert_same_session(link, session, dest / session)


def test_a_second_pull_into_the_same_folder_is_refused_while_one_runs(
    link: RobotLink, session: str, tmp_path: Path
) -> None:
    """Two pulls of one session into one folder would interleave their bytes."""
    dest = tmp_path / "data"
    part, _sidecar = partial_paths(dest, session)
    first = _popen_pull(link, session, "--dest", str(dest), *SLOW)
    try:
        _wait_for(lambda: _part_size(part) > 0, "the first pull to start writing")
        # frozen mid-download (it still holds its lock): on a fast machine it would
        # otherwise finish before the second pull has even started
        first.send_signal(signal.SIGSTOP)
        second = _pull(link, session, "--dest", str(dest))
        assert second.returncode == 2, second.stderr
        assert "another station pull is downloading" in second.stderr
    finally:
        first.send_signal(signal.SIGKILL)
        first.communicate()
    r = _result(_pull(link, session, "--dest", str(dest), "--json"))  # the lock died with it
    assert r["resumed_from"] > 0
    _assert_same_session(link, session, dest / session)


def test_a_second_pull_keeps_what_the_station_made_and_pull_all_skips_verified(
    link: RobotLink, session: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    dest = tmp_path / "data"

    def pull(*args: str) -> list[dict[str, Any]]:  # in this process: 4 s less per run
        code = station_main(["pull", "--config", str(link.config), "--dest", str(dest), *args])
        out = capsys.readouterr().out
        assert code == 0, out
        rows: list[dict[str, Any]] = json.loads(out)
        return rows

    def verify() -> tuple[int, str]:
        code = station_main(["verify", str(local)])
        out = capsys.readouterr()
        return code, out.out + out.err

    local = dest / session
    pull(session, "--json")
    (local / "groundtruth").mkdir()
    (local / "groundtruth" / "groundtruth.csv").write_text("t_ns,x,y,theta\n1,0,0,0\n")
    (local / "notes.txt").write_text("made on the station\n")

    [again] = pull(session, "--force", "--json")
    assert again["skipped"] is False and again["sent_bytes"] == again["bytes"]
    assert (local / "groundtruth" / "groundtruth.csv").read_text().endswith("1,0,0,0\n")
    assert (local / "notes.txt").exists()
    assert verify()[0] == 0

    # pull --all: the first fetches whatever else the robot has, the second skips them all
    assert {r["id"]: r["skipped"] for r in pull("--all", "--json")}[session] is True
    rows = pull("--all", "--json")
    assert rows and all(r["skipped"] and r["sent_bytes"] == 0 for r in rows)

    # a pulled file changed on the station: verify says so, and pull --all fetches it again
    log = local / "records.log"
    data = bytearray(log.read_bytes())
    data[len(data) // 2] ^= 0x01
    log.write_bytes(bytes(data))
    code, text = verify()
    assert code == 1 and "DIFFERS" in text
    fetched = {r["id"]: r for r in pull("--all", "--json")}[session]
    assert fetched["skipped"] is False and fetched["sent_bytes"] == fetched["bytes"]
    assert verify()[0] == 0
    assert (local / "groundtruth" / "groundtruth.csv").exists()
    (local / "notes.txt").unlink()
    _assert_same_session(link, session, local)
