"""The arena survey: where the floor markers are, and the robot's own marker.

Floor coordinates are metres, x along the arena's long side, y along the short
side, z up. A marker's corners are listed in OpenCV's ArUco order: top-left,
top-right, bottom-right, bottom-left of the printed marker, where "top" is the
marker's local +y. A marker with rotation 0 therefore has its top edge towards
floor +y.

See ``shared/data/arena_sim.toml`` for a documented example.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from shared.errors import UserError
from shared.textfile import read_user_text

ARUCO_DICTIONARIES = (
    "DICT_4X4_50",
    "DICT_4X4_100",
    "DICT_4X4_250",
    "DICT_5X5_50",
    "DICT_5X5_100",
    "DICT_6X6_50",
    "DICT_6X6_250",
    "DICT_ARUCO_ORIGINAL",
)

DEFAULT_SURVEY = Path(__file__).parent / "data" / "arena_sim.toml"


class SurveyError(UserError, ValueError):
    """A survey file that cannot be used; the message names the file and the key."""


def square_corners(
    center: tuple[float, float], size: float, rotation: float
) -> npt.NDArray[np.float64]:
    """The four corners (TL, TR, BR, BL) of a square marker, 4 x 2."""
    h = size / 2.0
    local = np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
    c, s = math.cos(rotation), math.sin(rotation)
    rot = np.array([[c, -s], [s, c]])
    return np.asarray(local @ rot.T + np.asarray(center), dtype=np.float64)


@dataclass(frozen=True)
class FloorMarker:
    id: int
    size: float
    corners: npt.NDArray[np.float64]  # 4 x 2, floor metres
    #: a marker on a box or a wall: its surface's height above the floor (m), and how well
    #: it is known; markers off the floor give the camera depth the floor alone cannot
    height: float = 0.0
    height_tolerance: float = 0.0

    @property
    def center(self) -> npt.NDArray[np.float64]:
        return np.asarray(self.corners.mean(axis=0), dtype=np.float64)


@dataclass(frozen=True)
class RobotMarker:
    id: int
    size: float
    height: float  # of the marker's surface above the floor, m
    offset: tuple[float, float]  # marker centre in the robot frame, m
    rotation: float  # marker x axis relative to the robot x axis, rad
    #: how well the printed edge length is known, m (default: a printer's 0.2 % scale error)
    size_tolerance: float = 0.0

    def corners_in_robot(self) -> npt.NDArray[np.float64]:
        return square_corners(self.offset, self.size, self.rotation)


@dataclass(frozen=True)
class Arena:
    width: float  # along x, m
    height: float  # along y, m
    wall_height: float = 0.3


@dataclass(frozen=True)
class CameraHeight:
    """The camera's height above the floor as a person measured it (tape measure)."""

    height: float  # m, of the lens's centre
    tolerance: float  # m, one sigma


#: A printer's scale error (one sigma), the default tolerance of a printed marker's size.
PRINT_SCALE_TOLERANCE = 0.002
#: A tape measure's accuracy over a camera's height (one sigma), m.
DEFAULT_HEIGHT_TOLERANCE = 0.01


@dataclass(frozen=True)
class Survey:
    dictionary: str
    arena: Arena
    floor_markers: tuple[FloorMarker, ...]
    robot_marker: RobotMarker
    camera: CameraHeight | None = None
    source: str = ""
    raw: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    def floor_marker(self, marker_id: int) -> FloorMarker | None:
        for m in self.floor_markers:
            if m.id == marker_id:
                return m
        return None


def _num(where: str, table: dict[str, Any], key: str, *, positive: bool = False) -> float:
    if key not in table:
        raise SurveyError(f"{where}: missing key '{key}'")
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise SurveyError(f"{where}.{key}: expected a number, got {type(v).__name__}")
    if positive and v <= 0:
        raise SurveyError(f"{where}.{key}: must be > 0, got {v}")
    return float(v)


def _pair(where: str, v: Any) -> tuple[float, float]:
    if (
        not isinstance(v, list)
        or len(v) != 2
        or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
    ):
        raise SurveyError(f"{where}: expected [x, y] in metres, got {v!r}")
    return float(v[0]), float(v[1])


def _check_keys(where: str, table: dict[str, Any], allowed: set[str]) -> None:
    for key in table:
        if key not in allowed:
            raise SurveyError(f"{where}.{key}: unknown key (allowed: {', '.join(sorted(allowed))})")


