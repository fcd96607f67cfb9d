"""`lsm figure EVAL_DIR`: the paper's figures and Table I from the tables an `lsm eval` run wrote.

Nothing is re-computed: the figures are :mod:`app.figures` drawn from the folder's ``summary.json``
(written by ``backend.evaluation.tables.write_results`` beside the CSV tables), styled by
:func:`app.figures.styled` at a size in inches and rendered by :func:`app.report.render_images`
(kaleido + Chromium: PDF and SVG vector, PNG at the dpi). Beside every figure: a caption,
``<name>.txt`` and ``<name>.tex`` (a ``\\caption{}`` snippet), saying what is drawn, with the
counts, and "simulated maps" when the run says its maps are simulated. Table I is written as
LaTeX (booktabs, best value per column in bold), CSV and Markdown.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import plotly.graph_objects as go

from backend.errors import LSMError
from backend.io.atomic import atomic_path, check_target

from . import figures as F
from .render.grid import WIDTHS  # IEEE column / page width in inches: one table for every figure
from .render.grid import parse_width as _parse_width
from .report import render_images

FIGURES = ("intra", "inter", "boxplots", "resolution", "mapsize", "table1")  # --only
FORMATS = ("pdf", "svg", "png")
# default width per figure and style; height = ratio x width (slides: at most 16:9)
DEFAULT_WIDTH = {"paper": {"intra": "column", "inter": "column", "boxplots": "page", "resolution": "column",
                           "mapsize": "column"},
                 "slides": dict.fromkeys(("intra", "inter", "boxplots", "resolution", "mapsize"), 10.0)}
HEIGHT_RATIO = {"intra": 0.8, "inter": 0.5, "boxplots": 0.45, "resolution": 0.85, "mapsize": 0.7}
TABLE_METRICS = (("f1", "F1"), ("precision", "P"), ("recall", "R"), ("iou", "IoU"))
SIM_CAPTION = "Simulated maps (procedural houses, simulated mapping methods), not real scans."


@dataclass
class Caption:
    """A caption as parts: plain strings, or (plain, LaTeX) pairs for maths."""

    parts: list

    def text(self) -> str:
        return "".join(p if isinstance(p, str) else p[0] for p in self.parts)

    def tex(self, label: str) -> str:
        body = "".join(tex_escape(p) if isinstance(p, str) else p[1] for p in self.parts)
        return f"\\caption{{{body}}}\n\\label{{fig:lsm-{label}}}\n"


def tex_escape(s: str) -> str:
    """Text for LaTeX: the ten special characters escaped."""
    rep = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{",
           "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}
    return "".join(rep.get(c, c) for c in s)


W2 = ("W2", "$W_2$")
C_LM = ("c_l^m = d(E_l) / d(E_m)", "$c_l^m = d(E_l) / d(E_m)$")


def read_eval(folder: str | Path) -> dict:
    """The tables of an `lsm eval` folder (its ``summary.json``), never re-run."""
    d = Path(folder)
    f = d / "summary.json"
    if not d.is_dir():
        raise LSMError("not an `lsm eval` output folder (expected a folder with summary.json)", path=d,
                       field="EVAL_DIR")
    if not f.is_file():
        raise LSMError("no summary.json in the folder; run `lsm eval MAPS --out DIR` first", path=f,
                       field="EVAL_DIR")
    try:
        tables = json.loads(f.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise LSMError(f"cannot read the eval summary ({e.__class__.__name__})", path=f, field="EVAL_DIR") from None
    missing = [k for k in ("queryability_summary", "intra", "inter_pairs", "inter_summary", "resolution")
               if not isinstance(tables, dict) or k not in tables]
    if missing:
        raise LSMError(f"summary.json has no {', '.join(missing)}: not written by `lsm eval`", path=f,
                       field="EVAL_DIR")
    return tables


def parse_width(text: str | None) -> float | None:
    """``column`` (3.5 in), ``page`` (7.16 in) or inches; None: each figure's default."""
    if text is None:
        return None
    return _parse_width(text)


