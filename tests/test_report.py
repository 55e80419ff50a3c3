"""station process: the report builds, and every figure in it exists and shows data."""

from __future__ import annotations

import base64
import json
import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from odomlab_testkit.sessions import Sim, SimSessions
from shared.session import read_manifest
from station.odometry.methods import METHODS
from station.report.slam_section import INPUTS, slam_methods
from tests.conftest import station
from tests.test_lidar_methods import LOOP_SESSIONS

#: the calibration session of both tests (the calibrated kinematics are fitted on it)
CAL = Sim(25, camera=False, drive="umbmark_ccw")
#: every method but SLAM's: their experiment (ten more SLAM runs a session) is the loop's test
NO_SLAM = [m for m in METHODS if m not in slam_methods(list(METHODS))]


def _check_images(html: str, plots: int, maps: int) -> None:
    """The report's PNGs: ``plots`` plots drawn in colour, then ``maps`` maps."""
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', html)
    assert len(images) == plots + maps
    for k, data in enumerate(images):
        img = cv2.imdecode(np.frombuffer(base64.b64decode(data), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[0] > 300 and img.shape[1] > 500
        if k < plots:  # (the maps are grey, their thin path is checked in the maps' test)
            # something was drawn in colour (plot lines, bars), not just black axes on white
            saturation = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)[:, :, 1]
            assert (saturation > 80).mean() > 0.001


def _check_methods(session: dict, out: Path, folder: Path, html: str) -> None:
    """Each method's row: a finite ATE over most records, its TUM file, the best one marked."""
    for name, m in session["methods"].items():
        assert math.isfinite(m["ate_rmse_m"]) and m["ate_rmse_m"] > 0, name
        assert m["origin"]["matched"] >= 140, name
        assert (out / folder.name / f"{name.replace('+', '_')}.tum").exists()
    best = min(session["methods"], key=lambda k: session["methods"][k]["ate_rmse_m"])
    for name in session["methods"]:
        assert f"<td>{name}{' <b>(best ATE)</b>' if name == best else ''}</td>" in html


def test_process_two_sessions_builds_the_report(tmp_path: Path, sim_sessions: SimSessions) -> None:
    """The camera's ground truth, every method but SLAM's (``--methods``), the report."""
    cal = sim_sessions.many({"cal": CAL})["cal"]
    run = sim_sessions(20, seed=11)  # test_groundtruth's session
    out = tmp_path / "report"
    # --slam-experiment asked, but no SLAM method: no experiment
    args = ["--methods", ",".join(NO_SLAM), "--slam-experiment"]
    p = station("process", str(cal), str(run), *args, "-o", str(out), timeout=300)
    assert p.returncode == 0, p.stderr
    assert f"report: {out / 'report.html'}" in p.stdout
    results = json.loads((out / "results.json").read_text())
    (session,) = results["sessions"]
    assert session["ground_truth"]["source"] == "overhead camera"
    assert session["ground_truth"]["coverage"]["detected"] > 0.99
    # which information pinned the camera, and the possible error that leaves
    fit = session["ground_truth"]["camera_fit"]
    assert "the robot marker in" in fit["mode"] and fit["possible_error_mm"] > 0, fit
    # --methods: only those run (and map); calibrated too: fitted on the first session
    assert set(session["methods"]) == set(NO_SLAM) == set(session["maps"]["methods"])
    assert session["slam_experiment"] is None  # no SLAM method asked for: no experiment
    # gyro heading beats kinematics with the physical track width on a slipping tracked robot
    assert (
        session["methods"]["rotary+gyro"]["ate_rmse_m"] < session["methods"]["rotary"]["ate_rmse_m"]
    )
    assert "Calibrated kinematics fitted on" in results["notes"][0]
    html = (out / "report.html").read_text()
    assert f"Camera: {fit['mode']}; the height correction may be off by up to " in html
    assert "SLAM from each" not in html
    # bars, the best few, error over, pose over time, RPE, one per method; the session has
    # LiDAR scans: a map from the ground truth and one per method
    _check_images(html, 5 + len(NO_SLAM), 1 + len(session["maps"]["methods"]))
    _check_methods(session, out, run, html)


def test_process_draws_and_scores_maps_of_a_session_with_lidar(
    tmp_path: Path, sim_sessions: SimSessions
) -> None:
    """Every method (SLAM and its experiment too): maps from the ground truth and every
    method, scored against the ground truth's."""
    folders = sim_sessions.many({**LOOP_SESSIONS, "cal": CAL})  # test_lidar_methods' loop
    out = tmp_path / "report"
    args = [str(folders["cal"]), str(folders["loop"]), "--slam-experiment"]
    p = station("process", *args, "-o", str(out), timeout=300)
    assert p.returncode == 0, p.stderr
    (session,) = json.loads((out / "results.json").read_text())["sessions"]
    assert set(session["methods"]) == set(METHODS)  # calibrated too: fitted on the first session
    maps = session["maps"]
    assert maps["scans_total"] == read_manifest(folders["loop"]).counts.lidar_scans > 150
    assert maps["scans"] >= 0.95 * maps["scans_total"]  # all but those outside a trajectory
    assert maps["reference_poses"].startswith("simulation truth")
    assert (maps["reference"]["in_reference"], maps["reference"]["reference_in"]) == (1.0, 1.0)
    assert set(maps["methods"]) == set(session["methods"])  # every pose source has its map
    for name, m in maps["methods"].items():
        assert 0.0 <= m["in_reference"] <= 1.0 and 0.0 <= m["reference_in"] <= 1.0, name
        assert (out / m["png"]).is_file(), name
    score = {k: v["in_reference"] for k, v in maps["methods"].items()}
    # measured: rotary+gyro 1.00 (and 1.00 back), generalized 1.00, rotary 0.50 (the tracks'
    # slip turns its walls: every wall of the arena drawn twice); icp 0.82-0.93 (its heading
    # error, 1-10° here, turns the far walls by several cells)
    assert maps["methods"]["rotary+gyro"]["reference_in"] > 0.95
    assert score["rotary+gyro"] > 0.95 and score["generalized"] > 0.9
    assert score["rotary"] < 0.8 and score["icp"] > score["rotary"]
    # the third paper's experiment: each SLAM method from each odometry input
    rows = {(r["method"], r["odometry"]): r for r in session["slam_experiment"]["rows"]}
    assert set(rows) == {(m, od) for m in ("slam-rbpf", "slam-graph") for od, _ in INPUTS}
    for (m, od), r in rows.items():
        assert r["skipped"] is None and r["map_in_reference"] is not None, (m, od)
        # the LiDAR-only runs are the methods of the main table, not run twice
        if od == "none":
            assert r["ate_rmse_m"] == pytest.approx(session["methods"][m]["ate_rmse_m"])
        else:
            assert r["odometry_ate_rmse_m"] == session["methods"][od]["ate_rmse_m"]
    # measured: the IMU alone 12 cm, the wheels alone 16 cm; SLAM from them 0.5-1.5 cm, maps >= 98 %
    for m in ("slam-rbpf", "slam-graph"):
        for od in ("imu", "rotary"):
            assert rows[m, od]["ate_rmse_m"] < 0.25 * rows[m, od]["odometry_ate_rmse_m"], (m, od)
        assert rows[m, "rotary"]["map_in_reference"] > maps["methods"]["rotary"]["in_reference"]
    slam_maps = session["slam_experiment"]["maps"]["methods"]
    assert set(slam_maps) == {f"{m} from {dict(INPUTS)[od]}" for m, od in rows}
    # timings are not results: the runs' CPU seconds are in timings.json, not results.json
    assert "cpu_s" not in json.dumps(session)
    (timed,) = json.loads((out / "timings.json").read_text())["sessions"]
    assert {(r["method"], r["odometry"]) for r in timed["slam_experiment"]} == {
        k for k in rows if k[1] != "none"
    }
    assert all(r["cpu_s"] > 0 for r in timed["slam_experiment"])
    html = (out / "report.html").read_text()
    # bars, the best few, error over, pose over time, RPE, one per method; a map from the
    # ground truth, one per method, one per SLAM experiment's run
    _check_images(html, 5 + len(METHODS), 1 + len(maps["methods"]) + len(slam_maps))
    _check_methods(session, out, folders["loop"], html)
    assert "SLAM from each odometry input" in html
    for name in slam_maps:
        assert f'alt="SLAM map: {name}"' in html
    assert "Occupancy-grid maps from the LiDAR scans" in html
    for name in ("reference", *maps["methods"]):
        assert f'alt="map: {name}"' in html
    ref = cv2.imread(str(out / maps["reference"]["png"]), cv2.IMREAD_COLOR)
    assert ref is not None and ref.shape[1] >= 600
    # one extent for every map: the pictures are the same size, side by side
    shapes = {cv2.imread(str(out / m["png"])).shape for m in maps["methods"].values()}
    assert shapes == {ref.shape}
    assert (ref.max(axis=2) < 40).mean() > 0.005  # black walls
    hsv = cv2.cvtColor(ref, cv2.COLOR_BGR2HSV)
    assert ((hsv[:, :, 1] > 120) & (hsv[:, :, 2] > 120)).mean() > 0.0005  # the red path
    # a session without LiDAR has no map section
    p = station(
        "process", str(folders["nolidar"]), "--slam-experiment", "-o", str(tmp_path / "plain"),
        timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    (plain,) = json.loads((tmp_path / "plain" / "results.json").read_text())["sessions"]
    assert plain["maps"] is None and "icp" in plain["skipped"]
    assert "Occupancy-grid" not in (tmp_path / "plain" / "report.html").read_text()
    assert plain["slam_experiment"] is None
    assert "SLAM from each" not in (tmp_path / "plain" / "report.html").read_text()
    # --methods (what runs is the first test's): a name that is none is refused in one line
    p = station("process", str(folders["loop"]), "--methods", "rotary,bogus", "-o", str(tmp_path))
    assert p.returncode == 2 and "unknown odometry method 'bogus'" in p.stderr
    assert "Traceback" not in p.stderr
