"""Odometry methods on simulated sessions whose true motion is known.

The sessions are made by the real ``robotd simulate --no-camera`` (all of them
at once, in parallel processes, once per module). Two robots:

- *no slip*: the simulator's tracks neither skid (icr_base = 1, icr_per_rad_s
  = 0) nor slip (longitudinal_slip = slip_noise = 0), and its IMU is
  noiseless. Kinematics with the simulator's own track parameters must then
  reproduce the true path, up to the quantization of the encoder counts: a
  rotary count is q_r = 2 pi 0.03 / 80 = 2.36 mm of track, an optical one
  q_o = 4.71 mm. A heading from counts is off by less than 2 q / B (each
  track's count is floored), 0.75° rotary, 1.5° optical, and a side of the
  square driven after such a turn is off sideways by that times its length.
- *default*: the simulator's slip model (effective track width = track_width
  * (1.15 + 0.12 |w_tracks|), 2 % forward slip) and IMU noise.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from odomlab_testkit.sessions import Sim, SimSessions
from shared.session import read_manifest
from shared.trajectory import Trajectory, read_tum, write_tum
from station.odometry import METHODS, load_source
from station.odometry.calibrated import fit
from station.odometry.errors import anchored, errors
from station.odometry.source import OdometryInput
from tests.conftest import station

ROTARY_Q = 2 * math.pi * 0.03 / 80
OPTICAL_Q = 2 * math.pi * 0.03 / 40
TRACK = 0.36

NO_SLIP = """
[devices.camera]
backend = "none"
[devices.lidar]
backend = "none"
[sim.robot]
icr_base = 1.0
icr_per_rad_s = 0.0
longitudinal_slip = 0.0
slip_noise = 0.0
[sim.imu]
gyro_noise = 0.0
gyro_bias_sigma = 0.0
gyro_bias_walk = 0.0
accel_noise = 0.0
accel_bias_sigma = 0.0
accel_bias_walk = 0.0
"""
DEFAULT = '[devices.camera]\nbackend = "none"\n[devices.lidar]\nbackend = "none"\n'

STILL = (0.0, 0.0, 2.0)
TURN_RATE = 1.0  # rad/s, commanded: the tracks' (v_R - v_L) / B, what the slip model takes
SQUARE = [(0.3, 0.0, 0.8 / 0.3), (0, 0, 0.5), (0.0, TURN_RATE, math.pi / 2), (0, 0, 0.5)] * 4
CAL_LAP = [
    (0.3, 0.0, 3.0),
    (0, 0, 0.5),
    (0.0, TURN_RATE, 2 * math.pi),
    (0, 0, 0.5),
    (-0.3, 0.0, 3.0),
    (0, 0, 0.5),
    (0.0, -TURN_RATE, 2 * math.pi),
    (0, 0, 0.5),
]
#: name -> (config, segments (linear, angular, duration), session seconds)
SESSIONS = {
    "ns_line": (NO_SLIP, [STILL, (0.3, 0.0, 5.0)], 9.0),
    "ns_turn": (NO_SLIP, [STILL, (0.0, TURN_RATE, 2 * math.pi)], 10.0),
    "ns_square": (NO_SLIP, [STILL, *SQUARE], 25.0),
    "turn": (DEFAULT, [STILL, (0.0, TURN_RATE, 2 * math.pi)], 10.0),
    "fwdback": (DEFAULT, [STILL, (0.3, 0.0, 4.0), (0, 0, 0.5), (-0.3, 0.0, 4.0)], 12.0),
    "cal": (DEFAULT, [STILL, *CAL_LAP, *CAL_LAP], 45.0),
    "square": (DEFAULT, [STILL, *SQUARE], 32.0),
}


@pytest.fixture(scope="module")
def sessions(sim_sessions: SimSessions) -> dict[str, Path]:
    # a script ends in a standstill: when it just stops, the robot drives on until the deadman
    sims = {
        name: Sim(duration, camera=False, script=(*segments, STILL), config=config)
        for name, (config, segments, duration) in SESSIONS.items()
    }
    return sim_sessions.many(sims)


@pytest.fixture(scope="module")
def data(sessions: dict[str, Path]) -> dict[str, OdometryInput]:
    return {name: load_source(path) for name, path in sessions.items()}


def _truth(d: OdometryInput) -> Trajectory:
    assert d.truth is not None
    return d.truth


def _run(name: str, d: OdometryInput, **overrides: object) -> Trajectory:
    m = METHODS[name]
    return m.run(d, m.params_for(d, dict(overrides)))


# -- the registry -----------------------------------------------------------------------------


def test_registry_names_describes_and_parametrises_every_method() -> None:
    assert set(METHODS) == {
        "rotary",
        "optical",
        "imu",
        "rotary+gyro",
        "optical+gyro",
        "ekf",
        "calibrated",
        "icp",
        "generalized",
        "slam-graph",
        "slam-rbpf",
    }
    for name, m in METHODS.items():
        assert m.name == name and m.description and "\n" not in m.description
        m.params_for(None)  # the built-in defaults are valid
    assert "set-point" in METHODS["optical"].description  # where the direction comes from


def test_parameters_come_from_the_sessions_config(tmp_path: Path) -> None:
    """A session recorded with other geometry is processed with that geometry."""
    d = OdometryInput(
        name="s",
        config={"sim": {"robot": {"track_width": 0.5, "sprocket_radius": 0.04}}},
        simulated=True,
        t_ns=np.zeros(1, dtype=np.int64),
        channels=(),
        enc_t=np.zeros(0, dtype=np.int64),
        enc_counts=np.zeros((0, 0)),
        imu_t=np.zeros(0, dtype=np.int64),
        gyro=np.zeros((0, 3)),
        accel=np.zeros((0, 3)),
        drive_left=np.zeros(1),
        drive_right=np.zeros(1),
        truth=None,
    )
    p = METHODS["rotary"].params_for(d)
    assert (p.track_width, p.sprocket_radius, p.rotary_counts_per_rev) == (0.5, 0.04, 80)
    real = replace(d, simulated=False, config={"drive": {"track_width": 0.41}})
    assert METHODS["rotary"].params_for(real).track_width == 0.41
    assert METHODS["rotary"].params_for(d, {"track_width": 0.3}).track_width == 0.3


# -- no slip: the true path, to the encoders' quantization ---------------------------------------

#: method -> (largest position error along the path, final heading error), no-slip robot.
#: Rotary-based: a count is 2.36 mm and a counted heading is within 0.75°; measured at most
#: 2.5 mm / 0.37°. Optical counts are twice as coarse, and their heading error (up to 1.5°,
#: measured 1.1°) swings the square's sides: measured 20.5 mm (optical), 9.4 mm (+gyro).
#: The noiseless gyro and accelerometer integrate to 2 mm (imu) and 0.01°.
NO_SLIP_BOUNDS = {
    "rotary": (0.005, 0.75),
    "optical": (0.030, 1.5),
    "imu": (0.005, 0.05),
    "rotary+gyro": (0.005, 0.05),
    "optical+gyro": (0.015, 0.05),
    "ekf": (0.005, 0.05),
    "calibrated": (0.005, 0.75),
}


@pytest.mark.parametrize("session", ["ns_line", "ns_turn", "ns_square"])
def test_every_method_reproduces_the_true_path_without_slip(
    data: dict[str, OdometryInput], session: str
) -> None:
    d = data[session]
    truth = _truth(d)
    # the calibration fitted on the no-slip square finds the physical geometry again
    cal = fit(
        data["ns_square"], _truth(data["ns_square"]), METHODS["calibrated"].params_for(d), "t"
    )
    assert cal.params.track_width == pytest.approx(TRACK, rel=0.005)
    assert cal.params.scale_left == pytest.approx(1.0, abs=0.005)
    assert cal.params.scale_right == pytest.approx(1.0, abs=0.005)
    for name, (max_m, max_deg) in NO_SLIP_BOUNDS.items():
        m = METHODS[name]
        traj = m.run(d, cal.params if name == "calibrated" else m.params_for(d))
        assert len(traj) == len(d) and np.array_equal(traj.t_ns, d.t_ns)
        e = errors(traj, truth)
        assert e.compared == len(d)
        assert e.max_m < max_m, f"{name} on {session}: {e}"
        assert abs(math.degrees(e.final_heading_rad)) < max_deg, f"{name} on {session}: {e}"
    # and the sessions did what they say
    turned = math.degrees(truth.theta[-1] - truth.theta[0])
    moved = truth.path_length()
    expect = {"ns_line": (0.0, 1.5), "ns_turn": (360.0, 0.0), "ns_square": (360.0, 3.2)}[session]
    assert turned == pytest.approx(expect[0], abs=3) and moved == pytest.approx(expect[1], abs=0.05)


# -- slip -----------------------------------------------------------------------------------------


def test_slip_makes_rotary_kinematics_overestimate_an_on_the_spot_turn(
    data: dict[str, OdometryInput],
) -> None:
    d = data["turn"]
    truth = _truth(d)
    true_turn = truth.theta[-1] - truth.theta[0]
    rotary = _run("rotary", d)
    # the tracks say a full turn; the body turned 1 / chi of it, chi = 1.15 + 0.12 * 1 rad/s
    chi = 1.15 + 0.12 * TURN_RATE
    # (a full turn to a percent: commands go at 20 Hz, so a segment lasts whole periods)
    assert rotary.theta[-1] == pytest.approx(2 * math.pi, rel=0.01)
    assert rotary.theta[-1] / true_turn == pytest.approx(chi, rel=0.02)
    # the gyro sees the body: within a degree
    gyro = _run("rotary+gyro", d)
    assert gyro.theta[-1] == pytest.approx(true_turn, abs=math.radians(1))


def test_optical_odometry_takes_the_direction_from_the_commands(
    data: dict[str, OdometryInput],
) -> None:
    d = data["fwdback"]
    truth = _truth(d)
    optical = anchored(_run("optical", d), truth)
    rotary = anchored(_run("rotary", d), truth)
    far = int(np.argmax(truth.x))
    # out 1.2 m and back: counted forward both ways it would end 2.4 m out
    assert truth.x[far] - truth.x[0] == pytest.approx(1.2, abs=0.05)
    assert abs(truth.x[-1] - truth.x[0]) < 0.03  # the forward slip varies
    assert optical.x[far] == pytest.approx(truth.x[far], abs=0.03)
    assert abs(optical.x[-1] - truth.x[-1]) < 0.03  # the 2 % slip, out and back
    # the signed rotary encoder agrees to a count: no count went the wrong way
    assert np.max(np.abs(optical.x - rotary.x)) < OPTICAL_Q + ROTARY_Q
    # the bare set-points (no motor lag) still give the direction, a little late at reversals
    plain = anchored(_run("optical", d, sign_lag_s=0.0), truth)
    assert abs(plain.x[-1] - truth.x[-1]) < 0.05


# -- calibration ----------------------------------------------------------------------------------


def test_calibration_recovers_the_effective_track_width_and_improves_the_ate(
    data: dict[str, OdometryInput], sessions: dict[str, Path]
) -> None:
    cal_data = data["cal"]
    robot = read_manifest(sessions["cal"]).config["sim"]["robot"]
    # the slip model at the calibration's one turn rate (the tracks' rate, as commanded)
    expected = robot["track_width"] * (robot["icr_base"] + robot["icr_per_rad_s"] * TURN_RATE)
    assert expected == pytest.approx(0.4572)
    nominal = METHODS["calibrated"].params_for(cal_data)
    c = fit(cal_data, _truth(cal_data), nominal, "sim truth")
    assert c.params.track_width == pytest.approx(expected, rel=0.02)
    assert c.track_turn_rate == pytest.approx(TURN_RATE, rel=0.05)
    for s in (c.params.scale_left, c.params.scale_right):  # 2 % forward slip
        assert s == pytest.approx(1 - robot["longitudinal_slip"], abs=0.01)
    assert c.after.ate_m < c.before.ate_m / 20
    # applied to another session (turning at the same rate): ATE and final error improve
    other = data["square"]
    before = errors(_run("rotary", other), _truth(other))
    after = errors(METHODS["calibrated"].run(other, c.params), _truth(other))
    assert before.ate_m > 0.1
    assert after.ate_m < before.ate_m / 5
    assert after.final_m < before.final_m / 5


# -- the IMU alone --------------------------------------------------------------------------------


def test_imu_only_drifts_but_its_gyro_heading_holds(data: dict[str, OdometryInput]) -> None:
    d = data["square"]
    truth = _truth(d)
    imu = anchored(_run("imu", d), truth)
    t = (d.t_ns - d.t_ns[0]) / 1e9
    err = np.hypot(imu.x - truth.x, imu.y - truth.y)
    early, late = err[t <= 10].mean(), err[(t >= 20) & (t <= 30)].mean()
    assert late > 0.05 and late > 3 * early, (early, late)
    heading = np.degrees(np.abs(imu.theta - truth.theta))[t <= 30]
    assert heading.max() < 3.0
    # the robot turned four times meanwhile: the gyro was not just idle
    assert truth.theta[-1] - truth.theta[0] > math.radians(250)


# -- the command line -----------------------------------------------------------------------------


def test_cli_lists_the_methods() -> None:
    r = station("odometry", "--list")
    assert r.returncode == 0, r.stderr
    listed = [line.split()[0] for line in r.stdout.splitlines() if line.strip()]
    assert set(METHODS) <= set(listed)
    r = station("odometry", "--list", "--method", "ekf")
    assert r.returncode == 0 and "encoder_window_s = 0.05" in r.stdout


def test_cli_writes_a_tum_file_with_one_pose_per_record(
    sessions: dict[str, Path], data: dict[str, OdometryInput], tmp_path: Path
) -> None:
    out = tmp_path / "rotary.tum"
    r = station("odometry", str(sessions["square"]), "--method", "rotary", "-o", str(out))
    assert r.returncode == 0, r.stderr
    traj = read_tum(out)
    d = data["square"]
    assert len(traj) == read_manifest(sessions["square"]).counts.records == len(d)
    assert np.array_equal(traj.t_ns, d.t_ns)
    expected = _run("rotary", d)
    assert np.allclose(traj.x, expected.x) and np.allclose(traj.y, expected.y)
    assert "ATE" in r.stdout  # compared with the simulation truth
    summary = station("odometry", str(sessions["square"]), "--method", "rotary+gyro")
    assert summary.returncode == 0 and "rotary+gyro on" in summary.stdout


def test_cli_calibrates_saves_and_applies(sessions: dict[str, Path], tmp_path: Path) -> None:
    gt = tmp_path / "cal_gt.tum"
    cal = load_source(sessions["cal"])
    write_tum(_truth(cal), gt)  # a ground-truth file, as the camera pipeline writes one
    saved = tmp_path / "cal.toml"
    r = station(
        "odometry",
        str(sessions["square"]),
        "--method",
        "calibrated",
        "--calibration-session",
        str(sessions["cal"]),
        "--calibration-gt",
        str(gt),
        "--save-calibration",
        str(saved),
        "-o",
        str(tmp_path / "a.tum"),
    )
    assert r.returncode == 0, r.stderr
    assert "effective track width 0.45" in r.stdout and "before" in r.stdout
    r = station(
        "odometry", str(sessions["square"]), "--method", "calibrated", "--params", str(saved)
    )
    assert r.returncode == 0, r.stderr
    r = station(
        "odometry",
        str(sessions["square"]),
        "--method",
        "calibrated",
        "--params",
        str(saved),
        "-o",
        str(tmp_path / "b.tum"),
    )
    a, b = read_tum(tmp_path / "a.tum"), read_tum(tmp_path / "b.tum")
    assert np.array_equal(a.x, b.x) and np.array_equal(a.theta, b.theta)


@pytest.mark.parametrize(
    ("params", "args", "message"),
    [
        (None, ["--method", "nope"], "unknown odometry method 'nope'"),
        ("track_width = 0.4\nwheel = 1\n", ["--method", "rotary"], "wheel: unknown parameter"),
        ("track_width = \n", ["--method", "rotary"], "not valid TOML"),
        ('track_width = "wide"\n', ["--method", "rotary"], "track_width: expected a number"),
        ("track_width = -0.3\n", ["--method", "rotary"], "track_width: must be > 0"),
        (None, ["--method", "calibrated"], "no calibration"),
    ],
)
def test_cli_errors_are_one_line(
    sessions: dict[str, Path], tmp_path: Path, params: str | None, args: list[str], message: str
) -> None:
    extra = []
    if params is not None:
        (tmp_path / "p.toml").write_text(params)
        extra = ["--params", str(tmp_path / "p.toml")]
    r = station("odometry", str(sessions["turn"]), *args, *extra)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert message in r.stderr
    assert r.stdout == ""
