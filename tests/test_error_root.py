"""The CLIs end a user's mistake with one line and 2, and a bug with its traceback.

Real ``station`` / ``robotd`` processes: the bug is made by a ``python -c``
runner that patches a function the command calls to fail as a bug would (a
ZeroDivisionError, or numpy's own ValueError, which ``station`` once took for
the user's mistake), then runs the CLI's ``main``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from shared import errors
from shared.errors import DeviceError, InputError, LinkError, OdomlabError, UserError
from shared.survey import DEFAULT_SURVEY

ROOT = Path(__file__).resolve().parents[1]
BUG_LINE = "this is a bug in odomlab"
#: exceptions that carry a signal, as KeyboardInterrupt does, not an error
SIGNALS = {"station.drive_run.Terminated"}


def _run(code: str, *argv: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-c", code, *argv],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env=env,
    )


def _runner(cli: str, patch: str) -> str:
    """Python that applies ``patch`` and then runs ``cli``'s main on ``sys.argv[1:]``."""
    return f"import sys\n{patch}\nimport {cli} as cli\nsys.exit(cli.main(sys.argv[1:]))\n"


def _survey(tmp_path: Path) -> Path:
    path = tmp_path / "arena.toml"
    path.write_text(DEFAULT_SURVEY.read_text())  # the built-in survey: a good one
    return path


def _assert_bug(r: subprocess.CompletedProcess[str], prog: str, exc_name: str) -> None:
    assert r.returncode == errors.BUG_EXIT, r.stderr
    assert "Traceback (most recent call last)" in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(f"{prog}: {BUG_LINE}"), last
    assert exc_name in last and f"`{prog} --version`" in last


def test_station_bug_in_a_command_shows_traceback_and_the_bug_line(tmp_path: Path) -> None:
    patch = (
        "import shared.survey_check as sc\ndef boom(survey): return 1 / 0\nsc.check_survey = boom\n"
    )
    r = _run(_runner("station.cli", patch), "survey", "check", str(_survey(tmp_path)))
    _assert_bug(r, "station", "ZeroDivisionError")
    assert ", in boom" in r.stderr  # the traceback reaches the failing function


def test_station_numpy_value_error_is_a_bug_not_exit_2(tmp_path: Path) -> None:
    patch = (
        "import numpy as np, shared.survey_check as sc\n"
        "def boom(survey): return np.zeros(3).reshape(2)\n"
        "sc.check_survey = boom\n"
    )
    r = _run(_runner("station.cli", patch), "survey", "check", str(_survey(tmp_path)))
    _assert_bug(r, "station", "ValueError")
    assert "cannot reshape" in r.stderr


def test_station_user_error_is_one_line_and_2(tmp_path: Path) -> None:
    r = _run(_runner("station.cli", ""), "survey", "check", str(tmp_path))
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == f"station: {tmp_path}: is a folder, not a survey file"

    bad = tmp_path / "bad.toml"
    bad.write_text("[[marker]\nid = ")  # damaged TOML
    r = _run(_runner("station.cli", ""), "survey", "check", str(bad))
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and str(bad) in r.stderr
    assert "Traceback" not in r.stderr


def test_robotd_bug_in_a_command_shows_traceback_and_the_bug_line(tmp_path: Path) -> None:
    patch = (
        "import robot.cli as rc\n"
        "def boom(args): raise ZeroDivisionError('inside the command')\n"
        "rc._config = boom\n"
    )
    out = tmp_path / "charuco"
    r = _run(_runner("robot.cli", patch), "simulate-charuco", "--out", str(out), "--count", "1")
    _assert_bug(r, "robotd", "ZeroDivisionError")
    assert "inside the command" in r.stderr


def test_robotd_user_error_is_one_line_and_2(tmp_path: Path) -> None:
    out = tmp_path / "charuco"
    r = _run(_runner("robot.cli", ""), "simulate-charuco", "--out", str(out), "--count", "0")
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == "robotd: simulate-charuco: --count must be at least 1"

    missing = tmp_path / "nope.toml"
    r = _run(
        _runner("robot.cli", ""),
        "simulate",
        "--config",
        str(missing),
        "--duration",
        "1",
        "--out",
        str(tmp_path / "s"),
    )
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and str(missing) in r.stderr


@pytest.mark.parametrize(
    ("exc", "code"),
    [
        (InputError("--x: bad"), 2),
        (FileNotFoundError("f: no such file"), 2),
        (PermissionError(13, "Permission denied", "/root/x"), 2),
        (LinkError("robot gone"), 1),
        (DeviceError("lidar lost"), 1),
    ],
)
def test_exit_code_for_expected_errors_is_one_line(
    exc: Exception, code: int, capsys: pytest.CaptureFixture[str]
) -> None:
    assert errors.exit_code_for("station", exc) == code
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [f"station: {exc}"]


def test_every_project_error_has_one_branch_and_names_are_unique() -> None:
    import importlib
    import pkgutil

    import robot
    import shared
    import station

    seen: dict[str, str] = {}
    for pkg in (robot, shared, station):
        for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            if ".sim" in info.name or "emulator" in info.name or "bridge" in info.name:
                continue  # heavy or optional imports; their errors are listed elsewhere
            try:
                mod = importlib.import_module(info.name)
            except ImportError:
                continue  # an optional extra not installed
            for name, obj in vars(mod).items():
                if not (isinstance(obj, type) and issubclass(obj, Exception)) or issubclass(
                    obj, Warning
                ):
                    continue
                if obj.__module__ != mod.__name__ or name.startswith("_") or mod is errors:
                    continue
                if f"{mod.__name__}.{name}" in SIGNALS:
                    continue
                assert issubclass(obj, OdomlabError), f"{mod.__name__}.{name} is not rooted"
                branches = [b for b in (UserError, DeviceError, LinkError) if issubclass(obj, b)]
                assert len(branches) == 1, f"{mod.__name__}.{name}: {branches}"
                where = f"{mod.__name__}.{name}"
                assert seen.setdefault(name, where) == where, f"{name}: {seen[name]} and {where}"


@pytest.mark.parametrize("cli", ["station.cli", "robot.cli"])
def test_the_version_the_bug_line_asks_for_is_there(cli: str) -> None:
    r = _run(_runner(cli, ""), "--version")
    assert r.returncode == 0 and "(odomlab) " in r.stdout, r.stderr