def _width(name: str, style: str, width: float | None) -> float:
    if width is not None:
        return width
    w = DEFAULT_WIDTH[style][name]
    return WIDTHS[w] if isinstance(w, str) else float(w)


def _height(name: str, style: str, width_in: float, n_groups: int) -> float:
    ratio = HEIGHT_RATIO[name] * (max(1, n_groups) if name == "inter" else 1)
    h = ratio * width_in
    if name == "boxplots":
        h = max(h, 2.6)
    if style == "slides":  # a 16:9 slide
        h = width_in * 9 / 16
    return round(h, 3)


def _sim(tables: Mapping) -> list:
    return [SIM_CAPTION + " "] if tables.get("simulated") else []


def _groups_text(rows: Sequence[Mapping], fmt) -> str:
    return "; ".join(fmt(r) for r in rows)


def figures(tables: Mapping, *, only: Sequence[str] = FIGURES) -> dict[str, tuple[str, go.Figure, Caption]]:
    """name -> (kind, figure, caption) for the kinds in ``only`` (Table I is written as text, not here)."""
    out: dict[str, tuple[str, go.Figure, Caption]] = {}
    sim = _sim(tables)
    if "intra" in only:
        intra = tables["intra"]
        counts = []
        for method, enc in F._groups(intra):
            v = [F._f(r["ratio"]) for r in intra if r["method"] == method and r["encoder"] == enc]
            v = [x for x in v if math.isfinite(x)]
            counts.append(f"{F._group_name(method, enc)}: {len(v)} labels, {sum(x > 1 for x in v)} with ratio > 1")
        out["intra_ratios"] = ("intra", F.intra_ratio_histogram(intra), Caption(
            sim + ["Intra-map distinctness: histogram (density) of the dispersion ratios ", C_LM,
                   " of every (map, label) per method, with a Gaussian KDE (Scott's rule); vertical lines: the "
                   "means, dotted: ratio 1 (below 1 a label is tighter than its map). " + "; ".join(counts) + "."]))
    has_pairs = bool(len((tables["inter_pairs"] or {}).get("w2") or []))  # W2 needs 2+ maps of a method
    if "inter" in only and has_pairs:
        fig = F.w2_histograms(tables["inter_pairs"])
        subs = (fig.layout.meta or {}).get("subtitles") or []
        out["w2_histograms"] = ("inter", fig, Caption(
            sim + ["Inter-map distinctness: squared ", W2, " distance between the Gaussians of (map, label) sets "
                   "of different maps of one method, matching pairs (same label, orange) and non-matching pairs "
                   "(blue) as fractions of their pairs on a log axis; dashed lines: medians. "
                   + "; ".join(subs) + "."]))
    if "boxplots" in only and has_pairs:
        label_rows = [r for r in tables["inter_summary"] if r.get("kind") == "label"]
        for gi, (method, enc) in enumerate(F._groups(label_rows)):
            fig = F.label_boxplots(tables["inter_pairs"], tables["inter_summary"], method=method, encoder=enc)
            few = (fig.layout.meta or {}).get("few_values") or 0
            n_lab = len([r for r in label_rows if r["method"] == method and r["encoder"] == enc])
            worse = sum(1 for r in label_rows if r["method"] == method and r["encoder"] == enc
                        and r.get("worse_than_chance") is True)
            extra = (f" Labels with fewer than {F.MIN_BOX} pairs in a group show each pair as a point "
                     f"({few} label groups)." if few else "")
            out[f"w2_labels_{gi + 1}"] = ("boxplots", fig, Caption(
                sim + ["Per-label squared ", W2, f" distances of {F._group_name(method, enc)}: matching pairs "
                       "(orange) and non-matching pairs (blue) of each of its "
                       f"{n_lab} labels, most separable first (the run's order); boxes: quartiles, whiskers 1.5 IQR, "
                       "outliers hidden; triangles: the most (up) and least (down) frequent labels; crosses: "
                       f"{worse} labels worse than chance (matching median not below non-matching)." + extra]))
    res = tables["resolution"]
    cells = sorted({F._f(r["cell_size"]) for r in res})
    cell_text = ", ".join(f"{c:g}" for c in cells)
    if "resolution" in only and res:
        out["f1_vs_cell_size"] = ("resolution", F.f1_vs_cell_size(res), Caption(
            sim + [f"Queryability against cell size: macro F1 of each method and query mode at cell sizes "
                   f"{cell_text} m; filled markers: maps built at that size, open: re-voxelised from a finer map "
                   "(weighted mean features, majority labels)."]))
    if "mapsize" in only and res:
        out["map_size_vs_cell_size"] = ("mapsize", F.map_size_vs_cell_size(res), Caption(
            sim + [f"Map size against cell size ({cell_text} m): mean over a method's maps of N voxels x D "
                   "dimensions x bits per value, in gigabits (Gbit), log axis."]))
    return out


