"""Shared test helpers: run the real command-line programs as processes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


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
