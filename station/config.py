"""The station's small config: where the robot is, its pinned key, our own keys.

``~/.config/odomlab/station.toml`` (or ``$ODOMLAB_STATION_CONFIG``, or
``--config``); every value can also be given as a flag, so daily use is short::

    robot = "192.168.4.1"             # the robot's address
    control_port = 7711
    telemetry_port = 7712
    key_port = 7713                   # where station keys pin fetches the robot's key
    robot_key = "~/.config/odomlab/robot.key"   # pinned public key of the robot
    keys_dir = "~/.config/odomlab"    # station.key / station.key_secret
    data_dir = "~/odomlab-data"       # where pulled sessions are unpacked
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Annotated, Any

import msgspec

from shared.defaults import CONTROL_PORT, KEY_PORT, TELEMETRY_PORT
from shared.errors import UserError

DEFAULT_DIR = Path("~/.config/odomlab")


class StationConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    robot: str = "127.0.0.1"
    control_port: Annotated[int, msgspec.Meta(ge=1, le=65535)] = CONTROL_PORT
    telemetry_port: Annotated[int, msgspec.Meta(ge=1, le=65535)] = TELEMETRY_PORT
    key_port: Annotated[int, msgspec.Meta(ge=1, le=65535)] = KEY_PORT  # robotd's key for pinning
    robot_key: str = str(DEFAULT_DIR / "robot.key")
    keys_dir: str = str(DEFAULT_DIR)
    data_dir: str = "~/odomlab-data"
    timeout_s: Annotated[float, msgspec.Meta(gt=0, le=600)] = 5.0

    @property
    def robot_key_path(self) -> Path:
        return Path(self.robot_key).expanduser()

    @property
    def keys_path(self) -> Path:
        return Path(self.keys_dir).expanduser()

    @property
    def data_path(self) -> Path:
        return Path(self.data_dir).expanduser()


class StationConfigError(UserError, ValueError):
    pass


def config_path(explicit: Path | None) -> Path:
    if explicit is not None:
        return explicit
    env = os.environ.get("ODOMLAB_STATION_CONFIG")
    return Path(env) if env else (DEFAULT_DIR / "station.toml").expanduser()


def load_station_config(explicit: Path | None, overrides: dict[str, Any]) -> StationConfig:
    path = config_path(explicit)
    data: dict[str, Any] = {}
    if path.exists():
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as e:
            raise StationConfigError(f"{path}: not valid TOML: {e}") from None
    elif explicit is not None:
        raise StationConfigError(f"{path}: no such station config file")
    data.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return msgspec.convert(data, type=StationConfig)
    except msgspec.ValidationError as e:
        raise StationConfigError(f"{path}: {e}") from None
