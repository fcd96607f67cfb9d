"""Plotly figures of an evaluation run (used by the HTML report and the dashboard).

Every function takes result tables (lists of row dicts as in ``backend.evaluation.COLUMNS``; the
W2 pairs as a dict of columns, lists or arrays) and returns a ``plotly.graph_objects.Figure``.
``simulated=True`` adds a visible "simulated maps" note to the figure.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from app.viewer import colours

MATCH = colours.hex_of(colours.MATCH)  # matching pairs / matches (orange)
NON_MATCH = colours.hex_of(colours.NON_MATCH)  # non-matching pairs / non-matches (blue)
PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22",
           "#17becf"]
SIM_NOTE = "SIMULATED maps (procedural houses, simulated mapping methods) - not real scans"
FONT = dict(family="Helvetica, Arial, sans-serif", size=13)


def _f(x) -> float:
    """A table cell as a float (None / '' / 'nan' -> NaN)."""
    if x is None or x == "":
        return math.nan
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def _layout(fig: go.Figure, title: str, simulated: bool, **kw) -> go.Figure:
    text = title
    if simulated:
        text += f"<br><span style='font-size:11px;color:#b45309'>{SIM_NOTE}</span>"
    fig.update_layout(title=dict(text=text, x=0.01, xanchor="left"), meta={"title": title}, template="plotly_white",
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
        cells=dict(values=cols, align="left", height=24, font=dict(size=12)),
        columnwidth=[1.4, 1.1, 1.1, 0.7, 0.8, 0.7, 0.7, 0.8, 0.8, 0.8, 0.9, 0.8]))
    return _layout(fig, "Table I: queryability (macro mean over (map, query) rows with a non-empty truth)",
                   simulated, height=max(300, 150 + 30 * len(rows)))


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
        col = PALETTE[gi % len(PALETTE)]
        name = _group_name(method, enc)
        above = int(np.sum(v > 1))
        fig.add_trace(go.Histogram(x=v, xbins=dict(start=edges[0], end=edges[-1], size=edges[1] - edges[0]),
                                   histnorm="probability density", name=f"{name}: {v.size} labels, {above} > 1",
                                   marker_color=col, opacity=0.45, legendgroup=name))
        if v.size >= 2 and np.ptp(v) > 0:
            kde = gaussian_kde(v, bw_method="scott")
            fig.add_trace(go.Scatter(x=grid, y=kde(grid), mode="lines", line=dict(color=col, width=2),
                                     name=f"{name} KDE", legendgroup=name, showlegend=False))
        mean = float(v.mean())
        fig.add_vline(x=mean, line=dict(color=col, width=2))
        fig.add_annotation(x=mean, y=1, yref="paper", text=f"mean {mean:.2f}", showarrow=False, yanchor="bottom",
                           font=dict(color=col, size=11), xshift=4 * (1 if gi % 2 == 0 else -1),
                           xanchor="left" if gi % 2 == 0 else "right")
    fig.add_vline(x=1.0, line=dict(color="#555", width=1, dash="dot"))
    fig.update_layout(barmode="overlay", xaxis_title="dispersion ratio d(E_l) / d(E_map)", yaxis_title="density",
                      legend=dict(orientation="h", y=-0.2))
    return _layout(fig, "Intra-map distinctness: label dispersion relative to the map", simulated, height=450)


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
        fig.update_xaxes(type="log" if log_x else "linear", title_text="squared W2 distance", row=gi + 1, col=1,
                         tickvals=tv, ticktext=tt)
        fig.update_yaxes(title_text="fraction of pairs", row=gi + 1, col=1)
    fig.update_layout(barmode="overlay", bargap=0, legend=dict(orientation="h", y=-0.12))
    return _layout(fig, "Inter-map distinctness: W2 between label Gaussians of different maps", simulated,
                   height=330 * len(groups) + 120)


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
    Defaults to the first (method, encoder) group."""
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
    for is_m, col, name in ((True, MATCH, "matching"), (False, NON_MATCH, "non-matching")):
        xs, stats = [], {k: [] for k in ("q1", "median", "q3", "lowerfence", "upperfence")}
        for lab in labels:
            involved = (la == lab) | (lb == lab)
            v = w[involved & (match if is_m else ~match)]
            v = v[v > 0]
            if v.size == 0:
                continue
            s = _box_stats(v)
            xs.append(lab)
            for k in stats:
                stats[k].append(float(s[k]))
        if xs:
            fig.add_trace(go.Box(x=xs, name=name, marker_color=col, boxpoints=False, **stats))
    freq = {str(r["label"]): _f(r.get("n_voxels")) for r in rows}
    order = sorted(labels, key=lambda lab: -freq.get(lab, 0))
    k = min(n_marked, len(order) // 2)
    most, least = order[:k], order[len(order) - k:] if k else []
    ymax = float(w.max()) if w.size else 1.0
    if most:
        fig.add_trace(go.Scatter(x=most, y=[ymax * 2.2] * len(most), mode="markers", name=f"{k} most frequent labels",
                                 marker=dict(symbol="triangle-up", size=10, color="#15803d")))
    if least:
        fig.add_trace(go.Scatter(x=least, y=[ymax * 2.2] * len(least), mode="markers",
                                 name=f"{k} least frequent labels",
                                 marker=dict(symbol="triangle-down", size=10, color="#b91c1c")))
    worse = [str(r["label"]) for r in rows if r.get("worse_than_chance") is True]
    if worse:
        fig.add_trace(go.Scatter(x=worse, y=[ymax * 1.5] * len(worse), mode="markers",
                                 name="worse than chance (matching median not below non-matching)",
                                 marker=dict(symbol="x", size=10, color="#7c2d12")))
    lo = float(w[w > 0].min()) if np.any(w > 0) else 1.0
    tv, tt = _log_ticks(lo, ymax)
    fig.update_layout(boxmode="group", yaxis=dict(type="log", title="squared W2 distance", tickvals=tv, ticktext=tt),
                      xaxis=dict(title="label (most separable first, in the run's separability order)",
                                 categoryorder="array", categoryarray=labels, tickangle=-60,
                                 tickvals=labels, ticktext=[f"{lab.replace('_', ' ')}" for lab in labels]),
                      legend=dict(orientation="h", y=1.08, x=1, xanchor="right"))
    return _layout(fig, f"Per-label W2, {_group_name(method, encoder)}", simulated, height=560,
                   width=max(900, 26 * len(labels) + 200))


# ============================================================================================ resolution


def _resolution_lines(resolution: Sequence[Mapping], y: str, ytitle: str, title: str, simulated: bool,
                      log_y: bool = False, by_mode: bool = True) -> go.Figure:
    fig = go.Figure()
    keys = list(dict.fromkeys((r["method"], r["encoder"], r["mode"] if by_mode else "") for r in resolution))
    dashes = ["solid", "dash", "dot", "dashdot"]
    modes = list(dict.fromkeys(r["mode"] for r in resolution))
    groups = _groups(resolution)
    for method, enc, mode in keys:
        rs = [r for r in resolution
              if r["method"] == method and r["encoder"] == enc and (not by_mode or r["mode"] == mode)]
        if not by_mode:  # one line per group (size does not depend on the mode)
            seen = {}
            for r in rs:
                seen.setdefault(_f(r["cell_size"]), r)
            rs = list(seen.values())
        rs.sort(key=lambda r: _f(r["cell_size"]))
        gi = groups.index((method, enc))
        fig.add_trace(go.Scatter(
            x=[_f(r["cell_size"]) for r in rs], y=[_f(r[y]) for r in rs], mode="lines+markers",
            name=_group_name(method, enc) + (f" / {mode}" if by_mode else ""),
            line=dict(color=PALETTE[gi % len(PALETTE)], dash=dashes[modes.index(mode) % 4] if by_mode else "solid"),
            customdata=[[r.get("n_maps"), r.get("n_voxels")] for r in rs],
            hovertemplate="cell %{x} m: %{y:.4g}<br>maps %{customdata[0]}, mean voxels %{customdata[1]:.0f}"))
    cells = sorted({_f(r["cell_size"]) for r in resolution})
    fig.update_layout(xaxis=dict(title="cell size (m)", type="log", tickvals=cells, ticktext=[f"{c:g}" for c in cells]),
                      yaxis=dict(title=ytitle, type="log" if log_y else "linear"), legend=dict(orientation="h", y=-0.2))
    return _layout(fig, title, simulated, height=460)


def f1_vs_cell_size(resolution: Sequence[Mapping], *, simulated: bool = False) -> go.Figure:
    """Macro F1 against cell size, one line per (method, encoder, mode)."""
    return _resolution_lines(resolution, "f1", "macro F1", "Queryability against cell size", simulated)


def map_size_vs_cell_size(resolution: Sequence[Mapping], *, simulated: bool = False) -> go.Figure:
    """Mean map size in Gb (N * D * bits per value / 1e9) against cell size, log axis."""
    return _resolution_lines(resolution, "map_gb", "mean map size (Gb)", "Map size against cell size", simulated,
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
