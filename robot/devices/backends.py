"""The backend table: (device kind, backend) -> the class that builds that device from its config.

The only place that knows which class serves which config, for the rig
(``robot.rig``) and ``robotd check`` alike; simulated devices are registered
the same way as real ones. Entries are ``"module:Class"`` strings, imported
when first used, so the simulated rig never imports pyserial or smbus2.

A new device kind is one file (a class with ``from_config`` - usually a
``robot.devices.runtime.DeviceRuntime`` - that reads like a ``Probe``) plus one
line here, as in Klipper's ``extras/``. Its config section is
``[devices.<kind>]`` with a ``backend`` key; the class's nested ``Config``
(a msgspec Struct) validates the rest, and its samples go into each record's
``extras``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import msgspec

from robot.clock import Clock
from robot.devices.base import Device

if TYPE_CHECKING:
    from robot.config import Config
    from robot.devices.sim.world import World
    from shared.survey import Survey

#: the kinds the daemon knows by name (its Rig has one attribute each); any other is an extra
BUILTIN_KINDS = ("encoders", "imu", "camera", "motors", "lidar")

BACKENDS: dict[tuple[str, str], str | type] = {
    ("encoders", "sim"): "robot.devices.simulated:SimEncodersBackend",
    ("encoders", "board"): "robot.devices.encoder_board.driver:EncoderBoard",
    ("imu", "sim"): "robot.devices.simulated:SimImuBackend",
    ("imu", "mpu6050"): "robot.devices.mpu6050:Mpu6050",
    ("camera", "sim"): "robot.devices.simulated:SimCameraBackend",
    ("camera", "v4l2"): "robot.devices.v4l2:V4l2Camera",
    ("motors", "sim"): "robot.devices.simulated:SimMotorsBackend",
    ("motors", "pca9685"): "robot.devices.pca9685:Pca9685Motors",
    ("lidar", "sim"): "robot.devices.simulated:SimLidarBackend",
    ("lidar", "rplidar"): "robot.devices.rplidar.driver:Rplidar",
}


class Backend(Protocol):
    def from_config(self, cfg: Any, ctx: BuildContext) -> Device: ...


class BackendConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The config of an extra kind whose class declares no ``Config`` of its own."""

    backend: str


@dataclass
class BuildContext:
    """What a backend may need beside its own config section; the world is made on first use."""

    cfg: Config
    clock: Clock
    _survey: Survey | None = None
    _world: World | None = field(default=None, repr=False)

    def survey(self) -> Survey:
        if self._survey is None:
            from shared.survey import DEFAULT_SURVEY, load_survey

            s = self.cfg.survey
            self._survey = load_survey(Path(s) if s else DEFAULT_SURVEY)
        return self._survey

    def world(self) -> World:
        if self._world is None:
            from robot.devices.sim.world import World

            self._world = World(self.cfg.sim, self.clock.now_ns())
        return self._world

    @property
    def world_built(self) -> World | None:
        """The world if a simulated device asked for it (else the session is not simulated)."""
        return self._world


def backend_class(kind: str, backend: str) -> Backend:
    entry = BACKENDS.get((kind, backend))
    if entry is None:
        known = ", ".join(sorted(b for k, b in BACKENDS if k == kind)) or "none"
        raise KeyError(f"no backend {backend!r} for device kind {kind!r} (known: {known})")
    if isinstance(entry, str):
        module, _, name = entry.partition(":")
        entry = getattr(importlib.import_module(module), name)
        assert isinstance(entry, type)
        BACKENDS[(kind, backend)] = entry
    cls: Backend = entry  # type: ignore[assignment]
    return cls


def kinds() -> list[str]:
    """Every kind in the table, the built-in ones first."""
    extra = sorted({k for k, _ in BACKENDS} - set(BUILTIN_KINDS))
    return [*BUILTIN_KINDS, *extra]


def section(cfg: Config, kind: str) -> Any:
    """The config section of a kind (None: an extra kind the config does not name)."""
    if kind in BUILTIN_KINDS:
        return getattr(cfg.devices, kind)
    return cfg.devices.extra.get(kind)


def configured(cfg: Config) -> list[tuple[str, str, Any]]:
    """(kind, backend, section) of every device the config asks for (not ``none``)."""
    out = []
    for kind in [*BUILTIN_KINDS, *cfg.devices.extra]:
        sec = section(cfg, kind)
        if sec is not None and sec.backend != "none":
            out.append((kind, sec.backend, sec))
    return out


def build(kind: str, backend: str, sec: Any, ctx: BuildContext) -> Device:
    return backend_class(kind, backend).from_config(sec, ctx)


def extra_config_type(kind: str, backend: str) -> type[msgspec.Struct]:
    """The Struct that validates ``[devices.<kind>]`` for an extra kind's backend."""
    cls = backend_class(kind, backend)
    t = getattr(cls, "Config", BackendConfig)
    assert isinstance(t, type) and issubclass(t, msgspec.Struct)
    return t
