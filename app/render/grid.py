"""The query grid figure (the paper's Figure 1): rows = maps, columns = queries, matches orange on
blue maps, one legend; written as PDF / SVG (vector text, raster only inside the 3D panels) or PNG
at a chosen dpi, all from one plotly layout exported by kaleido (app/report.py's Chromium).

Sizes are in inches: ``--width column`` 3.5 in, ``page`` 7.16 in (IEEE), text 8 pt. The layout is
drawn in CSS pixels (96 per inch: a kaleido PDF page is width / 96 inches wide, an SVG is read at
96 px/in), panels are rendered at ``dpi`` pixels per inch of their size, and a PNG is exported at
scale dpi / 96 and stamped with its dpi. The same inputs give the same PNG bytes (no timestamps).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import plotly.graph_objects as go

from app.viewer import colours
from backend.errors import LSMError
from backend.io.atomic import atomic_path

WIDTHS = {"column": 3.5, "page": 7.16}  # inches, IEEE column / page width
CSS_PX_PER_IN = 96.0
FONT_PT = 8.0
FONT_FAMILY = "Helvetica, Arial, sans-serif"
FORMATS = (".pdf", ".svg", ".png")
MAX_WIDTH_IN = 40.0
MAX_PIXELS = 120_000_000  # of the PNG: a 40 in x 40 in figure at 300 dpi is 144 Mpx


def parse_width(text: str) -> float:
    """``column`` / ``page`` / a number of inches, as inches."""
    if text in WIDTHS:
        return WIDTHS[text]
    try:
        w = float(text)
    except (TypeError, ValueError):
        raise LSMError(f"expected column, page or inches, got {text!r}", field="--width") from None
    if not (math.isfinite(w) and 1.0 <= w <= MAX_WIDTH_IN):
        raise LSMError(f"expected a width of 1 to {MAX_WIDTH_IN:g} inches, got {text!r}", field="--width")
    return w


@dataclass(frozen=True)
class GridLayout:
    """Where everything goes, in CSS pixels (96 per inch), for ``n_rows`` x ``n_cols`` panels of
    height / width ``aspect`` in a figure ``width_in`` inches wide."""

    width_in: float
    n_rows: int
    n_cols: int
    aspect: float

    @property
    def font_px(self) -> float:
        return FONT_PT * CSS_PX_PER_IN / 72.0

    @property
    def width(self) -> float:
        return self.width_in * CSS_PX_PER_IN

    @property
    def gap(self) -> float:
        return 3.0

    header_lines: int = 1  # of the query names above the first row (long ones wrap to 2)

    @property
    def header(self) -> float:
        return self.font_px * (0.3 + 1.2 * self.header_lines)

    @property
    def row_title(self) -> float:  # "method / encoder" above each row
        return self.font_px * 1.4

    @property
    def legend(self) -> float:
        return self.font_px * 2.0

    @property
    def panel_w(self) -> float:
        return (self.width - (self.n_cols - 1) * self.gap) / self.n_cols

    @property
    def panel_h(self) -> float:
        return self.panel_w * self.aspect

    @property
    def height(self) -> float:
        return self.header + self.n_rows * (self.row_title + self.panel_h) + (self.n_rows - 1) * self.gap + self.legend

    def panel_origin(self, r: int, c: int) -> tuple[float, float]:
        """Top-left corner (x right, y down) of panel (r, c)."""
        x = c * (self.panel_w + self.gap)
        y = self.header + r * (self.row_title + self.panel_h + self.gap) + self.row_title
        return x, y

    def panel_pixels(self, dpi: float) -> tuple[int, int]:
        """The size a panel is rendered at for ``dpi``."""
        s = dpi / CSS_PX_PER_IN
        return max(8, int(round(self.panel_w * s))), max(8, int(round(self.panel_h * s)))


def _png(pixels: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="PNG", optimize=False, compress_level=6)
    return buf.getvalue()


def grid_figure(panels: Sequence[Sequence[np.ndarray]], row_labels: Sequence[str], col_labels: Sequence[str],
                lay: GridLayout) -> go.Figure:
    """The plotly figure: ``panels[r][c]`` (H, W, 3) uint8 pictures placed as layout images, the
    query names above the columns, the row labels above the rows, one legend at the bottom."""
    import base64

    W, H, f = lay.width, lay.height, lay.font_px
    font = dict(family=FONT_FAMILY, size=f, color="#111111")
    images, notes, shapes = [], [], []
    for c, text in enumerate(col_labels):
        x, _ = lay.panel_origin(0, c)
        lines = wrap(f"\u201c{text}\u201d", lay.panel_w, f)
        notes.append(dict(x=x + lay.panel_w / 2, y=H - lay.header / 2, text="<br>".join(map(_escape, lines)),
                          xanchor="center", yanchor="middle", showarrow=False, font=font))
    for r, label in enumerate(row_labels):
        x, y = lay.panel_origin(r, 0)
        notes.append(dict(x=0, y=H - (y - lay.row_title / 2), text=_escape(label), xanchor="left", yanchor="middle",
                          showarrow=False, font=font))
        for c in range(len(col_labels)):
            x, y = lay.panel_origin(r, c)
            src = "data:image/png;base64," + base64.b64encode(_png(panels[r][c])).decode("ascii")
            images.append(dict(source=src, xref="x", yref="y", x=x, y=H - y, sizex=lay.panel_w, sizey=lay.panel_h,
                               xanchor="left", yanchor="top", sizing="stretch", layer="below"))
    # legend: orange / blue squares with words, centred under the grid
    sq = f * 0.8
    items = [("match", colours.MATCH), ("non-match", colours.NON_MATCH)]
    widths = [sq + 4 + 0.55 * f * len(t) for t, _ in items]
    x = W / 2 - (sum(widths) + 12 * (len(items) - 1)) / 2
    yc = lay.legend / 2
    for (text, rgb), w in zip(items, widths):
        shapes.append(dict(type="rect", xref="x", yref="y", x0=x, x1=x + sq, y0=yc - sq / 2, y1=yc + sq / 2,
                           fillcolor=colours.hex_of(rgb), line=dict(width=0)))
        notes.append(dict(x=x + sq + 3, y=yc, text=text, xanchor="left", yanchor="middle", showarrow=False,
                          font=font))
        x += w + 12
    axis = dict(visible=False, showgrid=False, zeroline=False, fixedrange=True)
    fig = go.Figure()
    fig.update_layout(width=W, height=H, margin=dict(l=0, r=0, t=0, b=0, pad=0), paper_bgcolor="white",
                      plot_bgcolor="white", showlegend=False, font=font, images=images, annotations=notes,
                      shapes=shapes, xaxis=dict(range=[0, W], **axis), yaxis=dict(range=[0, H], **axis))
    return fig


def wrap(text: str, width: float, font_px: float, *, max_lines: int = 2) -> list[str]:
    """``text`` broken at spaces into at most ``max_lines`` lines of about ``width`` px (a Helvetica
    character is ~0.5 em wide on average); the last line takes the rest."""
    per_line = max(4, int(width / (0.5 * font_px)))
    lines: list[str] = []
    for word in text.split(" "):
        if lines and len(lines[-1]) + 1 + len(word) <= per_line:
            lines[-1] += " " + word
        elif len(lines) < max_lines:
            lines.append(word)
        else:
            lines[-1] += " " + word
    return lines


def _escape(text: str) -> str:
    """Plotly annotation text is HTML-ish: keep a query's ``<`` and ``&`` literal."""
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def export(fig: go.Figure, out: Path, *, dpi: float, timeout: float = 120) -> Path:
    """Write ``fig`` to ``out`` (.pdf / .svg / .png at ``dpi``) with kaleido and the system Chromium,
    atomically. PNG bytes depend on the figure only: Pillow re-encodes kaleido's PNG with the dpi
    and nothing else (no time, no software chunk)."""
    import kaleido

    from app.report import find_browser

    browser = find_browser()
    if browser is None:
        raise LSMError("no Chromium found to draw the figure; install chromium or set BROWSER_PATH", path=out,
                       field="--out")
    fmt = out.suffix.lower().lstrip(".")
    w, h = float(fig.layout.width), float(fig.layout.height)
    scale = dpi / CSS_PX_PER_IN if fmt == "png" else 1.0

    try:
        data = kaleido.calc_fig_sync(fig, opts={"format": fmt, "width": w, "height": h, "scale": scale},
                                     kopts={"mathjax": False, "path": browser, "timeout": timeout})
    except (KeyboardInterrupt, LSMError):
        raise
    except Exception as e:  # kaleido / browser failures: one line
        raise LSMError(f"drawing the figure with {browser} failed ({e.__class__.__name__}: {e})", path=out,
                       field="--out") from None
    if fmt == "png":
        from PIL import Image

        img = Image.open(io.BytesIO(data)).convert("RGB")
        buf = io.BytesIO()
        img.save(buf, format="PNG", dpi=(dpi, dpi), compress_level=6)
        data = buf.getvalue()
    with atomic_path(out, field="--out") as tmp:
        tmp.write_bytes(data)
    return out


