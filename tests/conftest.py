"""Shared test helpers: run the real command-line programs as processes.

Starting a robotd with fresh keys lives in ``odomlab_testkit.robotd`` (the
benchmarks and the demo use it too); the simulated sessions the modules share
come from the session-scoped ``sim_sessions`` factory below.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from odomlab_testkit.robotd import REPO, Robotd, cli_env, free_port, terminate
from odomlab_testkit.sessions import SimSessions

__all__ = ["REPO", "RobotLink", "cli_env", "free_port", "terminate"]  # used by the test modules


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


#: The test files that take longest, longest first (measured on 2 workers). ``make test``
#: runs one file at a time on each xdist worker (``--dist loadfile``) in collection order
#: (``--no-loadscope-reorder``: xdist would otherwise sort the files by their number of
#: tests, which started the slowest files, with 2 tests each, last, on one worker while the
#: other stood idle); starting these first leaves the short files to even out the end.
SLOW_FILES = (
    "test_report.py",
    "test_process_parallel.py",
    "test_groundtruth.py",
    "test_dataset.py",
    "test_learned.py",
    "test_sessions.py",
    "test_ros_bags.py",
    "test_link.py",
    "test_slam.py",
    "test_lidar_methods.py",
    "test_groundtruth_random_camera.py",
    "test_drive.py",
    "test_hostile_link.py",
    "test_session_reader.py",
    "test_hw_daemon_emulated.py",
    "test_station_everyday.py",
    "test_groundtruth_inputs.py",
    "test_console.py",
    "test_pull.py",
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The slow files first, in SLOW_FILES' order; the rest after them as collected."""
    rank = {name: k for k, name in enumerate(SLOW_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file


@pytest.fixture
def nocam_config(tmp_path: Path) -> Path:
    """The simulated rig without the camera (fast), for tests that do not look at frames."""
    p = tmp_path / "nocam.toml"
    p.write_text('[devices.camera]\nbackend = "none"\n')
    return p


#: a real robotd on loopback with fresh keys, and a station config for it
RobotLink = Robotd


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


@pytest.fixture(scope="module")
def nocam_link(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RobotLink]:
    """One robotd without the camera (fast) for a whole module."""
    root = tmp_path_factory.mktemp("nocam-link")
    cfg = root / "nocam.toml"
    cfg.write_text('[devices.camera]\nbackend = "none"\n')
    link = RobotLink(root, ("--config", str(cfg)))
    try:
        yield link
    finally:
        link.stop()


@pytest.fixture(scope="session")
def sim_sessions(tmp_path_factory: pytest.TempPathFactory) -> SimSessions:
    """Simulated sessions shared by the modules (of this xdist worker), one per set of options.

    For reading: a test that changes a session copies it first.
    """
    return SimSessions(tmp_path_factory.mktemp("sim-sessions"))


def need(path: Path) -> Path:
    """``path``, or skip the test when that real data file is missing."""
    if not path.exists():
        pytest.skip(f"real CARMEN log missing: {path} (see ../shared/data/carmen/README.md)")
    return path