def parse_survey(data: dict[str, Any], source: str) -> Survey:
    _check_keys(source, data, {"dictionary", "arena", "floor_markers", "robot_marker", "camera"})
    dictionary = data.get("dictionary", "DICT_4X4_50")
    if dictionary not in ARUCO_DICTIONARIES:
        raise SurveyError(
            f"{source}: dictionary: unknown ArUco dictionary {dictionary!r} "
            f"(one of {', '.join(ARUCO_DICTIONARIES)})"
        )
    arena_t = data.get("arena", {})
    _check_keys(f"{source}: arena", arena_t, {"width", "height", "wall_height"})
    arena = Arena(
        width=_num(f"{source}: arena", arena_t, "width", positive=True),
        height=_num(f"{source}: arena", arena_t, "height", positive=True),
        wall_height=float(arena_t.get("wall_height", 0.3)),
    )
    markers = []
    raw_markers = data.get("floor_markers", [])
    if not isinstance(raw_markers, list):
        raise SurveyError(f"{source}: floor_markers: expected an array of tables")
    for i, m in enumerate(raw_markers):
        where = f"{source}: floor_markers[{i}]"
        if not isinstance(m, dict):
            raise SurveyError(f"{where}: expected a table")
        _check_keys(
            where,
            m,
            {"id", "size", "center", "rotation_deg", "corners", "height", "height_tolerance"},
        )
        if not isinstance(m.get("id"), int) or isinstance(m.get("id"), bool):
            raise SurveyError(f"{where}.id: expected an integer marker id")
        size = _num(where, m, "size", positive=True)
        if "corners" in m:
            c = m["corners"]
            if not isinstance(c, list) or len(c) != 4:
                raise SurveyError(f"{where}.corners: expected 4 [x, y] corners (TL, TR, BR, BL)")
            corners = np.array([_pair(f"{where}.corners[{k}]", p) for k, p in enumerate(c)])
        elif "center" in m:
            center = _pair(f"{where}.center", m["center"])
            rot = math.radians(float(m.get("rotation_deg", 0.0)))
            corners = square_corners(center, size, rot)
        else:
            raise SurveyError(f"{where}: give either 'center' (and 'rotation_deg') or 'corners'")
        z = _num(where, m, "height") if "height" in m else 0.0
        z_tol = _num(where, m, "height_tolerance") if "height_tolerance" in m else 0.002
        markers.append(
            FloorMarker(
                id=int(m["id"]), size=size, corners=corners, height=z, height_tolerance=z_tol
            )
        )
    rm = data.get("robot_marker")
    if not isinstance(rm, dict):
        raise SurveyError(f"{source}: missing table [robot_marker]")
    where = f"{source}: robot_marker"
    _check_keys(where, rm, {"id", "size", "height", "offset", "rotation_deg", "size_tolerance"})
    if not isinstance(rm.get("id"), int) or isinstance(rm.get("id"), bool):
        raise SurveyError(f"{where}.id: expected an integer marker id")
    rsize = _num(where, rm, "size", positive=True)
    robot = RobotMarker(
        id=int(rm["id"]),
        size=rsize,
        height=_num(where, rm, "height"),
        offset=_pair(f"{where}.offset", rm.get("offset", [0.0, 0.0])),
        rotation=math.radians(float(rm.get("rotation_deg", 0.0))),
        size_tolerance=(
            _num(where, rm, "size_tolerance", positive=True)
            if "size_tolerance" in rm
            else PRINT_SCALE_TOLERANCE * rsize
        ),
    )
    camera = None
    if "camera" in data:
        ct = data["camera"]
        where = f"{source}: camera"
        if not isinstance(ct, dict):
            raise SurveyError(f"{where}: expected a table")
        _check_keys(where, ct, {"height", "height_tolerance"})
        camera = CameraHeight(
            _num(where, ct, "height", positive=True),
            _num(where, ct, "height_tolerance", positive=True)
            if "height_tolerance" in ct
            else DEFAULT_HEIGHT_TOLERANCE,
        )
    return Survey(
        dictionary=dictionary,
        arena=arena,
        floor_markers=tuple(markers),
        robot_marker=robot,
        camera=camera,
        source=source,
        raw=data,
    )


def load_survey(path: Path) -> Survey:
    text = read_user_text(Path(path), "survey file", SurveyError)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SurveyError(f"{path}: not valid TOML: {e}") from None
    return parse_survey(data, str(path))