# ============================================================================================ Table I


def table_one_rows(summary: Sequence[Mapping]) -> tuple[list[str], list[tuple[str, str]], dict]:
    """(modes, groups, values): values[(method, encoder)][(mode, metric)] = float (NaN when absent)."""
    modes = list(dict.fromkeys(str(r["mode"]) for r in summary))
    groups = list(dict.fromkeys((str(r["method"]), str(r["encoder"])) for r in summary))
    values: dict = {g: {} for g in groups}
    for r in summary:
        g = (str(r["method"]), str(r["encoder"]))
        for key, _ in TABLE_METRICS:
            values[g][(str(r["mode"]), key)] = F._f(r.get(key))
    return modes, groups, values


def _cells(values: dict, g, modes, best: dict, *, missing: str, bold: str) -> list[str]:
    """The cells of group ``g``'s row of Table I, 3 decimals, ``bold`` (a format with one ``{}``)
    around the best of each column, ``missing`` where a value is NaN (LaTeX and Markdown alike)."""
    cells = []
    for m in modes:
        for k, _ in TABLE_METRICS:
            v = values[g].get((m, k), math.nan)
            s = f"{v:.3f}" if math.isfinite(v) else missing
            cells.append(bold.format(s) if g in best[(m, k)] else s)
    return cells


def _best(values: dict, groups, col) -> set:
    """The groups holding the best (highest, at the printed 3 decimals) value of a column."""
    vals = {g: round(values[g].get(col, math.nan), 3) for g in groups}
    finite = [v for v in vals.values() if math.isfinite(v)]
    if not finite:
        return set()
    top = max(finite)
    return {g for g, v in vals.items() if v == top}


def table_one_tex(summary: Sequence[Mapping], *, simulated: bool = False) -> str:
    """Table I as a LaTeX table (booktabs): rows = method (encoder), column groups = query modes,
    columns F1, P, R, IoU (macro means); the best value of every column in bold."""
    modes, groups, values = table_one_rows(summary)
    ncol = len(TABLE_METRICS)
    spec = "ll" + ("c" * ncol) * len(modes)
    head1 = " & ".join(f"\\multicolumn{{{ncol}}}{{c}}{{{tex_escape(m)}}}" for m in modes)
    rules = " ".join(f"\\cmidrule(lr){{{3 + i * ncol}-{2 + (i + 1) * ncol}}}" for i in range(len(modes)))
    head2 = " & ".join(label for _ in modes for _, label in TABLE_METRICS)
    best = {(m, k): _best(values, groups, (m, k)) for m in modes for k, _ in TABLE_METRICS}
    lines = [
        "% Table I of `lsm figure EVAL_DIR` (needs \\usepackage{booktabs})",
        "\\begin{table}[t]", "\\centering",
        "\\caption{Queryability: macro means over (map, query) rows with a non-empty ground truth; best value per "
        "column in bold." + (" " + tex_escape(SIM_CAPTION) if simulated else "") + "}",
        "\\label{tab:lsm-queryability}",
        f"\\begin{{tabular}}{{{spec}}}", "\\toprule",
        f" &  & {head1} \\\\", rules, f"Method & Encoder & {head2} \\\\", "\\midrule"]
    for g in groups:
        cells = _cells(values, g, modes, best, missing="--", bold="\\textbf{{{}}}")
        lines.append(f"{tex_escape(g[0])} & {tex_escape(g[1])} & " + " & ".join(cells) + " \\\\")
    lines += ["\\bottomrule", "\\end{tabular}", "\\end{table}", ""]
    return "\n".join(lines)


