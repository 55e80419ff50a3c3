"""docs/python-api.md: every Python block runs, in order, on a real simulated session."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from tests.conftest import robotd

DOC = Path(__file__).resolve().parents[1] / "docs" / "python-api.md"


def test_every_example_in_the_python_api_page_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) >= 6
    cfg = tmp_path / "small.toml"
    cfg.write_text("[devices.camera]\nwidth = 1280\nheight = 720\n")
    r = robotd(
        "simulate", "--duration", "4", "--pattern", "figure8", "--config", str(cfg),
        "--out", str(tmp_path / "session"), "-q",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, object] = {}
    for k, code in enumerate(blocks):
        exec(compile(code, f"{DOC.name} block {k + 1}", "exec"), namespace)
    # what the last blocks claim to have made is there
    assert (tmp_path / "ekf.tum").is_file()
    assert (tmp_path / "session-bag" / "metadata.yaml").is_file()
    assert os.path.getsize(tmp_path / "session-bag" / "session-bag.mcap") > 0
