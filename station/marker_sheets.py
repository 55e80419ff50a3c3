"""Printable pages of the survey's markers, at true scale.

The ground truth is only as good as the markers' printed size: a marker
printed 3 % too small makes every distance the camera measures off by 3 %.
So every marker is drawn with its printed edge (black border included) equal
to the surveyed ``size``, and every page carries a 5 cm scale bar to check
with a ruler after printing (printers' "fit to page" silently shrinks pages).

Around each marker is a white quiet zone of one module (one bit of the code),
which the detector needs to find the marker's outline; light corner ticks mark
where to cut. The id, dictionary and size are printed below, outside the
quiet zone. PNG pages carry their DPI in the file; PDF pages are vector, with
the paper's exact size.

Layout is in millimetres with y down from the page's top-left corner, for
both outputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt

from shared.errors import UserError
from shared.survey import Survey

U8 = npt.NDArray[np.uint8]
Paper = Literal["a4", "letter"]

PAPERS: dict[str, tuple[float, float]] = {"a4": (210.0, 297.0), "letter": (215.9, 279.4)}
MM_PER_INCH = 25.4

_MARGIN = 12.0  # most printers cannot print the outer ~5 mm
_HEADER = 8.0
_FOOTER = 18.0
_GAP = 6.0  # between cells
_LABEL = 11.0  # two lines of text under a marker
_MIN_QUIET = 4.0  # mm, for very small markers
_TICK = 4.0  # cut-mark length
_SCALE_MM = 50.0
_NOTE = "print at 100 % (no \u201cfit to page\u201d), check the scale bar: it must measure 5 cm"


class MarkerSheetError(UserError, ValueError):
    """The markers cannot be laid out as asked (e.g. one is larger than the paper)."""


@dataclass(frozen=True)
class SheetMarker:
    id: int
    size_mm: float
    kind: str  # "floor marker" or "robot marker"
    dictionary: str
    bits: npt.NDArray[np.bool_]  # True = black; (n x n) modules, border included

    @property
    def module_mm(self) -> float:
        return self.size_mm / len(self.bits)

    def labels(self) -> tuple[str, str]:
        return (
            f"id {self.id}   {self.dictionary}",
            f"{self.kind}, {self.size_mm:g} mm; this label is below the marker's bottom edge",
        )


@dataclass(frozen=True)
class Placement:
    marker: SheetMarker
    x: float  # mm, top-left of the printed (black) square
    y: float
    quiet: float  # mm of white paper around it, inside the cut marks

    @property
    def cell_w(self) -> float:
        return self.marker.size_mm + 2 * self.quiet

    @property
    def cell_h(self) -> float:
        return self.marker.size_mm + 2 * self.quiet + _LABEL


def sheet_markers(survey: Survey) -> list[SheetMarker]:
    """The robot marker, then the floor markers in the survey's order."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, survey.dictionary))
    n = d.markerSize + 2
    out = []
    rm = survey.robot_marker
    items = [(rm.id, rm.size, "robot marker")]
    items += [(m.id, m.size, "floor marker") for m in survey.floor_markers]
    for marker_id, size, kind in items:
        if not 0 <= marker_id < d.bytesList.shape[0]:
            raise MarkerSheetError(
                f"{survey.source}: {kind} id {marker_id} is not in {survey.dictionary}"
            )
        img = cv2.aruco.generateImageMarker(d, marker_id, n)
        out.append(SheetMarker(marker_id, size * 1000.0, kind, survey.dictionary, img < 128))
    return out


def layout(markers: Sequence[SheetMarker], paper: str) -> list[list[Placement]]:
    """Rows of cells, left to right and top to bottom, as many pages as needed.

    The quiet zone is one module; a marker too large for that on the paper
    (the simulated robot's 15 cm marker on A4) gets what fits, down to half a
    module, which the detector still handles.
    """
    if paper not in PAPERS:
        raise MarkerSheetError(f"unknown paper {paper!r} (one of {', '.join(PAPERS)})")
    pw, ph = PAPERS[paper]
    left, top = _MARGIN, _MARGIN + _HEADER
    right, bottom = pw - _MARGIN, ph - _MARGIN - _FOOTER
    pages: list[list[Placement]] = [[]]
    x, y, row_h = left, top, 0.0
    row_start = 0  # index in the current page of the current row's first cell

    def centre_row() -> None:
        """Shift the finished row to the middle of the page, for even cutting margins."""
        page = pages[-1]
        shift = (right - (x - _GAP)) / 2
        for k in range(row_start, len(page)):
            pl = page[k]
            page[k] = Placement(pl.marker, pl.x + shift, pl.y, pl.quiet)

    for m in markers:
        room = min(right - left - m.size_mm, bottom - top - m.size_mm - _LABEL) / 2
        quiet = min(max(m.module_mm, _MIN_QUIET), room)
        if quiet < max(m.module_mm / 2, _MIN_QUIET / 2):
            raise MarkerSheetError(
                f"{m.kind} id {m.id} ({m.size_mm:g} mm) does not fit on {paper} paper with a "
                f"white quiet zone around it ({right - left:.0f} x {bottom - top:.0f} mm "
                "printable); try --paper letter, or print it elsewhere"
            )
        cell = Placement(m, 0.0, 0.0, quiet)
        if x + cell.cell_w > right + 1e-9:  # next row
            centre_row()
            x, y, row_h = left, y + row_h + _GAP, 0.0
            row_start = len(pages[-1])
        if y + cell.cell_h > bottom + 1e-9:  # next page
            if x > left:
                centre_row()
            if pages[-1]:
                pages.append([])
            x, y, row_h, row_start = left, top, 0.0, 0
        pages[-1].append(Placement(m, x + quiet, y + quiet, quiet))
        x += cell.cell_w + _GAP
        row_h = max(row_h, cell.cell_h)
    centre_row()
    return pages