def table_one_csv(summary: Sequence[Mapping]) -> str:
    """Table I as CSV: one row per (method, encoder), columns ``<mode>_<metric>`` (full precision)."""
    modes, groups, values = table_one_rows(summary)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", "encoder"] + [f"{m}_{k}" for m in modes for k, _ in TABLE_METRICS])
    for g in groups:
        w.writerow(list(g) + [("nan" if not math.isfinite(v) else repr(v))
                              for v in (values[g].get((m, k), math.nan) for m in modes for k, _ in TABLE_METRICS)])
    return buf.getvalue()


def table_one_md(summary: Sequence[Mapping], *, simulated: bool = False) -> str:
    """Table I as a Markdown table (the best value per column in bold)."""
    modes, groups, values = table_one_rows(summary)
    head = ["method", "encoder"] + [f"{m} {label}" for m in modes for _, label in TABLE_METRICS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    best = {(m, k): _best(values, groups, (m, k)) for m in modes for k, _ in TABLE_METRICS}
    for g in groups:
        cells = _cells(values, g, modes, best, missing="n/a", bold="**{}**")
        lines.append("| " + " | ".join([g[0], g[1]] + cells) + " |")
    note = ("Macro means over (map, query) rows with a non-empty ground truth; best value per column in bold."
            + (" " + SIM_CAPTION if simulated else ""))
    return "\n".join(lines) + "\n\n" + note + "\n"


# ============================================================================================ writing


def _write_text(target: Path, text: str) -> Path:
    with atomic_path(target) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return target


def write_figures(eval_dir: str | Path, out: str | Path, *, only: Sequence[str] = FIGURES, style: str = "paper",
                  width: float | None = None, formats: Sequence[str] = FORMATS, dpi: float = 300,
                  progress=None) -> list[Path]:
    """Write the figures of ``only`` (FIGURES names) of the eval folder into ``out``: each as
    ``<name>.<fmt>`` plus ``<name>.txt`` / ``<name>.tex`` captions; Table I as ``table1.tex``,
    ``.csv`` and ``.md``. Returns the written paths."""

    bad = [o for o in only if o not in FIGURES]
    if bad:
        raise LSMError(f"--only must be some of {','.join(FIGURES)}, not {','.join(bad)}", field="--only")
    badf = [f for f in formats if f not in FORMATS]
    if badf or not formats:
        raise LSMError(f"--format must be some of {','.join(FORMATS)}, not {','.join(badf) or 'nothing'}",
                       field="--format")
    if style not in F.STYLES:
        raise LSMError(f"--style must be one of {', '.join(F.STYLES)}, not {style!r}", field="--style")
    if not 30 <= dpi <= 2400:
        raise LSMError(f"--dpi must be between 30 and 2400, not {dpi:g}", field="--dpi")
    tables = read_eval(eval_dir)
    folder = check_target(out, field="--out", directory=True, make=True)
    written: list[Path] = []
    simulated = bool(tables.get("simulated"))
    if "table1" in only:
        summ = tables["queryability_summary"]
        written += [_write_text(folder / "table1.tex", table_one_tex(summ, simulated=simulated)),
                    _write_text(folder / "table1.csv", table_one_csv(summ)),
                    _write_text(folder / "table1.md", table_one_md(summ, simulated=simulated))]
    figs = {}
    for name, (kind, fig, cap) in figures(tables, only=only).items():
        w = _width(kind, style, width)
        n_groups = len((fig.layout.meta or {}).get("subtitles") or []) if kind == "inter" else 1
        figs[name] = F.styled(fig, style=style, width_in=w, height_in=_height(kind, style, w, n_groups))
        written += [_write_text(folder / f"{name}.txt", cap.text() + "\n"),
                    _write_text(folder / f"{name}.tex", cap.tex(name.replace("_", "-")))]
    if figs:
        written += render_images(figs, folder, formats=tuple(formats), png_scale=dpi / 96, progress=progress)
    return written


# ============================================================================================ command line


def _formats(text: str) -> tuple[str, ...]:
    return tuple(dict.fromkeys(f.strip().lower().lstrip(".") for f in text.split(",") if f.strip()))


class _Parser(argparse.ArgumentParser):
    """A bad flag or value is one LSMError line (exit 2), as for every `lsm figure` family."""

    def error(self, message: str):
        raise LSMError(message, field=self.prog)


def eval_parser() -> argparse.ArgumentParser:
    """The arguments of ``lsm figure EVAL_DIR`` (after the folder)."""
    p = _Parser(
        prog="lsm figure EVAL_DIR",
        description="Every figure of the paper and Table I from an `lsm eval` output folder, read back from its "
                    "summary.json (nothing is re-run): PDF and SVG (vector) and PNG at --dpi, a caption .txt and "
                    ".tex beside each figure, Table I as table1.tex (booktabs), .csv and .md. See docs/figures.md.")
    p.add_argument("--only", default=",".join(FIGURES), metavar="|".join(FIGURES),
                   help="comma-separated figures to make (default all)")
    p.add_argument("--style", default="paper", choices=F.STYLES,
                   help="paper: 8 pt text, no titles in the image, IEEE widths (default); slides: 14 pt, titles, 16:9")
    p.add_argument("--width", default=None, metavar="column|page|INCHES",
                   help="figure width: column 3.5 in, page 7.16 in, or inches (default: per figure; the per-label "
                        "box plots page, the others column; slides 10 in)")
    p.add_argument("--format", default=",".join(FORMATS), metavar="pdf,svg,png",
                   help="comma-separated output formats (default pdf,svg,png)")
    p.add_argument("--dpi", type=float, default=300.0, help="dots per inch of the PNG (default 300)")
    p.add_argument("--out", default=None, help="output folder (default EVAL_DIR/figures-STYLE)")
    return p


def run_cli(eval_dir: str, argv: Sequence[str]) -> int:
    """``lsm figure EVAL_DIR [options]``: parse ``argv`` and write; prints one line per figure."""
    p = eval_parser()
    try:
        a = p.parse_args(list(argv))
    except SystemExit as e:  # --help
        return int(e.code or 0)
    only = tuple(o.strip() for o in a.only.split(",") if o.strip())
    out = Path(a.out) if a.out else Path(eval_dir) / f"figures-{a.style}"
    t = read_eval(eval_dir)  # the folder first: a wrong EVAL_DIR is the likelier mistake
    written = write_figures(eval_dir, out, only=only, style=a.style, width=parse_width(a.width),
                            formats=_formats(a.format), dpi=a.dpi)
    names = sorted({w.stem for w in written})
    print(f"{len(written)} files in {out}/: " + ", ".join(names))
    if any(o in only for o in ("inter", "boxplots")) and not len((t["inter_pairs"] or {}).get("w2") or []):
        print("note: no inter-map W2 pairs in this run (W2 needs two or more maps of one method and encoder): "
              "no inter-map histograms or per-label box plots")
    return 0
