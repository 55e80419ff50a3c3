"""The learned odometry (station.learned): data split, model file, CLI, and that it learns.

Three short simulated sessions (no camera): two to train on, a third, with a
different seed, held out for testing. Training uses one torch thread: these
networks are too small for a second one to help, and on a busy two-core
machine a second thread can make a test many times slower.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip(
    "torch", reason="PyTorch is not installed (pip install 'odomlab[learned]'; make test has it)"
)

from odomlab_testkit.sessions import Sim, SimSessions  # noqa: E402
from shared.session import SessionReader  # noqa: E402
from shared.trajectory import Trajectory  # noqa: E402
from station.learned import (  # noqa: E402
    SENSOR_SETS,
    LearnedModel,
    ModelFileError,
    OverlapError,
    SessionData,
    TrainConfig,
    build_samples,
    cut_paths,
    evaluate_paths,
    load_model,
    load_session_data,
    predict_trajectory,
    rollout,
    save_model,
    sensor_inputs,
    train,
)
from station.learned.model import input_names, state_inputs, to_target, to_world  # noqa: E402
from tests.conftest import station  # noqa: E402

CFG = TrainConfig(epochs=200, batch_size=256, threads=1, seed=0)


@pytest.fixture(scope="module")
def sessions(sim_sessions: SimSessions) -> dict[str, Path]:
    runs = (("train_a", 11, 60), ("train_b", 12, 60), ("test", 13, 150))
    return sim_sessions.many({name: Sim(t, camera=False, seed=seed) for name, seed, t in runs})


@pytest.fixture(scope="module")
def data(sessions: dict[str, Path]) -> dict[str, SessionData]:
    return {k: load_session_data(v) for k, v in sessions.items()}


@pytest.fixture(scope="module")
def body_model(data: dict[str, SessionData]) -> LearnedModel:
    return train([data["train_a"], data["train_b"]], "rotary", "body", CFG)


@pytest.fixture(scope="module")
def paper_model(data: dict[str, SessionData]) -> LearnedModel:
    return train([data["train_a"], data["train_b"]], "rotary", "paper", CFG)


# -- the data and the two frames -------------------------------------------------------------


def test_session_data_is_one_row_per_record_with_the_simulation_truth(
    sessions: dict[str, Path], data: dict[str, SessionData]
) -> None:
    reader = SessionReader(sessions["test"])
    records = reader.records()
    d = data["test"]
    assert len(d) == len(records) == 1500
    assert [r.t_ns for r in records] == d.t_ns.tolist()
    k = 700
    assert records[k].encoders is not None
    assert d.counts[k].tolist() == records[k].encoders.counts  # the rotary/optical order
    s = sensor_inputs(d, "rotary")
    c = records[k].encoders.counts
    prev = records[k - 1].encoders.counts
    assert s[k].tolist() == [c[0] - prev[0], c[1] - prev[1], (d.t_ns[k] - d.t_ns[k - 1]) / 1e9]
    assert np.isnan(s[0]).all()  # no previous record
    truth = reader.sim_truth()
    assert truth is not None
    np.testing.assert_allclose(d.gt[:, 0], truth.x)
    np.testing.assert_allclose(np.cos(d.gt[:, 2]), np.cos(truth.theta), atol=1e-12)


@pytest.mark.parametrize("variant", ["paper", "body"])
def test_samples_are_teacher_forced_ground_truth_steps(
    data: dict[str, SessionData], variant: str
) -> None:
    d = data["train_a"]
    s = build_samples([d], "rotary+imu", variant)
    width = 2 + 6 + 1 + (3 if variant == "paper" else 2)  # counts, IMU, dt, previous state
    assert s.inputs.shape[1] == len(input_names("rotary+imu", variant)) == width
    assert s.seq[0] == 2 and len(s) == len(d) - 2
    g = d.gt
    k = s.seq
    heading = torch.from_numpy(g[k - 1, 2])
    # the target, back in the world frame, is the true step k-1 -> k
    world = to_world(variant, torch.from_numpy(s.targets), heading).numpy()
    np.testing.assert_allclose(world[:, :2], g[k, :2] - g[k - 1, :2], atol=1e-12)
    np.testing.assert_allclose(world[:, 2], g[k, 2] - g[k - 1, 2], atol=1e-9)
    # the previous-state inputs are the true motion k-2 -> k-1 (and heading, for the paper's)
    state = s.inputs[:, -3:] if variant == "paper" else s.inputs[:, -2:]
    expect = state_inputs(variant, torch.from_numpy(g[k - 1, :2] - g[k - 2, :2]), heading)
    np.testing.assert_allclose(state, expect.numpy(), atol=1e-12)
    if variant == "body":
        # forward motion is along the heading: for a robot that does not skid
        # sideways much, |sideways| is a small part of the step
        step = np.hypot(s.targets[:, 0], s.targets[:, 1])
        moving = step > 0.005
        assert np.median(np.abs(s.targets[moving, 1]) / step[moving]) < 0.2
    d_round = to_target(variant, torch.from_numpy(world), heading).numpy()
    np.testing.assert_allclose(d_round, s.targets, atol=1e-12)


# -- the data split ---------------------------------------------------------------------------


def test_training_never_sees_the_test_session(
    data: dict[str, SessionData], body_model: LearnedModel
) -> None:
    used = body_model.trained_on()
    keys = {u["key"] for u in used}
    assert keys == {data["train_a"].key, data["train_b"].key}
    assert data["test"].key not in keys
    assert sum(u["samples"] for u in used) == body_model.config["samples"]
    samples = build_samples([data["train_a"], data["train_b"]], "rotary", "body")
    assert len(samples) == body_model.config["samples"]
    assert set(np.unique(samples.session).tolist()) == {0, 1}
    # a test on training records is refused, not silently reported
    with pytest.raises(OverlapError, match="overlap the training records"):
        evaluate_paths(body_model, [data["train_a"]])


def test_parts_of_one_session_split_by_records(data: dict[str, SessionData]) -> None:
    d = data["test"]
    first, rest = d.part(0, 900), d.part(900, len(d))
    model = train([first], "rotary", "body", TrainConfig(epochs=2, batch_size=512, threads=1))
    (used,) = model.trained_on()
    assert (used["first_seq"], used["last_seq"]) == (0, 899)
    samples = build_samples([first], "rotary", "body")
    assert samples.records_used(0).max() < rest.seq[0]
    assert len(evaluate_paths(model, [rest]).paths) == 1  # 600 records: one 500-sample path
    with pytest.raises(OverlapError):
        evaluate_paths(model, [d.part(850, len(d))])


def test_paths_are_the_papers_500_samples_and_skip_gaps(data: dict[str, SessionData]) -> None:
    d = data["test"]
    assert cut_paths(d) == [(0, 500), (500, 1000), (1000, 1500)]
    gt = d.gt.copy()
    gt[620] = np.nan  # a frame without a ground-truth pose
    holed = dataclasses.replace(d, gt=gt)
    assert cut_paths(holed) == [(0, 500), (621, 1121)]


# -- learning ---------------------------------------------------------------------------------


def test_rotary_network_beats_trivial_baselines_on_held_out_paths(
    data: dict[str, SessionData], body_model: LearnedModel
) -> None:
    test = [data["test"]]
    net = evaluate_paths(body_model, test)
    zero = evaluate_paths("zero", test)
    constant = evaluate_paths("constant", test)
    assert len(net.paths) == len(zero.paths) == 3
    assert [p.start_seq for p in net.paths] == [p.start_seq for p in zero.paths]
    # standing still is the strong baseline in a 3 m x 1.5 m arena
    assert net.mean_error_m < 0.8 * zero.mean_error_m
    assert net.mean_error_m < 0.5 * constant.mean_error_m
    assert net.ate_rmse_m < zero.ate_rmse_m
    assert all(p.path_length_m > 1.0 for p in net.paths)  # the paths are real drives


def test_the_robot_frame_variant_beats_the_papers_frame(
    data: dict[str, SessionData], body_model: LearnedModel, paper_model: LearnedModel
) -> None:
    """The comparison the report makes, on the same held-out paths.

    Trained with teacher forcing, the paper's network leans on its "last
    position change" input (at 10 Hz the true last step predicts the next one
    to about a millimetre, better than the quantised counts do), and in the
    roll-out that input is its own output, so its errors compound. In the
    robot's frame the encoders give the forward step directly, and it uses
    them.
    """
    test = [data["test"]]
    paper = evaluate_paths(paper_model, test)
    body = evaluate_paths(body_model, test)
    assert [p.start_seq for p in paper.paths] == [p.start_seq for p in body.paths]
    assert body.mean_error_m < 0.5 * paper.mean_error_m


# -- the model file ---------------------------------------------------------------------------


def test_model_file_round_trips_bit_for_bit(
    tmp_path: Path, data: dict[str, SessionData], body_model: LearnedModel
) -> None:
    path = tmp_path / "m.pt"
    save_model(body_model, path)
    loaded = load_model(path)
    assert (loaded.sensors, loaded.variant) == ("rotary", "body")
    assert loaded.input_names == body_model.input_names
    assert loaded.config == body_model.config
    for name in ("input_mean", "input_std", "output_mean", "output_std", "input_min", "input_max"):
        assert np.array_equal(getattr(loaded.scalers, name), getattr(body_model.scalers, name))
    d = data["test"]
    paths = cut_paths(d)
    sens = np.stack([sensor_inputs(d, "rotary")[a:b] for a, b in paths])
    start = np.stack([d.gt[a : a + 2] for a, _ in paths])
    a = rollout(body_model, sens, start).poses
    b = rollout(loaded, sens, start).poses
    assert np.isfinite(a).all()
    assert a.tobytes() == b.tobytes()


def test_loader_rejects_corrupt_and_foreign_files(tmp_path: Path, body_model: LearnedModel) -> None:
    good = tmp_path / "good.pt"
    save_model(body_model, good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00not a model at all" * 50)
    foreign = tmp_path / "foreign.pt"
    torch.save(body_model.net.state_dict(), foreign)  # a bare state_dict
    for path, what in (
        (truncated, "not a readable model file"),
        (garbage, "not a readable model file"),
        (foreign, "not an odomlab learned-odometry model"),
    ):
        with pytest.raises(ModelFileError, match=what) as e:
            load_model(path)
        assert str(path) in str(e.value)
    with pytest.raises(FileNotFoundError, match="no such model file"):
        load_model(tmp_path / "missing.pt")
    # inconsistent: weights of another shape under a valid header
    payload = torch.load(good, weights_only=True)
    payload["state_dict"]["layers.0.weight"] = torch.zeros(32, 7)
    wrong = tmp_path / "wrong.pt"
    torch.save(payload, wrong)
    with pytest.raises(ModelFileError, match="weights do not fit") as e:
        load_model(wrong)
    assert str(wrong) in str(e.value)


# -- the command line and predict_trajectory ---------------------------------------------------


def test_station_train_writes_a_model_that_predicts_every_record(
    tmp_path: Path, sessions: dict[str, Path], data: dict[str, SessionData]
) -> None:
    out = tmp_path / "rotary.pt"
    r = station(
        "train",
        str(sessions["train_a"]),
        str(sessions["train_b"]),
        "--sensors",
        "rotary",
        "--variant",
        "body",
        "--epochs",
        "50",
        "--batch-size",
        "256",
        "--threads",
        "1",
        "-o",
        str(out),
    )
    assert r.returncode == 0, r.stderr
    assert "rotary (body)" in r.stdout and "trained in" in r.stdout
    model = load_model(out)
    assert (model.sensors, model.variant) == ("rotary", "body")
    assert model.config["epochs"] == 50 and model.config["torch_version"] == str(torch.__version__)
    assert {u["key"] for u in model.trained_on()} == {data["train_a"].key, data["train_b"].key}

    traj = predict_trajectory(model, sessions["test"])
    d = data["test"]
    assert isinstance(traj, Trajectory)
    assert len(traj) == len(d) and traj.t_ns.tolist() == d.t_ns.tolist()
    assert traj.x[:2].tolist() == d.gt[:2, 0].tolist()  # starts at the first two true poses
    assert np.all(np.isfinite(traj.xy))
    # the roll-out uses no ground truth after the first two poses
    two = Trajectory(d.t_ns[:2], d.gt[:2, 0], d.gt[:2, 1], d.gt[:2, 2])
    again = predict_trajectory(model, sessions["test"], gt=two)
    assert again.xy.tobytes() == traj.xy.tobytes()


def test_station_train_reports_bad_input_in_one_line(
    tmp_path: Path, sessions: dict[str, Path]
) -> None:
    r = station(
        "train", str(sessions["train_a"]), "--sensors", "rotary", "--gt", "nope.tum", "-o",
        str(tmp_path / "m.pt"),
    )  # fmt: skip
    assert r.returncode == 2
    assert "nope.tum" in r.stderr and "Traceback" not in r.stderr


def test_sensor_sets_are_the_papers_five() -> None:
    assert SENSOR_SETS == ("rotary", "optical", "imu", "rotary+imu", "optical+imu")
    assert input_names("rotary", "paper") == (
        "d_rotary_left",
        "d_rotary_right",
        "dt",
        "last_dx",
        "last_dy",
        "last_theta",
    )
    assert input_names("optical+imu", "body")[-2:] == ("last_forward", "last_sideways")
    assert "last_theta" not in input_names("imu", "body")
    assert len(input_names("imu", "paper")) == 6 + 1 + 3


def test_ground_truth_from_a_tum_file_or_a_camera_csv(
    tmp_path: Path, sessions: dict[str, Path], data: dict[str, SessionData]
) -> None:
    from shared.trajectory import write_tum
    from station.learned.command import resolve_gt

    d = data["train_a"]
    tum = tmp_path / "gt.tum"
    write_tum(d.gt_trajectory(np.arange(len(d))), tum)
    from_tum = load_session_data(sessions["train_a"], tum)
    np.testing.assert_array_equal(from_tum.gt[:, :2], d.gt[:, :2])
    np.testing.assert_allclose(from_tum.gt[:, 2], d.gt[:, 2], atol=1e-9)  # unwrapped again
    # station groundtruth's CSV: rows without a pose have empty x, y, theta
    csv_path = tmp_path / "groundtruth.csv"
    lines = ["t,x,y,theta,status,t_ns"]
    for i, (t, (x, y, th)) in enumerate(zip(d.t_ns.tolist(), d.gt.tolist(), strict=True)):
        if 100 <= i < 110:
            lines.append(f"{(t - d.t_ns[0]) / 1e9},,,,missing,{t}")
        else:
            lines.append(f"{(t - d.t_ns[0]) / 1e9},{x!r},{y!r},{th!r},detected,{t}")
    csv_path.write_text("\n".join(lines) + "\n")
    from_csv = load_session_data(sessions["train_a"], csv_path)
    missing = ~np.isfinite(from_csv.gt).all(axis=1)
    assert np.flatnonzero(missing).tolist() == list(range(100, 110))
    samples = build_samples([from_csv], "rotary", "paper")
    assert not set(range(100, 112)) & set(samples.seq.tolist())  # k, k-1, k-2 all need a pose
    assert len(samples) == len(d) - 2 - 12
    # --gt: a relative path is looked up inside each session folder (these sessions are this
    # module's alone: sim_sessions shares them with no other)
    for name in ("train_a", "train_b"):
        (sessions[name] / "gt-test.tum").write_text(tum.read_text())
    a, b = resolve_gt([sessions["train_a"], sessions["train_b"]], ["gt-test.tum"])
    assert (a, b) == (sessions["train_a"] / "gt-test.tum", sessions["train_b"] / "gt-test.tum")
    assert resolve_gt([sessions["train_a"]], None) == ["sim"]


def test_the_station_parser_does_not_import_torch() -> None:
    """torch is an optional extra and slow to import: only `station train` may load it."""
    import subprocess
    import sys

    from tests.conftest import cli_env

    code = "import sys, station.cli; station.cli.build_parser(); print('torch' in sys.modules)"
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=cli_env(), timeout=60
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"


def test_training_is_reproducible_and_leaves_the_callers_random_state(
    data: dict[str, SessionData],
) -> None:
    cfg = TrainConfig(epochs=3, batch_size=256, threads=1, seed=7)
    torch.manual_seed(123)
    before = torch.rand(3)
    torch.manual_seed(123)
    a = train([data["train_a"]], "imu", "paper", cfg)
    after = torch.rand(3)
    b = train([data["train_a"]], "imu", "paper", cfg)
    assert torch.equal(before, after)  # fork_rng: the caller's generator is untouched
    for (name, wa), wb in zip(a.net.state_dict().items(), b.net.state_dict().values(), strict=True):
        assert torch.equal(wa, wb), name
    c = train([data["train_a"]], "imu", "paper", dataclasses.replace(cfg, seed=8))
    assert not torch.equal(a.net.layers[0].weight, c.net.layers[0].weight)
