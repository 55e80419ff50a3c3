"""The LiDAR odometry methods (icp, generalized) on a simulated session and on the real ACES log.

The simulated session drives a loop that stays inside the simulator's
3 x 1.5 m arena (its LiDAR sees through a wall the robot crosses, which no
scan matcher survives) and starts and ends standing still, so that the gyro
bias of ``generalized`` is estimated. Bounds are measured values with margin:
over seeds 1-5 of this loop, icp's ATE was 1.6-2.3 cm (largest error
5.1-7.4 cm), generalized's 1.5-2.1 cm (5.6-7.7 cm), rotary's 16 cm.
"""

from __future__ import annotations

import gzip
import inspect
import json
import math
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest

from odomlab_testkit.sessions import Sim, SimSessions
from shared.session import read_manifest
from shared.trajectory import Trajectory, read_tum
from station.lidar import icp as icp_module
from station.lidar import odometry as lidar_odometry
from station.lidar.carmen import read_carmen, scan_times_ns
from station.lidar.grid import load_map_server, map_agreement
from station.odometry import METHODS, OdometryError, load_source
from station.odometry.errors import errors
from station.odometry.lidar_methods import ICP_DEFAULTS, ICP_METHODS, MODES
from station.odometry.source import OdometryInput
from station.odometry.tracks import OdometryWarning
from tests.conftest import need, station

CARMEN = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"
ACES = CARMEN / "aces-corrected.log.gz"
CSAIL = CARMEN / "csail-corrected.log.gz"

#: (linear m/s, angular rad/s, seconds): out, turn, arc, back along the arc, turn back
LOOP = [
    (0.0, 0.0, 2.0),
    (0.25, 0.0, 3.0),
    (0.0, 1.0, 2.5),
    (0.25, 0.4, 5.0),
    (0.0, 0.0, 0.5),
    (-0.25, -0.4, 5.0),
    (0.0, -1.0, 2.5),
    (-0.25, 0.0, 2.0),
    (0.0, 0.0, 2.0),
]
CONFIGS = {
    "loop": '[devices.camera]\nbackend = "none"\n',
    "nolidar": '[devices.camera]\nbackend = "none"\n[devices.lidar]\nbackend = "none"\n',
}


#: the loop (with LiDAR) and a short one without: also test_report's maps sessions
LOOP_SESSIONS = {
    name: Sim(25.0 if name == "loop" else 5.0, camera=False, script=tuple(LOOP), config=config)
    for name, config in CONFIGS.items()
}


@pytest.fixture(scope="module")
def sessions(sim_sessions: SimSessions) -> dict[str, Path]:
    return sim_sessions.many(LOOP_SESSIONS)


@pytest.fixture(scope="module")
def loop(sessions: dict[str, Path]) -> OdometryInput:
    return load_source(sessions["loop"])


def _one_line_error(r: subprocess.CompletedProcess[str]) -> str:
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stdout == ""
    return r.stderr


# -- the registry -----------------------------------------------------------------------------


def test_icp_and_generalized_are_registered_with_the_scan_matchers_defaults() -> None:
    assert {"icp", "generalized"} <= set(METHODS)
    # the parameters' defaults are written out (no scipy import for encoder runs): still equal?
    signature = inspect.signature(lidar_odometry.icp_odometry).parameters
    for name, value in ICP_DEFAULTS.items():
        assert signature[name].default == value, name
    assert MODES == lidar_odometry.MODES and ICP_METHODS == icp_module.METHODS
    p = METHODS["generalized"].params_for(None)
    assert (p.mode, p.map_scans, p.gate_m, p.fine_gate_m) == ("scan_to_map", 10, 1.0, 0.3)
    assert p.still_min_s == METHODS["rotary+gyro"].params_for(None).still_min_s


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"trim": 1.5}, "trim must be <= 1"),
        ({"fine_gate_m": 2.0}, "must not exceed gate_m"),
        ({"mode": "scan_to_mop"}, "mode: expected one of scan_to_scan, scan_to_map"),
        ({"map_scans": 0}, "map_scans: must be > 0"),
    ],
)
def test_bad_icp_parameters_are_refused_before_matching(
    loop: OdometryInput, overrides: dict[str, object], message: str
) -> None:
    m = METHODS["icp"]
    with pytest.raises(OdometryError, match=message):
        m.run(loop, m.params_for(loop, overrides, "p.toml"))


# -- a simulated session ----------------------------------------------------------------------


def test_scans_are_read_on_first_use(sessions: dict[str, Path]) -> None:
    d = load_source(sessions["loop"])
    assert "scans" not in vars(d)  # the encoder methods never pay for reading them
    expected = read_manifest(sessions["loop"]).counts.lidar_scans
    assert len(d.scans) == expected > 150
    assert np.all(np.diff(d.scan_t_ns) > 0)
    assert len(load_source(sessions["nolidar"]).scans) == 0


def test_icp_and_generalized_follow_the_true_path(loop: OdometryInput) -> None:
    truth = loop.truth
    assert truth is not None
    rotary = errors(METHODS["rotary"].run(loop), truth)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", OdometryWarning)
        runs = {name: METHODS[name].run(loop) for name in ("icp", "generalized")}
    assert not [w for w in caught if issubclass(w.category, OdometryWarning)]  # bias estimated
    assert len(loop.derived) == 1  # generalized reused icp's scan matching
    for name, traj in runs.items():
        assert len(traj) == len(loop) and np.array_equal(traj.t_ns, loop.t_ns), name
        assert (traj.x[0], traj.y[0], traj.theta[0]) == (0.0, 0.0, 0.0), name
        e = errors(traj, truth)
        print(f"{name}: {e}")
        assert e.compared == len(loop)
        assert e.ate_m < 0.05 and e.max_m < 0.15, f"{name}: {e}"
        # scan matching does not see the tracks slip
        assert e.ate_m < rotary.ate_m / 3, f"{name}: {e} vs rotary {rotary}"
    # generalized's heading is the bias-corrected gyro's: measured 0.1° at the end
    final = errors(runs["generalized"], truth).final_heading_rad
    assert abs(math.degrees(final)) < 1.0


