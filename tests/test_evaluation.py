"""Trajectory evaluation: the TUM format, and the metrics checked against evo's.

evo (a dev-only dependency) is the reference implementation of the metrics'
definitions; these tests run it and ours on the same random planar runs and
require equal numbers to 1e-9. Where the definitions differ on purpose (evo
lets one pose match twice, evo's 3-D Umeyama may turn a mirrored plane over,
evo has no RPE in seconds), a test below pins the difference down instead.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from evo.core import metrics, sync
from evo.core.trajectory import PoseTrajectory3D
from evo.core.units import Unit
from evo.tools import file_interface
from scipy.spatial.transform import Rotation

from shared.trajectory import Trajectory, TrajectoryError, read_tum, wrap_angle, write_tum
from station import evaluation as E
from tests.conftest import station

EPOCH_NS = 1_700_000_000_123_456_789  # realistic stamps: float seconds lose the ns here
TOL = 1e-9


# -- random runs --------------------------------------------------------------------------


def unicycle(rng: np.random.Generator, t_s: np.ndarray) -> tuple[np.ndarray, ...]:
    """A smooth random drive (speed and turn rate wander), sampled at ``t_s``."""
    fine = np.arange(0.0, float(t_s.max()) + 0.01, 0.001)
    p1, p2 = rng.uniform(0, 2 * math.pi, 2)
    v = 0.25 + 0.1 * np.sin(0.7 * fine + p1)
    w = 0.2 + 0.9 * np.sin(0.3 * fine + p2)
    th = np.cumsum(w) * 0.001
    x = np.cumsum(v * np.cos(th)) * 0.001
    y = np.cumsum(v * np.sin(th)) * 0.001
    return tuple(np.interp(t_s, fine, a) for a in (x, y, th))


def random_pair(seed: int, duration_s: float = 40.0) -> tuple[Trajectory, Trajectory]:
    """Ground truth at ~30 Hz with jitter; an estimate at 50 Hz, 7 ms late, drifting,
    in its own frame (a random SE(2) away), over a shorter span than the ground truth."""
    rng = np.random.default_rng(seed)
    n_gt = int(duration_s * 30)
    t_gt = np.sort(
        np.arange(n_gt, dtype=np.int64) * 33_333_333 + rng.integers(-2_000_000, 2_000_000, n_gt)
    )
    t_est = np.arange(int(1e9), int((duration_s - 2) * 1e9), 20_000_000, dtype=np.int64)
    t_est += 7_000_000
    path_rng = np.random.default_rng(seed + 1000)
    gx, gy, gth = unicycle(path_rng, t_gt / 1e9)
    path_rng = np.random.default_rng(seed + 1000)
    ex, ey, eth = unicycle(path_rng, t_est / 1e9)
    n = len(t_est)
    ex = ex + np.cumsum(rng.normal(0, 3e-4, n))
    ey = ey + np.cumsum(rng.normal(0, 3e-4, n))
    eth = eth + np.cumsum(rng.normal(0, 1e-3, n))
    gt = Trajectory(t_gt + EPOCH_NS, gx, gy, gth)
    est = Trajectory(t_est + EPOCH_NS, ex, ey, eth)
    frame = E.SE2(rng.uniform(-math.pi, math.pi), *rng.uniform(-3, 3, 2))
    return gt, frame.apply(est)


def to_evo(t: Trajectory) -> PoseTrajectory3D:
    n = len(t)
    zero = np.zeros(n)
    xyz = np.column_stack([t.x, t.y, zero])
    wxyz = np.column_stack([np.cos(t.theta / 2), zero, zero, np.sin(t.theta / 2)])
    return PoseTrajectory3D(positions_xyz=xyz, orientations_quat_wxyz=wxyz, timestamps=t.t_ns / 1e9)


def evo_stats(m: metrics.PE) -> dict[str, float]:
    return {k: float(v) for k, v in m.get_all_statistics().items()}


def ours(s: E.Stats) -> dict[str, float]:
    d = s.to_json()
    d.pop("n")
    return d


def max_diff(a: dict[str, float], b: dict[str, float]) -> float:
    """Largest difference of the statistics, SSE relative: it is a sum of squares (m² over
    a thousand poses, or deg²), whose last bits are worth far more than 1e-9."""
    assert a.keys() == b.keys()
    assert a["sse"] == pytest.approx(b["sse"], rel=1e-12)
    return max(abs(a[k] - b[k]) for k in a if k != "sse")


# -- against evo --------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("align", ["none", "origin", "se2"])
def test_ate_heading_and_alignment_equal_evo(seed: int, align: str) -> None:
    gt, est = random_pair(seed)
    ev = E.evaluate(gt, est, align=align, max_diff_s=0.02)

    ref, e = sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.02)
    # The same pairs: the estimate covers only part of the ground truth, so not all match.
    assert ev.association.matched == ref.num_poses < len(gt)
    np.testing.assert_allclose(ev.association.gt.t_ns / 1e9, ref.timestamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ev.association.est.t_ns / 1e9, e.timestamps, rtol=0, atol=1e-6)

    if align == "origin":
        m = e.align_origin(ref)
    elif align == "se2":
        r, t, _ = e.align(ref, correct_scale=False)
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = r, t
    else:
        m = np.eye(4)
    # Planar data: evo's 3-D transform is our SE(2) with the floor kept up.
    tf = ev.transform
    c, s = math.cos(tf.theta), math.sin(tf.theta)
    ours_m = np.array([[c, -s, 0, tf.tx], [s, c, 0, tf.ty], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(ours_m, m, rtol=0, atol=TOL)

    aligned = tf.apply(ev.association.est)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, e))
    assert np.max(np.abs(E.ape_translation(ev.association.gt, aligned) - ape.error)) < TOL
    assert max_diff(ours(ev.ate), evo_stats(ape)) < TOL

    rot = metrics.APE(metrics.PoseRelation.rotation_angle_deg)
    rot.process_data((ref, e))
    heading_deg = np.degrees(E.heading_error(ev.association.gt, aligned))
    assert np.max(np.abs(heading_deg - rot.error)) < TOL
    assert max_diff(ours(ev.heading.scaled(180 / math.pi)), evo_stats(rot)) < TOL


@pytest.mark.parametrize("seed", [4, 5])
@pytest.mark.parametrize("pairs_from", ["gt", "est"])
@pytest.mark.parametrize("delta", [0.25, 1.0])
def test_rpe_in_metres_equals_evo(seed: int, pairs_from: E.PairsFrom, delta: float) -> None:
    gt, est = random_pair(seed)
    ev = E.evaluate(gt, est, align="se2", rpe_delta=delta, rpe_unit="m", rpe_pairs_from=pairs_from)
    ref, e = sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.02)
    e.align(ref, correct_scale=False)  # RPE does not depend on it; evo_rpe -a does the same
    for relation, got in (
        (metrics.PoseRelation.translation_part, ev.rpe.translation),
        (metrics.PoseRelation.rotation_angle_rad, ev.rpe.rotation),
    ):
        rpe = metrics.RPE(
            relation, delta, Unit.meters, all_pairs=False, pairs_from_reference=pairs_from == "gt"
        )
        rpe.process_data((ref, e))
        assert list(ev.rpe.pairs[:, 1]) == rpe.delta_ids  # the same pose pairs
        assert len(got) == len(rpe.error) >= 8
        assert np.max(np.abs(got - rpe.error)) < TOL
    # Real errors, not zeros that would match anything.
    assert 1e-3 < float(np.mean(ev.rpe.translation)) < 0.2


def test_rpe_in_seconds_is_evo_frames_on_even_sampling() -> None:
    """Our time windows have no evo counterpart; on poses exactly every 40 ms a window of
    0.4 s is evo's delta of 10 frames, pair for pair."""
    rng = np.random.default_rng(7)
    t = EPOCH_NS + np.arange(900, dtype=np.int64) * 40_000_000
    x, y, th = unicycle(rng, (t - EPOCH_NS) / 1e9)
    gt = Trajectory(t, x, y, th)
    est = Trajectory(
        t, x + rng.normal(0, 2e-3, 900), y + rng.normal(0, 2e-3, 900), th + rng.normal(0, 0.01, 900)
    )
    ev = E.evaluate(gt, est, align="origin", rpe_delta=0.4, rpe_unit="s")
    ref, e = sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.02)
    for relation, got in (
        (metrics.PoseRelation.translation_part, ev.rpe.translation),
        (metrics.PoseRelation.rotation_angle_rad, ev.rpe.rotation),
    ):
        rpe = metrics.RPE(relation, 10, Unit.frames, all_pairs=False)
        rpe.process_data((ref, e))
        assert len(got) == len(rpe.error) == 89
        assert np.max(np.abs(got - rpe.error)) < TOL
    assert np.all(np.diff(ev.rpe.pairs, axis=1) == 10)


