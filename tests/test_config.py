"""Bad config files stop start-up with one line naming the file, the key and the problem."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import robotd

CASES = [
    ("unknown.toml", "[drive]\nmax_lineer = 0.5\n", "drive.max_lineer: unknown key"),
    ("type.toml", '[session]\nrate_hz = "fast"\n', "session.rate_hz: Expected `float`, got `str`"),
    ("range.toml", "[drive]\ndeadman_s = -1\n", "drive.deadman_s: Expected `float` > 0"),
    ("toplevel.toml", "colour = 3\n", "colour: unknown key"),
    (
        "backend.toml",
        '[devices.imu]\nbackend = "bogus"\n',
        "devices.imu.backend: Invalid enum value 'bogus'",
    ),
    ("syntax.toml", "[drive\nmax_linear = 1\n", "not valid TOML"),
    ("nested.toml", "[sim.camera]\nposition = [1, 2]\n", "sim.camera.position: Expected `array`"),
    ("rate.toml", "[session]\nrate_hz = 25\n[devices.camera]\nfps = 15\n", "session.rate_hz"),
]


@pytest.mark.parametrize(("name", "text", "expected"), CASES, ids=[c[0] for c in CASES])
def test_bad_config_one_line(tmp_path: Path, name: str, text: str, expected: str) -> None:
    path = tmp_path / name
    path.write_text(text)
    r = robotd("run", "--config", str(path), "--state-dir", str(tmp_path / "state"), timeout=30)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"robotd: {path}: ")
    assert expected in lines[0]
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "state").exists() or not any((tmp_path / "state").iterdir())


def test_missing_config_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    r = robotd("run", "--config", str(missing), timeout=30)
    assert r.returncode == 2
    assert r.stderr.strip() == f"robotd: {missing}: no such config file"


def test_good_config_is_accepted(tmp_path: Path) -> None:
    path = tmp_path / "ok.toml"
    path.write_text('[devices.camera]\nbackend = "none"\n[session]\nrate_hz = 5\n')
    r = robotd(
        "run",
        "--config",
        str(path),
        "--state-dir",
        str(tmp_path / "s"),
        "--duration",
        "0.3",
        timeout=30,
    )
    assert r.returncode == 0, r.stderr


def test_example_config_is_the_builtin_default() -> None:
    from robot.config import config_to_dict, load_config

    example = Path(__file__).resolve().parents[1] / "examples" / "robot-sim.toml"
    assert config_to_dict(load_config(example)) == config_to_dict(load_config(None))
