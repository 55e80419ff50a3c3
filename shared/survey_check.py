"""Checks of an arena survey that parsing alone cannot make.

``parse_survey`` rejects files that cannot be read at all (bad TOML, missing
keys, wrong types). A survey that parses can still be wrong in ways that
quietly ruin the ground truth: two markers with one id (the detector cannot
tell which is which), an id the dictionary does not have (never detected),
markers printed over each other, hand-measured corners that do not make the
square the marker is, or a mistyped corner order (the camera pose then comes
out mirrored or rotated). ``check_survey`` finds those, each as a Problem that
names the marker the way the file does (``floor_markers[3] (id 7)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from shared.survey import FloorMarker, Survey

F64 = npt.NDArray[np.float64]
Severity = Literal["error", "warning"]

# Ids per dictionary and the marker's bits across (without its black border);
# a test checks these against OpenCV.
DICTIONARY_SIZES = {
    "DICT_4X4_50": (50, 4),
    "DICT_4X4_100": (100, 4),
    "DICT_4X4_250": (250, 4),
    "DICT_5X5_50": (50, 5),
    "DICT_5X5_100": (100, 5),
    "DICT_6X6_50": (50, 6),
    "DICT_6X6_250": (250, 6),
    "DICT_ARUCO_ORIGINAL": (1024, 5),
}

EDGE_TOLERANCE_M = 0.002  # a tape measure's honest accuracy over a marker's edge
ANGLE_TOLERANCE_DEG = 1.0


@dataclass(frozen=True)
class Problem:
    severity: Severity
    where: str  # e.g. "floor_markers[3] (id 7)"
    message: str
    kind: str  # a stable name for the check: "duplicate_id", "overlap", ...

    def to_json(self) -> dict[str, str]:
        return {
            "severity": self.severity,
            "where": self.where,
            "message": self.message,
            "kind": self.kind,
        }


def _where(i: int, m: FloorMarker) -> str:
    return f"floor_markers[{i}] (id {m.id})"


def module_size(survey: Survey, size: float) -> float:
    """One module (bit) of a marker of printed edge ``size``: its code plus the black border."""
    bits = DICTIONARY_SIZES.get(survey.dictionary, (0, 4))[1]
    return size / (bits + 2)


def _signed_area(poly: F64) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _is_convex(poly: F64) -> bool:
    """Whether the polygon turns the same way at every corner (and does not cross itself)."""
    e = np.roll(poly, -1, axis=0) - poly
    cross = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
    return bool((cross > 0).all() or (cross < 0).all())


def _clip(subject: F64, clip: F64) -> F64:
    """The part of convex ``subject`` inside convex, counter-clockwise ``clip``.

    Sutherland-Hodgman: clip by each of ``clip``'s edges in turn.
    """
    out = [tuple(p) for p in subject]
    n = len(clip)
    for k in range(n):
        a, b = clip[k], clip[(k + 1) % n]
        edge = b - a

        def inside(p: tuple[float, float], a: F64 = a, edge: F64 = edge) -> bool:
            return bool(edge[0] * (p[1] - a[1]) - edge[1] * (p[0] - a[0]) >= 0)

        pts, out = out, []
        for i, p in enumerate(pts):
            q = pts[i - 1]
            if inside(p):
                if not inside(q):
                    out.append(_intersect(q, p, a, b))
                out.append(p)
            elif inside(q):
                out.append(_intersect(q, p, a, b))
        if not out:
            return np.zeros((0, 2))
    return np.array(out, dtype=np.float64)


def _intersect(
    p: tuple[float, float], q: tuple[float, float], a: F64, b: F64
) -> tuple[float, float]:
    """Where segment p-q crosses the line through a and b."""
    d1 = (q[0] - p[0], q[1] - p[1])
    d2 = (b[0] - a[0], b[1] - a[1])
    den = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(den) < 1e-18:
        return p
    t = ((a[0] - p[0]) * d2[1] - (a[1] - p[1]) * d2[0]) / den
    return p[0] + t * d1[0], p[1] + t * d1[1]


def overlap_area(a: F64, b: F64) -> float:
    """Area shared by two convex polygons (either winding), m²."""
    ccw = [p if _signed_area(p) > 0 else p[::-1] for p in (a, b)]
    inter = _clip(ccw[0], ccw[1])
    return abs(_signed_area(inter)) if len(inter) >= 3 else 0.0


def _point_segment(p: F64, a: F64, b: F64) -> float:
    ab = b - a
    t = float(np.clip((p - a) @ ab / max(float(ab @ ab), 1e-30), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def gap_between(a: F64, b: F64) -> float:
    """Shortest distance between two polygons that do not overlap, m.

    For polygons apart, it is always from a corner of one to an edge of the other.
    """
    best = math.inf
    for p, q in ((a, b), (b, a)):
        for pt in p:
            for k in range(len(q)):
                best = min(best, _point_segment(pt, q[k], q[(k + 1) % len(q)]))
    return best


def _check_shape(survey: Survey, i: int, m: FloorMarker) -> list[Problem]:
    """Corners given by hand: the stated square, in ArUco order, clockwise seen from above."""
    where = _where(i, m)
    c = m.corners
    if not _is_convex(c):
        return [
            Problem(
                "error",
                where,
                "corners are not in order: the outline TL, TR, BR, BL crosses itself",
                "corner_order",
            )
        ]
    problems = []
    if _signed_area(c) > 0:
        problems.append(
            Problem(
                "error",
                where,
                "corners run counter-clockwise seen from above; ArUco's TL, TR, BR, BL run "
                "clockwise (the marker's top is its local +y): the order is mirrored",
                "corner_order",
            )
        )
    names = ("TL-TR", "TR-BR", "BR-BL", "BL-TL")
    edges = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    bad = [
        f"{n} {e * 1000:.1f} mm"
        for n, e in zip(names, edges, strict=True)
        if abs(e - m.size) > EDGE_TOLERANCE_M
    ]
    if bad:
        problems.append(
            Problem(
                "error",
                where,
                f"edges do not match size {m.size * 1000:.1f} mm (±{EDGE_TOLERANCE_M * 1000:g} "
                f"mm): {', '.join(bad)}",
                "corner_shape",
            )
        )
    angle_names = ("TL", "TR", "BR", "BL")
    bad_angles = []
    for k in range(4):
        u = c[k - 1] - c[k]
        v = c[(k + 1) % 4] - c[k]
        ang = math.degrees(math.acos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1)))
        if abs(ang - 90.0) > ANGLE_TOLERANCE_DEG:
            bad_angles.append(f"{angle_names[k]} {ang:.1f}°")
    if bad_angles:
        problems.append(
            Problem(
                "error",
                where,
                f"corner angles are not square (±{ANGLE_TOLERANCE_DEG:g}°): "
                + ", ".join(bad_angles),
                "corner_shape",
            )
        )
    return problems


def check_survey(survey: Survey) -> list[Problem]:
    """Every problem found, errors and warnings: marker by marker, then pairs of markers."""
    problems = _check_header(survey)
    raw = survey.raw.get("floor_markers", [])
    first_with: dict[int, int] = {}
    for i, m in enumerate(survey.floor_markers):
        explicit = i < len(raw) and isinstance(raw[i], dict) and "corners" in raw[i]
        problems.extend(_check_marker(survey, i, m, first_with, explicit))
    problems.extend(_check_pairs(survey))
    return problems


def _id_range_message(survey: Survey, marker_id: int) -> str | None:
    """Why ``marker_id`` is not in the survey's dictionary (None when it is, or is unknown)."""
    n_ids, _ = DICTIONARY_SIZES.get(survey.dictionary, (0, 0))
    if n_ids and not 0 <= marker_id < n_ids:
        return f"id {marker_id} is not in {survey.dictionary} (ids 0..{n_ids - 1})"
    return None


