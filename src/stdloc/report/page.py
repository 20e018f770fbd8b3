"""The HTML page of a report: :class:`ReportFigure` and :func:`write_report`.

A figure is either a picture (a ``uint8`` / float image, see
:func:`stdloc.report.images.to_uint8`) or a matplotlib :class:`~matplotlib.figure.Figure`
(drawn by :mod:`stdloc.report.plots`); :func:`write_report` saves each as a PNG next to a
self-contained ``report.html`` with the tables and captions.
"""

from __future__ import annotations

import html
import io
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np
from matplotlib.figure import Figure
from PIL import Image

from stdloc.atomic import atomic_write_bytes, atomic_write_text
from stdloc.report.images import to_uint8

__all__ = ["ReportFigure", "figure_png", "write_report"]

_NO_TABLES: Mapping[str, Sequence[Mapping[str, object]]] = MappingProxyType({})


@dataclass(frozen=True)
class ReportFigure:
    """One picture of a report.

    Attributes:
        title: heading shown above the picture (plain text, escaped in the HTML).
        image: the picture (see :func:`~stdloc.report.images.to_uint8`) # [H, W, 3]
            or a matplotlib figure (saved at its own size and dpi).
        caption: text below the picture.
    """

    title: str
    image: np.ndarray | Figure
    caption: str = ""


def figure_png(image: np.ndarray | Figure) -> bytes:
    """The PNG bytes of a picture or a matplotlib figure (rendered by Agg, no pyplot)."""
    buf = io.BytesIO()
    if isinstance(image, Figure):
        image.savefig(buf, format="png", dpi=image.dpi)
    else:
        Image.fromarray(to_uint8(image)).save(buf, format="PNG")
    return buf.getvalue()


def _slug(text: str, limit: int = 40) -> str:
    s = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:limit].strip("-")
    return s or "figure"


def _format_cell(value: object) -> str:
    """A table cell: floats to 3 significant digits (no exponent in [1e3, 1e7)), None empty."""
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if not math.isfinite(v):
            return str(v)
        if 1e3 <= abs(v) < 1e7:
            return f"{v:.0f}"
        return f"{v:.3g}"
    return str(value)


def _table_html(rows: Sequence[Mapping[str, object]]) -> str:
    if not rows:
        return "<p class=\"empty\">(no rows)</p>"
    keys: list[str] = []
    for row in rows:
        keys.extend(k for k in row if k not in keys)
    head = "".join(f"<th>{html.escape(str(k))}</th>" for k in keys)
    body = []
    for row in rows:
        cells = "".join(f"<td>{html.escape(_format_cell(row.get(k)))}</td>" for k in keys)
        body.append(f"<tr>{cells}</tr>")
    return (f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n" + "\n".join(body)
            + "\n</tbody>\n</table>")


_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto;
       max-width: 1100px; padding: 0 1em; color: #222; background: #fff; }
h1 { font-size: 1.6em; border-bottom: 1px solid #ddd; padding-bottom: .3em; }
h2 { font-size: 1.2em; margin-top: 1.6em; }
table { border-collapse: collapse; margin: .5em 0 1em; font-size: .92em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: right; }
th { background: #f3f3f3; }
td:first-child, th:first-child { text-align: left; }
figure { margin: 1.2em 0 2em; }
figure img { max-width: 100%; image-rendering: pixelated; border: 1px solid #ddd; }
figure img.chart { image-rendering: auto; border: none; }
figcaption { color: #555; font-size: .92em; margin-top: .4em; }
""".strip()


def write_report(out_dir: str | os.PathLike[str], title: str, figures: Sequence[ReportFigure],
                 tables: Mapping[str, Sequence[Mapping[str, object]]] = _NO_TABLES,
                 intro: str = "") -> Path:
    """Write the figures as PNGs and a self-contained ``report.html`` referencing them.

    Figure ``i`` (from 1) goes to ``out_dir/fig_<ii>_<slug of its title>.png``; the HTML has
    inline CSS, the intro (blank lines separate paragraphs), one table per ``tables`` entry (a
    header from the union of the rows' keys in first-seen order, floats to 3 significant
    digits) and the figures with titles and captions, linked by relative path. All text is
    HTML-escaped; every file is written atomically.

    Args:
        out_dir: output folder (created if missing).
        title: page title and heading.
        figures: the pictures, in order.
        tables: table name -> rows (each a mapping column -> value).
        intro: text under the heading.

    Returns:
        the path of ``report.html``.
    """
    out = Path(out_dir)
    parts = [
        "<!DOCTYPE html>",
        "<html lang=\"en\">",
        "<head>",
        "<meta charset=\"utf-8\">",
        f"<title>{html.escape(title)}</title>",
        f"<style>\n{_CSS}\n</style>",
        "</head>",
        "<body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    for para in re.split(r"\n\s*\n", intro.strip()) if intro.strip() else []:
        parts.append(f"<p>{html.escape(para.strip())}</p>")
    for name, rows in tables.items():
        parts.append(f"<h2>{html.escape(str(name))}</h2>")
        parts.append(_table_html(rows))
    if figures:
        parts.append("<h2>Figures</h2>")
    for i, fig in enumerate(figures, start=1):
        fname = f"fig_{i:02d}_{_slug(fig.title)}.png"
        atomic_write_bytes(out / fname, figure_png(fig.image))
        t = html.escape(fig.title)
        cap = f" {html.escape(fig.caption)}" if fig.caption else ""
        cls = " class=\"chart\"" if isinstance(fig.image, Figure) else ""
        parts.append(
            f"<figure id=\"fig-{i}\">\n<img{cls} src=\"{html.escape(fname)}\" alt=\"{t}\">\n"
            f"<figcaption><strong>Figure {i}. {t}</strong>{cap}</figcaption>\n</figure>")
    parts += ["</body>", "</html>", ""]
    return atomic_write_text(out / "report.html", "\n".join(parts))
