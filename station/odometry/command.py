"""``station odometry``: run one method on a source, list the methods, calibrate.

A source is a session folder or a CARMEN log (``load_source``). The summary
compares the result with the source's reference when it has one, named as
what it is: a simulated session's truth, or a log's corrected (SLAM) poses.

Errors are :class:`OdometryError` (a ValueError), which ``station.cli.main``
prints as one line with exit status 2; the methods' warnings (no standstill
for the gyro bias, no drive state for the optical signs, ...) are printed as
one line each on stderr, and the run goes on.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from collections.abc import Callable
from typing import Any, TypeVar

from shared.trajectory import Trajectory, read_tum, write_tum
from station.odometry import calibrated as cal
from station.odometry.errors import Errors, errors
from station.odometry.methods import METHODS, get_method
from station.odometry.params import describe_params, format_value, read_params_file
from station.odometry.registry import fitted_method
from station.odometry.source import OdometryError, load_source
from station.odometry.tracks import OdometryWarning

T = TypeVar("T")


def _warn_through(fn: Callable[[], T]) -> T:
    """Run ``fn``, printing the odometry warnings it raised as one line each."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", OdometryWarning)
        result = fn()
    for w in caught:
        if issubclass(w.category, OdometryWarning):
            print(f"station: odometry: warning: {w.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return result


def _list(method: str | None) -> int:
    if method is not None:
        m = get_method(method)
        print(f"{m.name}: {m.description}")
        print("parameters (built-in defaults; a session's config replaces the geometry):")
        for name, default, help_text in describe_params(m.params):
            print(f"  {name} = {format_value(default)}    {help_text}")
        return 0
    width = max(len(n) for n in METHODS)
    for m in METHODS.values():
        print(f"{m.name:<{width}}  {m.description}")
    print("parameters of one: station odometry --list --method NAME")
    return 0


def _errors_line(what: str, e: Errors) -> str:
    return (
        f"vs {what}: ATE {e.ate_m:.4f} m (aligned), final position error {e.final_m:.4f} m, "
        f"heading {math.degrees(e.final_heading_rad):+.2f}° (anchored at the start)"
    )


def _calibrate(args: argparse.Namespace, overrides: dict[str, Any], source: str) -> Any:
    """Fit the calibration and print what it did; returns the fitted parameters."""
    data = load_source(args.calibration_session)
    if args.calibration_gt is not None:
        truth: Trajectory | None = read_tum(args.calibration_gt)
        truth_name = str(args.calibration_gt)
    else:
        truth = data.truth
        truth_name = f"{args.calibration_session}'s simulation truth"
        if truth is None:
            raise OdometryError(
                f"{args.calibration_session}: no simulation truth: give its ground truth "
                "with --calibration-gt FILE.tum"
            )
    assert truth is not None
    cal.check_overlap(data, truth, truth_name)
    method, fit = fitted_method()
    nominal = method.params_for(data, overrides, source)
    c: cal.Calibration = _warn_through(lambda: fit(data, truth, nominal, truth_name))
    p = c.params
    print(f"calibration: {c.intervals} intervals of {args.calibration_session} vs {truth_name}")
    print(
        f"  effective track width {p.track_width:.4f} m (nominal {c.nominal.track_width:g} m, "
        f"x{p.track_width / c.nominal.track_width:.3f}) for turns of about {c.turn_rate:.2f} rad/s "
        f"({c.track_turn_rate:.2f} rad/s by the tracks)"
    )
    print(
        f"  scale left {p.scale_left:.4f}, right {p.scale_right:.4f}; curvature bias "
        f"{p.curvature_bias:+.5f} rad/m; residuals {c.heading_rms:.4f} rad, "
        f"{c.distance_rms * 1e3:.1f} mm per interval"
    )
    print(f"  before: {_errors_line(truth_name, c.before)}")
    print(f"  after:  {_errors_line(truth_name, c.after)}")
    if args.save_calibration is not None:
        cal.save(args.save_calibration, c)
        print(f"  saved to {args.save_calibration} (use it with --params)")
    return p


def run(args: argparse.Namespace) -> int:
    if args.list:
        return _list(args.method)
    if args.source is None:
        raise OdometryError("odometry: give a SOURCE (a session folder or a CARMEN log), or --list")
    if args.method is None:
        raise OdometryError("odometry: give --method NAME (station odometry --list shows them)")
    method = get_method(args.method)
    calibrating = args.calibration_session is not None
    if not calibrating and (args.calibration_gt or args.save_calibration):
        raise OdometryError(
            "odometry: --calibration-gt and --save-calibration go with --calibration-session"
        )
    if calibrating and method.fit is None:
        raise OdometryError("odometry: --calibration-session is for --method calibrated")
    overrides = read_params_file(args.params) if args.params is not None else {}
    source = str(args.params) if args.params is not None else "<params>"
    data = load_source(args.source)
    params = _calibrate(args, overrides, source) if calibrating else None
    if params is None:
        params = method.params_for(data, overrides, source)
    traj = _warn_through(lambda: method.run(data, params))
    if args.out is not None:
        write_tum(traj, args.out)
        print(f"wrote {args.out}: {len(traj)} poses ({method.name} on {args.source})")
    else:
        print(f"{method.name} on {args.source}: {len(traj)} poses over {traj.duration_s:.1f} s")
        print(
            f"  path {traj.path_length():.3f} m; final pose x {traj.x[-1]:+.4f} m, "
            f"y {traj.y[-1]:+.4f} m, heading {math.degrees(traj.theta[-1]):+.2f}°"
        )
        shown = " ".join(f"{k}={format_value(v)}" for k, v in params.as_dict().items())
        print(f"  parameters: {shown}")
    if data.truth is not None:
        print(f"  {_errors_line(data.truth_name, errors(traj, data.truth))}")
    return 0