def _check_header(survey: Survey) -> list[Problem]:
    """The robot marker's id, and whether there are floor markers at all."""
    problems: list[Problem] = []
    rm = survey.robot_marker
    bad_id = _id_range_message(survey, rm.id)
    if bad_id:
        problems.append(Problem("error", f"robot_marker (id {rm.id})", bad_id, "id_range"))
    if not survey.floor_markers:
        problems.append(
            Problem(
                "warning",
                "floor_markers",
                "no floor markers: the camera's pose on the floor cannot be found",
                "no_markers",
            )
        )
    return problems


def _check_marker(
    survey: Survey, i: int, m: FloorMarker, first_with: dict[int, int], explicit: bool
) -> list[Problem]:
    """One floor marker: its id (unique, not the robot's, in the dictionary), shape, place.

    ``first_with`` maps each id seen so far to its first marker's index (updated here).
    """
    problems: list[Problem] = []
    where = _where(i, m)
    if m.id in first_with:
        j = first_with[m.id]
        problems.append(
            Problem("error", where, f"id {m.id} is also used by floor_markers[{j}]", "duplicate_id")
        )
    else:
        first_with[m.id] = i
    if m.id == survey.robot_marker.id:
        problems.append(
            Problem(
                "error",
                where,
                f"id {m.id} is the robot marker's id: the robot and this marker would be confused",
                "robot_id",
            )
        )
    bad_id = _id_range_message(survey, m.id)
    if bad_id:
        problems.append(Problem("error", where, f"{bad_id}: it can never be detected", "id_range"))
    if explicit:
        problems.extend(_check_shape(survey, i, m))
    outside = _outside_arena(survey, m)
    if outside:
        problems.append(Problem("warning", where, outside, "outside_arena"))
    return problems