def test_se2_alignment_of_a_mirrored_estimate_stays_in_the_plane() -> None:
    """Where evo's 3-D Umeyama and ours part: the best orthogonal fit of a mirror image is
    a reflection; evo then returns a rotation that turns the floor over (R[2, 2] = -1),
    ours the best rotation within the plane, with a real (large) error to show for it."""
    gt, _ = random_pair(8)
    mirrored = Trajectory(gt.t_ns, gt.x, -gt.y, -gt.theta)
    ev = E.evaluate(gt, mirrored, align="se2")
    ref, e = sync.associate_trajectories(to_evo(gt), to_evo(mirrored), max_diff=0.02)
    r, _, _ = e.align(ref, correct_scale=False)
    assert r[2, 2] == pytest.approx(-1.0)
    assert ev.ate.rmse > 0.05
    # and no other rotation in the plane (with its best translation) does better than ours
    a = ev.association
    for dtheta in (-0.01, 0.01):
        turned = E.SE2(ev.transform.theta + dtheta).apply(a.est)
        shift = a.gt.xy.mean(axis=0) - turned.xy.mean(axis=0)
        worse = E.SE2(0.0, *shift).apply(turned)
        assert E.Stats.of(E.ape_translation(a.gt, worse)).rmse > ev.ate.rmse