def _title(survey: Survey, page: int, pages: int) -> str:
    name = Path(survey.source).name if survey.source else "survey"
    return f"odomlab markers: {name}, page {page} of {pages}"


def _font_path() -> str:
    from matplotlib import font_manager

    return str(font_manager.findfont(font_manager.FontProperties(family="DejaVu Sans")))


# -- PNG ------------------------------------------------------------------------------------


def _png_page(
    survey: Survey, page: list[Placement], number: int, pages: int, paper: str, dpi: float
) -> U8:
    from PIL import Image, ImageDraw, ImageFont

    pw, ph = PAPERS[paper]
    px = dpi / MM_PER_INCH  # pixels per mm

    def p(mm: float) -> int:
        return round(mm * px)

    img = np.full((p(ph), p(pw)), 255, np.uint8)
    for pl in page:
        m = pl.marker
        n = len(m.bits)
        px0, py0 = p(pl.x), p(pl.y)
        edge = p(m.size_mm)
        # Module boundaries rounded one by one: the edge is exact, each module within 1 px.
        b = [round(k * edge / n) for k in range(n + 1)]
        for r in range(n):
            for c in range(n):
                if m.bits[r, c]:
                    img[py0 + b[r] : py0 + b[r + 1], px0 + b[c] : px0 + b[c + 1]] = 0
    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    path = _font_path()
    small = ImageFont.truetype(path, max(8, p(2.6)))
    big = ImageFont.truetype(path, max(8, p(3.5)))
    tick = max(1, p(0.25))
    for pl in page:
        m = pl.marker
        q = pl.quiet
        x0, y0, x1, y1 = pl.x - q, pl.y - q, pl.x + m.size_mm + q, pl.y + m.size_mm + q
        for cx, cy, sx, sy in ((x0, y0, 1, 1), (x1, y0, -1, 1), (x1, y1, -1, -1), (x0, y1, 1, -1)):
            draw.line([(p(cx), p(cy)), (p(cx + sx * _TICK), p(cy))], fill=160, width=tick)
            draw.line([(p(cx), p(cy)), (p(cx), p(cy + sy * _TICK))], fill=160, width=tick)
        line1, line2 = m.labels()
        mid = p((x0 + x1) / 2)
        draw.text((mid, p(y1 + 1.5)), line1, fill=0, font=big, anchor="mt")
        draw.text((mid, p(y1 + 6.5)), line2, fill=0, font=small, anchor="mt")
    draw.text((p(_MARGIN), p(_MARGIN)), _title(survey, number, pages), fill=0, font=big)
    _png_scale_bar(draw, p, ph, small, big)
    return np.asarray(pil, dtype=np.uint8)


