"""Learned odometry: the core paper's five networks, and a variant in the robot's frame.

A separate package from ``station.odometry`` (the classical methods) because
it needs PyTorch and ground truth to train, while those need neither.

- ``data``: a session as one row per record (sensor readings, ground truth)
- ``model``: the network, the two variants, the model file, the roll-out
- ``training``: teacher-forced samples and the training loop
- ``paths``: the paper's test (500-sample held-out paths), baselines,
  :func:`predict_trajectory` for ``station odometry`` / ``station process``
- ``command``: ``station train``

The names below are loaded on first use (PEP 562): PyTorch is an optional
extra (``odomlab[learned]``) and takes a second or two to import, and
``station``'s parser, which every command builds, must not pay for it or
fail without it. ``data`` and ``command`` do not import torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from station.learned.data import (
        SENSOR_SETS,
        SIM,
        VARIANTS,
        LearnedError,
        SessionData,
        load_session_data,
        sensor_inputs,
    )
    from station.learned.model import (
        LearnedModel,
        ModelFileError,
        Rollout,
        describe,
        load_model,
        rollout,
        save_model,
    )
    from station.learned.paths import (
        BASELINES,
        PATH_SAMPLES,
        OverlapError,
        PathError,
        PathEvaluation,
        check_held_out,
        cut_paths,
        evaluate_paths,
        predict_trajectory,
    )
    from station.learned.training import Samples, TrainConfig, build_samples, train

_WHERE = {
    "data": (
        "SENSOR_SETS",
        "SIM",
        "VARIANTS",
        "LearnedError",
        "SessionData",
        "load_session_data",
        "sensor_inputs",
    ),
    "model": (
        "LearnedModel",
        "ModelFileError",
        "Rollout",
        "describe",
        "load_model",
        "rollout",
        "save_model",
    ),
    "paths": (
        "BASELINES",
        "PATH_SAMPLES",
        "OverlapError",
        "PathError",
        "PathEvaluation",
        "check_held_out",
        "cut_paths",
        "evaluate_paths",
        "predict_trajectory",
    ),
    "training": ("Samples", "TrainConfig", "build_samples", "train"),
}
_MODULE_OF = {name: module for module, names in _WHERE.items() for name in names}

__all__ = [
    "BASELINES",
    "PATH_SAMPLES",
    "SENSOR_SETS",
    "SIM",
    "VARIANTS",
    "LearnedError",
    "LearnedModel",
    "ModelFileError",
    "OverlapError",
    "PathError",
    "PathEvaluation",
    "Rollout",
    "Samples",
    "SessionData",
    "TrainConfig",
    "build_samples",
    "check_held_out",
    "cut_paths",
    "describe",
    "evaluate_paths",
    "load_model",
    "load_session_data",
    "predict_trajectory",
    "rollout",
    "save_model",
    "sensor_inputs",
    "train",
]


def __getattr__(name: str) -> Any:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'station.learned' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"station.learned.{module}"), name)
    globals()[name] = value
    return value
