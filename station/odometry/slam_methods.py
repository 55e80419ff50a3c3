"""SLAM as odometry methods: ``slam-graph`` and ``slam-rbpf`` (``station.slam``).

Both take their front end's guesses from another registered method
(``odometry``: ``none`` for constant velocity, LiDAR only), so ``station
process`` compares SLAM fed by each odometry input with the camera's ground
truth, as the third paper (seed 002) does with GMapping. Like every method
they give one pose per record, starting at the origin. The result is
memoised per input and parameters, and the front end per odometry input:
``slam-graph`` and ``slam-rbpf`` from LiDAR only share theirs (``shares``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

from shared.trajectory import Trajectory
from station.odometry.params import MethodParams, param
from station.odometry.registry import get_method
from station.odometry.source import OdometryError, OdometryInput

if TYPE_CHECKING:
    from station.slam.run import SlamResult


@dataclass(frozen=True)
class SlamParams(MethodParams):
    odometry: str = param(
        "none",
        "the odometry method giving the front end's guesses (none: constant velocity)",
    )
    particles: int = param(30, "particles (slam-rbpf)", gt=0)
    seed: int = param(0, "random seed (slam-rbpf)", ge=0)


def slam_result(
    data: OdometryInput, method: str, p: SlamParams, odometry: Trajectory | None = None
) -> SlamResult:
    """SLAM over the input's scans, computed once per input, method and parameters.

    ``odometry`` is ``p.odometry``'s trajectory when the caller has it already
    (station process takes it from the report's table); else it is run here.
    """
    from station.slam.run import front_end, run_slam

    data.require_scans(f"slam-{method}")
    key = ("slam", method, tuple(getattr(p, f.name) for f in dataclasses.fields(p)))
    if key not in data.derived:
        odom = odometry
        if p.odometry != "none" and odom is None:
            if p.odometry.startswith("slam-"):
                raise OdometryError(f"{data.name}: SLAM's odometry cannot be SLAM ({p.odometry})")
            odom = get_method(p.odometry).run(data)
        front = None
        if method == "graph" or odom is None:
            # the ICP front end (rbpf from an odometry has none): graph and rbpf from LiDAR
            # only ask for the same one, which is seconds a minute of scans
            front_key = ("slam_front", p.odometry)
            if front_key not in data.derived:
                data.derived[front_key] = front_end(data.scans, data.scan_t_ns, odom)
            front = data.derived[front_key]
        data.derived[key] = run_slam(
            data.scans, data.scan_t_ns, method, odometry=odom, particles=p.particles,
            seed=p.seed, front=front,
        )  # fmt: skip
    result: SlamResult = data.derived[key]
    return result


def _as_method(data: OdometryInput, method: str, p: SlamParams) -> Trajectory:
    from station.lidar.odometry import interpolate, rebase

    return rebase(interpolate(slam_result(data, method, p).trajectory, data.t_ns))


def slam_graph(data: OdometryInput, p: SlamParams) -> Trajectory:
    return _as_method(data, "graph", p)


def slam_rbpf(data: OdometryInput, p: SlamParams) -> Trajectory:
    return _as_method(data, "rbpf", p)