# -- our own definitions ------------------------------------------------------------------


def test_alignment_recovers_a_known_frame() -> None:
    gt, _ = random_pair(9)
    frame = E.SE2(2.5, -1.25, 0.75)
    est = frame.apply(gt)  # the same run, seen in another frame
    for how in ("origin", "se2"):
        ev = E.evaluate(gt, est, align=how)
        undo = ev.transform
        # undo ∘ frame = identity
        assert wrap_angle(undo.theta + frame.theta) == pytest.approx(0, abs=1e-12)
        assert ev.ate.max < 1e-9
        assert ev.heading.max < 1e-12
        assert ev.final_error_m < 1e-9
    assert E.evaluate(gt, est, align="none").ate.min > 0.5


def test_drift_is_end_error_over_ground_truth_path() -> None:
    t = np.arange(21, dtype=np.int64) * 100_000_000
    x = np.linspace(0.0, 2.0, 21)  # 2 m straight on
    gt = Trajectory(t, x, np.zeros(21), np.zeros(21))
    est = Trajectory(t, x, np.linspace(0.0, 0.1, 21), np.zeros(21))  # 10 cm off at the end
    ev = E.evaluate(gt, est, align="none", rpe_delta=0.5)
    assert ev.path_length_m == pytest.approx(2.0)
    assert ev.final_error_m == pytest.approx(0.1)
    assert ev.drift_percent == pytest.approx(5.0)
    assert ev.ate.max == pytest.approx(0.1)
    assert ev.ate.mean == pytest.approx(0.05)
    assert len(ev.rpe.pairs) == 4  # every 0.5 m of the 2 m
    assert ev.rpe.translation == pytest.approx(np.full(4, 0.025))


def test_association_uses_each_pose_once_and_the_tolerance_exactly() -> None:
    ms = 1_000_000
    gt = Trajectory(
        np.arange(10, dtype=np.int64) * 100 * ms, np.zeros(10), np.zeros(10), np.zeros(10)
    )
    # two estimate poses near gt[0] (a burst), one exactly max_diff from gt[5], one just over
    t_est = np.array([0, 5 * ms, 520 * ms, 720 * ms + 1], dtype=np.int64)
    est = Trajectory(t_est, np.zeros(4), np.zeros(4), np.zeros(4))
    a = E.associate(gt, est, max_diff_s=0.02)
    assert list(a.gt_idx) == [0, 5]
    assert list(a.est_idx) == [0, 2]
    assert a.possible == 4
    # evo lets gt[0] count twice, and its float seconds put 0.52 - 0.5 just over 0.02
    ref, _ = sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.02)
    assert list(ref.timestamps) == [0.0, 0.0]


