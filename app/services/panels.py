"""Numbers behind the query panels: confusion counts, PR curve, Otsu, histograms; the per-class table.

The definitions are ``backend.metrics`` (docs/methods.md §3), the same ones `lsm query` and
`lsm eval` use; this module only shapes them for the page (decimated curves, JSON-safe values).
The per-class table runs every label of the map as a query through the mode registry
(``backend.query.get_mode``), so it follows whatever modes exist.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from backend import metrics as bm
from backend.encoders import embed_texts
from backend.errors import LSMError
from backend.jsonsafe import clean
from backend.latent_map import LatentMap
from backend.progress import tick
from backend.query import QueryParams, SegmentationCache, TruthParams, get_mode, resolve_truth


def confusion(mask: np.ndarray, truth: np.ndarray, evaluated: np.ndarray) -> dict:
    """TP, FP, FN, TN over evaluated voxels and P, R, F1, IoU (0/0 is NaN)."""
    d = bm.confusion_metrics(np.asarray(mask, bool), np.asarray(truth, bool), np.asarray(evaluated, bool))
    return {k: d[k] for k in ("tp", "fp", "fn", "tn", "precision", "recall", "f1", "iou")}


def pr_curve(scores: np.ndarray, truth: np.ndarray, evaluated: np.ndarray, *, max_points: int = 400) -> dict:
    """PR curve of ``score >= t`` (decimated to about ``max_points`` for plotting), AP, F1-optimal threshold."""
    ev = np.asarray(evaluated, bool)
    tr = np.asarray(truth, bool)
    n_pos = int((tr & ev).sum())
    out = {"n_pos": n_pos, "n_neg": int(ev.sum()) - n_pos}
    if n_pos == 0:
        return {**out, "precision": [], "recall": [], "thresholds": [], "ap": math.nan,
                "best_threshold": math.nan, "best_f1": math.nan}
    precision, recall, thr = bm.pr_curve(scores, tr, ev)
    precision, recall = precision[:-1], recall[:-1]  # drop sklearn's appended (1, 0) end point
    ap = bm.average_precision(scores, tr, ev)
    bt, bf = bm.best_f1_threshold(scores, tr, ev)
    k = int(np.searchsorted(thr, bt))
    keep = np.arange(len(thr))
    if len(thr) > max_points:
        keep = np.unique(np.r_[np.linspace(0, len(thr) - 1, max_points).round().astype(int), k])
    return {**out, "precision": precision[keep].tolist(), "recall": recall[keep].tolist(),
            "thresholds": thr[keep].tolist(), "ap": ap, "best_threshold": bt, "best_f1": bf,
            "best_precision": float(precision[k]), "best_recall": float(recall[k])}


def histograms(scores: np.ndarray, truth: np.ndarray | None, evaluated: np.ndarray | None, *,
               bins: int = 60, lo: float | None = None, hi: float | None = None) -> dict:
    """Histogram of scores over all voxels and, with a ground truth, split GT+ / GT- (evaluated only)."""
    s = np.asarray(scores, np.float64)
    lo = float(np.nanmin(s)) if lo is None else lo
    hi = float(np.nanmax(s)) if hi is None else hi
    if not hi > lo:
        hi = lo + 1e-6
    edges = np.linspace(lo, hi, bins + 1)
    out = {"edges": edges.tolist(), "all": np.histogram(s, edges)[0].tolist()}
    if truth is not None and evaluated is not None:
        ev = np.asarray(evaluated, bool)
        tr = np.asarray(truth, bool)
        out["pos"] = np.histogram(s[ev & tr], edges)[0].tolist()
        out["neg"] = np.histogram(s[ev & ~tr], edges)[0].tolist()
    return out


def query_panels(m: LatentMap, cosine: np.ndarray, *, map_id: str, text: str, params: QueryParams,
                 truth=None, metrics: dict | None = None) -> dict:
    """PR curve (of the cosine score), Otsu's threshold and histograms split GT+ / GT- of one shown map.

    ``truth`` is a ``backend.query.Truth`` or None; ``metrics`` the confusion of the query's mask.
    """
    ev = truth.evaluated if truth is not None else None
    tr = truth.truth if truth is not None else None
    # Otsu over the evaluated voxels with a ground truth (as backend.metrics.threshold_free), else all
    pool = ev if ev is not None else (m.norms > 0)
    out: dict = {"map_id": map_id, "text": text, "mode": params.mode, "score_name": "cosine similarity",
                 "otsu": bm.otsu_threshold(np.asarray(cosine[pool]), 256)}
    out["hist"] = histograms(cosine, tr, ev, bins=60, lo=float(np.min(cosine)), hi=float(np.max(cosine)))
    if truth is not None:
        out["pr"] = pr_curve(cosine, tr, ev)
        movable = get_mode(params.mode).movable
        cur = metrics or {}
        out["current"] = {"precision": cur.get("precision"), "recall": cur.get("recall"),
                          "threshold": params.threshold if movable == "threshold" else None}
        ot = out["otsu"]
        if ot is not None and math.isfinite(ot):
            out["otsu_point"] = confusion(cosine >= ot, tr, ev)
    return clean(out)


def class_table(m: LatentMap, enc, params: QueryParams, truth: TruthParams, *,
                cache: SegmentationCache | None = None, force_encoder: bool = False,
                progress: Callable[[float, str], object] | None = None) -> list[dict]:
    """Per-class queryability of map ``m`` under the mode and options of ``params``.

    Every label present in the map is queried by its name (through the mode registry); its
    ground truth is the label itself (``truth.include_void`` decides whether void and unlabeled
    voxels count as negatives). AP, F1* and Otsu are of the threshold-free cosine score.
    """
    if m.labels is None:
        raise LSMError("the map has no ground-truth labels, so there is no per-class table", field="labels")
    ls = m.label_set
    present = [i for i in ls.query_ids if np.any(m.labels == i)]
    names = [ls.names[i] for i in present]
    cos = m.cosine(embed_texts(enc, names, params.templates).T)  # (N, K): every class, one GEMM
    mode = get_mode(params.mode)
    rows = []
    for k, (lab, name) in enumerate(zip(present, names)):
        t = resolve_truth(m, name, TruthParams(mode="labels", labels=(name,), include_void=truth.include_void))
        mask = mode.run(m, params.replace(text=name), enc, force_encoder=force_encoder, cache=cache).mask
        c = confusion(mask, t.truth, t.evaluated)
        tf = bm.threshold_free(cos[:, k], t.truth, t.evaluated)
        rows.append({"label": name, "label_id": lab, "color": ls.colors[lab], "n_true": int(t.truth.sum()),
                     "n_pred": int(mask.sum()), **c, "ap": tf["ap"], "best_f1": tf["best_f1"],
                     "best_threshold": tf["best_threshold"], "otsu_threshold": tf["otsu_threshold"],
                     "otsu_f1": tf["otsu_f1"]})
        tick(progress, (k + 1) / len(present), f"{name} ({k + 1}/{len(present)})")
    return clean(rows)
