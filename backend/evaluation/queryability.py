"""Queryability stage (methods.md §3): one row per (map, mode, query), and Table I from the rows.

Owns the tables ``queryability``, ``queryability_summary`` and the per-map / per-class
aggregations. Every mode runs through the query registry (``backend.query.run``); segmentation
label queries share one segmentation of the map (a :class:`~backend.query.SegmentationCache`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from ..latent_map import LatentMap
from ..metrics import aggregate_by, threshold_free
from ..metrics.queryability import confusion_counts, ratios
from ..progress import Progress, tick
from ..query import QueryResult, SegmentationCache, get_mode, run, truth_mask
from ..query.fastpath import suspended as fastpath_suspended
from .options import EvalOptions, Query

SCORES_MODE = "threshold"  # the threshold-free summaries (§3.3) are of this mode's cosine scores


def query_rows(m: LatentMap, name: str, queries: Sequence[Query], enc, opts: EvalOptions, force: bool,
               progress: Progress = None) -> list[dict]:
    """Queryability rows of one map at its own cell size, every mode and query.

    Without the fast path (docs/methods.md §2.5): every query's threshold-free summary needs its full
    scores (one full product), so the low-rank basis (one more pass to build, N x 64 float32 of
    coordinates: 0.64 GB for 2.5M voxels) would only add memory; the masks are the same."""
    with fastpath_suspended():
        return _query_rows(m, name, queries, enc, opts, force, progress)


def _query_rows(m: LatentMap, name: str, queries: Sequence[Query], enc, opts: EvalOptions, force: bool,
                progress: Progress) -> list[dict]:
    cache = SegmentationCache(max_entries=1)
    texts = [q.text for q in queries]
    for mode in opts.modes:  # per-map work shared by the queries (segmentation: one segmentation of the map)
        get_mode(mode).prepare_map(m, opts.query_params("", mode), enc, texts, cache=cache)
    base = {"map": name, "method": m.meta.method, "encoder": m.meta.encoder, "cell_size": m.cell_size}
    rows = []
    for qi, q in enumerate(queries):
        truth, ev = truth_mask(m, list(q.labels), include_void=opts.include_void)
        results: dict = {}  # QueryParams -> QueryResult: a mode asked twice with the same options runs once

        def result(mode: str) -> QueryResult:
            p = opts.query_params(q.text, mode)
            if p not in results:
                results[p] = run(m, p, enc, force_encoder=force, cache=cache)
            return results[p]

        tf = threshold_free(result(SCORES_MODE).scores, truth, ev, bins=opts.otsu_bins)
        n_true = int(truth.sum())
        for mode in opts.modes:
            mask = result(mode).mask
            c = confusion_counts(mask, truth, ev)
            rows.append({**base, "mode": mode, "query": q.text, "n_true": n_true, "n_pred": int((mask & ev).sum()),
                         **c, **ratios(c["tp"], c["fp"], c["fn"]), **tf})
        tick(progress, (qi + 1) / len(queries))
    return rows


@dataclass
class Summaries:
    """Aggregations of the queryability rows (methods.md §3.4): ``table1`` per (method, encoder,
    mode), ``per_map`` per (map, method, encoder, mode), ``per_class`` per (method, encoder, mode,
    query)."""

    table1: list[dict]
    per_map: list[dict]
    per_class: list[dict]


def summarise(rows: Sequence[dict], *, absent: str) -> Summaries:
    """Table I (macro and micro averages, counts of maps) and the per-map / per-class tables."""
    table1 = aggregate_by(rows, ["method", "encoder", "mode"], absent=absent, extra_means=["ap", "best_f1"])
    n_maps: dict[tuple, set] = {}
    for r in rows:
        n_maps.setdefault((r["method"], r["encoder"], r["mode"]), set()).add(r["map"])
    for s in table1:
        s["n_maps"] = len(n_maps[(s["method"], s["encoder"], s["mode"])])
    per_map = aggregate_by(rows, ["map", "method", "encoder", "mode"], absent=absent, extra_means=["ap"])
    per_class = aggregate_by(rows, ["method", "encoder", "mode", "query"], absent=absent, extra_means=["ap"])
    return Summaries(table1, per_map, per_class)
