"""Keys (authorize, pin, doctor), private session data, and ``status --watch`` on a real robotd."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import time
from pathlib import Path

from shared.keys import fingerprint, load_public
from tests.conftest import REPO, RobotLink, StallProbe, robotd, station


def _one_line(r: subprocess.CompletedProcess[str], code: int, text: str) -> None:
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    assert text in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr


def test_authorize_refuses_secrets_and_names_outside_the_folder(nocam_link: RobotLink) -> None:
    state = ("--sim", "--state-dir", str(nocam_link.state))
    secret = str(nocam_link.station_keys / "station.key_secret")
    _one_line(robotd("keys", "authorize", *state, secret), 2, "SECRET")
    public = str(nocam_link.station_keys / "station.key")
    for name in ("../../X", "/tmp/X", ".hidden"):
        _one_line(robotd("keys", "authorize", *state, public, "--name", name), 2, "plain file name")
    assert not (nocam_link.root / "X.key").exists() and not (nocam_link.state / "X.key").exists()
    r = robotd("keys", "authorize", *state, public, "--name", "laptop")
    assert r.returncode == 0, r.stderr
    written = nocam_link.state / "authorized_keys" / "laptop.key"
    assert load_public(written) == load_public(Path(public)) and "secret" not in written.read_text()
    written.unlink()


def test_session_data_and_secrets_are_private(nocam_link: RobotLink) -> None:
    with nocam_link.client() as c:  # type: ignore[attr-defined]
        sid = c.call("session_start", label="private")["id"]
        time.sleep(0.5)
        c.call("session_stop")
    sessions = nocam_link.state / "sessions"
    assert stat.S_IMODE(sessions.stat().st_mode) == 0o700
    folder = sessions / sid
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    for p in folder.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) & 0o077 == 0, p
    for p in (
        nocam_link.state / "keys" / "robot.key_secret",
        nocam_link.station_keys / "station.key_secret",
    ):
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p


def test_keys_pin_and_doctor(nocam_link: RobotLink, tmp_path: Path) -> None:
    pinned = tmp_path / "robot.key"
    args = ("--robot-key", str(pinned), "--key-port", str(nocam_link.key_port))
    r = nocam_link.station("keys", "pin", "127.0.0.1", "--yes", *args)
    assert r.returncode == 0, r.stderr
    robot_key = load_public(nocam_link.state / "keys" / "robot.key")
    assert load_public(pinned) == robot_key and fingerprint(robot_key) in r.stdout
    assert robotd("keys", "show", "--sim", "--state-dir", str(nocam_link.state)).stderr.strip() == (
        fingerprint(robot_key)
    )
    other = tmp_path / "other.key"
    other.write_bytes((nocam_link.station_keys / "station.key").read_bytes())  # some other key
    r = nocam_link.station("keys", "pin", "--yes", "--robot-key", str(other), "--key-port",
                     str(nocam_link.key_port))  # fmt: skip
    _one_line(r, 2, "DIFFERENT robot key")
    r = nocam_link.station("doctor", *args)
    assert r.returncode == 0 and "FAIL" not in r.stdout, r.stdout + r.stderr
    # a station the robot does not know: doctor says to authorize it
    keys = tmp_path / "stranger"
    assert station("keys", "init", "--keys-dir", str(keys)).returncode == 0
    r = nocam_link.station("doctor", *args, "--keys-dir", str(keys))
    assert r.returncode == 1 and "robotd keys authorize" in r.stdout, r.stdout


def test_status_watch_says_link_lost_and_reconnects(nocam_link: RobotLink) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "station.cli", "status", "--watch", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=nocam_link.env, cwd=REPO,
    )  # fmt: skip
    assert proc.stdout is not None
    try:
        assert "session" in json.loads(proc.stdout.readline())
        with StallProbe() as probe:
            nocam_link.proc.kill()
            killed = time.monotonic()
            while True:
                line = json.loads(proc.stdout.readline())
                if line.get("link") == "lost":
                    break
            said = time.monotonic() - killed
        # one second without telemetry, plus the last period, plus this VM's measured stalls
        assert said <= 1.0 + 0.1 + probe.max_late_s + 0.5, (said, probe.max_late_s)
        nocam_link.restart()
        assert "session" in json.loads(proc.stdout.readline())  # reconnected by itself
    finally:
        proc.kill()
        proc.wait()
