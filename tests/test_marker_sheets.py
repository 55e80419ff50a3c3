"""Printable marker pages: read back, every marker is detected, with its id, at true scale."""

from __future__ import annotations

import copy
import re
import shutil
import subprocess
import tomllib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pytest
from PIL import Image

from shared.survey import DEFAULT_SURVEY, Survey, load_survey, parse_survey
from station.marker_sheets import (
    PAPERS,
    MarkerSheetError,
    edge_px,
    pages_needed,
    write_marker_sheets,
)
from tests.conftest import station

BASE: dict[str, Any] = tomllib.loads(DEFAULT_SURVEY.read_text())


def detect(page: npt.NDArray[np.uint8], dictionary: str) -> dict[int, npt.NDArray[np.float64]]:
    """Marker id -> its four corners (4 x 2), sub-pixel refined."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)), params
    )
    corners, ids, _ = det.detectMarkers(page)
    if ids is None:
        return {}
    return {
        int(i): np.asarray(c, dtype=np.float64).reshape(4, 2)
        for i, c in zip(ids.ravel(), corners, strict=True)
    }


def expected_sizes(survey: Survey) -> dict[int, float]:
    sizes = {m.id: m.size for m in survey.floor_markers}
    sizes[survey.robot_marker.id] = survey.robot_marker.size
    return sizes


def check_pages(paths: list[Path], survey: Survey, dpi: float, paper: str) -> None:
    """Every marker once, its edge size/0.0254*dpi within 1 px, DPI in the file, page size."""
    sizes = expected_sizes(survey)
    seen: list[int] = []
    pw, ph = PAPERS[paper]
    for path in paths:
        img = Image.open(path)
        # PNG stores whole pixels per metre: 150 dpi comes back as 150.012.
        assert img.info["dpi"] == pytest.approx((dpi, dpi), rel=1e-4)
        assert img.size == (round(pw / 25.4 * dpi), round(ph / 25.4 * dpi))
        page = np.asarray(img.convert("L"))
        found = detect(page, survey.dictionary)
        assert found, f"{path}: no marker detected"
        for marker_id, c in found.items():
            assert marker_id in sizes, f"{path}: unexpected id {marker_id}"
            want = edge_px(sizes[marker_id], dpi)
            edges = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
            assert np.abs(edges - want).max() < 1.0, (path, marker_id, edges, want)
            # Upright: TL is top-left on the page, so the marker's top is the page's top.
            assert c[0, 0] < c[1, 0] and c[0, 1] < c[3, 1]
            seen.append(marker_id)
        check_scale_bar(page, dpi, ph)
    assert sorted(seen) == sorted(sizes), "every marker exactly once"


def check_scale_bar(page: npt.NDArray[np.uint8], dpi: float, ph: float) -> None:
    """The 5 cm bar, 12 mm from the left, 20-17 mm above the bottom edge, is 5 cm long."""
    px = dpi / 25.4
    row = page[round((ph - 18.5) * px), : round(64 * px)]
    dark = np.nonzero(row < 128)[0]
    assert len(dark), "no scale bar"
    assert abs((dark[-1] - dark[0] + 1) - 50 * px) <= 1.0


@pytest.mark.parametrize(("dpi", "paper"), [(300, "a4"), (150, "letter")])
def test_png_pages_true_scale(tmp_path: Path, dpi: float, paper: str) -> None:
    survey = load_survey(DEFAULT_SURVEY)
    paths = write_marker_sheets(survey, tmp_path, fmt="png", dpi=dpi, paper=paper)
    # 10 cm markers with a one-module quiet zone and a label: one a page on either paper.
    assert len(paths) == 16 == pages_needed(survey, paper)
    check_pages(paths, survey, dpi, paper)


def test_small_markers_share_pages(tmp_path: Path) -> None:
    data = copy.deepcopy(BASE)
    data["robot_marker"]["size"] = 0.05
    data["dictionary"] = "DICT_5X5_100"
    data["floor_markers"] = [
        {"id": 60 + k, "size": 0.04, "center": [0.1 + 0.1 * k, 0.2]} for k in range(20)
    ]
    survey = parse_survey(data, "small.toml")
    paths = write_marker_sheets(survey, tmp_path, fmt="png", dpi=200, paper="a4")
    assert 1 < len(paths) < 21 // 4  # at least four on a page
    check_pages(paths, survey, 200, "a4")


def test_marker_too_large_for_the_paper(tmp_path: Path) -> None:
    data = copy.deepcopy(BASE)
    data["floor_markers"][7]["size"] = 0.25
    survey = parse_survey(data, "big.toml")
    with pytest.raises(MarkerSheetError, match=r"floor marker id 7 \(250 mm\) does not fit on a4"):
        write_marker_sheets(survey, tmp_path, fmt="png")


def test_pdf_page_size(tmp_path: Path) -> None:
    survey = load_survey(DEFAULT_SURVEY)
    for paper in PAPERS:
        (path,) = write_marker_sheets(survey, tmp_path / paper, fmt="pdf", paper=paper)
        raw = path.read_bytes()
        assert raw.startswith(b"%PDF")
        boxes = re.findall(rb"/MediaBox \[ *([-\d.]+) +([-\d.]+) +([-\d.]+) +([-\d.]+) *\]", raw)
        assert len(boxes) == pages_needed(survey, paper) == 16
        pw, ph = PAPERS[paper]
        for box in boxes:
            x0, y0, x1, y1 = (float(v) for v in box)
            assert (x0, y0) == (0.0, 0.0)
            assert x1 == pytest.approx(pw / 25.4 * 72, abs=0.01)
            assert y1 == pytest.approx(ph / 25.4 * 72, abs=0.01)


@pytest.mark.skipif(shutil.which("pdftoppm") is None, reason="pdftoppm (poppler-utils) not here")
def test_pdf_markers_true_scale(tmp_path: Path) -> None:
    """Rasterised by poppler, the vector markers are as large as the survey says."""
    survey = load_survey(DEFAULT_SURVEY)
    (path,) = write_marker_sheets(survey, tmp_path, fmt="pdf")
    subprocess.run(
        [
            "pdftoppm",
            "-r",
            "150",
            "-gray",
            "-f",
            "1",
            "-l",
            "3",
            "-png",
            str(path),
            str(tmp_path / "p"),
        ],
        check=True,
        timeout=60,
    )
    pages = sorted(tmp_path.glob("p-*.png"))
    assert len(pages) == 3
    sizes = expected_sizes(survey)
    seen = []
    for p in pages:
        for marker_id, c in detect(
            np.asarray(Image.open(p).convert("L")), survey.dictionary
        ).items():
            edges = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
            assert np.abs(edges - edge_px(sizes[marker_id], 150)).max() < 1.0
            seen.append(marker_id)
    assert seen == [42, 0, 1]  # the robot marker first, then the floor in survey order


def test_cli_markers(tmp_path: Path) -> None:
    r = station("markers", str(DEFAULT_SURVEY), "--out", str(tmp_path / "png"), "--dpi", "100")
    assert r.returncode == 0, r.stderr
    assert "16 markers" in r.stdout and "scale bar" in r.stdout
    assert len(list((tmp_path / "png").glob("markers-*.png"))) == 16
    r = station("markers", str(DEFAULT_SURVEY), "--out", str(tmp_path / "pdf"), "--format", "pdf")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "pdf" / "markers.pdf").stat().st_size > 1000


def test_cli_markers_errors_one_line(tmp_path: Path) -> None:
    data = tomllib.loads(DEFAULT_SURVEY.read_text())
    text = DEFAULT_SURVEY.read_text().replace("size = 0.10", "size = 0.30", 1)
    assert tomllib.loads(text) != data
    big = tmp_path / "big.toml"
    big.write_text(text)
    for args in (
        (str(big), "--out", str(tmp_path / "o")),
        (str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")),
        (str(DEFAULT_SURVEY), "--out", str(tmp_path / "o"), "--dpi", "5"),
    ):
        r = station("markers", *args)
        assert r.returncode == 2, r.stdout
        assert len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith("station: ")
        assert "Traceback" not in r.stderr
