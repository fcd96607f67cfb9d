"""Plotly figures of an evaluation run (used by the HTML report and the dashboard).

Every function takes result tables (lists of row dicts as in ``backend.evaluation.COLUMNS``; the
W2 pairs as a dict of columns, lists or arrays) and returns a ``plotly.graph_objects.Figure``.
``simulated=True`` adds a visible "simulated maps" note to the figure.

Colours have one meaning each, everywhere (docs/figures.md): orange = match / matching pairs, blue =
non-match / non-matching pairs (``app.viewer.colours``); methods get :data:`METHOD_COLOURS`, a
qualitative palette without orange or blue, together with a line style and a marker symbol each
(:func:`method_style`), so two methods whose curves coincide stay visible. :func:`styled` turns a
figure into the paper (8 pt, no title) or slides style at a size in inches (`lsm figure EVAL_DIR`).
"""

from __future__ import annotations

import math
import re
from typing import Mapping, Sequence

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from app.viewer import colours

MATCH = colours.hex_of(colours.MATCH)  # matching pairs / matches (orange)
NON_MATCH = colours.hex_of(colours.NON_MATCH)  # non-matching pairs / non-matches (blue)
# methods: no orange, no blue (they mean match / non-match), no green / red / purple (TP / FP / FN)
METHOD_COLOURS = ["#222222", "#8c564b", "#e377c2", "#bcbd22", "#17becf", "#7f7f7f"]
METHOD_DASHES = ["solid", "dash", "dot", "dashdot", "longdash", "longdashdot"]
METHOD_SYMBOLS = ["circle", "square", "diamond", "triangle-up", "cross", "star"]
MARK = "#444444"  # neutral marks (frequent / rare labels, worse than chance, reference lines)
SIM_NOTE = "SIMULATED maps (procedural houses, simulated mapping methods) - not real scans"
FONT = dict(family="Helvetica, Arial, sans-serif", size=13)
PT = 96 / 72  # CSS px per point: plotly sizes in px, kaleido renders 96 px per inch in PDF / SVG


def method_style(i: int) -> dict:
    """Colour, line dash and marker symbol of the i-th (method, encoder) group."""
    return {"color": METHOD_COLOURS[i % len(METHOD_COLOURS)], "dash": METHOD_DASHES[i % len(METHOD_DASHES)],
            "symbol": METHOD_SYMBOLS[i % len(METHOD_SYMBOLS)]}


def _f(x) -> float:
    """A table cell as a float (None / '' / 'nan' -> NaN)."""
    if x is None or x == "":
        return math.nan
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def _layout(fig: go.Figure, title: str, simulated: bool, **kw) -> go.Figure:
    """Title (and the simulated note under it), fonts, margins; ``meta`` keeps the title as plain
    text (the report's section heading) beside what the figure function stored there."""
    text = title
    if simulated:
        text += f"<br><span style='font-size:11px;color:#4b5563'>{SIM_NOTE}</span>"
    meta = dict(fig.layout.meta) if isinstance(fig.layout.meta, dict) else {}
    meta["title"] = re.sub(r"<[^>]+>", "", title)
    meta["title_html"] = title
    fig.update_layout(title=dict(text=text, x=0.01, xanchor="left"), meta=meta, template="plotly_white",
                      font=FONT,
                      margin=dict(l=70, r=30, t=95 if simulated else 70, b=60), **kw)
    return fig


def _group_name(method: str, encoder: str) -> str:
    return f"{method} ({encoder})"


def _groups(rows: Sequence[Mapping]) -> list[tuple[str, str]]:
    return list(dict.fromkeys((str(r["method"]), str(r["encoder"])) for r in rows))


def _log_ticks(lo: float, hi: float) -> tuple[list[float], list[str]]:
    """1-2-5 ticks covering [lo, hi] (> 0) for a log axis, with plain labels."""
    if not (lo > 0 and hi > 0):
        return [], []
    vals = []
    for e in range(int(math.floor(math.log10(lo))) - 1, int(math.ceil(math.log10(hi))) + 2):
        for m in (1, 2, 5):
            v = m * 10.0 ** e
            if lo / 1.5 <= v <= hi * 1.5:
                vals.append(v)
    if len(vals) > 12:  # wide ranges: decades only
        vals = [v for v in vals if f"{v:.0e}".startswith("1")]
    return vals, [f"{v:g}" for v in vals]


