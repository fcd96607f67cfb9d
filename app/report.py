"""The HTML report of an evaluation run: one self-contained offline page plus PNG/SVG figures.

``report.html`` (the Jinja2 template ``app/templates/report.html.j2``) inlines plotly.js from the
installed plotly package (no CDN, no network) and every figure of :mod:`app.figures`;
``figures/<name>.png`` and ``.svg`` are rendered by kaleido with the system Chromium
(``/usr/bin/chromium``, or ``$BROWSER_PATH``), MathJax off (it would be fetched from a CDN).
When any map is simulated, the page says so at the top, in every section and on every figure.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import threading
from pathlib import Path
from typing import Mapping

import jinja2
import plotly.graph_objects as go
from plotly.offline import get_plotlyjs

from backend.errors import LSMError
from backend.io.atomic import atomic_path, check_target
from backend.jsonsafe import clean
from backend.progress import Progress, tick

from . import figures as F

CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome")
FIG_SIZE = {"table1": (1100, None), "w2_histograms": (1000, None)}
TEMPLATE = "report.html.j2"
MAP_COLUMNS = ("map", "scene", "method", "encoder", "dim", "cell_size", "n_voxels", "dtype", "simulated",
               "query_encoder")
# Autoescape on: values are escaped unless the template marks them safe (the CSS, plotly.js and
# plotly's figure divs).
_TEMPLATES = jinja2.Environment(loader=jinja2.PackageLoader("app", "templates"), autoescape=True,
                                undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)

CAPTIONS = {
    "table1": "Macro averages over (map, query) rows whose ground truth is non-empty (rows with 0/0 skipped and "
              "counted); micro values pool TP, FP, FN over the same rows (methods.md §3.4).",
    "intra_ratios": "c_l^m = d(E_l) / d(E_map), d(E) = mean |1 - cos(e, mean E)| over a seeded per-label subsample. "
                    "Below 1: the label is tighter than the map average (methods.md §4).",
    "w2_histograms": "Squared 2-Wasserstein distance between the Gaussians of (map, label) sets from different maps; "
                     "matching = same label. Dashed lines: medians (methods.md §5).",
    "w2_labels": "Per label: W2 of its matching (orange) and non-matching (blue) pairs, most separable first in the "
                 "run's order (Kruskal-Wallis H between the two groups, worse-than-chance labels last and crossed); "
                 "whiskers 1.5 IQR, outliers hidden; a group of fewer than 5 pairs shows each pair as a point; "
                 "triangles mark the most / least frequent labels.",
    "f1_vs_cell_size": "Macro F1 of each method at each cell size. Filled markers: maps built at that size (given "
                       "to the run; source = built in resolution.csv); open markers: maps re-voxelised from a finer "
                       "one (weighted mean features, majority labels; source = revoxelised, or mixed; methods.md §6).",
    "map_size_vs_cell_size": "Map size = N voxels x D x bits per value, in gigabits (Gbit), mean over the maps of a "
                             "method; lines that coincide are drawn one over the other and the legend says so.",
}

CSS = """
body{font-family:Helvetica,Arial,sans-serif;margin:0;color:#111;background:#fafafa}
header{background:#1f2937;color:#fff;padding:14px 24px}
header h1{margin:0;font-size:20px} header p{margin:4px 0 0;font-size:13px;color:#d1d5db}
.sim{background:#f3f4f6;border:2px solid #374151;color:#111;padding:8px 14px;margin:12px 24px;border-radius:4px;
     font-weight:bold}
.simtag{color:#374151;font-size:12px;font-weight:bold;margin-left:8px}
main{padding:0 24px 40px}
section{background:#fff;border:1px solid #e5e7eb;border-radius:6px;margin:16px 0;padding:12px 16px}
h2{font-size:16px;margin:4px 0 8px} .cap{font-size:12px;color:#4b5563;margin:4px 0 8px}
table.t{border-collapse:collapse;font-size:12px}
table.t td,table.t th{border:1px solid #e5e7eb;padding:3px 8px;text-align:left}
table.t th{background:#f3f4f6} code{font-size:12px}
nav a{margin-right:12px;font-size:13px}
"""


def find_browser() -> str | None:
    """The Chromium used for PNG/SVG export: ``$BROWSER_PATH`` if set, else the system one."""
    env = os.environ.get("BROWSER_PATH")
    if env:
        return env if Path(env).is_file() else None
    for c in CHROMIUM_CANDIDATES:
        if Path(c).is_file():
            return c
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    return found


def _run(coro):
    """Run a coroutine to completion, also from inside a running event loop (in a helper thread)."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coro)
    box: dict = {}

    def target():
        try:
            box["v"] = asyncio.run(coro)
        except BaseException as e:  # noqa: BLE001 - re-raised in the caller
            box["e"] = e

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join()
    if "e" in box:
        raise box["e"]
    return box.get("v")


def render_images(figs: Mapping[str, go.Figure], folder: str | Path, *, formats=("png", "svg"),
                  png_scale: float = 1.0, progress: Progress = None, timeout: float = 120) -> list[Path]:
    """Render each figure to ``folder/<name>.<fmt>`` (png, svg, pdf) with kaleido and the system
    Chromium (one browser for all); files are written atomically. The size is the figure's layout
    width x height in CSS px (96 per inch: PDF and SVG are vector at that size); a PNG has
    ``png_scale`` times as many pixels (``dpi / 96`` for a dpi). Raises LSMError when no browser is found."""
    import kaleido

    browser = find_browser()
    if browser is None:
        raise LSMError("no Chromium found for PNG/SVG export; install chromium or set BROWSER_PATH",
                       field="figures")
    folder = check_target(folder, field="figures", directory=True, make=True)
    jobs = [(name, fmt) for name in figs for fmt in formats]
    written: list[Path] = []

    async def go_all():
        async with kaleido.Kaleido(n=1, mathjax=False, path=browser, timeout=timeout) as k:
            for i, (name, fmt) in enumerate(jobs):
                fig = figs[name]
                w = fig.layout.width or FIG_SIZE.get(name, (1000, None))[0] or 1000
                h = fig.layout.height or 500
                opts = {"format": fmt, "width": float(w), "height": float(h)}  # fractional px: exact inches
                if fmt == "png":
                    opts["scale"] = png_scale
                data = await k.calc_fig(fig, opts=opts)
                target = folder / f"{name}.{fmt}"
                with atomic_path(target) as tmp:
                    tmp.write_bytes(data)
                written.append(target)
                tick(progress, (i + 1) / len(jobs), f"figure {name}.{fmt}")

    try:
        _run(go_all())
    except (KeyboardInterrupt, LSMError):
        raise
    except Exception as e:  # kaleido / browser failures: one clear message
        raise LSMError(f"rendering the figures with {browser} failed ({e.__class__.__name__}: {e}); "
                       f"pass --no-figures to skip them", field="figures") from None
    return written


def _cell(v) -> str:
    """A table cell: floats to 4 significant digits (NaN: n/a), None empty."""
    if isinstance(v, float):
        return "n/a" if v != v else f"{v:.4g}"
    return str(v if v is not None else "")


def report_html(tables: Mapping, figs: Mapping[str, go.Figure], *, simulated: bool) -> str:
    """The report page as one HTML string (plotly.js inlined once), from templates/report.html.j2."""
    opts = tables.get("options", {})
    vers = tables.get("versions", {})
    maps = tables.get("maps", [])
    sections = []
    for name, fig in figs.items():
        meta = fig.layout.meta if isinstance(fig.layout.meta, dict) else {}
        div = fig.to_html(full_html=False, include_plotlyjs=False, div_id=f"fig_{name}",
                          config={"displaylogo": False, "responsive": True})
        sections.append({"id": name, "title": meta.get("title") or name, "div": div,
                         "caption": CAPTIONS.get(name, CAPTIONS["w2_labels"] if name.startswith("w2_labels") else "")})
    nav = [("maps", "Maps"), ("table1", "Table I")] + [(k, k.replace("_", " ")) for k in figs if k != "table1"] + \
        [("options", "Options")]
    return _TEMPLATES.get_template(TEMPLATE).render(
        simulated=simulated, sim_note_text=F.SIM_NOTE, css=CSS, plotlyjs=get_plotlyjs(),
        n_maps=len(maps), preset=str(opts.get("preset", "")), modes=", ".join(opts.get("modes", [])),
        version=str(vers.get("lsm_inspector", "")), nav=nav, map_columns=MAP_COLUMNS,
        map_rows=[[_cell(r.get(c)) for c in MAP_COLUMNS] for r in maps], sections=sections,
        options_json=json.dumps(clean(opts), indent=1), versions_json=json.dumps(clean(vers), indent=1),
        skipped=(tables.get("skipped") or [])[:200])


def write_report(tables: Mapping, out_dir: str | Path, *, simulated: bool, images: bool = True,
                 progress: Progress = None) -> list[Path]:
    """Write ``report.html`` and (``images``) ``figures/*.png|svg`` into ``out_dir``.

    ``tables``: ``backend.evaluation.summary_dict(result)`` (or any mapping with the same keys).
    """
    out = check_target(out_dir, field="--out", directory=True, make=True)
    figs = F.all_figures(tables, simulated=simulated)
    target = out / "report.html"
    with atomic_path(target) as tmp:
        tmp.write_text(report_html(tables, figs, simulated=simulated), encoding="utf-8")
    written = [target]
    if images:
        written += render_images(figs, out / "figures", progress=progress)
    return written
