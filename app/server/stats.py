"""Numbers behind the dashboard's query panels: confusion counts, PR curve, Otsu, histograms.

The definitions are ``backend.metrics`` (methods.md §3.2-3.3), the same ones `lsm query` and
`lsm eval` use; this module only shapes them for the page (decimated curves, JSON-safe values).
"""

from __future__ import annotations

import math

import numpy as np

from backend import metrics as bm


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


def otsu(scores: np.ndarray, *, bins: int = 256) -> float:
    """Otsu's threshold on the score histogram (backend.metrics.otsu_threshold)."""
    return bm.otsu_threshold(np.asarray(scores), bins)


def threshold_free(scores: np.ndarray, truth: np.ndarray, evaluated: np.ndarray) -> dict:
    return bm.threshold_free(scores, np.asarray(truth, bool), np.asarray(evaluated, bool))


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


def clean(x):
    """JSON-safe: NaN/Inf -> None, numpy scalars -> Python, recursively."""
    if isinstance(x, dict):
        return {k: clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