def _fmt(v, digits=3) -> str:
    v = _f(v)
    return "n/a" if math.isnan(v) else f"{v:.{digits}f}"


# ============================================================================================ Table I


def table_one(summary: Sequence[Mapping], *, simulated: bool = False) -> go.Figure:
    """The paper's Table I: macro F1 / precision / recall / IoU per (method, encoder, mode), with
    the micro values and the number of (map, query) rows averaged (NaN rows skipped, counted)."""
    rows = list(summary)
    header = ["method", "encoder", "mode", "F1", "precision", "recall", "IoU", "micro F1", "micro IoU", "mean AP",
              "rows (maps)", "NaN P / R"]
    cols = [[r["method"] for r in rows], [r["encoder"] for r in rows], [r["mode"] for r in rows],
            [_fmt(r.get("f1")) for r in rows], [_fmt(r.get("precision")) for r in rows],
            [_fmt(r.get("recall")) for r in rows], [_fmt(r.get("iou")) for r in rows],
            [_fmt(r.get("micro_f1")) for r in rows], [_fmt(r.get("micro_iou")) for r in rows],
            [_fmt(r.get("mean_ap")) for r in rows],
            [f"{r.get('n_rows')} ({r.get('n_maps')})" for r in rows],
            [f"{r.get('n_nan_precision')} / {r.get('n_nan_recall')}" for r in rows]]
    fig = go.Figure(go.Table(
        header=dict(values=header, fill_color="#e5e7eb", align="left", font=dict(size=12)),
        cells=dict(values=cols, align="left", height=26, font=dict(size=12)),
        columnwidth=[1.4, 1.1, 1.1, 0.7, 0.8, 0.7, 0.7, 0.8, 0.8, 0.8, 0.9, 0.8]))
    # room for every row: top and bottom margins, a two-line header, the rows, and some slack (the
    # image used to cut its last row off)
    top = 95 if simulated else 70
    return _layout(fig, "Table I: queryability (macro mean over (map, query) rows with a non-empty truth)",
                   simulated, height=top + 60 + 60 + 28 * len(rows) + 20)


# ============================================================================================ intra


def intra_ratio_histogram(intra: Sequence[Mapping], *, simulated: bool = False, bins: int = 30) -> go.Figure:
    """Histogram of the intra-map dispersion ratios c_l^m per method (density), a Gaussian KDE
    (scipy.stats.gaussian_kde, Scott's rule) and the mean as a vertical line."""
    from scipy.stats import gaussian_kde

    fig = go.Figure()
    groups = _groups(intra)
    vals_all = np.array([_f(r["ratio"]) for r in intra])
    vals_all = vals_all[np.isfinite(vals_all)]
    if vals_all.size == 0:
        return _layout(fig, "Intra-map dispersion ratios (no data)", simulated)
    lo, hi = float(vals_all.min()), float(vals_all.max())
    pad = 0.05 * (hi - lo or 1.0)
    edges = np.linspace(lo - pad, hi + pad, bins + 1)
    grid = np.linspace(edges[0], edges[-1], 300)
    for gi, (method, enc) in enumerate(groups):
        v = np.array([_f(r["ratio"]) for r in intra if r["method"] == method and r["encoder"] == enc])
        v = v[np.isfinite(v)]
        if v.size == 0:
            continue
        st = method_style(gi)
        col = st["color"]
        name = _group_name(method, enc)
        above = int(np.sum(v > 1))
        fig.add_trace(go.Histogram(x=v, xbins=dict(start=edges[0], end=edges[-1], size=edges[1] - edges[0]),
                                   histnorm="probability density",
                                   name=f"{name}: {v.size} labels, {above} with ratio > 1",
                                   marker=dict(color=col), opacity=0.4, legendgroup=name))
        if v.size >= 2 and np.ptp(v) > 0:
            kde = gaussian_kde(v, bw_method="scott")
            fig.add_trace(go.Scatter(x=grid, y=kde(grid), mode="lines", line=dict(color=col, width=2, dash=st["dash"]),
                                     name=f"{name} KDE", legendgroup=name, showlegend=False))
        mean = float(v.mean())
        fig.add_vline(x=mean, line=dict(color=col, width=2, dash=st["dash"]))
        # (no fill patterns: Chromium rasterises them in a PDF.) One row per group above the plot, so
        # two close means never print over each other
        fig.add_annotation(x=mean, y=1 + 0.07 * gi, yref="paper", text=f"mean {mean:.2f}", showarrow=False,
                           yanchor="bottom", font=dict(color=col, size=11), xanchor="center")
    fig.add_vline(x=1.0, line=dict(color=MARK, width=1, dash="dot"))
    fig.update_layout(barmode="overlay",
                      xaxis_title="dispersion ratio c<sub>l</sub><sup>m</sup> = d(E<sub>l</sub>) / d(E<sub>m</sub>)",
                      yaxis_title="density", legend=dict(orientation="h", y=-0.25))
    fig = _layout(fig, "Intra-map distinctness: label dispersion relative to the map", simulated, height=450)
    # the rows of mean labels above the plot, under the title
    return fig.update_layout(margin_t=fig.layout.margin.t + 18 * len(groups))