def test_lidar_methods_refuse_a_session_without_scans(sessions: dict[str, Path]) -> None:
    d = load_source(sessions["nolidar"])
    folder = sessions["nolidar"].name  # the message names the session
    for name in ("icp", "generalized"):
        with pytest.raises(OdometryError, match=rf"{folder}: .* needs LiDAR scans, the source has"):
            METHODS[name].run(d)


# -- the real ACES log ------------------------------------------------------------------------


def test_cli_icp_on_a_carmen_log_writes_one_pose_per_scan(tmp_path: Path) -> None:
    log = read_carmen(need(ACES))
    out = tmp_path / "aces_icp.tum"
    r = station("odometry", str(ACES), "--method", "icp", "-o", str(out))
    assert r.returncode == 0, r.stderr
    assert "vs the log's corrected poses: ATE" in r.stdout
    traj = read_tum(out)
    t = scan_times_ns(log.scans)
    assert len(traj) == len(log.scans) == 440
    assert np.max(np.abs(traj.t_ns - t)) <= 1_000  # TUM keeps the times to the microsecond
    assert (traj.x[0], traj.y[0], traj.theta[0]) == (0.0, 0.0, 0.0)
    p = np.array([s.pose for s in log.scans])
    ref = Trajectory(traj.t_ns, p[:, 0], p[:, 1], np.unwrap(p[:, 2]))
    e = errors(traj, ref)
    # measured ATE 0.51 m over the log's 323 m (the corrected poses are a SLAM result,
    # with loop closures that chained matching cannot have)
    assert e.ate_m < 1.0, e
    step_t, step_r = [], []
    for k in range(1, len(traj)):
        a = lidar_odometry.relative(log.scans[k - 1].pose, log.scans[k].pose)  # type: ignore[arg-type]
        b = lidar_odometry.relative(
            (traj.x[k - 1], traj.y[k - 1], traj.theta[k - 1]), (traj.x[k], traj.y[k], traj.theta[k])
        )
        step_t.append(math.hypot(a[0] - b[0], a[1] - b[1]))
        step_r.append(abs(math.degrees(math.remainder(a[2] - b[2], 2 * math.pi))))
    # measured median 0.028 m and 0.23° per scan
    assert float(np.median(step_t)) < 0.04 and float(np.median(step_r)) < 0.5
    # and station evaluate takes the log itself as the reference, pairing every scan
    ev = station("evaluate", str(ACES), str(out), "--json")
    assert ev.returncode == 0, ev.stderr
    doc = json.loads(ev.stdout)
    assert doc["matched"] == 440
    assert doc["ate"]["rmse"] == pytest.approx(e.ate_m, rel=1e-3)


def test_cli_generalized_on_a_carmen_log_names_the_missing_imu() -> None:
    err = _one_line_error(station("odometry", str(need(ACES)), "--method", "generalized"))
    assert str(ACES) in err and "needs IMU samples, the source has none" in err


def test_cli_bad_carmen_logs_are_one_line(tmp_path: Path) -> None:
    good = "FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 1.5 host 1.5\n"
    bad = tmp_path / "bad.log"
    bad.write_text(f"# a comment\n{good}FLASER 3 1.0 oops 3.0 0 0 0 0 0 0 2.5 host 2.5\n")
    err = _one_line_error(station("odometry", str(bad), "--method", "icp"))
    assert f"{bad}:3: bad FLASER line" in err
    cut = tmp_path / "cut.log.gz"
    lines = "".join(
        f"FLASER 3 {k % 7}.{k} {k % 5}.{k} 3.0 0 0 0 0 0 0 {k}.5 host {k}.5\n" for k in range(500)
    )
    whole = gzip.compress(lines.encode())
    cut.write_bytes(whole[: len(whole) // 2])  # a download that stopped half-way
    err = _one_line_error(station("odometry", str(cut), "--method", "icp"))
    assert f"{cut}: cannot read the log" in err
    tum = tmp_path / "x.tum"
    tum.write_text("1.0 0 0 0 0 0 0 1\n")
    err = _one_line_error(station("odometry", str(tum), "--method", "icp"))
    assert "neither a session folder nor a CARMEN log" in err


def test_cli_map_of_a_log_pairs_tum_poses_with_the_scans(tmp_path: Path) -> None:
    """CSAIL's stamps have 10 s resolution: poses pair with scans by scan_times_ns, not stamps."""
    log = need(CSAIL)
    poses = tmp_path / "csail.tum"
    assert station("import", "carmen", str(log), "--poses", str(poses)).returncode == 0
    own, from_tum = tmp_path / "own", tmp_path / "tum"
    r = station("map", str(log), "-o", str(own))
    assert r.returncode == 0, r.stderr
    r = station("map", str(log), "--poses", str(poses), "-o", str(from_tum))
    assert r.returncode == 0, r.stderr
    # the log's own poses, through a TUM file (microseconds, a quaternion): the same map, but
    # for cells a rounding error tips over (paired by stamp, most scans got another's pose)
    a, b = map_agreement(load_map_server(own / "map.yaml"), load_map_server(from_tum / "map.yaml"))
    print(f"CSAIL map via TUM: {a:.4f}, {b:.4f}")
    assert a > 0.99 and b > 0.99
