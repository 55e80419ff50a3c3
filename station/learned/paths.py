"""Testing as the paper does: held-out paths of 500 samples, mean position error per path.

The paper tests each network on "a path of 500 samples ... not used in the
training set" and compares "the average positioning error on this path". Here
every held-out session is cut into as many such paths as it holds (one path
is a weak basis for ranking five networks), each network is rolled out
recursively on every path from the path's first two ground-truth poses, and
per path we report:

- ``mean_error_m``: the paper's metric, the mean Euclidean distance between
  the rolled-out and the ground-truth positions over the poses the network
  produced (the two given start poses, equal by construction, are left out);
- ``ate_rmse_m``: the ATE of ``station.evaluation`` (SE(2)-aligned RMSE), the
  number the rest of the project and the literature use;
- ``final_error_m`` and ``path_length_m``, for drift per metre.

Two trivial baselines run on the same paths, so "the network learned
something" is a comparison and not a feeling: ``zero`` (the robot stays at
its start pose) and ``constant`` (the first step's world-frame motion
repeated for the whole path).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from shared.errors import InputError
from shared.trajectory import Trajectory
from station.evaluation import EvaluationError, evaluate
from station.learned.data import SIM, LearnedError, SessionData, load_session_data, sensor_inputs
from station.learned.model import LearnedModel, rollout

FloatArray = npt.NDArray[np.float64]

PATH_SAMPLES = 500  # the paper's test path
BASELINES: tuple[str, ...] = ("zero", "constant")


class OverlapError(LearnedError):
    """A test on records the model was trained on."""


def check_held_out(model: LearnedModel, data: SessionData) -> None:
    """Refuse ``data`` if any of its records was in the model's training set.

    Sessions are matched by their key (manifest id and wall-clock start), so
    a copied or renamed folder is still recognised; a different part of a
    training session (:meth:`SessionData.part`) passes if its record numbers
    do not overlap the ones used, including the two poses before each sample.
    """
    for s in model.trained_on():
        if s.get("key") != data.key or not len(data):
            continue
        lo, hi = int(s["first_seq"]), int(s["last_seq"])
        if lo <= int(data.seq[-1]) and int(data.seq[0]) <= hi:
            raise OverlapError(
                f"{data.name}: records {int(data.seq[0])}..{int(data.seq[-1])} overlap the "
                f"training records {lo}..{hi} of {model.name} (session {data.key})"
            )


def cut_paths(data: SessionData, length: int = PATH_SAMPLES) -> list[tuple[int, int]]:
    """Non-overlapping ``[start, stop)`` index ranges of ``length`` consecutive usable records.

    Usable: a ground-truth pose and every sensor reading, consecutive record
    numbers. A path never spans a record without them; the records of a
    stretch that do not fill a whole path are left out.
    """
    if length < 3:
        raise InputError("a path needs at least 3 samples (two start poses and one step)")
    n = len(data)
    ok = np.all(np.isfinite(data.gt), axis=1)
    ok &= np.all(np.isfinite(data.counts), axis=1) & np.all(np.isfinite(data.gyro), axis=1)
    ok &= np.all(np.isfinite(data.accel), axis=1)
    linked = np.ones(n, dtype=bool)  # record i follows record i-1 directly
    linked[1:] = np.diff(data.seq) == 1
    paths: list[tuple[int, int]] = []
    i = 0
    while i < n:
        if not ok[i]:
            i += 1
            continue
        j = i + 1
        while j < n and ok[j] and linked[j]:
            j += 1
        paths.extend((a, a + length) for a in range(i, j - length + 1, length))
        i = j
    return paths


@dataclass(frozen=True)
class PathError:
    session: str
    start_seq: int
    samples: int
    mean_error_m: float  # the paper's metric
    ate_rmse_m: float  # station.evaluation, SE(2) aligned
    final_error_m: float
    path_length_m: float
    clamped_steps: int = 0  # steps whose fed-back motion left the training range


@dataclass(frozen=True)
class PathEvaluation:
    """One method (a model or a baseline) on every held-out path."""

    method: str
    paths: tuple[PathError, ...]

    @property
    def mean_error_m(self) -> float:
        """The paper's metric averaged over the paths."""
        return float(np.mean([p.mean_error_m for p in self.paths])) if self.paths else math.nan

    @property
    def clamped_share(self) -> float:
        """Share of the rolled-out steps whose fed-back motion had to be clamped."""
        steps = sum(p.samples - 2 for p in self.paths)
        return sum(p.clamped_steps for p in self.paths) / steps if steps else 0.0

    @property
    def ate_rmse_m(self) -> float:
        return float(np.mean([p.ate_rmse_m for p in self.paths])) if self.paths else math.nan

    def to_json(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "paths": len(self.paths),
            "mean_error_m": self.mean_error_m,
            "median_path_error_m": float(np.median([p.mean_error_m for p in self.paths]))
            if self.paths
            else math.nan,
            "ate_rmse_m": self.ate_rmse_m,
            "clamped_share": self.clamped_share,
            "per_path": [vars(p) for p in self.paths],
        }


