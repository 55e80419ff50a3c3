"""The paper's odometry network, its model file, and the recursive roll-out.

The network (core paper, section 5.3): fully connected, 32, 32 and 16 ReLU
units, a 10 % dropout between the third hidden layer and the 3-unit linear
output. Per step k its inputs are the sensor set's readings
(:func:`station.learned.data.sensor_inputs`), the time step, the last
position change ``(x[k-1] - x[k-2], y[k-1] - y[k-2])`` and the last heading
``theta[k-1]``; its outputs are the change of x, y and heading, added to the
previous pose. Inputs and outputs are standardised with the training set's
mean and standard deviation, which are part of the model.

Two variants share the network and differ only in the frame of the motion
(:func:`state_inputs`, :func:`to_world`):

- ``paper``: as published. The motion is in the world (arena) frame and the
  heading is an input (wrapped to [-pi, pi], as the camera reports it), so the
  network itself has to learn to rotate the tracks' motion by the heading
  (a product of inputs, which ReLU units can only approximate piecewise), and
  the wrap at +-pi is a jump in an input for the same motion.
- ``body`` (ours): the last motion goes in, and the motion comes out, in the
  robot's frame at the previous pose (forward, sideways, dtheta); the roll-out
  rotates it by the current heading. The absolute heading is no input: the
  motion of a robot does not depend on which way the arena is drawn.

The roll-out is recursive from two ground-truth poses, as in the paper's test:
each step's "last position change" and "last heading" are the network's own
earlier outputs. Training instead feeds the ground truth there (teacher
forcing), so errors the network makes at test time are inputs it never saw.
"""

from __future__ import annotations

import io
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from shared.atomic import write_atomic
from shared.errors import MissingFileError
from station.learned.data import SENSOR_SETS, VARIANTS, LearnedError, sensor_input_names

FloatArray = npt.NDArray[np.float64]

HIDDEN: tuple[int, ...] = (32, 32, 16)
DROPOUT = 0.1

FORMAT = "odomlab.learned-odometry"
FORMAT_VERSION = 1

_STATE_NAMES = {
    "paper": ("last_dx", "last_dy", "last_theta"),
    "body": ("last_forward", "last_sideways"),
}
OUTPUT_NAMES = {
    "paper": ("dx", "dy", "dtheta"),
    "body": ("forward", "sideways", "dtheta"),
}


class ModelFileError(LearnedError):
    """A model file that cannot be used: corrupt, foreign, or inconsistent."""


def check_variant(variant: str) -> str:
    if variant not in VARIANTS:
        raise LearnedError(f"unknown variant {variant!r} (one of {', '.join(VARIANTS)})")
    return variant


def input_names(sensors: str, variant: str) -> tuple[str, ...]:
    """The network's inputs in column order: sensor set, ``dt``, then the previous state."""
    return sensor_input_names(sensors) + _STATE_NAMES[check_variant(variant)]


