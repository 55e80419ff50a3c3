"""Shared test helpers: run the real command-line programs as processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO

import pytest

REPO = Path(__file__).resolve().parents[1]


def wait_for(pred: Callable[[], bool], timeout: float = 5.0) -> bool:
    """Wait for a condition a device's reader thread brings about (not a timing assertion)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


class StallProbe:
    """Measures how late this machine wakes a sleeping thread (a VM stalls every process).

    Timing assertions on a shared VM allow exactly the scheduling lateness
    measured while they ran, not an assumed margin: ``with StallProbe() as p:``
    ... ``p.max_late_s``.
    """

    def __init__(self, step_s: float = 0.002) -> None:
        self.step_s = step_s
        self.max_late_s = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            t = time.monotonic()
            time.sleep(self.step_s)
            self.max_late_s = max(self.max_late_s, time.monotonic() - t - self.step_s)

    def __enter__(self) -> StallProbe:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def healthy_or_slow(health: str) -> bool:
    """A device's health is ok, or degraded only by its rate (which a loaded machine sets)."""
    return health == "ok" or (
        health.startswith("degraded") and (" Hz of " in health or " rev/s of " in health)
    )


def terminate(proc: subprocess.Popen[str], log: IO[str] | None = None) -> int:
    """SIGTERM a daemon, SIGKILL it if it does not exit in 15 s; its exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    if log is not None:
        log.close()
    return proc.returncode


def cli_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO)
    env.pop("NOTIFY_SOCKET", None)
    env.pop("WATCHDOG_USEC", None)
    return env


def robotd(*args: str, timeout: float = 120, **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robot.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=cli_env(),
        **kw,  # type: ignore[call-overload]
    )


def station(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "station.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=cli_env(),
    )


def robotd_popen(*args: str, **kw: object) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "robot.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=kw.pop("env", None) or cli_env(),  # type: ignore[arg-type]
        **kw,  # type: ignore[call-overload]
    )


@pytest.fixture
def nocam_config(tmp_path: Path) -> Path:
    """The simulated rig without the camera (fast), for tests that do not look at frames."""
    p = tmp_path / "nocam.toml"
    p.write_text('[devices.camera]\nbackend = "none"\n')
    return p


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class RobotLink:
    """A real robotd process on loopback with fresh keys, and a station config for it."""

    def __init__(self, root: Path, extra_args: tuple[str, ...] = ()) -> None:
        self.root = root
        self.state = root / "robot"
        self.control_port = free_port()
        self.telemetry_port = free_port()
        self.key_port = free_port()
        self.station_keys = root / "station-keys"
        self.data = root / "data"
        r = robotd("keys", "init", "--sim", "--state-dir", str(self.state))
        assert r.returncode == 0, r.stderr
        r = station("keys", "init", "--keys-dir", str(self.station_keys))
        assert r.returncode == 0, r.stderr
        r = robotd(
            "keys",
            "authorize",
            "--sim",
            "--state-dir",
            str(self.state),
            str(self.station_keys / "station.key"),
        )
        assert r.returncode == 0, r.stderr
        self.config = root / "station.toml"
        self.config.write_text(
            f'robot = "127.0.0.1"\ncontrol_port = {self.control_port}\n'
            f"telemetry_port = {self.telemetry_port}\n"
            f'robot_key = "{self.state / "keys" / "robot.key"}"\n'
            f'keys_dir = "{self.station_keys}"\ndata_dir = "{self.data}"\n'
        )
        self.env = cli_env()
        self.env["ODOMLAB_STATION_CONFIG"] = str(self.config)
        self.log = open(root / "robotd.log", "w")  # noqa: SIM115 (closed in stop())
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "robot.cli",
                "run",
                "--sim",
                "--state-dir",
                str(self.state),
                "--control-port",
                str(self.control_port),
                "--telemetry-port",
                str(self.telemetry_port),
                "--key-port",
                str(self.key_port),
                *extra_args,
            ],
            stdout=self.log,
            stderr=subprocess.STDOUT,
            text=True,
            env=cli_env(),
        )
        self.wait_ready()

    def station(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "station.cli", *args],
            capture_output=True,
            text=True,
            timeout=timeout,
            env=self.env,
        )

    def client(self, **kw: object) -> object:
        from station.client import RobotClient
        from station.config import load_station_config

        return RobotClient(load_station_config(self.config, {}), **kw)  # type: ignore[arg-type]

    def wait_ready(self, timeout: float = 30.0) -> None:
        import time

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"robotd exited: {(self.root / 'robotd.log').read_text()}")
            if self.station("status", "--json", "--timeout", "1").returncode == 0:
                return
        raise AssertionError("robotd never answered")

    def stop(self) -> int:
        return terminate(self.proc, self.log)


@pytest.fixture
def robot_link(tmp_path: Path) -> Iterator[RobotLink]:
    link = RobotLink(tmp_path)
    try:
        yield link
    finally:
        link.stop()


@pytest.fixture(scope="module")
def module_link(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RobotLink]:
    """One robotd for a whole test module, for tests that leave it as they found it."""
    link = RobotLink(tmp_path_factory.mktemp("link"))
    try:
        yield link
    finally:
        link.stop()
