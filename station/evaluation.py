"""Planar (SE(2)) trajectory evaluation: an odometry estimate against the ground truth.

The steps and the names are the literature's, and the definitions are evo's
(github.com/MichaelGrupp/evo), so that a number printed here can be put next to
a number from a paper that used evo:

1. Association (:func:`associate`): pair each pose of the sparser trajectory
   with the nearest-in-time pose of the other, keeping only pairs within a
   stated tolerance (evo's ``sync.associate_trajectories``).
2. Alignment (:func:`align_origin`, :func:`align_se2`): ``none``; ``origin``
   (the estimate moved so that its first matched pose is the ground truth's,
   evo's ``align_origin``); ``se2`` (the least-squares rotation and translation
   of the matched positions, Umeyama without scale, evo's
   ``align(correct_scale=False)``).
3. Metrics, all on the associated poses after the one alignment:
   APE/ATE translation part (Sturm et al. 2012's ATE), RPE translation and
   rotation over consecutive pose pairs a fixed distance or time apart (the
   TUM RGB-D RPE), the end-point drift as a share of the distance travelled,
   and the heading error (APE rotation part).

Why not call evo: it is GPL-3.0 (this project is MIT), it pulls pandas,
seaborn and rosbags into the station, and it is 3-D, where a planar robot needs
headings wrapped in the plane and an alignment that cannot flip the floor. evo
is a test dependency only: ``tests/test_evaluation.py`` checks that these
numbers equal evo's on the same trajectories.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np
import numpy.typing as npt
from rich.table import Table

from shared.errors import UserError
from shared.trajectory import Trajectory, wrap_angle

Alignment = Literal["none", "origin", "se2"]
RpeUnit = Literal["m", "s"]
PairsFrom = Literal["gt", "est"]
ALIGNMENTS: tuple[str, ...] = get_args(Alignment)
RPE_UNITS: tuple[str, ...] = get_args(RpeUnit)

DEFAULT_MAX_DIFF_S = 0.02
# The arena is 3 m x 1.5 m: half a metre is a few pairs per lap, not one.
DEFAULT_RPE_DELTA = 0.5
DEFAULT_RPE_UNIT: RpeUnit = "m"
# Below this share of possible matches the clocks or the rates are probably wrong.
LOW_MATCH_SHARE = 0.5


class EvaluationError(UserError, ValueError):
    """Two trajectories that cannot be compared as asked (a user's problem: exit 2)."""


# -- association --------------------------------------------------------------------------


@dataclass(frozen=True)
class Association:
    """The matched poses: ``gt[k]`` and ``est[k]`` are the k-th pair, in time order."""

    gt: Trajectory
    est: Trajectory
    gt_idx: npt.NDArray[np.intp]  # indices into the original trajectories
    est_idx: npt.NDArray[np.intp]
    max_diff_s: float
    possible: int  # the sparser trajectory's poses: the most that could match

    @property
    def matched(self) -> int:
        return len(self.gt_idx)

    @property
    def time_diff_s(self) -> npt.NDArray[np.float64]:
        """est - gt stamp of each pair."""
        return np.asarray((self.est.t_ns - self.gt.t_ns) / 1e9, dtype=np.float64)


def _span(t: Trajectory) -> str:
    return f"{t.t_ns[0] / 1e9:.3f}..{t.t_ns[-1] / 1e9:.3f} s"


def associate(
    gt: Trajectory, est: Trajectory, max_diff_s: float = DEFAULT_MAX_DIFF_S
) -> Association:
    """Pair poses by nearest timestamp, each pose used at most once, within ``max_diff_s``.

    As evo's ``associate_trajectories`` (nearest_time): every pose of the
    trajectory with fewer poses (the estimate on a tie) looks up the nearest
    stamp of the other (the earlier one on an exact tie) and keeps it if it is
    at most ``max_diff_s`` away. One difference: evo lets two poses of the
    sparser trajectory take the same pose of the denser one (a burst of
    stamps, or a tolerance wider than half the other's period); here that pose
    goes to the nearer of them only, so no ground-truth pose counts twice and
    the matched times stay strictly increasing. With a tolerance under half of
    both sampling periods the two give the same pairs.

    Computed on integer nanoseconds, so the tolerance is exact (evo compares
    float seconds, where a stamp of 1.7e9 s is only good to ~0.2 µs).
    """
    if not math.isfinite(max_diff_s) or max_diff_s < 0:
        raise EvaluationError(f"--max-diff must be a time >= 0 s, got {max_diff_s}")
    if len(gt) == 0 or len(est) == 0:
        raise EvaluationError("nothing to associate: a trajectory has no poses")
    tol = round(max_diff_s * 1e9)
    est_is_long = len(est) > len(gt)
    short, long_ = (gt, est) if est_is_long else (est, gt)
    s, lt = short.t_ns, long_.t_ns

    k = np.searchsorted(lt, s, side="right")  # lt[k-1] <= s < lt[k]
    lo = np.clip(k - 1, 0, len(lt) - 1)
    hi = np.clip(k, 0, len(lt) - 1)
    d_lo = np.where(k > 0, s - lt[lo], np.iinfo(np.int64).max)
    d_hi = np.where(k < len(lt), lt[hi] - s, np.iinfo(np.int64).max)
    take_hi = d_hi < d_lo  # the earlier neighbour wins a tie, as in evo
    li = np.where(take_hi, hi, lo)
    dist = np.where(take_hi, d_hi, d_lo)
    ok = dist <= tol
    si = np.flatnonzero(ok)
    li, dist = li[ok], dist[ok]

    # Each pose of the denser trajectory once: the nearest claimant keeps it
    # (the earlier on a tie). lexsort's last key is the primary one.
    order = np.lexsort((si, dist, li))
    first = np.unique(li[order], return_index=True)[1]
    keep = np.sort(order[first])
    si, li = si[keep], li[keep]

    if si.size == 0:
        raise EvaluationError(
            f"no poses match in time within --max-diff {max_diff_s:g} s: the ground truth "
            f"spans {_span(gt)}, the estimate {_span(est)} (same clock? enough overlap?)"
        )
    gi, ei = (si, li) if est_is_long else (li, si)
    return Association(
        gt=gt.take(gi),
        est=est.take(ei),
        gt_idx=gi.astype(np.intp),
        est_idx=ei.astype(np.intp),
        max_diff_s=max_diff_s,
        possible=len(short),
    )


# -- alignment ----------------------------------------------------------------------------


@dataclass(frozen=True)
class SE2:
    """A rigid planar motion: rotate by ``theta`` about the origin, then move by (tx, ty)."""

    theta: float = 0.0
    tx: float = 0.0
    ty: float = 0.0

    def apply(self, traj: Trajectory) -> Trajectory:
        """The trajectory moved by this transform (positions and headings), times unchanged."""
        c, s = math.cos(self.theta), math.sin(self.theta)
        return Trajectory(
            traj.t_ns,
            c * traj.x - s * traj.y + self.tx,
            s * traj.x + c * traj.y + self.ty,
            traj.theta + self.theta,
        )

    def to_json(self) -> dict[str, float]:
        return {"theta_deg": math.degrees(self.theta), "tx": self.tx, "ty": self.ty}


def align_origin(gt: Trajectory, est: Trajectory) -> SE2:
    """The transform that puts the estimate's first pose on the ground truth's first pose.

    What odometry assumes (it starts where it is told it starts): all later
    error is then drift, seen in the ground truth's frame.
    """
    theta = float(gt.theta[0] - est.theta[0])
    c, s = math.cos(theta), math.sin(theta)
    x0, y0 = float(est.x[0]), float(est.y[0])
    return SE2(theta, float(gt.x[0]) - (c * x0 - s * y0), float(gt.y[0]) - (s * x0 + c * y0))


def align_se2(gt: Trajectory, est: Trajectory) -> SE2:
    """The rotation + translation minimising sum |R p_est + t - p_gt|² over paired positions.

    Umeyama (1991) / Kabsch without scale, written out for the plane: with
    centred points e_i, g_i the best rotation angle is
    ``atan2(sum e_i x g_i, sum e_i . g_i)`` and ``t = mean(g) - R mean(e)``.
    That is the SVD solution with its determinant fix, restricted to SO(2),
    without an SVD. It equals evo's 3-D ``umeyama_alignment`` on the same points
    with z = 0 whenever evo's answer keeps the floor up; for a mirrored estimate
    (whose best orthogonal fit is a reflection) evo returns a 3-D rotation that
    turns the plane over (R[2, 2] = -1), which is not a planar motion, while
    this stays the best proper rotation in the plane. Headings are not used:
    the fit is on positions only, as in the ATE of Sturm et al.
    """
    if len(gt) != len(est):
        raise EvaluationError("align_se2: the trajectories must be associated (equal lengths)")
    e = est.xy - est.xy.mean(axis=0)
    g = gt.xy - gt.xy.mean(axis=0)
    cross = float(np.sum(e[:, 0] * g[:, 1] - e[:, 1] * g[:, 0]))
    dot = float(np.sum(e[:, 0] * g[:, 0] + e[:, 1] * g[:, 1]))
    spread = math.sqrt(float(np.sum(e * e)) * float(np.sum(g * g)))
    if spread == 0 or math.hypot(cross, dot) <= 1e-12 * spread:
        raise EvaluationError(
            "--align se2 needs positions that move: the matched ground truth or estimate "
            "stays in one place, so no rotation fits better than another; use --align origin"
        )
    theta = math.atan2(cross, dot)
    c, s = math.cos(theta), math.sin(theta)
    me, mg = est.xy.mean(axis=0), gt.xy.mean(axis=0)
    return SE2(
        theta, float(mg[0] - (c * me[0] - s * me[1])), float(mg[1] - (s * me[0] + c * me[1]))
    )


def alignment(method: str, gt: Trajectory, est: Trajectory) -> SE2:
    if method == "none":
        return SE2()
    if method == "origin":
        return align_origin(gt, est)
    if method == "se2":
        return align_se2(gt, est)
    raise EvaluationError(f"unknown alignment {method!r} (choose from {', '.join(ALIGNMENTS)})")


# -- metrics ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Stats:
    """evo's statistics of an error array: RMSE, mean, median, std (population), min, max, SSE."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float
    n: int

    @classmethod
    def of(cls, errors: npt.ArrayLike) -> Stats:
        e = np.asarray(errors, dtype=np.float64)
        if e.size == 0:
            raise EvaluationError("no errors to summarise")
        sse = float(np.sum(e * e))
        return cls(
            rmse=math.sqrt(float(np.mean(e * e))),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
            sse=sse,
            n=int(e.size),
        )

    def scaled(self, k: float) -> Stats:
        """The same statistics for errors multiplied by ``k`` > 0 (a unit change)."""
        return Stats(
            self.rmse * k,
            self.mean * k,
            self.median * k,
            self.std * k,
            self.min * k,
            self.max * k,
            self.sse * k * k,
            self.n,
        )

    def to_json(self) -> dict[str, float]:
        return {
            "rmse": self.rmse,
            "mean": self.mean,
            "median": self.median,
            "std": self.std,
            "min": self.min,
            "max": self.max,
            "sse": self.sse,
            "n": self.n,
        }


def _same_length(gt: Trajectory, est: Trajectory) -> None:
    if len(gt) != len(est):
        raise EvaluationError("the trajectories must be associated first (equal lengths)")


def ape_translation(gt: Trajectory, est: Trajectory) -> npt.NDArray[np.float64]:
    """|p_est - p_gt| per pair (m): evo's APE translation part, the ATE's terms."""
    _same_length(gt, est)
    return np.asarray(np.hypot(est.x - gt.x, est.y - gt.y), dtype=np.float64)


def heading_error(gt: Trajectory, est: Trajectory) -> npt.NDArray[np.float64]:
    """|theta_est - theta_gt| wrapped to [0, pi] per pair (rad): evo's APE rotation angle."""
    _same_length(gt, est)
    return np.abs(wrap_angle(est.theta - gt.theta))


def rpe_pairs(traj: Trajectory, delta: float, unit: str) -> npt.NDArray[np.intp]:
    """Consecutive, non-overlapping pose pairs ``delta`` apart, k x 2 indices.

    ``unit="m"``: evo's ``filter_pairs_by_path`` with ``all_pairs=False``: from
    pose 0, walk along the path adding the steps' lengths; the first pose where
    the sum reaches ``delta`` ends a pair and starts the next walk from zero.
    The same float sums as evo's loop, so the same pairs even at the edges.

    ``unit="s"`` (our definition; evo has none in seconds): the same walk in
    time. From pose i, the pair ends at the first pose j with
    ``t_j - t_i >= delta``, and j starts the next pair. On evenly sampled
    poses every ``k`` periods this is evo's ``--delta_unit f`` with delta k; a
    gap in the poses (ground truth lost for a while) gives one longer pair,
    as a gap in the path does for metres.
    """
    if not math.isfinite(delta) or delta <= 0:
        raise EvaluationError(f"--rpe-delta must be > 0, got {delta}")
    n = len(traj)
    ids = [0]
    if unit == "m":
        steps = np.sqrt(np.diff(traj.x) ** 2 + np.diff(traj.y) ** 2).tolist()
        walked = 0.0
        for i, step in enumerate(steps, start=1):
            walked += step
            if walked >= delta:
                ids.append(i)
                walked = 0.0
    elif unit == "s":
        step_ns = max(1, round(delta * 1e9))  # t_j - t_i >= delta, to the nearest ns
        while True:
            j = int(np.searchsorted(traj.t_ns, traj.t_ns[ids[-1]] + step_ns, side="left"))
            if j >= n:
                break
            ids.append(j)
    else:
        raise EvaluationError(f"unknown RPE unit {unit!r} (choose from {', '.join(RPE_UNITS)})")
    a = np.array(ids, dtype=np.intp)
    return np.column_stack([a[:-1], a[1:]]).astype(np.intp)


@dataclass(frozen=True)
class Rpe:
    """Relative pose errors of pose pairs (i, j): translation (m) and rotation (rad)."""

    pairs: npt.NDArray[np.intp]
    translation: npt.NDArray[np.float64]
    rotation: npt.NDArray[np.float64]


def rpe(
    gt: Trajectory,
    est: Trajectory,
    delta: float = DEFAULT_RPE_DELTA,
    unit: str = DEFAULT_RPE_UNIT,
    pairs_from: PairsFrom = "gt",
) -> Rpe:
    """The TUM RGB-D relative pose error over pairs ``delta`` apart.

    For a pair (i, j): Q = gt_i⁻¹ gt_j and P = est_i⁻¹ est_j (each motion in its
    own body frame at i), E = Q⁻¹ P. Its translation norm is
    ``|R(-θe_i)(pe_j - pe_i) - R(-θg_i)(pg_j - pg_i)|`` and its rotation angle
    ``|wrap(Δθe - Δθg)|``: evo's RPE translation part and rotation angle.
    Unchanged by any alignment of the estimate.

    ``pairs_from``: whose path chooses the pairs. The ground truth by default,
    so that "per 0.5 m" means 0.5 m actually driven and a bad estimate cannot
    change which stretches it is judged on; evo's default is the estimate
    (its ``pairs_from_reference=False``), available as ``"est"``.
    """
    _same_length(gt, est)
    pairs = rpe_pairs(gt if pairs_from == "gt" else est, delta, unit)
    if len(pairs) == 0:
        src = gt if pairs_from == "gt" else est
        have = f"{src.path_length():.3f} m long" if unit == "m" else f"{src.duration_s:.3f} s long"
        raise EvaluationError(
            f"RPE: no pose pairs {delta:g} {unit} apart: the matched "
            f"{'ground truth' if pairs_from == 'gt' else 'estimate'} is only {have}; "
            "use a smaller --rpe-delta"
        )
    i, j = pairs[:, 0], pairs[:, 1]

    def body_step(t: Trajectory) -> npt.NDArray[np.float64]:
        dx, dy = t.x[j] - t.x[i], t.y[j] - t.y[i]
        c, s = np.cos(t.theta[i]), np.sin(t.theta[i])
        return np.column_stack([c * dx + s * dy, -s * dx + c * dy])

    d = body_step(est) - body_step(gt)
    dtheta = (est.theta[j] - est.theta[i]) - (gt.theta[j] - gt.theta[i])
    return Rpe(
        pairs=pairs,
        translation=np.asarray(np.hypot(d[:, 0], d[:, 1]), dtype=np.float64),
        rotation=np.abs(wrap_angle(dtheta)),
    )


# -- the whole evaluation -----------------------------------------------------------------


@dataclass(frozen=True)
class Evaluation:
    """Every metric of one estimate against one ground truth, after one alignment."""

    alignment: str
    transform: SE2
    association: Association
    gt_poses: int
    est_poses: int
    ate: Stats  # m
    heading: Stats  # rad
    rpe_delta: float
    rpe_unit: str
    rpe_pairs_from: str
    rpe: Rpe
    path_length_m: float
    final_error_m: float
    drift_percent: float | None  # None when the ground truth did not move
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        a = self.association
        dt = np.abs(a.time_diff_s)
        return {
            "alignment": {"method": self.alignment, **self.transform.to_json()},
            "matched": a.matched,
            "possible_matches": a.possible,
            "gt_poses": self.gt_poses,
            "est_poses": self.est_poses,
            "max_diff_s": a.max_diff_s,
            "time_diff_s": {"mean_abs": float(np.mean(dt)), "max_abs": float(np.max(dt))},
            "ate": self.ate.to_json(),
            "rpe": {
                "delta": self.rpe_delta,
                "unit": self.rpe_unit,
                "pairs_from": self.rpe_pairs_from,
                "pairs": len(self.rpe.pairs),
                "translation": Stats.of(self.rpe.translation).to_json(),
                "rotation_deg": Stats.of(self.rpe.rotation).scaled(180 / math.pi).to_json(),
            },
            "path_length_m": self.path_length_m,
            "final_error_m": self.final_error_m,
            "drift_percent": self.drift_percent,
            "heading_deg": self.heading.scaled(180 / math.pi).to_json(),
            "warnings": self.warnings,
        }


def evaluate(
    gt: Trajectory,
    est: Trajectory,
    *,
    align: str = "se2",
    max_diff_s: float = DEFAULT_MAX_DIFF_S,
    rpe_delta: float = DEFAULT_RPE_DELTA,
    rpe_unit: str = DEFAULT_RPE_UNIT,
    rpe_pairs_from: PairsFrom = "gt",
) -> Evaluation:
    """Associate, align once, then every metric on the same aligned pairs.

    The final drift is ``|p_end_est - p_end_gt| / (path length of the matched
    ground truth)`` at the last matched pair, after the chosen alignment: with
    ``origin`` that is the usual odometry drift from a known start; with
    ``se2`` the fit spreads the error over the run and the figure is smaller.
    """
    if align not in ALIGNMENTS:
        raise EvaluationError(f"unknown alignment {align!r} (choose from {', '.join(ALIGNMENTS)})")
    if rpe_unit not in RPE_UNITS:
        raise EvaluationError(f"unknown RPE unit {rpe_unit!r} (choose from m, s)")
    if not math.isfinite(rpe_delta) or rpe_delta <= 0:
        raise EvaluationError(f"--rpe-delta must be > 0, got {rpe_delta}")
    a = associate(gt, est, max_diff_s)
    warnings: list[str] = []
    if a.matched < LOW_MATCH_SHARE * a.possible:
        warnings.append(
            f"only {a.matched} of {a.possible} poses matched within {max_diff_s:g} s "
            "(different clocks, or a tolerance below the sampling period?)"
        )
    if a.matched < 2:
        raise EvaluationError(
            f"only {a.matched} pose matched in time within {max_diff_s:g} s: "
            "nothing to evaluate (need at least 2)"
        )
    transform = alignment(align, a.gt, a.est)
    est_aligned = transform.apply(a.est)
    ate = ape_translation(a.gt, est_aligned)
    rel = rpe(a.gt, est_aligned, rpe_delta, rpe_unit, rpe_pairs_from)
    length = a.gt.path_length()
    end_error = float(ate[-1])
    return Evaluation(
        alignment=align,
        transform=transform,
        association=a,
        gt_poses=len(gt),
        est_poses=len(est),
        ate=Stats.of(ate),
        heading=Stats.of(heading_error(a.gt, est_aligned)),
        rpe_delta=rpe_delta,
        rpe_unit=rpe_unit,
        rpe_pairs_from=rpe_pairs_from,
        rpe=rel,
        path_length_m=length,
        final_error_m=end_error,
        drift_percent=100 * end_error / length if length > 0 else None,
        warnings=warnings,
    )


def evaluation_table(ev: Evaluation, title: str) -> Table:
    """The human-readable summary: one row per metric, errors in mm and degrees."""
    a = ev.association
    t = Table(title=title)
    for col in ("metric", "RMSE", "mean", "median", "std", "max", "unit"):
        t.add_column(col, justify="left" if col in ("metric", "unit") else "right")

    def row(name: str, s: Stats, k: float, unit: str) -> None:
        s = s.scaled(k)
        t.add_row(name, *(f"{v:.2f}" for v in (s.rmse, s.mean, s.median, s.std, s.max)), unit)

    deg = 180 / math.pi
    row(f"ATE translation ({a.matched} poses)", ev.ate, 1e3, "mm")
    row("heading error (APE rotation)", ev.heading, deg, "°")
    per = f"per {ev.rpe_delta:g} {ev.rpe_unit}, {len(ev.rpe.pairs)} pairs"
    row(f"RPE translation ({per})", Stats.of(ev.rpe.translation), 1e3, "mm")
    row(f"RPE rotation ({per})", Stats.of(ev.rpe.rotation), deg, "°")
    drift = f"{ev.drift_percent:.2f} %" if ev.drift_percent is not None else "- (no motion)"
    t.caption = (
        f"alignment {ev.alignment} (rotation {math.degrees(ev.transform.theta):.2f}°, "
        f"shift {ev.transform.tx:+.3f}, {ev.transform.ty:+.3f} m); "
        f"matched {a.matched} of {a.possible} possible within {a.max_diff_s:g} s; "
        f"final drift {drift} ({ev.final_error_m * 1e3:.1f} mm over {ev.path_length_m:.2f} m)"
    )
    return t