class OdometryNet(nn.Module):
    """Fully connected n-32-32-16-3, ReLU, 10 % dropout before the output layer."""

    def __init__(self, n_inputs: int) -> None:
        super().__init__()
        a, b, c = HIDDEN
        self.layers = nn.Sequential(
            nn.Linear(n_inputs, a),
            nn.ReLU(),
            nn.Linear(a, b),
            nn.ReLU(),
            nn.Linear(b, c),
            nn.ReLU(),
            nn.Dropout(DROPOUT),
            nn.Linear(c, 3),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.layers(x)
        return out


# -- the frame of the motion: the one place the two variants differ ----------------------


def state_inputs(variant: str, motion: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """The previous-state inputs from the last position change (N x 2) and heading (N).

    Used both to build the training set (from the ground truth) and in the
    roll-out (from the network's own poses), so the two cannot disagree.
    """
    if variant == "paper":
        wrapped = torch.atan2(torch.sin(heading), torch.cos(heading))
        return torch.column_stack([motion[:, 0], motion[:, 1], wrapped])
    c, s = torch.cos(heading), torch.sin(heading)
    return torch.column_stack(
        [c * motion[:, 0] + s * motion[:, 1], -s * motion[:, 0] + c * motion[:, 1]]
    )


def to_target(variant: str, delta: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """A world-frame step (dx, dy, dtheta), N x 3, as the variant's network outputs it."""
    if variant == "paper":
        return delta
    c, s = torch.cos(heading), torch.sin(heading)
    dx, dy = delta[:, 0], delta[:, 1]
    return torch.column_stack([c * dx + s * dy, -s * dx + c * dy, delta[:, 2]])


def to_world(variant: str, out: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`to_target`: the network's output as a world-frame step."""
    if variant == "paper":
        return out
    c, s = torch.cos(heading), torch.sin(heading)
    f, side = out[:, 0], out[:, 1]
    return torch.column_stack([c * f - s * side, s * f + c * side, out[:, 2]])


# -- the model ----------------------------------------------------------------------------


@dataclass
class Scalers:
    """Training-set mean and standard deviation of every input and output (float64)."""

    input_mean: FloatArray
    input_std: FloatArray
    output_mean: FloatArray
    output_std: FloatArray
    input_min: FloatArray  # the training range, to keep the roll-out's fed-back inputs in it
    input_max: FloatArray

    @staticmethod
    def fit(inputs: FloatArray, targets: FloatArray) -> Scalers:
        """Mean and std per column; a constant column (the simulator's dt) gets std 1.

        A constant input carries no information in training, and dividing by
        its zero spread would turn any other value at test time into infinity.
        """

        def spread(a: FloatArray) -> FloatArray:
            s = a.std(axis=0)
            return np.where(s > 1e-12 * np.maximum(1.0, np.abs(a.mean(axis=0))), s, 1.0)

        return Scalers(
            inputs.mean(axis=0),
            spread(inputs),
            targets.mean(axis=0),
            spread(targets),
            inputs.min(axis=0),
            inputs.max(axis=0),
        )


@dataclass
class LearnedModel:
    """A trained network with everything needed to use it on another session."""

    net: OdometryNet
    sensors: str
    variant: str
    input_names: tuple[str, ...]
    scalers: Scalers
    config: dict[str, Any] = field(default_factory=dict)  # how it was trained, on what
    torch_version: str = str(torch.__version__)  # a plain str: TorchVersion is no safe global

    @property
    def output_names(self) -> tuple[str, ...]:
        return OUTPUT_NAMES[self.variant]

    @property
    def name(self) -> str:
        return f"{self.sensors} ({self.variant})"

    def trained_on(self) -> list[dict[str, Any]]:
        """The training sessions: key, folder, the records used (first and last seq), samples."""
        sessions: list[dict[str, Any]] = self.config.get("sessions", [])
        return sessions


def _tensor(a: FloatArray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))


@dataclass(frozen=True)
class Rollout:
    """Poses B x L x 3 (x, y, theta) and, per path, how many steps had a clamped input."""

    poses: FloatArray
    clamped: npt.NDArray[np.int64]


def rollout(
    model: LearnedModel, sensor: FloatArray, start: FloatArray, *, clamp: bool = True
) -> Rollout:
    """Roll the network out over B paths at once.

    ``sensor`` is B x L x m, the per-record inputs of the model's sensor set
    (:func:`station.learned.data.sensor_inputs`) along each path; ``start``
    is B x 2 x 3, the two first poses of each path, which are kept as given.
    Pose k (k >= 2) is pose k-1 plus the network's step from sensor row k, the
    time step, and the motion and heading of the poses k-2 and k-1 *it
    produced*.

    ``clamp``: the fed-back motion inputs are kept inside the range they had
    in training. Without it, a network whose output grows faster than its
    "last motion" input outside that range (a ReLU network extrapolates
    linearly, with any slope) feeds its own growth back and the roll-out runs
    off to infinity within a few dozen steps; with it, such a step is counted
    in ``clamped`` so the evaluation can show how often a network left what it
    was trained on. The network itself is unchanged.

    A sensor value that is missing (NaN) is replaced by its training mean,
    with a warning, so a record with a lost reading still gets a pose. The
    steps run in a Python loop (each depends on the previous one) but over all
    B paths at once, so many test paths cost what one does; pose sums are
    float64, the network float32 like its weights.
    """
    if sensor.ndim != 3 or start.shape != (sensor.shape[0], 2, 3):
        raise ValueError(
            f"rollout: sensor B x L x m and start B x 2 x 3, got {sensor.shape}, {start.shape}"
        )
    b, length, m = sensor.shape
    sc = model.scalers
    if m + len(_STATE_NAMES[model.variant]) != len(sc.input_mean):
        raise LearnedError(f"rollout: {m} sensor inputs, the model {model.name} needs others")
    s = np.array(sensor, dtype=np.float64)
    missing = ~np.isfinite(s[:, 2:])
    if missing.any():
        warnings.warn(
            f"{int(missing.any(axis=2).sum())} steps have missing sensor readings; "
            "the training mean stands in for them",
            stacklevel=2,
        )
        s = np.where(np.isfinite(s), s, np.broadcast_to(sc.input_mean[:m], s.shape))
    x_mean, x_std = _tensor(sc.input_mean), _tensor(sc.input_std)
    y_mean, y_std = _tensor(sc.output_mean), _tensor(sc.output_std)
    lo, hi = _tensor(sc.input_min[m : m + 2]), _tensor(sc.input_max[m : m + 2])
    sens = _tensor(s)
    poses = torch.zeros((b, length, 3), dtype=torch.float64)
    poses[:, :2] = _tensor(start)
    clamped = torch.zeros(b, dtype=torch.int64)
    net = model.net
    was_training = net.training
    net.eval()
    try:
        with torch.no_grad():
            for k in range(2, length):
                prev = poses[:, k - 1]
                heading = prev[:, 2]
                state = state_inputs(model.variant, prev[:, :2] - poses[:, k - 2, :2], heading)
                if clamp:
                    motion = state[:, :2]
                    kept = torch.minimum(torch.maximum(motion, lo), hi)
                    clamped += (kept != motion).any(dim=1).long()
                    state[:, :2] = kept
                x = (torch.cat([sens[:, k], state], dim=1) - x_mean) / x_std
                out = net(x.float()).double() * y_std + y_mean
                poses[:, k] = prev + to_world(model.variant, out, heading)
    finally:
        net.train(was_training)
    return Rollout(poses.numpy(), clamped.numpy())


# -- the model file -----------------------------------------------------------------------


def model_payload(model: LearnedModel) -> dict[str, Any]:
    """What a model file holds: tensors, plain Python values, nothing executable."""
    sc = model.scalers
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "sensors": model.sensors,
        "variant": model.variant,
        "input_names": list(model.input_names),
        "output_names": list(model.output_names),
        "architecture": {"hidden": list(HIDDEN), "dropout": DROPOUT, "activation": "relu"},
        "state_dict": model.net.state_dict(),
        "scalers": {
            "input_mean": _tensor(sc.input_mean),
            "input_std": _tensor(sc.input_std),
            "output_mean": _tensor(sc.output_mean),
            "output_std": _tensor(sc.output_std),
            "input_min": _tensor(sc.input_min),
            "input_max": _tensor(sc.input_max),
        },
        "config": model.config,
        "torch_version": model.torch_version,
    }


def save_model(model: LearnedModel, path: Path | str) -> None:
    """Write the model file atomically (``torch.save`` of :func:`model_payload`)."""
    buf = io.BytesIO()
    torch.save(model_payload(model), buf)
    write_atomic(Path(path), buf.getvalue())


_INPUT_SCALERS = ("input_mean", "input_std", "input_min", "input_max")
_OUTPUT_SCALERS = ("output_mean", "output_std")


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__


def load_model(path: Path | str) -> LearnedModel:
    """Read a model file written by :func:`save_model` (``station train``).

    Loaded with ``weights_only=True``: a model file is data, and a pickle
    from elsewhere must not run code on the station. Anything that is not a
    complete, self-consistent model of this format raises
    :class:`ModelFileError` naming the file and what is wrong with it.
    """
    path = Path(path)
    if not path.exists():
        raise MissingFileError(f"{path}: no such model file")
    if path.is_dir():
        raise ModelFileError(f"{path}: is a folder, not a model file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many kinds for a damaged or foreign file
        raise ModelFileError(
            f"{path}: not a readable model file (corrupt, truncated, or not written by "
            f"`station train`): {_first_line(e)}"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ModelFileError(
            f"{path}: a torch file, but not an odomlab learned-odometry model "
            f"(no format {FORMAT!r}; it may be a bare state_dict or another project's model)"
        )
    version = payload.get("format_version")
    if version != FORMAT_VERSION:
        raise ModelFileError(
            f"{path}: model format version {version!r}; this station reads version {FORMAT_VERSION}"
        )

    def bad(what: str) -> ModelFileError:
        return ModelFileError(f"{path}: damaged model file: {what}")

    try:
        sensors, variant = payload["sensors"], payload["variant"]
        names = tuple(payload["input_names"])
        sc = payload["scalers"]
        state = payload["state_dict"]
        config = payload["config"]
        torch_version = str(payload["torch_version"])
    except (KeyError, TypeError) as e:
        raise bad(f"missing {e}") from None
    if sensors not in SENSOR_SETS:
        raise bad(f"unknown sensor set {sensors!r}")
    if variant not in VARIANTS:
        raise bad(f"unknown variant {variant!r}")
    expected = input_names(sensors, variant)
    if names != expected:
        raise bad(
            f"its inputs {list(names)} are not this station's inputs for {sensors} "
            f"({variant}): {list(expected)}"
        )
    if not isinstance(config, dict):
        raise bad("the training config is not a mapping")
    try:
        arrays = {k: sc[k].numpy().astype(np.float64) for k in _INPUT_SCALERS + _OUTPUT_SCALERS}
    except (KeyError, TypeError, AttributeError) as e:
        raise bad(f"scalers: {_first_line(e)}") from None
    shapes = {k: a.shape for k, a in arrays.items()}
    want = {k: (len(names),) for k in _INPUT_SCALERS} | {k: (3,) for k in _OUTPUT_SCALERS}
    if shapes != want:
        raise bad(f"scaler shapes {shapes}, expected {want}")
    if not all(np.all(np.isfinite(a)) for a in arrays.values()) or any(
        np.any(arrays[k] <= 0) for k in ("input_std", "output_std")
    ):
        raise bad("scalers that are not finite, or a standard deviation <= 0")
    net = OdometryNet(len(names))
    try:
        net.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError, AttributeError) as e:
        raise bad(f"weights do not fit the network: {_first_line(e)}") from None
    if not all(bool(torch.isfinite(p).all()) for p in net.parameters()):
        raise bad("weights that are not finite")
    net.eval()
    return LearnedModel(
        net=net,
        sensors=sensors,
        variant=variant,
        input_names=names,
        scalers=Scalers(**arrays),
        config=config,
        torch_version=torch_version,
    )


def describe(model: LearnedModel) -> str:
    """One line: what the model is and how it was trained."""
    c = model.config
    secs = c.get("train_seconds")
    took = f" in {secs:.1f} s" if isinstance(secs, float) and math.isfinite(secs) else ""
    return (
        f"{model.name}: {c.get('samples', '?')} samples from {len(model.trained_on())} "
        f"session(s), {c.get('epochs', '?')} epochs{took}, torch {model.torch_version}"
    )
