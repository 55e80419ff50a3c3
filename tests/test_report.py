"""station process: the report builds, and every figure in it exists and shows data."""

from __future__ import annotations

import base64
import json
import math
import re
from pathlib import Path

import cv2
import numpy as np

from station.odometry.methods import METHODS
from tests.conftest import robotd, station


def test_process_two_sessions_builds_the_report(tmp_path: Path) -> None:
    cal = tmp_path / "calibration"
    run = tmp_path / "run"
    r = robotd(
        "simulate",
        "--duration",
        "25",
        "--no-camera",
        "--drive",
        "umbmark_ccw",
        "--out",
        str(cal),
        "-q",
    )
    assert r.returncode == 0, r.stderr
    r = robotd("simulate", "--duration", "15", "--seed", "5", "--out", str(run), "-q")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "report"
    p = station("process", str(cal), str(run), "-o", str(out), timeout=300)
    assert p.returncode == 0, p.stderr
    assert f"report: {out / 'report.html'}" in p.stdout
    results = json.loads((out / "results.json").read_text())
    (session,) = results["sessions"]
    assert session["ground_truth"]["source"] == "overhead camera"
    assert session["ground_truth"]["coverage"]["detected"] > 0.99
    assert set(session["methods"]) == set(METHODS)  # calibrated too: fitted on the first session
    for name, m in session["methods"].items():
        assert math.isfinite(m["ate_rmse_m"]) and m["ate_rmse_m"] > 0, name
        assert m["origin"]["matched"] >= 140, name
        assert (out / "run" / f"{name.replace('+', '_')}.tum").exists()
    # gyro heading beats kinematics with the physical track width on a slipping tracked robot
    assert (
        session["methods"]["rotary+gyro"]["ate_rmse_m"] < session["methods"]["rotary"]["ate_rmse_m"]
    )
    assert "Calibrated kinematics fitted on" in results["notes"][0]
    html = (out / "report.html").read_text()
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', html)
    assert len(images) == 3 + len(METHODS)  # bars, all methods, error over, one per method
    for data in images:
        img = cv2.imdecode(np.frombuffer(base64.b64decode(data), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[0] > 300 and img.shape[1] > 500
        # something was drawn in colour (plot lines, bars), not just black axes on white
        saturation = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)[:, :, 1]
        assert (saturation > 80).mean() > 0.001
    for name in METHODS:
        assert f"<td>{name}</td>" in html
