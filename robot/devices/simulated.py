"""The simulated devices' entries in the backend table: each built from its config section.

The simulated devices themselves live in ``robot.devices.sim``; these
builders only gather what each needs (the world, the clock, the ``sim.*``
config) so that the rig builds them exactly as it builds real drivers.
"""

from __future__ import annotations

from robot.config import CameraConfig, EncodersConfig, ImuConfig, LidarConfig, MotorsConfig
from robot.devices.backends import BuildContext
from robot.devices.base import Camera, Encoders, Imu, Lidar, Motors


class SimEncodersBackend:
    @staticmethod
    def from_config(cfg: EncodersConfig, ctx: BuildContext) -> Encoders:
        from robot.devices.sim.sensors import SimEncoders

        e = ctx.cfg.sim.encoders
        world = ctx.world()
        return SimEncoders(
            world, ctx.clock, e.rotary_counts_per_rev, e.optical_counts_per_rev, cfg.rate_hz
        )


class SimImuBackend:
    @staticmethod
    def from_config(cfg: ImuConfig, ctx: BuildContext) -> Imu:
        from robot.devices.sim.sensors import SimImu

        sim = ctx.cfg.sim
        return SimImu(ctx.world(), ctx.clock, sim.imu, cfg.rate_hz, sim.seed)


class SimLidarBackend:
    @staticmethod
    def from_config(cfg: LidarConfig, ctx: BuildContext) -> Lidar:
        from robot.devices.sim.sensors import SimLidar

        sim = ctx.cfg.sim
        arena = ctx.survey().arena
        return SimLidar(ctx.world(), ctx.clock, sim.lidar, arena, cfg.rate_hz, sim.seed)


class SimMotorsBackend:
    @staticmethod
    def from_config(cfg: MotorsConfig, ctx: BuildContext) -> Motors:
        from robot.devices.sim.sensors import SimMotors

        return SimMotors(ctx.world(), ctx.clock, cfg.max_track_speed)


class SimCameraBackend:
    @staticmethod
    def from_config(cfg: CameraConfig, ctx: BuildContext) -> Camera:
        import numpy as np

        from robot.devices.sim.camera import SimCamera
        from robot.devices.sim.camera_model import CameraModel
        from robot.devices.sim.render import OverheadRenderer

        sim = ctx.cfg.sim
        model = CameraModel.from_config(sim.camera, cfg.width, cfg.height)
        renderer = OverheadRenderer(
            model,
            ctx.survey(),
            sim.robot,
            noise_sigma=sim.camera.noise_sigma,
            exposure_ms=sim.camera.exposure_ms,
            supersample=sim.camera.supersample,
            jpeg_quality=cfg.jpeg_quality,
            rng=np.random.default_rng([sim.seed, 5]),
        )
        return SimCamera(
            ctx.world(), ctx.clock, renderer, fps=cfg.fps, width=cfg.width, height=cfg.height
        )
