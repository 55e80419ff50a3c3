"""Sessions end to end with real processes and real files: simulate, kill -9, full disks."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from odomlab_testkit.sessions import SimSessions
from shared import recordlog
from shared.session import SessionReader, read_manifest
from tests.conftest import cli_env, robotd, robotd_popen, station


def _inspect(folder: Path) -> dict[str, object]:
    r = station("inspect", str(folder), "--json")
    assert r.returncode == 0, r.stderr
    info: dict[str, object] = json.loads(r.stdout)
    return info


def test_simulated_20s_session_has_every_sensor_in_every_record(sim_sessions: SimSessions) -> None:
    out = sim_sessions(20, seed=11)  # test_groundtruth's (the config's 10 Hz records)
    info = _inspect(out)
    assert abs(int(info["records"]) - 200) <= 1  # type: ignore[call-overload]
    assert info["times_strictly_increasing"] is True
    assert info["late_ticks"] == 0 and info["recovered"] is False
    records = SessionReader(out).records()
    for rec in records:
        assert rec.camera is not None and rec.camera.data[:2] == b"\xff\xd8"  # a JPEG
        assert rec.encoders is not None and rec.imu is not None and rec.drive is not None
        assert rec.raw_encoders is not None and rec.raw_imu is not None
        if rec.seq > 0:  # the first record holds everything since the session started
            assert len(rec.raw_imu.t_ns) // 8 == 20  # 200 Hz IMU, 10 Hz records
        assert rec.t_ns == rec.camera.t_ns
    assert sum(len(rec.lidar) for rec in records) >= 130  # 7 Hz over 20 s
    truth = SessionReader(out).sim_truth()
    assert truth is not None and len(truth.seq) == len(records)
    assert list(truth.t_ns) == [rec.t_ns for rec in records]
    skew = info["skew_ms"]
    assert isinstance(skew, dict) and set(skew) == {"encoders", "imu"}


def _frames(log: Path) -> int:
    return recordlog.scan(log).frames if log.exists() else 0


def _wait_for_session(state: Path, timeout: float = 20.0) -> Path:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = list((state / "sessions").glob("*/records.log"))
        if found and _frames(found[0]) > 3:
            return found[0].parent
        time.sleep(0.1)
    raise AssertionError("the daemon never started writing a session")


def test_kill9_then_restart_recovers_and_cuts_the_torn_tail(tmp_path: Path) -> None:
    state = tmp_path / "state"
    proc = robotd_popen(
        "run", "--sim", "--state-dir", str(state), "--record", "crash", "--drive", "random"
    )
    try:
        folder = _wait_for_session(state)
        # watch the durability promise while it records: the manifest's durable count
        # never lags the records written more than one durability interval (1 s) ago
        history: list[tuple[float, int]] = []
        for _ in range(25):
            history.append((time.monotonic(), _frames(folder / "records.log")))
            durable = read_manifest(folder).durable_records
            now = time.monotonic()
            older = [n for t, n in history if t < now - 1.3]
            if older:
                assert durable >= max(older), (durable, older)
            time.sleep(0.1)
        written_before = _frames(folder / "records.log")
        time.sleep(1.2)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert read_manifest(folder).state == "recording"
    # a power cut in the middle of a write leaves half a frame: emulate one
    log = folder / "records.log"
    good = log.stat().st_size
    torn = recordlog.encode_frame(b"x" * 5000)[:3001]
    with open(log, "ab") as f:
        f.write(torn)
    r = robotd("run", "--sim", "--state-dir", str(state), "--duration", "0.2")
    assert r.returncode == 0, r.stderr
    assert "recovered session" in r.stderr and f"cut {len(torn)} torn bytes" in r.stderr
    m = read_manifest(folder)
    assert m.state == "recovered" and m.recovery is not None
    assert m.recovery.bytes_cut == len(torn)
    assert log.stat().st_size == good
    assert m.recovery.records_kept >= written_before
    assert m.counts.records == m.recovery.records_kept == len(SessionReader(folder).records())
    info = _inspect(folder)
    assert info["recovered"] is True and info["times_strictly_increasing"] is True
    # simulation truth was cut to the same records
    truth = SessionReader(folder).sim_truth()
    assert truth is not None and len(truth.seq) == m.counts.records


@pytest.fixture
def small_fs(tmp_path: Path) -> Iterator[Path]:
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(mnt)], capture_output=True, text=True
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root): {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.parametrize("stop_free_mb", [2.0, 0.0], ids=["floor", "enospc"])
def test_full_disk_closes_the_session_cleanly(
    tmp_path: Path, small_fs: Path, stop_free_mb: float
) -> None:
    cfg = tmp_path / "small.toml"
    cfg.write_text(f"[session]\nmin_free_mb = 1\nstop_free_mb = {stop_free_mb}\n")
    out = small_fs / "full"
    r = robotd("simulate", "--config", str(cfg), "--duration", "60", "--out", str(out), "-q")
    assert r.returncode == 3, r.stderr
    assert "disk full" in r.stderr and "Traceback" not in r.stderr
    m = read_manifest(out)
    assert m.state == "closed" and m.stop_reason == "disk_full"
    records = SessionReader(out).records()
    assert 5 < len(records) < 600
    assert len(records) == m.counts.records == m.durable_records
    assert recordlog.scan(out / "records.log").torn_bytes == 0
    # the full disk now refuses a new session, with a reason and no traceback
    r2 = robotd("simulate", "--duration", "1", "--out", str(small_fs / "next"), "-q")
    assert r2.returncode == 2
    assert "MB free" in r2.stderr and "min_free_mb" in r2.stderr
    assert not (small_fs / "next").exists()


def test_systemd_notify_ready_watchdog_stopping(tmp_path: Path, nocam_config: Path) -> None:
    sock_path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(10)
    env = cli_env()
    env["NOTIFY_SOCKET"] = str(sock_path)
    env["WATCHDOG_USEC"] = "200000"
    proc = robotd_popen(
        "run",
        "--config",
        str(nocam_config),
        "--state-dir",
        str(tmp_path / "s"),
        "--record",
        "svc",
        env=env,
    )
    got: list[str] = []
    try:
        while not any(m.startswith("READY=1") for m in got):
            got.append(sock.recv(4096).decode())
        while sum(m == "WATCHDOG=1" for m in got) < 3:
            got.append(sock.recv(4096).decode())
        proc.send_signal(signal.SIGTERM)
        while "STOPPING=1" not in got:
            got.append(sock.recv(4096).decode())
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
    folder = next((tmp_path / "s" / "sessions").iterdir())
    m = read_manifest(folder)
    assert m.state == "closed" and m.stop_reason == "shutdown" and m.counts.records > 0
    assert os.environ.get("NOTIFY_SOCKET") != str(sock_path)
