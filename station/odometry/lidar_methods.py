"""LiDAR odometry methods: ``icp`` (scan matching) and ``generalized`` (seed 002).

Both are thin adapters from an :class:`OdometryInput` to
``station.lidar.odometry``, which does the work:

- ``icp`` chains ICP matches over the scans (scan-to-local-map by default).
  Its initial guesses are the source's own odometry when it has one (a
  CARMEN log's ``ODOM`` lines), else constant velocity: the method stays
  LiDAR-only on a session, so it can be compared with the encoder methods.
  Each revolution is de-skewed (the robot's motion during the sweep undone)
  with the motion of the previous match, then again with the motion its own
  match found (``deskew_passes``); ``deskew_gyro`` takes the rotation from
  the gyro instead (more exact in sharp turns, but then it is LiDAR + gyro).
- ``generalized`` takes only the speed from that scan matching and the turn
  rate from the bias-corrected gyro (eqs. 5-9).

The scan trajectory has one pose per scan; like every method these give one
pose per record, at the record times, starting at the origin: the scan poses
are interpolated linearly to the record times (held before the first scan
and after the last, at most one revolution) and re-based on the first record.
A CARMEN log's records are its scans, so there nothing is interpolated.

The ICP parameters' defaults are ``icp_odometry``'s own, written out here
rather than read from its signature: importing the scan matcher pulls in
``scipy.spatial`` (0.17 s), which every ``station odometry`` run of an encoder
method would pay. A test checks that they still agree.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from shared.trajectory import Trajectory
from station.odometry.inertial import StillParams, gyro_heading
from station.odometry.params import MethodParams, param
from station.odometry.source import OdometryError, OdometryInput
from station.odometry.tracks import OdometryWarning

if TYPE_CHECKING:
    from station.lidar.odometry import LidarOdometry

#: station.lidar.odometry.MODES and station.lidar.icp.METHODS
MODES = ("scan_to_scan", "scan_to_map")
ICP_METHODS = ("point_to_point", "point_to_line")
#: icp_odometry's keyword defaults (max_dist: its gates, widest first)
ICP_DEFAULTS: dict[str, Any] = {
    "mode": "scan_to_map",
    "method": "point_to_line",
    "map_scans": 10,
    "max_dist": (1.0, 0.3),
    "trim": 0.9,
    "min_points": 20,
    "min_inliers": 0.3,
    "deskew": True,
    "deskew_passes": 2,
    "map_voxel": 0.03,
    "robust": True,
}
_D = ICP_DEFAULTS
#: warn when more than this share of the matches is degenerate (corridor-like)
DEGENERATE_WARN = 0.1


@dataclass(frozen=True)
class IcpParams(MethodParams):
    mode: str = param(
        _D["mode"],
        "scan_to_map: match each scan to the last map_scans scans placed with their poses; "
        "scan_to_scan: to the previous scan only (drifts more)",
        choices=MODES,
    )
    method: str = param(
        _D["method"],
        "ICP error: a point's distance to its pair's line, or point",
        choices=ICP_METHODS,
    )
    map_scans: int = param(_D["map_scans"], "scans in the local map (scan_to_map)", gt=0)
    gate_m: float = param(
        float(_D["max_dist"][0]), "m, the first, wide pairing gate (pulls a poor guess in)", gt=0
    )
    fine_gate_m: float = param(
        float(_D["max_dist"][-1]), "m, the final, narrow pairing gate (at most gate_m)", gt=0
    )
    trim: float = param(_D["trim"], "share of the closest pairs kept (trimmed ICP), <= 1", gt=0)
    min_inliers: float = param(
        _D["min_inliers"], "a match pairing fewer than this share failed: keep its guess", ge=0
    )
    min_points: int = param(_D["min_points"], "scans with fewer returns are not matched", ge=3)
    deskew: bool = param(
        _D["deskew"], "undo the robot's motion during each revolution (timed scans only)"
    )
    deskew_gyro: bool = param(
        False, "de-skew with the gyro's turn rate, not the previous match's (LiDAR + gyro)"
    )
    # two passes by default: measured on four short simulated sessions (random operator,
    # the demo's scripted runs) ATE 0.33-1.53 cm with two, 0.35-1.22 cm with one, but over
    # an hour 3.8 cm with two against 7.5 cm with one; one is 35 % faster (370 scans/s
    # against 275)
    deskew_passes: int = param(
        _D["deskew_passes"],
        "1: de-skew with the previous match's motion; 2: again with the scan's own",
        gt=0,
    )
    map_voxel_m: float = param(
        _D["map_voxel"], "m, the local map keeps one mean point per cell this size; 0: all", ge=0
    )
    robust: bool = param(
        _D["robust"],
        "judge each match by its fit; from zero motion and a search when it fails (flagged)",
    )


@dataclass(frozen=True)
class GeneralizedParams(IcpParams, StillParams):
    """The scan matching that gives the speed, and the standstills that give the gyro bias."""

    heading_drift_window_s: float = param(
        0.0,
        "s; > 0: take out the gyro heading's slow drift against the scan matcher's heading "
        "over windows this long (not in the paper); 0: the gyro alone",
        ge=0,
    )


def _icp_kwargs(data: OdometryInput, p: IcpParams) -> dict[str, Any]:
    """``icp_odometry``'s keyword arguments: the one place that maps parameters onto them.

    Anything else the scan matcher takes is one more entry here (plus a
    field in :class:`IcpParams` if it is a choice, which keys the memo).
    """
    if p.trim > 1:
        raise OdometryError(f"{data.name}: trim must be <= 1, got {p.trim}")
    if p.deskew_passes > 2:
        raise OdometryError(f"{data.name}: deskew_passes must be 1 or 2, got {p.deskew_passes}")
    if p.fine_gate_m > p.gate_m:
        raise OdometryError(
            f"{data.name}: fine_gate_m ({p.fine_gate_m:g}) must not exceed gate_m ({p.gate_m:g})"
        )
    return {
        "mode": p.mode,
        "method": p.method,
        "map_scans": p.map_scans,
        "max_dist": (p.gate_m, p.fine_gate_m),
        "trim": p.trim,
        "min_points": p.min_points,
        "min_inliers": p.min_inliers,
        "deskew": p.deskew,
        "deskew_passes": p.deskew_passes,
        "gyro": _gyro(data, p) if p.deskew and p.deskew_gyro else None,
        "map_voxel": p.map_voxel_m,
        "robust": p.robust,
    }


def _gyro(data: OdometryInput, p: IcpParams) -> tuple[Any, Any]:
    data.require_imu("de-skewing with the gyro (deskew_gyro)")
    return data.imu_t, data.gyro[:, 2]


def scan_matching(data: OdometryInput, p: IcpParams, what: str) -> LidarOdometry:
    """ICP odometry over the input's scans, computed once per input and parameter set.

    ``station process`` runs ``icp`` and ``generalized`` on the same input:
    the match (seconds on a minute of scans) is shared, not repeated.
    """
    from station.lidar.odometry import icp_odometry

    data.require_scans(what)
    kw = _icp_kwargs(data, p)
    # keyed by the ICP parameters alone: generalized's extra (standstill) ones do not matter
    key = ("scan_matching", tuple(getattr(p, f.name) for f in dataclasses.fields(IcpParams)))
    if key not in data.derived:
        lo = icp_odometry(data.scans, data.scan_t_ns, odom=data.odom_guess, **kw)
        _warn_quality(data, lo, p)
        data.derived[key] = lo
    result: LidarOdometry = data.derived[key]
    return result


def _warn_quality(data: OdometryInput, lo: LidarOdometry, p: IcpParams) -> None:
    failed = sum(r.inlier_share < p.min_inliers for r in lo.results)
    if failed:
        warnings.warn(
            f"{data.name}: {failed} of {len(lo.results)} scan matches failed "
            "(too few pairs): their guesses were kept",
            OdometryWarning,
            stacklevel=3,
        )
    if any(lo.flagged):
        warnings.warn(
            f"{data.name}: {sum(lo.flagged)} of {len(lo.results)} scan matches failed the fit "
            "check even after the search: kept, but not to be trusted",
            OdometryWarning,
            stacklevel=3,
        )
    if lo.degenerate_share > DEGENERATE_WARN:
        warnings.warn(
            f"{data.name}: {lo.degenerate_share:.0%} of the scan matches were degenerate "
            "(a corridor-like view constrains one direction poorly)",
            OdometryWarning,
            stacklevel=3,
        )


def icp(data: OdometryInput, p: IcpParams) -> Trajectory:
    from station.lidar.odometry import interpolate, rebase

    lo = scan_matching(data, p, "icp odometry")
    return rebase(interpolate(lo.trajectory, data.t_ns))


def generalized(data: OdometryInput, p: GeneralizedParams) -> Trajectory:
    from station.lidar.odometry import generalized_odometry

    # the IMU first: a log without one is refused before seconds of scan matching
    data.require_imu("generalized odometry (turn rate from the gyro)")
    data.require_scans("generalized odometry (speed from scan matching)")
    heading = gyro_heading(data, p)
    lo = scan_matching(data, p, "generalized odometry")
    window = p.heading_drift_window_s or None
    return generalized_odometry(
        lo.trajectory, data.imu_t, heading, data.t_ns, drift_window_s=window
    )