def _outside_arena(survey: Survey, m: FloorMarker) -> str | None:
    """How ``m`` goes past the arena's edges (None when it lies inside)."""
    arena, c = survey.arena, m.corners
    outside = (c[:, 0] < 0) | (c[:, 0] > arena.width) | (c[:, 1] < 0) | (c[:, 1] > arena.height)
    if not outside.any():
        return None
    how = "lies outside" if outside.all() else "reaches outside"
    return (
        f"{how} the arena (0..{arena.width:g} x 0..{arena.height:g} m): "
        f"centre ({m.center[0]:.3f}, {m.center[1]:.3f}) m"
    )


def _check_pairs(survey: Survey) -> list[Problem]:
    """Every pair of convex markers: overlapping, or closer than one module's quiet zone."""
    markers = survey.floor_markers
    convex = [_is_convex(m.corners) for m in markers]
    problems: list[Problem] = []
    for i in range(len(markers)):
        for j in range(i + 1, len(markers)):
            if convex[i] and convex[j]:
                problem = _check_pair(survey, i, markers[i], j, markers[j])
                if problem is not None:
                    problems.append(problem)
    return problems


def _check_pair(survey: Survey, i: int, a: FloorMarker, j: int, b: FloorMarker) -> Problem | None:
    reach = float(np.max(np.linalg.norm(a.corners - a.center, axis=1))) + float(
        np.max(np.linalg.norm(b.corners - b.center, axis=1))
    )
    gap = max(module_size(survey, a.size), module_size(survey, b.size))
    if float(np.linalg.norm(a.center - b.center)) > reach + 2 * gap:
        return None  # far apart: the common case, and cheap
    area = overlap_area(a.corners, b.corners)
    if area > 0:
        return Problem(
            "error", _where(j, b), f"overlaps {_where(i, a)} by {area * 1e4:.1f} cm²", "overlap"
        )
    # Each marker needs a white quiet zone of one module around it.
    if gap_between(a.corners, b.corners) < gap:
        return Problem(
            "warning",
            _where(j, b),
            f"closer to {_where(i, a)} than one module ({gap * 1000:.0f} mm): "
            "the white quiet zone the detector needs is missing",
            "quiet_zone",
        )
    return None