def test_no_overlap_in_time_is_a_clear_error() -> None:
    gt, est = random_pair(10)
    late = Trajectory(est.t_ns + 3_600 * 10**9, est.x, est.y, est.theta)
    with pytest.raises(E.EvaluationError, match=r"no poses match in time within --max-diff 0.02 s"):
        E.evaluate(gt, late)


def test_rpe_delta_longer_than_the_run_is_a_clear_error() -> None:
    gt, est = random_pair(11, duration_s=8)
    with pytest.raises(E.EvaluationError, match=r"no pose pairs 50 m apart.*m long"):
        E.evaluate(gt, est, rpe_delta=50)


def test_stationary_estimate_cannot_be_se2_aligned() -> None:
    gt, est = random_pair(12, duration_s=8)
    still = Trajectory(est.t_ns, np.ones(len(est)), np.ones(len(est)), est.theta)
    with pytest.raises(E.EvaluationError, match="--align origin"):
        E.evaluate(gt, still, align="se2")
    assert E.evaluate(gt, still, align="origin").ate.max > 0


# -- Trajectory and TUM -------------------------------------------------------------------


def test_trajectory_checks_its_invariants() -> None:
    t = np.array([1, 2, 3], dtype=np.int64)
    z = np.zeros(3)
    with pytest.raises(TrajectoryError, match="same length"):
        Trajectory(t, z, z[:2], z)
    with pytest.raises(TrajectoryError, match=r"strictly increasing: t_ns\[2\] = 2"):
        Trajectory(np.array([1, 2, 2]), z, z, z)
    with pytest.raises(TrajectoryError, match="integer nanoseconds"):
        Trajectory(np.array([0.1, 0.2, 0.3]), z, z, z)
    with pytest.raises(TrajectoryError, match=r"y\[1\] is not finite"):
        Trajectory(t, z, np.array([0, np.nan, 0]), z)
    tr = Trajectory(t, z, z, z)
    with pytest.raises(ValueError, match="read-only"):
        tr.x[0] = 1.0


