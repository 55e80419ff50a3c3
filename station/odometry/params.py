"""Method parameters: one frozen dataclass per method, defaults from the session, TOML overrides.

A method's parameters live in one place, its dataclass, so the report can
print exactly what a trajectory was computed with. Geometry that the robot's
config knows (track width, sprocket radius, counts per revolution, ...) is
taken from the session's manifest, so a session recorded with another robot
config is processed with that config's numbers without anyone retyping them;
anything can be overridden by a small flat TOML file (``--params``)::

    track_width = 0.46   # m
    still_min_s = 0.8

Fields are declared with :func:`param`, which records a help text and the
allowed range; :func:`make_params` checks types and ranges and names the file
and the key in a one-line error.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any, TypeVar

from shared.textfile import read_user_text
from station.odometry.source import OdometryError, OdometryInput


def param(
    default: Any,
    help: str,
    *,
    gt: float | None = None,
    ge: float | None = None,
    choices: tuple[str, ...] = (),
) -> Any:
    """A dataclass field with its help text and the range a value must be in."""
    meta = {"help": help, "gt": gt, "ge": ge, "choices": choices}
    return dataclasses.field(default=default, metadata=meta)


class MethodParams:
    """Base of every method's (frozen dataclass) parameters."""

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)  # type: ignore[call-overload]


P = TypeVar("P", bound=MethodParams)


def _lookup(config: dict[str, Any], dotted: str) -> Any:
    node: Any = config
    for key in dotted.split("."):
        if not isinstance(node, dict) or key not in node:
            return None
        node = node[key]
    return node


def config_defaults(data: OdometryInput | None) -> dict[str, Any]:
    """Parameter values the robot config in effect knows, by parameter name.

    The track width of a simulated session is the simulator's physical one
    (``sim.robot.track_width``); of a real robot, the one the drive mixes with
    (``drive.track_width``), the only geometry its config has. The sprocket
    radius and counts per revolution exist only under ``sim.*`` so far, and
    are used for both (override them with ``--params`` for other hardware).
    """
    cfg = data.config if data is not None else {}
    simulated = data.simulated if data is not None else True
    paths = {
        "track_width": "sim.robot.track_width" if simulated else "drive.track_width",
        "sprocket_radius": "sim.robot.sprocket_radius",
        "rotary_counts_per_rev": "sim.encoders.rotary_counts_per_rev",
        "optical_counts_per_rev": "sim.encoders.optical_counts_per_rev",
        "sign_lag_s": "sim.robot.motor_time_constant",
        "gyro_sigma": "sim.imu.gyro_noise",
    }
    out: dict[str, Any] = {}
    for name, dotted in paths.items():
        value = _lookup(cfg, dotted)
        if value is None and dotted.startswith("sim.robot.track"):
            value = _lookup(cfg, "drive.track_width")
        if isinstance(value, int | float) and not isinstance(value, bool):
            out[name] = value
    return out


def _check_value(f: dataclasses.Field[Any], value: Any, where: str) -> Any:
    default = f.default
    meta = f.metadata
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise OdometryError(f"{where}: expected true or false, got {value!r}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise OdometryError(f"{where}: expected a string, got {value!r}")
        if meta["choices"] and value not in meta["choices"]:
            raise OdometryError(f"{where}: expected one of {', '.join(meta['choices'])}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise OdometryError(f"{where}: expected a whole number, got {value!r}")
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise OdometryError(f"{where}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise OdometryError(f"{where}: expected a finite number, got {value}")
    if meta["gt"] is not None and not value > meta["gt"]:
        raise OdometryError(f"{where}: must be > {meta['gt']:g}, got {value}")
    if meta["ge"] is not None and not value >= meta["ge"]:
        raise OdometryError(f"{where}: must be >= {meta['ge']:g}, got {value}")
    return value


def make_params(
    cls: type[P],
    data: OdometryInput | None,
    overrides: dict[str, Any] | None = None,
    source: str = "<params>",
) -> P:
    """The method's parameters: dataclass defaults < the session's config < ``overrides``."""
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    values: dict[str, Any] = {}
    for name, value in config_defaults(data).items():
        if name in fields:
            where = f"{data.name if data else '<config>'}: config value for {name}"
            values[name] = _check_value(fields[name], value, where)
    for name, value in (overrides or {}).items():
        if name not in fields:
            known = ", ".join(fields)
            raise OdometryError(f"{source}: {name}: unknown parameter (this method has: {known})")
        values[name] = _check_value(fields[name], value, f"{source}: {name}")
    return cls(**values)


def read_params_file(path: Path) -> dict[str, Any]:
    """A flat TOML table of parameter overrides."""
    text = read_user_text(Path(path), "params file", OdometryError)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise OdometryError(f"{path}: not valid TOML: {e}") from None
    for key, value in data.items():
        if isinstance(value, dict):
            raise OdometryError(f"{path}: [{key}]: expected flat key = value lines, not a table")
    return data


def describe_params(cls: type[MethodParams]) -> list[tuple[str, Any, str]]:
    """(name, built-in default, help) of every parameter, for ``--list``."""
    built_in = make_params(cls, None)
    return [
        (f.name, getattr(built_in, f.name), f.metadata.get("help", ""))
        for f in dataclasses.fields(cls)  # type: ignore[arg-type]
    ]


def format_value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)
