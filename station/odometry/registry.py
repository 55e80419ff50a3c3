"""The table of odometry methods, and what each entry carries (``station.odometry.methods``).

Apart from the methods themselves, so that a method can look another up by
name (SLAM takes its front end's guesses from one) without an import circle:
``station.odometry.methods`` fills :data:`METHODS`, and the package imports it
first, so the table is full wherever a method runs.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Generic

from shared.trajectory import Trajectory
from station.odometry.params import P, make_params
from station.odometry.source import OdometryError, OdometryInput


@dataclass(frozen=True)
class Method(Generic[P]):
    name: str
    description: str
    params: type[P]
    fn: Callable[[OdometryInput, P], Trajectory]
    # methods with the same ``shares`` reuse one costly result (OdometryInput.derived), so
    # station process runs them in one task; "": nothing shared, a task of its own
    shares: str = ""
    # a method whose parameters are fitted to ground truth first: ``fit(data, truth, nominal,
    # truth_name)`` gives a fit whose ``params`` it runs with. station process fits it on a
    # calibration session of its own; without a fit it refuses. None: the defaults will do.
    fit: Callable[..., Any] | None = None

    def params_for(
        self, data: OdometryInput | None, overrides: dict[str, Any] | None = None, source: str = ""
    ) -> P:
        """Defaults, then the session's config, then ``overrides`` (from ``source``)."""
        return make_params(self.params, data, overrides, source or "<params>")

    def run(self, data: OdometryInput, params: P | None = None) -> Trajectory:
        return self.fn(data, params if params is not None else self.params_for(data))


#: every method by name, in the order of ``station odometry --list`` and the report
METHODS: dict[str, Method[Any]] = {}


def get_method(name: str) -> Method[Any]:
    if name not in METHODS:
        raise OdometryError(f"unknown odometry method {name!r} (one of {', '.join(METHODS)})")
    return METHODS[name]


def needs_fit(names: Iterable[str]) -> bool:
    """Whether any of the methods ``names`` needs its parameters fitted first."""
    return any(METHODS[n].fit is not None for n in names)


def fitted_method() -> tuple[Method[Any], Callable[..., Any]]:
    """The method whose parameters are fitted on a calibration session (there is one), its fit."""
    ((method, fit),) = ((m, m.fit) for m in METHODS.values() if m.fit is not None)
    return method, fit
