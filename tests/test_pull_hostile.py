"""``station pull`` against a hostile robot: a fake one on loopback, holding the pinned key.

The fake robot speaks the real protocol (``shared.protocol``, CurveZMQ with
keys made by ``shared.keys``) and serves one real session, but its session list
also names sessions whose ids would leave the destination (``../../../victim``)
or are not ids at all. The station must pull the good one, refuse the others
in one line each, never ask the robot for them, and write nothing outside
``--dest``.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgspec
import pytest

from odomlab_testkit import fake_robot as testkit_fake_robot
from shared import archive
from shared.keys import init_keys
from shared.protocol import ArchiveInfo, decode_request, error_reply, ok_reply
from shared.session import read_manifest, write_manifest
from station.cli import main as station_main
from tests.conftest import REPO, cli_env, free_port

GOOD = "20240501T100000Z-0001-good"
HOSTILE: list[Any] = [
    "../../../victim",
    "victim/../../../x",
    "/tmp/victim-abs",
    "..",
    ".hidden",
    "café",
    "a" * 200,
    "",
    12345,  # not even a string
]


class FakeRobot(testkit_fake_robot.FakeRobot):
    """A fake robot with the robot's key: lists ``rows``, serves ``layouts`` like robotd."""

    def __init__(self, secret_file: Path, rows: list[dict[str, Any]], folder: Path) -> None:
        self.rows = rows
        self.layout = archive.archive_layout(folder)
        self.digest = archive.archive_sha256(self.layout, cache=False)
        self.asked: list[tuple[str, Any]] = []  # (op, args["id"]) of every request
        super().__init__(secret_file)

    def _result(self, op: str, args: dict[str, Any]) -> tuple[bytes, list[bytes]]:
        if op == "session_list":
            return msgspec.msgpack.encode(self.rows), []
        sid = args.get("id")
        if op == "pull_open":  # a hostile robot would answer for any id it listed
            info = ArchiveInfo(id=sid, size=self.layout.size, sha256=self.digest, name="x.tar")
            return msgspec.msgpack.encode(info), []
        if op == "pull_chunk":
            data = self.layout.read(args["offset"], args["length"])
            return msgspec.msgpack.encode({"offset": args["offset"], "length": len(data)}), [data]
        return b"", []

    def answer(self, frames: list[bytes]) -> list[bytes]:
        (frame,) = frames
        req = decode_request(frame)
        self.asked.append((req.op, req.args.get("id")))
        result, extra = self._result(req.op, req.args)
        if not result:
            return [error_reply(req.id, "unknown_op", req.op)]
        return [ok_reply(req.id, msgspec.msgpack.decode(result)), *extra]


def _row(sid: Any) -> dict[str, Any]:
    return {
        "id": sid,
        "label": "",
        "state": "closed",
        "records": 15,
        "bytes": 1,
        "wall_clock_start": "2024-05-01T10:00:00Z",
        "duration_s": 1.0,
    }


@pytest.fixture
def hostile(tmp_path: Path) -> Iterator[tuple[FakeRobot, dict[str, str], Path]]:
    session = tmp_path / "robot-side" / GOOD
    shutil.copytree(REPO / "tests" / "data" / "v1_session", session)
    m = read_manifest(session)
    m.id = GOOD
    write_manifest(session, m)
    robot_pub, robot_secret = init_keys(tmp_path / "robot-keys", "robot")
    init_keys(tmp_path / "station-keys", "station")
    robot = FakeRobot(robot_secret, [_row(s) for s in [*HOSTILE, GOOD]], session)
    dest = tmp_path / "a" / "b" / "c" / "dest"  # ../../../ from dest/.partial is still inside
    config = tmp_path / "station.toml"
    config.write_text(
        f'robot = "127.0.0.1"\ncontrol_port = {robot.port}\ntelemetry_port = {free_port()}\n'
        f'robot_key = "{robot_pub}"\nkeys_dir = "{tmp_path / "station-keys"}"\n'
        f'data_dir = "{dest}"\ntimeout_s = 5\n'
    )
    env = cli_env()
    env["ODOMLAB_STATION_CONFIG"] = str(config)
    try:
        yield robot, env, dest
    finally:
        robot.close()


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def _station(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "station.cli", *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )


def test_hostile_ids_are_refused_and_nothing_is_written_outside_dest(
    hostile: tuple[FakeRobot, dict[str, str], Path], tmp_path: Path
) -> None:
    robot, env, dest = hostile
    before = _tree(tmp_path)
    r = _station(env, "pull", "--all", "--json")
    assert r.returncode == 1, r.stderr  # the robot misbehaved: not a clean success
    assert "Traceback" not in r.stderr
    refused = [ln for ln in r.stderr.splitlines() if "bad session" in ln]
    assert len(refused) == len(HOSTILE) and all(ln.endswith(": skipped") for ln in refused)
    results = json.loads(r.stdout)
    assert [x["id"] for x in results] == [GOOD]
    # the good session is pulled, whole, and verifies against the robot's digest
    assert (dest / GOOD / "records.log").read_bytes() == (
        robot.layout.folder / "records.log"
    ).read_bytes()
    assert station_main(["verify", str(dest / GOOD)]) == 0
    # the station never named a hostile id to the robot, and wrote only inside dest
    assert {sid for _op, sid in robot.asked if sid is not None} == {GOOD}
    outside = {p for p in _tree(tmp_path) - before if not (tmp_path / p).is_relative_to(dest)}
    assert outside == {"a", "a/b", "a/b/c"}  # the folders that lead to dest
    assert not list(tmp_path.rglob("*victim*"))


def test_a_hostile_id_given_by_the_user_is_one_line_exit_2(
    hostile: tuple[FakeRobot, dict[str, str], Path],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    robot, env, dest = hostile
    monkeypatch.setenv("ODOMLAB_STATION_CONFIG", env["ODOMLAB_STATION_CONFIG"])
    assert station_main(["pull", "../../../victim", "--dest", str(dest)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "invalid session id" in err, err
    assert robot.asked == []