def row_label(m) -> str:
    """``method / encoder``, and ``simulated`` where the map says so."""
    label = f"{m.meta.method} / {m.meta.encoder}"
    return label + " (simulated)" if m.meta.simulated else label


def figure_queries(maps: Sequence[str | Path], params: Sequence, *, out: str | Path, encoder: str | None = None,
                   force_encoder: bool = False, view: str = "top", height_cut="auto", rgb_tint: bool = False,
                   dpi: float = 300.0, width: str = "column") -> Path:
    """Write the query grid of ``maps`` (paths) x ``params`` (one :class:`QueryParams` per column,
    as `lsm query` builds them) to ``out``; returns the path. Every input is checked before the
    work: the output path, the width, the view, the queries, each map and its encoder."""
    from backend.encoders import check_texts, resolve_encoder
    from backend.io import load_map
    from backend.io.atomic import check_target
    from backend.io.probe import probe
    from backend.query import SegmentationCache, get_mode, run

    from .panel import MapView, aspect_of, frame_for
    from .voxels import camera_of

    out = Path(out)
    if out.suffix.lower() not in FORMATS:
        raise LSMError(f"expected a {', '.join(FORMATS)} file", path=out, field="--out")
    check_target(out, field="--out", probe=True)
    width_in = parse_width(width)
    camera = camera_of(view)
    texts = check_texts([p.text for p in params])
    if not maps or not params:
        raise LSMError("expected at least one map and one query", field="--queries")
    rows: list[tuple[str, list[np.ndarray], MapView]] = []
    for path in maps:
        m = load_map(probe(path))
        enc = resolve_encoder(m, encoder, force=force_encoder)
        cache = SegmentationCache(max_entries=1)
        get_mode(params[0].mode).prepare_map(m, params[0], enc, texts, cache=cache)
        masks = [run(m, p, enc, force_encoder=force_encoder, cache=cache).mask for p in params]
        rows.append((row_label(m), masks, MapView.of(m, camera, height_cut=height_cut)))
        del m, cache  # one map's features in memory at a time
    views = [v for _, _, v in rows]
    lay = GridLayout(width_in, len(rows), len(params), min(max(aspect_of(views), 0.35), 1.6))
    lay = GridLayout(width_in, len(rows), len(params), lay.aspect,
                     max(len(wrap(f"\u201c{t}\u201d", lay.panel_w, lay.font_px)) for t in texts))
    if (lay.width * dpi / CSS_PX_PER_IN) * (lay.height * dpi / CSS_PX_PER_IN) > MAX_PIXELS:
        raise LSMError(f"{lay.width_in:g} x {lay.height / CSS_PX_PER_IN:.1f} in at {dpi:g} dpi is more than "
                       f"{MAX_PIXELS / 1e6:.0f} Mpx; lower --dpi or --width", field="--dpi")
    frame = frame_for(views, width=lay.panel_pixels(dpi)[0], height=lay.panel_pixels(dpi)[1])
    panels = [[v.render(mask, frame, rgb_tint=rgb_tint) for mask in masks]
              for _, masks, v in rows]
    fig = grid_figure(panels, [label for label, _, _ in rows], texts, lay)
    return export(fig, out, dpi=dpi)
