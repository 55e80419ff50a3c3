"""Everyday use of ``station``: ids by prefix or label, session delete and info, help, version."""

from __future__ import annotations

import argparse
import json

from shared import __version__
from station.cli import build_parser
from tests.conftest import RobotLink, station


def _commands() -> list[str]:
    top = build_parser()
    sub = next(a for a in top._actions if isinstance(a, argparse._SubParsersAction))
    return list(sub.choices)


def _flags(p: argparse.ArgumentParser, path: str) -> list[tuple[str, argparse.Action]]:
    out = []
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sp in a.choices.items():
                out += _flags(sp, f"{path} {name}")
        elif not isinstance(a, argparse._HelpAction | argparse._VersionAction):
            out.append((path, a))
    return out


def test_every_flag_has_help_and_says_its_default() -> None:
    missing = []
    for cmd in _commands():
        for path, a in _flags(build_parser(cmd), "station"):
            if not path.startswith(f"station {cmd}"):
                continue  # the other commands are only listed when building cmd's parser
            name = "/".join(a.option_strings) or a.dest
            if not a.help:
                missing.append(f"{path} {name}: no help")
            elif a.default not in (None, False, []) and "default" not in a.help:
                missing.append(f"{path} {name}: default {a.default!r} not in its help")
    assert not missing, "\n".join(missing)


def test_version_and_help_without_heavy_imports() -> None:
    r = station("--version")
    assert r.returncode == 0 and __version__ in r.stdout
    # the listing builds no command's arguments, so no command's module is imported
    r = station("--help")
    assert r.returncode == 0 and "export" in r.stdout and "groundtruth" in r.stdout
    import subprocess
    import sys

    from tests.conftest import cli_env

    probe = (
        "import sys; from station.cli import build_parser; build_parser(); "
        "print(sorted(m for m in ('matplotlib', 'scipy', 'cv2', 'numpy', 'torch', 'zmq') "
        "if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, env=cli_env(), timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_sessions_by_prefix_and_label_info_and_delete(robot_link: RobotLink) -> None:
    ids = []
    for label in ("first run", "second run"):
        r = robot_link.station("session", "start", "--label", label, "--json")
        assert r.returncode == 0, r.stderr
        ids.append(json.loads(r.stdout)["id"])
        if label == "second run":  # refused while recording, by name and by the robot
            r = robot_link.station("session", "delete", "second run", "--yes")
            assert r.returncode == 2 and "is recording" in r.stderr
        assert robot_link.station("session", "stop").returncode == 0
    a, b = ids
    common = next((k for k, (x, y) in enumerate(zip(a, b, strict=False)) if x != y), len(a))
    # a prefix both share is ambiguous; one that only one has names it
    if common:
        r = robot_link.station("session", "info", a[:common])
        assert r.returncode == 2 and "names 2 sessions" in r.stderr
    r = robot_link.station("session", "info", a[: common + 1], "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["id"] == a
    r = robot_link.station("session", "info", "second run")
    assert r.returncode == 0 and b in r.stdout and "records" in r.stdout
    assert "{" not in r.stdout  # a summary, not the manifest
    listed = robot_link.station("session", "list")
    assert a in listed.stdout and b in listed.stdout  # whole ids, never cut to "2026..."
    # delete asks; without a terminal it needs --yes
    r = robot_link.station("session", "delete", "first run")
    assert r.returncode == 2 and "--yes" in r.stderr
    r = robot_link.station("session", "delete", "first run", "--yes")
    assert r.returncode == 0, r.stderr
    rows = json.loads(robot_link.station("session", "list", "--json").stdout)
    assert [s["id"] for s in rows] == [b]