# ============================================================================================ W2


def _pair_columns(pairs) -> dict[str, np.ndarray]:
    if isinstance(pairs, Mapping):
        return {k: np.asarray(v) for k, v in pairs.items()}
    rows = list(pairs)
    keys = rows[0].keys() if rows else ["method", "encoder", "w2", "matching", "label_a", "label_b"]
    return {k: np.asarray([r[k] for r in rows]) for k in keys}


def _bool(a: np.ndarray) -> np.ndarray:
    if a.dtype == bool:
        return a
    return np.array([x is True or str(x).lower() in ("true", "1") for x in a.tolist()], bool)


def w2_histograms(pairs, *, simulated: bool = False, bins: int = 60, log_x: bool = True) -> go.Figure:
    """Matching (orange) vs non-matching (blue) W2 distance histograms per (method, encoder),
    dashed vertical lines at the medians. ``log_x``: logarithmic bins and axis (W2 spans decades)."""
    p = _pair_columns(pairs)
    methods, encoders = p.get("method", np.array([])), p.get("encoder", np.array([]))
    groups = list(dict.fromkeys(zip(methods.tolist(), encoders.tolist())))
    if not groups:
        return _layout(go.Figure(), "Inter-map W2 distances (no pairs)", simulated)
    w = p["w2"].astype(np.float64)
    match = _bool(p["matching"])
    titles = []
    for method, enc in groups:
        sel = (methods == method) & (encoders == enc)
        mm = w[sel & match]
        mn = w[sel & ~match]
        med_m = float(np.median(mm)) if mm.size else math.nan
        med_n = float(np.median(mn)) if mn.size else math.nan
        ratio = med_n / med_m if med_m > 0 else math.nan
        titles.append(f"{_group_name(method, enc)}: median matching {med_m:.3g} (n = {mm.size:,}), "
                      f"non-matching {med_n:.3g} (n = {mn.size:,}), ratio {ratio:.2f}")
    fig = make_subplots(rows=len(groups), cols=1, subplot_titles=titles,
                        vertical_spacing=0.14 if len(groups) > 1 else 0.1)
    for gi, (method, enc) in enumerate(groups):
        sel = (methods == method) & (encoders == enc)
        wg = w[sel]
        pos = wg[wg > 0] if log_x else wg
        if pos.size == 0:
            continue
        if log_x:
            edges = np.geomspace(pos.min(), pos.max() * 1.0001, bins + 1)
        else:
            edges = np.linspace(wg.min(), wg.max() * 1.0001, bins + 1)
        centres = np.sqrt(edges[:-1] * edges[1:]) if log_x else (edges[:-1] + edges[1:]) / 2
        top = 0.0
        meds = []
        for is_m, col, label in ((False, NON_MATCH, "non-matching"), (True, MATCH, "matching")):
            v = wg[match[sel] == is_m]
            if v.size == 0:
                continue
            h, _ = np.histogram(v, edges)
            dens = h / max(1, v.size)
            top = max(top, float(dens.max()))
            med = float(np.median(v))
            meds.append((med, col, label))
            fig.add_trace(go.Bar(x=centres, y=dens, width=np.diff(edges), marker_color=col, opacity=0.6,
                                 name=f"{label} pairs", legendgroup=label, showlegend=gi == 0,
                                 offsetgroup=0), row=gi + 1, col=1)
        for med, col, label in meds:  # dashed medians (a line trace: exact on log axes)
            fig.add_trace(go.Scatter(x=[med, med], y=[0, top * 1.05], mode="lines", line=dict(color=col, dash="dash",
                                     width=2), name=f"median ({label})", legendgroup=f"median {label}",
                                     showlegend=gi == 0,
                                     hovertemplate=f"median {label}: {med:.4g}<extra></extra>"), row=gi + 1, col=1)
        tv, tt = _log_ticks(float(pos.min()), float(pos.max())) if log_x else (None, None)
        fig.update_xaxes(type="log" if log_x else "linear", title_text="squared W<sub>2</sub> distance", row=gi + 1, col=1,
                         tickvals=tv, ticktext=tt)
        fig.update_yaxes(title_text="fraction of pairs", row=gi + 1, col=1, rangemode="tozero")
    fig.update_layout(barmode="overlay", bargap=0, legend=dict(orientation="h", y=-0.12))
    fig.update_layout(meta={"subtitles": titles, "short_subtitles": [_group_name(m_, e_) for m_, e_ in groups]})
    return _layout(fig, "Inter-map distinctness: W<sub>2</sub> between label Gaussians of different maps", simulated,
                   height=330 * len(groups) + 120)


