"""A file (or nothing) given where a session folder is expected: one line, exit 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from station.cli import main as station_main


@pytest.mark.parametrize(
    ("command", "what"),
    [
        (["inspect"], "file"),
        (["inspect", "--json"], "missing"),
        (["inspect"], "garbage"),
        (["groundtruth"], "file"),
        (["process", "-o", "{tmp}/out"], "file"),
        (["map", "-o", "{tmp}/out"], "garbage"),
        (["odometry", "--method", "rotary"], "file"),
        (["verify"], "file"),
    ],
)
def test_a_file_is_not_a_session_folder(
    command: list[str], what: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "session.txt"
    if what == "file":
        target.write_text("not a session\n")
    elif what == "garbage":
        target.write_bytes(bytes(range(256)) * 4)
    args = [a.replace("{tmp}", str(tmp_path)) for a in command]
    assert station_main([args[0], str(target), *args[1:]]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and str(target) in lines[0], err
    assert "Traceback" not in err and "axis" not in err
    assert not (tmp_path / "out").exists()  # nothing half-made
