"""The composition root for devices: every configured device, built through the backend table.

Each device kind has a simulated backend and a real driver behind the same
interface (``robot.devices.base``), and ``robot.devices.backends`` says
which class serves which config; ``none`` leaves a device out. Kinds beyond
the five (``extras``) are probes whose samples the records carry raw.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import cast

from robot.clock import Clock
from robot.config import Config
from robot.devices import backends
from robot.devices.base import Camera, Device, Encoders, Imu, Lidar, Motors, Probe
from robot.devices.sim.world import World
from shared.survey import Survey


@dataclass
class Rig:
    clock: Clock
    survey: Survey
    encoders: Encoders | None
    imu: Imu | None
    camera: Camera | None
    lidar: Lidar | None
    motors: Motors
    world: World | None = None
    closed: bool = field(default=False)
    #: device kinds beyond the five, by kind
    extras: dict[str, Probe] = field(default_factory=dict)

    def truth(self, t_ns: int) -> tuple[float, float, float, float, float]:
        assert self.world is not None
        p = self.world.pose_at(t_ns)
        return float(p.x), float(p.y), float(p.theta), float(p.v), float(p.w)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.motors.neutral()
        for dev in (self.encoders, self.imu, self.camera, self.lidar, self.motors):
            if dev is not None:
                dev.close()
        for extra in self.extras.values():
            extra.close()


def build_rig(cfg: Config, clock: Clock, *, camera: bool = True) -> Rig:
    """Every device the config names; ``camera=False`` leaves the camera out whatever it says.

    The simulated world exists while any simulated device reads it; with none
    the session is not simulated (no ground truth from a world nobody sees).
    """
    ctx = backends.BuildContext(cfg, clock)
    built: dict[str, Device] = {}
    try:
        for kind, backend, sec in backends.configured(cfg):
            if kind == "camera" and not camera:
                continue
            built[kind] = backends.build(kind, backend, sec, ctx)
    except BaseException:
        for dev in built.values():
            dev.close()
        raise
    # the table says which class serves each kind; each kind's Protocol is its contract
    extras = {k: cast(Probe, d) for k, d in built.items() if k not in backends.BUILTIN_KINDS}
    return Rig(
        clock,
        ctx.survey(),
        cast(Encoders | None, built.get("encoders")),
        cast(Imu | None, built.get("imu")),
        cast(Camera | None, built.get("camera")),
        cast(Lidar | None, built.get("lidar")),
        cast(Motors, built["motors"]),
        ctx.world_built,
        extras=extras,
    )