MIN_BOX = 5  # fewer values than this per box: the plot shows the values, not a box


def _box_stats(v: np.ndarray) -> dict:
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    iqr = q3 - q1
    lo = v[v >= q1 - 1.5 * iqr].min()
    hi = v[v <= q3 + 1.5 * iqr].max()
    return {"q1": q1, "median": med, "q3": q3, "lowerfence": lo, "upperfence": hi}


def label_boxplots(pairs, inter_summary: Sequence[Mapping], *, method: str | None = None, encoder: str | None = None,
                   simulated: bool = False, n_marked: int = 10) -> go.Figure:
    """Per-label box plots of matching (orange) and non-matching (blue) W2 on a log axis, labels in
    the order of the rows' ``rank`` (computed once by the backend: the run's separability order,
    methods.md §5; unranked labels last), outliers hidden (whiskers 1.5 IQR), the ``n_marked`` most
    (triangle up) and least (triangle down) frequent labels marked, and the labels that are worse
    than chance (``worse_than_chance``: matching median not below non-matching) marked with a cross.
    A box of fewer than :data:`MIN_BOX` values is drawn as its values (points), and its legend
    entry says so. Defaults to the first (method, encoder) group."""
    p = _pair_columns(pairs)
    label_rows = [r for r in inter_summary if r.get("kind") == "label"]
    groups = _groups(label_rows)
    if not groups:
        return _layout(go.Figure(), "Per-label W2 (no pairs)", simulated)
    if method is None:
        method, encoder = groups[0]
    elif encoder is None:
        encoder = next(e for m_, e in groups if m_ == method)
    rows = [r for r in label_rows if r["method"] == method and r["encoder"] == encoder]
    rows.sort(key=lambda r: (_f(r.get("rank")) if not math.isnan(_f(r.get("rank"))) else 1e9))
    sel = (p["method"] == method) & (p["encoder"] == encoder)
    w = p["w2"].astype(np.float64)[sel]
    match = _bool(p["matching"])[sel]
    la, lb = p["label_a"][sel], p["label_b"][sel]
    labels = [str(r["label"]) for r in rows]
    fig = go.Figure()
    few_labels = 0
    for is_m, col, name in ((True, MATCH, "matching"), (False, NON_MATCH, "non-matching")):
        xs, stats = [], {k: [] for k in ("q1", "median", "q3", "lowerfence", "upperfence")}
        px, py = [], []  # fewer than MIN_BOX values: the values themselves
        for lab in labels:
            involved = (la == lab) | (lb == lab)
            v = w[involved & (match if is_m else ~match)]
            v = v[v > 0]
            if v.size == 0:
                continue
            if v.size < MIN_BOX:
                px += [lab] * v.size
                py += v.tolist()
                continue
            s = _box_stats(v)
            xs.append(lab)
            for k in stats:
                stats[k].append(float(s[k]))
        if xs:
            fig.add_trace(go.Box(x=xs, name=f"{name} pairs", marker_color=col, boxpoints=False, offsetgroup=name,
                                 legendgroup=name, **stats))
        if px:
            few_labels += len(set(px))
            fig.add_trace(go.Box(x=px, y=py, name=f"{name} pairs (< {MIN_BOX} per label: each pair a point)",
                                 offsetgroup=name, legendgroup=name, boxpoints="all", jitter=0.4, pointpos=0,
                                 marker=dict(color=col, size=5, line=dict(color="#000", width=0.5)),
                                 line=dict(color="rgba(0,0,0,0)"), fillcolor="rgba(0,0,0,0)",
                                 hoveron="points"))
    fig.update_layout(meta={"few_values": few_labels, "min_box": MIN_BOX})
    freq = {str(r["label"]): _f(r.get("n_voxels")) for r in rows}
    order = sorted(labels, key=lambda lab: -freq.get(lab, 0))
    k = min(n_marked, len(order) // 2)
    most, least = order[:k], order[len(order) - k:] if k else []
    ymax = float(w.max()) if w.size else 1.0
    if most:
        fig.add_trace(go.Scatter(x=most, y=[ymax * 2.2] * len(most), mode="markers", name=f"{k} most frequent labels",
                                 marker=dict(symbol="triangle-up", size=9, color=MARK)))
    if least:
        fig.add_trace(go.Scatter(x=least, y=[ymax * 2.2] * len(least), mode="markers",
                                 name=f"{k} least frequent labels",
                                 marker=dict(symbol="triangle-down-open", size=9, color=MARK)))
    worse = [str(r["label"]) for r in rows if r.get("worse_than_chance") is True]
    if worse:
        fig.add_trace(go.Scatter(x=worse, y=[ymax * 1.5] * len(worse), mode="markers",
                                 name="worse than chance (matching median not below non-matching)",
                                 marker=dict(symbol="x", size=9, color="#000")))
    lo = float(w[w > 0].min()) if np.any(w > 0) else 1.0
    tv, tt = _log_ticks(lo, ymax)
    fig.update_layout(boxmode="group", yaxis=dict(type="log", title="squared W<sub>2</sub> distance", tickvals=tv,
                                                  ticktext=tt),
                      xaxis=dict(title="label (most separable first, in the run's separability order)",
                                 categoryorder="array", categoryarray=labels, tickangle=-60,
                                 tickvals=labels, ticktext=[f"{lab.replace('_', ' ')}" for lab in labels]),
                      legend=dict(orientation="h", y=1.08, x=1, xanchor="right"))
    return _layout(fig, f"Per-label W<sub>2</sub>, {_group_name(method, encoder)}", simulated, height=560,
                   width=max(900, 26 * len(labels) + 200))


# ============================================================================================ resolution


def _resolution_lines(resolution: Sequence[Mapping], y: str, ytitle: str, title: str, simulated: bool,
                      log_y: bool = False, by_mode: bool = True) -> go.Figure:
    """One line per (method, encoder[, mode]): the method's colour, marker symbol and line style
    (modes as line styles when ``by_mode``); a filled marker where the maps were built at that size,
    open where they were re-voxelised from a finer map (or mixed). Lines that coincide are drawn
    wider first, and the legend says they coincide."""
    fig = go.Figure()
    keys = list(dict.fromkeys((r["method"], r["encoder"], r["mode"] if by_mode else "") for r in resolution))
    modes = list(dict.fromkeys(r["mode"] for r in resolution))
    groups = _groups(resolution)
    lines = []
    for method, enc, mode in keys:
        rs = [r for r in resolution
              if r["method"] == method and r["encoder"] == enc and (not by_mode or r["mode"] == mode)]
        if not by_mode:  # one line per group (size does not depend on the mode)
            seen = {}
            for r in rs:
                seen.setdefault(_f(r["cell_size"]), r)
            rs = list(seen.values())
        rs.sort(key=lambda r: _f(r["cell_size"]))
        lines.append((method, enc, mode, rs))
    drawn: dict[tuple, list[str]] = {}  # the y values of a line -> names already drawn with them
    for li, (method, enc, mode, rs) in enumerate(lines):
        gi = groups.index((method, enc))
        st = method_style(gi)
        sources = [r.get("source") or "revoxelised" for r in rs]
        sym = st["symbol"]
        yv = tuple(round(_f(r[y]), 12) for r in rs)
        xv = tuple(_f(r["cell_size"]) for r in rs)
        name = _group_name(method, enc) + (f" / {mode}" if by_mode else "")
        same = drawn.setdefault((xv, yv), [])
        label = name + (f", coincides with {', '.join(same)}" if same else "")
        same.append(method + (f" / {mode}" if by_mode else ""))
        dash = METHOD_DASHES[(modes.index(mode) if by_mode else gi) % len(METHOD_DASHES)]
        fig.add_trace(go.Scatter(
            x=list(xv), y=[_f(r[y]) for r in rs], mode="lines+markers", name=label,
            line=dict(color=st["color"], dash=dash, width=max(1.5, 4 - 1.5 * (len(same) - 1))),
            marker=dict(size=max(5, 11 - 3 * (len(same) - 1)), color=st["color"],
                        symbol=[sym if src == "built" else f"{sym}-open" for src in sources]),
            customdata=[[r.get("n_maps"), r.get("n_voxels"), src] for r, src in zip(rs, sources)],
            hovertemplate="cell %{x} m: %{y:.4g}<br>maps %{customdata[0]}, mean voxels %{customdata[1]:.0f}"
                          "<br>%{customdata[2]}"))
    cells = sorted({_f(r["cell_size"]) for r in resolution})
    if any((r.get("source") or "revoxelised") != "built" for r in resolution):
        fig.add_annotation(text="open markers: re-voxelised from a finer map",
                           xref="paper", yref="paper", x=0, y=1.02, showarrow=False, xanchor="left",
                           yanchor="bottom", font=dict(size=10, color="#4b5563"))
    yaxis = dict(title=ytitle, type="log" if log_y else "linear")
    if not log_y:
        yaxis["rangemode"] = "tozero"
    else:
        yv = [_f(r[y]) for r in resolution if _f(r[y]) > 0]
        if yv:
            yaxis["tickvals"], yaxis["ticktext"] = _log_ticks(min(yv), max(yv))
    fig.update_layout(xaxis=dict(title="cell size (m)", type="log", tickvals=cells, ticktext=[f"{c:g}" for c in cells]),
                      yaxis=yaxis, legend=dict(orientation="h", y=-0.25))
    return _layout(fig, title, simulated, height=460)


def f1_vs_cell_size(resolution: Sequence[Mapping], *, simulated: bool = False) -> go.Figure:
    """Macro F1 against cell size, one line per (method, encoder, mode); the F1 axis starts at 0."""
    fig = _resolution_lines(resolution, "f1", "macro F1", "Queryability against cell size", simulated)
    fig.update_yaxes(range=[0, 1.02])
    return fig


def map_size_vs_cell_size(resolution: Sequence[Mapping], *, simulated: bool = False) -> go.Figure:
    """Mean map size in gigabits (N voxels x D x bits per value / 1e9, written "Gbit") against cell
    size, log axis."""
    return _resolution_lines(resolution, "map_gb", "mean map size (Gbit)", "Map size against cell size", simulated,
                             log_y=True, by_mode=False)


# ============================================================================================ all


def all_figures(tables: Mapping, *, simulated: bool = False) -> dict[str, go.Figure]:
    """Every report figure from the tables of a run (``backend.evaluation.summary_dict`` or an
    EvalResult's attributes): name -> Figure, in report order."""
    figs = {"table1": table_one(tables["queryability_summary"], simulated=simulated),
            "intra_ratios": intra_ratio_histogram(tables["intra"], simulated=simulated),
            "w2_histograms": w2_histograms(tables["inter_pairs"], simulated=simulated)}
    label_rows = [r for r in tables["inter_summary"] if r.get("kind") == "label"]
    for gi, (method, enc) in enumerate(_groups(label_rows)):
        figs[f"w2_labels_{gi + 1}"] = label_boxplots(tables["inter_pairs"], tables["inter_summary"], method=method,
                                                     encoder=enc, simulated=simulated)
    figs["f1_vs_cell_size"] = f1_vs_cell_size(tables["resolution"], simulated=simulated)
    figs["map_size_vs_cell_size"] = map_size_vs_cell_size(tables["resolution"], simulated=simulated)
    return figs


# ============================================================================================ styles

STYLES = ("paper", "slides")
STYLE_FONT_PT = {"paper": 8, "slides": 14}


def styled(fig: go.Figure, *, style: str = "paper", width_in: float = 3.5, height_in: float = 2.5) -> go.Figure:
    """A copy of ``fig`` for a document: ``width_in`` x ``height_in`` inches (plotly px at 96 per
    inch, so PDF / SVG come out at that size and a PNG at ``scale = dpi / 96`` has inches x dpi
    pixels), every text at the style's point size (8 pt for ``paper``, 14 pt for ``slides``).

    ``paper`` has no title and no simulated note in the image (the caption file says what is drawn
    and that the maps are simulated) and tight margins; subplot titles shrink to the group name.
    ``slides`` keeps the title."""
    if style not in STYLES:
        raise ValueError(f"style {style!r} is not one of {STYLES}")
    f = go.Figure(fig)
    px = STYLE_FONT_PT[style] * PT
    meta = dict(f.layout.meta) if isinstance(f.layout.meta, dict) else {}
    short = meta.get("short_subtitles") or []
    for i, ann in enumerate(f.layout.annotations or ()):
        ann.font = dict(ann.font.to_plotly_json() if ann.font else {}, size=px)
        if style == "paper" and i < len(short) and ann.text == (meta.get("subtitles") or [None] * len(short))[i]:
            ann.text = short[i]
    # rows of text above the plot area (means, notes, the first subplot title) get room in the margin
    rows_above = len({round(a.y, 3) for a in f.layout.annotations or () if a.yref == "paper" and (a.y or 0) >= 1})
    if style == "paper":
        f.update_layout(title=None, margin=dict(l=int(5.5 * px), r=int(1.2 * px), b=int(3.5 * px),
                                                t=int((0.8 + 1.4 * rows_above) * px)))
    else:
        f.update_layout(title=dict(text=meta.get("title_html") or meta.get("title") or "", font=dict(size=px * 1.25)),
                        margin=dict(l=int(5.5 * px), r=int(1.5 * px), b=int(3.5 * px),
                                    t=int((2.5 + 1.4 * rows_above) * px)))
    # the legend goes below the x axis title, at the bottom of the figure, with room for its rows
    width_px = width_in * 96
    # plotly puts a horizontal legend in one row if it fits, else in columns as wide as its widest entry
    widths = [2.6 * px + 0.58 * px * len(re.sub(r"<[^>]+>", "", t.name)) for t in f.data
              if t.showlegend is not False and t.name]
    avail = width_px - 10
    rows = 1 if sum(widths) <= avail else math.ceil(len(widths) / max(1, int(avail // max(widths))))
    m = f.layout.margin
    f.update_layout(width=width_px, height=height_in * 96,
                    font=dict(family=FONT["family"], size=px, color="#000"),
                    legend=dict(font=dict(size=px), orientation="h", xref="container", x=0, xanchor="left", yref="container", y=0,
                                yanchor="bottom", tracegroupgap=0, traceorder="normal"),
                    margin=dict(l=m.l, r=m.r, t=m.t, b=int((3.4 + 1.45 * rows) * px)),
                    meta={**meta, "style": style, "width_in": width_in, "height_in": height_in})
    f.update_xaxes(title_font=dict(size=px), tickfont=dict(size=px), title_standoff=int(0.3 * px))
    xaxes = [k for k in f.layout.to_plotly_json() if k.startswith("xaxis")]
    if style == "paper" and len(xaxes) > 1:  # stacked panels of one quantity: its name under the last only
        y_of = {k: f.layout[k].anchor for k in xaxes}
        lowest = min(xaxes, key=lambda k: (f.layout["yaxis" + y_of[k][1:]].domain or (0, 1))[0])
        for k in xaxes:
            if k != lowest:
                f.layout[k].title.text = None
    f.update_yaxes(title_font=dict(size=px), tickfont=dict(size=px), title_standoff=int(0.3 * px))
    # a static figure needs no click-grouping, and plotly lays out a horizontal legend of groups one per row
    f.for_each_trace(lambda t: t.update(legendgroup=""))
    f.for_each_trace(lambda t: t.update(marker=dict(size=min(t.marker.size or 6, px * 0.7)))
                     if t.type == "scatter" and t.mode and "markers" in t.mode and not isinstance(t.marker.size, tuple)
                     else None)
    return f
