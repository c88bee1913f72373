"""Printable tags: SVG at true scale, in the reference orientation.

What users print must be what the map means: the tag's *size* is the edge of
the outer black square (CONTRACT.md), so that square is exactly ``size``
millimetres on paper at 100 % scale, and the module grid is the AprilTag
reference image's (AprilRobotics/apriltag-imgs), not OpenCV's 180-degree
rotated drawing. Each tag has a white quiet zone of two modules, its family,
id and size written in a strip underneath, and a light grey dashed cut line
round both, so the label stays on the cut-out tag.

Layout: one long sheet as wide as an A4 page (210 mm; wider if a tag needs
it), tags left to right in rows, and no row straddles a 297 mm page break, so
the sheet prints page by page at "actual size" without cutting a tag. Units
inside the SVG are millimetres (``viewBox`` in mm, ``width``/``height`` in mm).
"""

from __future__ import annotations

import math
from xml.sax.saxutils import escape

import cv2
import numpy as np

from tagdock.detect import DICTIONARIES
from tagdock.errors import DetectionError

A4_WIDTH_MM = 210.0
A4_HEIGHT_MM = 297.0
PAGE_MARGIN_MM = 10.0
GAP_MM = 6.0
QUIET_MODULES = 2
LABEL_MM = 7.0


def tag_modules(tag_id: int, family: str = "tag36h11", border_bits: int = 1) -> np.ndarray:
    """Module grid (n, n) of one tag in the reference orientation, True = white,
    black border included (no quiet zone); n = data bits + 2 * border_bits."""
    if family not in DICTIONARIES:
        raise DetectionError(f"family: unknown tag family {family!r} ({', '.join(DICTIONARIES)})")
    if border_bits not in (1, 2):
        raise DetectionError(f"border_bits: must be 1 or 2, got {border_bits!r}")
    dictionary = cv2.aruco.getPredefinedDictionary(DICTIONARIES[family])
    count = dictionary.bytesList.shape[0]
    if (
        isinstance(tag_id, bool)
        or not isinstance(tag_id, int | np.integer)
        or not (0 <= tag_id < count)
    ):
        raise DetectionError(f"ids: {tag_id!r} is not a {family} id (0..{count - 1})")
    n = dictionary.markerSize + 2 * border_bits
    marker = cv2.aruco.generateImageMarker(dictionary, int(tag_id), n, borderBits=border_bits)
    return np.rot90(marker, 2) > 127  # OpenCV draws APRILTAG dictionaries rotated 180 degrees


def _mm(value: float) -> str:
    text = f"{value:.4f}".rstrip("0").rstrip(".")
    return text if text not in ("", "-0") else "0"


def tags_svg(ids: list[int], size: float, family: str = "tag36h11", border_bits: int = 1) -> str:
    """An SVG document of the tags ``ids`` with black squares of ``size`` metres
    (see the module docstring for the layout). One ``<g>`` per tag carries
    ``data-id``, ``data-family`` and ``data-size-mm``; one ``<rect>`` per black
    module, in that group's millimetre coordinates."""
    if (
        isinstance(size, bool)
        or not isinstance(size, int | float)
        or not math.isfinite(size)
        or size <= 0
    ):
        raise DetectionError(f"size: must be a positive number of metres, got {size!r}")
    ids = list(ids)
    if not ids:
        raise DetectionError("ids: give at least one tag id")
    grids = [tag_modules(i, family, border_bits) for i in ids]
    n = grids[0].shape[0]
    size_mm = 1000.0 * size
    module = size_mm / n
    quiet = QUIET_MODULES * module
    cell_w = size_mm + 2 * quiet
    cell_h = cell_w + LABEL_MM
    sheet_w = max(A4_WIDTH_MM, cell_w + 2 * PAGE_MARGIN_MM)
    columns = max(1, int((sheet_w - 2 * PAGE_MARGIN_MM + GAP_MM) // (cell_w + GAP_MM)))

    body: list[str] = []
    y = PAGE_MARGIN_MM
    for row_start in range(0, len(ids), columns):
        page_end = (math.floor(y / A4_HEIGHT_MM) + 1) * A4_HEIGHT_MM - PAGE_MARGIN_MM
        if y + cell_h > page_end and cell_h <= A4_HEIGHT_MM - 2 * PAGE_MARGIN_MM:
            y = page_end + 2 * PAGE_MARGIN_MM  # start the row on the next page
        for k, index in enumerate(range(row_start, min(row_start + columns, len(ids)))):
            x = PAGE_MARGIN_MM + k * (cell_w + GAP_MM)
            body.append(_tag_group(ids[index], grids[index], family, size_mm, module, quiet, x, y))
        y += cell_h + GAP_MM
    sheet_h = y - GAP_MM + PAGE_MARGIN_MM
    head = (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{_mm(sheet_w)}mm" '
        f'height="{_mm(sheet_h)}mm" viewBox="0 0 {_mm(sheet_w)} {_mm(sheet_h)}">\n'
        f"<title>{escape(family)} tags {escape(_id_list(ids))}, black square "
        f"{_mm(size_mm)} mm</title>\n"
        f'<desc>Print at 100 % ("actual size"). The size is the edge of the outer black '
        f"square: check it with a ruler.</desc>\n"
        f'<rect x="0" y="0" width="{_mm(sheet_w)}" height="{_mm(sheet_h)}" fill="#ffffff"/>\n'
    )
    return head + "".join(body) + "</svg>\n"


def _tag_group(
    tag_id: int,
    grid: np.ndarray,
    family: str,
    size_mm: float,
    module: float,
    quiet: float,
    x: float,
    y: float,
) -> str:
    """One tag: its black modules, the cut line and the label. The group origin
    is the top-left corner of the black square."""
    parts = [
        f'<g id="{escape(family)}-{tag_id}" data-family="{escape(family)}" data-id="{tag_id}" '
        f'data-size-mm="{_mm(size_mm)}" transform="translate({_mm(x + quiet)} {_mm(y + quiet)})">\n'
    ]
    side = size_mm + 2 * quiet
    parts.append(
        f'<rect class="cut" x="{_mm(-quiet)}" y="{_mm(-quiet)}" width="{_mm(side)}" '
        f'height="{_mm(side + LABEL_MM)}" fill="none" stroke="#b0b0b0" stroke-width="0.2" '
        f'stroke-dasharray="1 1"/>\n'
    )
    parts.append('<g class="modules" fill="#000000" shape-rendering="crispEdges">\n')
    for r, c in zip(*np.nonzero(~grid), strict=True):
        parts.append(
            f'<rect x="{_mm(c * module)}" y="{_mm(r * module)}" width="{_mm(module)}" '
            f'height="{_mm(module)}"/>\n'
        )
    parts.append("</g>\n")
    label = f"{family} id {tag_id} · {_mm(size_mm)} mm"
    font = min(4.0, max(1.5, 0.9 * side / (0.6 * len(label))))
    parts.append(
        f'<text x="{_mm(size_mm / 2)}" y="{_mm(size_mm + quiet + LABEL_MM / 2 + 0.35 * font)}" '
        f'font-family="sans-serif" font-size="{_mm(font)}" text-anchor="middle" '
        f'fill="#404040">{escape(label)}</text>\n'
    )
    parts.append("</g>\n")
    return "".join(parts)


def _id_list(ids: list[int]) -> str:
    return ", ".join(str(i) for i in ids) if len(ids) <= 12 else f"{ids[0]}…{ids[-1]}"
