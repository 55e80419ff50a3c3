"""Survey checks: each problem a survey can have is found and names the marker.

Surveys are built from the shipped arena's TOML with one thing broken at a
time, so every test also shows that the rest of that survey stays clean.
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import cv2
import pytest

from shared.survey import DEFAULT_SURVEY, load_survey, parse_survey, square_corners
from shared.survey_check import DICTIONARY_SIZES, Problem, check_survey
from tests.conftest import station

BASE: dict[str, Any] = tomllib.loads(DEFAULT_SURVEY.read_text())


def survey_with(**changes: Any) -> dict[str, Any]:
    data = copy.deepcopy(BASE)
    data.update(changes)
    return data


def check(data: dict[str, Any]) -> list[Problem]:
    return check_survey(parse_survey(data, "test.toml"))


def marker(i: int, **kw: Any) -> dict[str, Any]:
    m = copy.deepcopy(BASE["floor_markers"][i])
    for key in kw:
        if key == "corners":
            m.pop("center", None)
            m.pop("rotation_deg", None)
    m.update(kw)
    return m


def with_marker(i: int, **kw: Any) -> dict[str, Any]:
    data = survey_with()
    data["floor_markers"][i] = marker(i, **kw)
    return data


def only(problems: list[Problem], kind: str) -> Problem:
    assert [p.kind for p in problems] == [kind], problems
    return problems[0]


def corners_list(center: tuple[float, float], size: float, rot_deg: float) -> list[list[float]]:
    return square_corners(center, size, math.radians(rot_deg)).tolist()


# -- the shipped survey ------------------------------------------------------------------------


def test_shipped_arena_passes() -> None:
    assert check_survey(load_survey(DEFAULT_SURVEY)) == []


def test_dictionary_sizes_match_opencv() -> None:
    for name, (n, bits) in DICTIONARY_SIZES.items():
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        assert (d.bytesList.shape[0], d.markerSize) == (n, bits), name


# -- ids -------------------------------------------------------------------------------------


def test_duplicate_id_names_both_markers() -> None:
    p = only(check(with_marker(3, id=1)), "duplicate_id")
    assert p.severity == "error"
    assert p.where == "floor_markers[3] (id 1)"
    assert "floor_markers[1]" in p.message


def test_robot_marker_id_on_the_floor() -> None:
    p = only(check(with_marker(2, id=42)), "robot_id")
    assert p.severity == "error"
    assert p.where == "floor_markers[2] (id 42)"
    assert "robot marker" in p.message


def test_floor_id_outside_the_dictionary() -> None:
    p = only(check(with_marker(5, id=50)), "id_range")
    assert p.severity == "error"
    assert p.where == "floor_markers[5] (id 50)"
    assert "DICT_4X4_50" in p.message and "0..49" in p.message
    # The same id is fine in a larger dictionary.
    data = with_marker(5, id=50)
    data["dictionary"] = "DICT_4X4_100"
    assert check(data) == []


def test_negative_id_is_outside_the_dictionary() -> None:
    assert only(check(with_marker(0, id=-1)), "id_range").where == "floor_markers[0] (id -1)"


def test_robot_id_outside_the_dictionary() -> None:
    data = survey_with()
    data["robot_marker"] = {**data["robot_marker"], "id": 99}
    p = only(check(data), "id_range")
    assert p.where == "robot_marker (id 99)"


# -- overlaps ----------------------------------------------------------------------------------


def test_overlapping_markers() -> None:
    # Marker 1 moved to 5 cm right of marker 0: the two 10 cm squares share 5 x 10 cm.
    p = only(check(with_marker(1, center=[0.25, 0.2])), "overlap")
    assert p.severity == "error"
    assert p.where == "floor_markers[1] (id 1)"
    assert "floor_markers[0] (id 0)" in p.message
    assert "50.0 cm²" in p.message


def test_rotated_markers_overlap_only_where_they_do() -> None:
    # Turned 45°, marker 1's corner reaches 7.07 cm from its centre towards marker 0,
    # whose edge is 5 cm from its own: 2 cm of paper between them is clear (more than
    # a module), 11 cm between the centres overlaps.
    clear = with_marker(1, center=[0.2 + 0.05 + 0.0707 + 0.02, 0.2], rotation_deg=45)
    assert check(clear) == []
    hit = with_marker(1, center=[0.2 + 0.11, 0.2], rotation_deg=45)
    assert only(check(hit), "overlap").where == "floor_markers[1] (id 1)"


def test_missing_quiet_zone_is_a_warning() -> None:
    # 1 cm of paper between them, less than one module (10 cm / 6 = 16.7 mm).
    p = only(check(with_marker(1, center=[0.31, 0.2])), "quiet_zone")
    assert p.severity == "warning"
    assert p.where == "floor_markers[1] (id 1)"
    assert "floor_markers[0] (id 0)" in p.message and "17 mm" in p.message
    # 2 cm is enough.
    assert check(with_marker(1, center=[0.32, 0.2])) == []


# -- corners given by hand -------------------------------------------------------------------


def test_explicit_corners_of_a_true_square_pass() -> None:
    for rot in (0.0, 30.0, -120.0):
        assert check(with_marker(6, corners=corners_list((0.85, 0.75), 0.1, rot))) == []
    # Within the 2 mm tape-measure tolerance.
    c = corners_list((0.85, 0.75), 0.1, 0.0)
    c[1][0] += 0.0015
    assert check(with_marker(6, corners=c)) == []


def test_edge_length_wrong() -> None:
    c = corners_list((0.85, 0.75), 0.1, 0.0)
    c[1][0] += 0.005  # TR 5 mm too far right: TL-TR is 105 mm and the TR, BR angles go off
    problems = check(with_marker(6, corners=c))
    assert {p.kind for p in problems} == {"corner_shape"}
    edges = next(p for p in problems if "edges" in p.message)
    assert edges.where == "floor_markers[6] (id 6)"
    assert "TL-TR 105.0 mm" in edges.message
    assert "100.0 mm" in edges.message


def test_corners_of_a_rhombus() -> None:
    # Every edge exactly 10 cm, but sheared by 3°: only the angles can tell.
    s, a = 0.1, math.radians(3.0)
    tl = (0.8, 0.8)
    c = [
        [tl[0], tl[1]],
        [tl[0] + s, tl[1]],
        [tl[0] + s + s * math.sin(a), tl[1] - s * math.cos(a)],
        [tl[0] + s * math.sin(a), tl[1] - s * math.cos(a)],
    ]
    p = only(check(with_marker(6, corners=c)), "corner_shape")
    assert p.where == "floor_markers[6] (id 6)"
    assert "angles" in p.message and "93.0°" in p.message and "87.0°" in p.message


def test_corners_counter_clockwise_are_mirrored() -> None:
    c = corners_list((0.85, 0.75), 0.1, 0.0)
    tl, tr, br, bl = c
    p = only(check(with_marker(6, corners=[tl, bl, br, tr])), "corner_order")
    assert p.severity == "error"
    assert p.where == "floor_markers[6] (id 6)"
    assert "counter-clockwise" in p.message


def test_corners_out_of_order_cross() -> None:
    tl, tr, br, bl = corners_list((0.85, 0.75), 0.1, 0.0)
    p = only(check(with_marker(6, corners=[tl, tr, bl, br])), "corner_order")
    assert "crosses itself" in p.message
    assert p.where == "floor_markers[6] (id 6)"


# -- the arena ---------------------------------------------------------------------------------


def test_marker_reaching_outside_the_arena_is_a_warning() -> None:
    p = only(check(with_marker(14, center=[2.97, 1.3])), "outside_arena")
    assert p.severity == "warning"
    assert p.where == "floor_markers[14] (id 14)"
    assert "reaches outside" in p.message
    p = only(check(with_marker(14, center=[4.0, 1.3])), "outside_arena")
    assert "lies outside" in p.message


def test_no_floor_markers_is_a_warning() -> None:
    p = only(check(survey_with(floor_markers=[])), "no_markers")
    assert p.severity == "warning"


def test_several_problems_are_all_reported() -> None:
    data = survey_with()
    data["floor_markers"][1] = marker(1, id=0)
    data["floor_markers"][2] = marker(2, id=42)
    data["floor_markers"][14] = marker(14, center=[2.97, 1.3])
    kinds = sorted(p.kind for p in check(data))
    assert kinds == ["duplicate_id", "outside_arena", "robot_id"]


# -- the command -------------------------------------------------------------------------------


def write_toml(path: Path, data: dict[str, Any]) -> Path:
    """A tiny TOML writer for the survey's shapes (tomllib cannot write)."""

    def value(v: Any) -> str:
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = [f"dictionary = {value(data['dictionary'])}", "[arena]"]
    lines += [f"{k} = {value(v)}" for k, v in data["arena"].items()]
    lines.append("[robot_marker]")
    lines += [f"{k} = {value(v)}" for k, v in data["robot_marker"].items()]
    for m in data["floor_markers"]:
        lines.append("[[floor_markers]]")
        lines += [f"{k} = {value(v)}" for k, v in m.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_cli_ok() -> None:
    r = station("survey", "check", str(DEFAULT_SURVEY))
    assert r.returncode == 0, r.stderr
    assert "survey OK: 15 floor markers, robot marker id 42" in r.stdout


def test_cli_errors_exit_1_and_name_file_and_marker(tmp_path: Path) -> None:
    path = write_toml(tmp_path / "dup.toml", with_marker(3, id=1))
    r = station("survey", "check", str(path))
    assert r.returncode == 1, r.stdout + r.stderr
    out = " ".join(r.stdout.split())  # the table wraps long cells
    assert "dup.toml" in out
    assert "floor_markers[3] (id 1)" in out
    assert "also used by floor_markers[1]" in out


def test_cli_warnings_alone_exit_0(tmp_path: Path) -> None:
    path = write_toml(tmp_path / "edge.toml", with_marker(14, center=[2.97, 1.3]))
    r = station("survey", "check", str(path))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "warning" in r.stdout and "floor_markers[14] (id 14)" in r.stdout


def test_cli_json(tmp_path: Path) -> None:
    path = write_toml(tmp_path / "dup.toml", with_marker(3, id=1))
    r = station("survey", "check", str(path), "--json")
    assert r.returncode == 1
    out = json.loads(r.stdout)
    assert out["file"] == str(path) and out["ok"] is False
    assert out["floor_markers"] == 15 and out["robot_marker"] == 42
    assert out["problems"] == [
        {
            "severity": "error",
            "where": "floor_markers[3] (id 1)",
            "message": "id 1 is also used by floor_markers[1]",
            "kind": "duplicate_id",
        }
    ]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("[arena\nwidth = 3\n", "not valid TOML"),
        (
            "[arena]\nwidth = 3.0\nheight = 1.5\n[robot_marker]\nid = 42\nheight = 0.18\n",
            "robot_marker: missing key 'size'",
        ),
        (
            "[arena]\nwidth = 3.0\nheight = 1.5\n[robot_marker]\nid = 1\nsize = 0.1\nheight = 0.1\n"
            "[[floor_markers]]\nid = 0\nsize = 0.1\n",
            "floor_markers[0]: give either 'center'",
        ),
    ],
    ids=["syntax", "missing-key", "no-position"],
)
def test_cli_malformed_file_one_line_exit_2(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    r = station("survey", "check", str(path))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"station: {path}: ")
    assert expected in lines[0]
    assert "Traceback" not in r.stderr and r.stdout == ""


def test_cli_missing_file_and_folder(tmp_path: Path) -> None:
    for path in (tmp_path / "nope.toml", tmp_path):
        r = station("survey", "check", str(path))
        assert r.returncode == 2
        assert len(r.stderr.strip().splitlines()) == 1 and str(path) in r.stderr
        assert "Traceback" not in r.stderr