def test_tum_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(13)
    n = 500
    t = EPOCH_NS + np.cumsum(rng.integers(1, 50_000_000, n))  # odd nanoseconds
    tr = Trajectory(t, rng.normal(0, 3, n), rng.normal(0, 3, n), rng.uniform(-20, 20, n))
    p = tmp_path / "run.tum"
    write_tum(tr, p)
    back = read_tum(p)
    assert np.array_equal(back.t_ns, tr.t_ns)
    assert np.array_equal(back.x, tr.x)
    assert np.array_equal(back.y, tr.y)
    assert np.max(np.abs(wrap_angle(back.theta - tr.theta))) < 1e-12
    assert np.all(np.abs(back.theta) <= math.pi)
    # evo reads our files as the same poses ...
    theirs = file_interface.read_tum_trajectory_file(str(p))
    np.testing.assert_allclose(theirs.timestamps, tr.t_ns / 1e9, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(theirs.positions_xyz[:, :2], tr.xy)
    # ... and we read evo's
    q = tmp_path / "evo.tum"
    file_interface.write_tum_trajectory_file(str(q), theirs)
    again = read_tum(q)
    np.testing.assert_allclose(again.xy, tr.xy, rtol=1e-15, atol=1e-15)
    assert np.max(np.abs(wrap_angle(again.theta - tr.theta))) < 1e-12


def test_read_tum_takes_the_yaw_of_any_quaternion(tmp_path: Path) -> None:
    tilted = Rotation.from_euler("ZYX", [30, 8, -5], degrees=True).as_quat()  # x y z w
    p = tmp_path / "q.tum"
    p.write_text(
        "# a comment, then a blank line\n\n"
        "0.5 1 2 0.3 0 0 0.8660254037844386 0.5\n"  # 120°, unit
        "1.5 1 2 0 0 0 1.7320508075688772 1.0\n"  # 120°, norm 2
        f"2.5 1 2 0 {' '.join(repr(float(v)) for v in tilted)}\n"
    )
    tr = read_tum(p)
    assert list(tr.t_ns) == [500_000_000, 1_500_000_000, 2_500_000_000]
    np.testing.assert_allclose(np.degrees(tr.theta), [120, 120, 30], atol=1e-12)


@pytest.mark.parametrize(
    ("text", "line", "what"),
    [
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n", 2, "expected 8 values"),
        ("# t x y z qx qy qz qw\n1.0 0 abc 0 0 0 0 1\n", 2, "ty 'abc' is not a number"),
        ("x 0 0 0 0 0 0 1\n", 1, "timestamp 'x' is not a finite number"),
        ("1.0 nan 0 0 0 0 0 1\n", 1, "tx is nan"),
        ("1.0 0 0 0 0 0 0 0\n", 1, "the quaternion is all zeros"),
        ("1.0 0 0 0 0 0 0 1\n\n1.0 0 0 0 0 0 0 1\n", 3, "is not after the one on line 1"),
    ],
)
def test_malformed_tum_names_file_and_line(tmp_path: Path, text: str, line: int, what: str) -> None:
    p = tmp_path / "bad.tum"
    p.write_text(text)
    with pytest.raises(TrajectoryError) as e:
        read_tum(p)
    assert str(e.value).startswith(f"{p}:{line}: ")
    assert what in str(e.value)


def test_empty_tum_is_an_error(tmp_path: Path) -> None:
    p = tmp_path / "empty.tum"
    p.write_text("# nothing here\n")
    with pytest.raises(TrajectoryError, match="no poses"):
        read_tum(p)


# -- the command line ---------------------------------------------------------------------


def test_station_evaluate_json_and_table(tmp_path: Path) -> None:
    gt, est = random_pair(14, duration_s=20)
    g, e = tmp_path / "gt.tum", tmp_path / "est.tum"
    write_tum(gt, g)
    write_tum(est, e)
    r = station("evaluate", str(g), str(e), "--align", "origin", "--rpe-delta", "1", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    expect = E.evaluate(read_tum(g), read_tum(e), align="origin", rpe_delta=1.0)
    assert out["alignment"]["method"] == "origin"
    assert out["matched"] == expect.association.matched > 500
    for k in ("rmse", "mean", "median", "max"):
        assert out["ate"][k] == pytest.approx(getattr(expect.ate, k), rel=1e-12)
    assert out["rpe"]["unit"] == "m"
    assert out["rpe"]["pairs"] == len(expect.rpe.pairs)
    assert out["rpe"]["translation"]["rmse"] == pytest.approx(
        E.Stats.of(expect.rpe.translation).rmse, rel=1e-12
    )
    assert out["drift_percent"] == pytest.approx(expect.drift_percent, rel=1e-12)
    assert out["heading_deg"]["max"] == pytest.approx(math.degrees(expect.heading.max), rel=1e-12)

    r = station("evaluate", str(g), str(e), "--rpe-unit", "s", "--rpe-delta", "2")
    assert r.returncode == 0, r.stderr
    assert "ATE translation" in r.stdout and "per 2 s" in r.stdout


def test_station_evaluate_errors_are_one_line(tmp_path: Path) -> None:
    gt, est = random_pair(15, duration_s=8)
    g, e = tmp_path / "gt.tum", tmp_path / "est.tum"
    write_tum(gt, g)
    write_tum(Trajectory(est.t_ns + 100 * 10**9, est.x, est.y, est.theta), e)
    r = station("evaluate", str(g), str(e), "--json")
    assert r.returncode == 2
    assert r.stdout == ""
    assert r.stderr.startswith("station: no poses match in time") and "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1

    e.write_text(e.read_text().replace(" 0 0 0 ", " 0 0 ", 1))  # line 2 loses a field
    r = station("evaluate", str(g), str(e))
    assert r.returncode == 2
    assert (
        r.stderr == f"station: {e}:2: expected 8 values (timestamp tx ty tz qx qy qz qw), got 7\n"
    )