def _baseline(name: str, start: FloatArray, length: int) -> FloatArray:
    b = start.shape[0]
    poses = np.repeat(start[:, 1:2], length, axis=1)
    poses[:, 0] = start[:, 0]
    if name == "constant":
        step = start[:, 1] - start[:, 0]
        poses[:, 1:] = start[:, 1:2] + np.arange(length - 1)[None, :, None] * step[:, None, :]
    elif name != "zero":
        raise LearnedError(f"unknown baseline {name!r} (one of {', '.join(BASELINES)})")
    return poses.reshape(b, length, 3)


def _path_error(data: SessionData, a: int, est: FloatArray, clamped: int = 0) -> PathError:
    idx = np.arange(a, a + len(est))
    gt = data.gt[idx]
    gt_t = data.gt_trajectory(idx)
    if not np.all(np.isfinite(est)):  # an unclamped roll-out that ran off to infinity
        inf = math.inf
        return PathError(data.name, int(data.seq[a]), len(idx), inf, inf, inf, gt_t.path_length())
    d = np.hypot(est[2:, 0] - gt[2:, 0], est[2:, 1] - gt[2:, 1])
    est_t = Trajectory(data.t_ns[idx], est[:, 0], est[:, 1], est[:, 2])
    try:
        ate = evaluate(gt_t, est_t, align="se2").ate.rmse
    except EvaluationError:  # a path on which the robot stood still: nothing to align
        ate = evaluate(gt_t, est_t, align="origin").ate.rmse
    return PathError(
        session=data.name,
        start_seq=int(data.seq[a]),
        samples=len(idx),
        mean_error_m=float(np.mean(d)),
        ate_rmse_m=float(ate),
        final_error_m=float(d[-1]),
        path_length_m=gt_t.path_length(),
        clamped_steps=clamped,
    )


def evaluate_paths(
    method: LearnedModel | str,
    sessions: Sequence[SessionData],
    length: int = PATH_SAMPLES,
    *,
    clamp: bool = True,
) -> PathEvaluation:
    """Roll ``method`` (a model, or a name in :data:`BASELINES`) out on every held-out path.

    A model is refused (:class:`OverlapError`) on a session part it was
    trained on. The paths are the same for every method on the same sessions.
    ``clamp``: see :func:`station.learned.model.rollout`.
    """
    results: list[PathError] = []
    for data in sessions:
        if isinstance(method, LearnedModel):
            check_held_out(method, data)
        paths = cut_paths(data, length)
        if not paths:
            continue
        start = np.stack([data.gt[a : a + 2] for a, _ in paths])
        if isinstance(method, LearnedModel):
            s = sensor_inputs(data, method.sensors)
            r = rollout(method, np.stack([s[a:b] for a, b in paths]), start, clamp=clamp)
            est, clamped = r.poses, r.clamped.tolist()
        else:
            est, clamped = _baseline(method, start, length), [0] * len(paths)
        for (a, _), e, c in zip(paths, est, clamped, strict=True):
            results.append(_path_error(data, a, e, int(c)))
    name = method.name if isinstance(method, LearnedModel) else method
    return PathEvaluation(name, tuple(results))


def predict_trajectory(
    model: LearnedModel,
    session_dir: Path | str,
    gt: str | Path | Trajectory | None = "auto",
    *,
    clamp: bool = True,
) -> Trajectory:
    """The model's odometry for a whole session: one pose per record, at the record times.

    The roll-out starts from the ground truth's poses at the first two
    records, as in the paper's test, and is recursive from there. ``gt``:
    ``"auto"`` takes the simulation truth of a simulated session, else the
    session's ``groundtruth/groundtruth.csv``; ``"sim"`` or a TUM/CSV file or
    a :class:`Trajectory` name it; None starts at the origin with heading 0
    and no motion, the classical methods' convention (for the ``paper``
    variant that puts the arena's x axis where the robot pointed at the start,
    which changes what its heading input means).
    """
    folder = Path(session_dir)
    if isinstance(gt, str) and gt == "auto":
        camera = folder / "groundtruth" / "groundtruth.csv"
        if (folder / "sim_truth.csv").exists():
            gt = SIM
        elif camera.exists():
            gt = camera
        else:
            raise LearnedError(
                f"{folder}: the roll-out starts from two ground-truth poses, and the session "
                "has neither simulation truth nor groundtruth/groundtruth.csv "
                "(run `station groundtruth`, or start at the origin with gt=None)"
            )
    data = load_session_data(folder, gt)
    n = len(data)
    if n < 2:
        raise LearnedError(f"{folder}: {n} record(s); the roll-out needs at least two")
    if gt is None:
        start = np.zeros((2, 3))
    else:
        start = data.gt[:2]
        if not np.all(np.isfinite(start)):
            raise LearnedError(
                f"{folder}: no ground-truth pose at the first two records ({data.gt_source}); "
                "the roll-out starts from them"
            )
    sens = sensor_inputs(data, model.sensors)
    est = rollout(model, sens[None], start[None], clamp=clamp).poses[0]
    return Trajectory(data.t_ns, est[:, 0], est[:, 1], est[:, 2])