def _png_scale_bar(draw: Any, p: Any, ph: float, small: Any, big: Any) -> None:
    x0, y0 = _MARGIN, ph - _MARGIN - 8.0
    h = 3.0
    for k in range(int(_SCALE_MM // 10)):
        fill = 0 if k % 2 == 0 else 255
        draw.rectangle([p(x0 + 10 * k), p(y0), p(x0 + 10 * (k + 1)) - 1, p(y0 + h) - 1], fill=fill)
    draw.rectangle([p(x0), p(y0), p(x0 + _SCALE_MM) - 1, p(y0 + h) - 1], outline=0, width=1)
    draw.text((p(x0 + _SCALE_MM + 3), p(y0 + h / 2)), "5 cm", fill=0, font=big, anchor="lm")
    draw.text((p(x0), p(y0 + h + 1.5)), _NOTE, fill=0, font=small)


def write_png_pages(
    survey: Survey, out: Path, *, dpi: float = 300, paper: str = "a4"
) -> list[Path]:
    from PIL import Image

    if not 72 <= dpi <= 2400:
        raise MarkerSheetError(f"--dpi {dpi:g}: expected 72..2400")
    pages = layout(sheet_markers(survey), paper)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, page in enumerate(pages, start=1):
        img = _png_page(survey, page, k, len(pages), paper, dpi)
        path = out / f"markers-{k:02d}.png"
        Image.fromarray(img).save(path, dpi=(dpi, dpi))
        paths.append(path)
    return paths


# -- PDF ------------------------------------------------------------------------------------


def write_pdf(survey: Survey, out: Path, *, paper: str = "a4") -> Path:
    """One PDF, a vector page per sheet, each exactly the paper's size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.patches import PathPatch, Rectangle
    from matplotlib.path import Path as MplPath

    pages = layout(sheet_markers(survey), paper)
    pw, ph = PAPERS[paper]
    pt = 72.0 / MM_PER_INCH  # points per mm
    out.mkdir(parents=True, exist_ok=True)
    path = out / "markers.pdf"
    with PdfPages(path, metadata={"Title": f"odomlab markers ({survey.source})"}) as pdf:
        for number, page in enumerate(pages, start=1):
            fig = plt.figure(figsize=(pw / MM_PER_INCH, ph / MM_PER_INCH))
            ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
            ax.set_xlim(0, pw)
            ax.set_ylim(ph, 0)  # y down, as the layout
            ax.set_axis_off()
            for pl in page:
                m = pl.marker
                n = len(m.bits)
                mod = m.size_mm / n
                verts: list[tuple[float, float]] = []
                codes: list[np.uint8] = []
                for r, c in zip(*np.nonzero(m.bits), strict=True):
                    x, y = pl.x + c * mod, pl.y + r * mod
                    verts += [(x, y), (x + mod, y), (x + mod, y + mod), (x, y + mod), (x, y)]
                    codes += [MplPath.MOVETO] + [MplPath.LINETO] * 3 + [MplPath.CLOSEPOLY]
                # One compound path: a single fill, so no hairline seams between modules.
                ax.add_patch(
                    PathPatch(MplPath(verts, codes), facecolor="black", edgecolor="none", lw=0)
                )
                q = pl.quiet
                x0, y0 = pl.x - q, pl.y - q
                x1, y1 = pl.x + m.size_mm + q, pl.y + m.size_mm + q
                for cx, cy, sx, sy in (
                    (x0, y0, 1, 1),
                    (x1, y0, -1, 1),
                    (x1, y1, -1, -1),
                    (x0, y1, 1, -1),
                ):
                    ax.plot([cx, cx + sx * _TICK], [cy, cy], color="0.63", lw=0.7)
                    ax.plot([cx, cx], [cy, cy + sy * _TICK], color="0.63", lw=0.7)
                line1, line2 = m.labels()
                mid = (x0 + x1) / 2
                ax.text(mid, y1 + 1.5, line1, ha="center", va="top", fontsize=3.5 * pt)
                ax.text(mid, y1 + 6.5, line2, ha="center", va="top", fontsize=2.6 * pt)
            ax.text(
                _MARGIN, _MARGIN, _title(survey, number, len(pages)), va="top", fontsize=3.5 * pt
            )
            sx0, sy0, h = _MARGIN, ph - _MARGIN - 8.0, 3.0
            for k in range(int(_SCALE_MM // 10)):
                color = "black" if k % 2 == 0 else "white"
                ax.add_patch(Rectangle((sx0 + 10 * k, sy0), 10, h, facecolor=color, lw=0))
            ax.add_patch(
                Rectangle((sx0, sy0), _SCALE_MM, h, facecolor="none", edgecolor="black", lw=0.5)
            )
            ax.text(sx0 + _SCALE_MM + 3, sy0 + h / 2, "5 cm", va="center", fontsize=3.5 * pt)
            ax.text(sx0, sy0 + h + 1.5, _NOTE, va="top", fontsize=2.6 * pt)
            pdf.savefig(fig)  # no bbox_inches: the page must keep the paper's size
            plt.close(fig)
    return path


def write_marker_sheets(
    survey: Survey,
    out: Path,
    *,
    fmt: str = "png",
    dpi: float = 300,
    paper: str = "a4",
) -> list[Path]:
    """PNG pages or one PDF, into the folder ``out`` (created)."""
    if fmt == "png":
        return write_png_pages(survey, out, dpi=dpi, paper=paper)
    if fmt == "pdf":
        return [write_pdf(survey, out, paper=paper)]
    raise MarkerSheetError(f"unknown format {fmt!r} (png or pdf)")


def pages_needed(survey: Survey, paper: str) -> int:
    return len(layout(sheet_markers(survey), paper))


def edge_px(size_m: float, dpi: float) -> float:
    """A marker's printed edge in pixels at ``dpi``."""
    return size_m / 0.0254 * dpi
