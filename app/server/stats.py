"""Numbers behind the dashboard's query panels: confusion counts, PR curve, Otsu, histograms.

Pure functions of arrays (methods.md §3.2-3.3). When ``backend.metrics`` provides the same
quantity it is used instead (one definition for the CLI, the report and the page); the local
versions below follow the same formulas and are used until then.
"""

from __future__ import annotations

import math

import numpy as np

try:  # the shared definitions, when the metrics package is there
    from backend import metrics as _bm  # noqa: F401
except Exception:  # pragma: no cover - depends on the state of the repository
    _bm = None


def _div(a: float, b: float) -> float:
    return float(a) / float(b) if b else math.nan


def confusion(mask: np.ndarray, truth: np.ndarray, evaluated: np.ndarray) -> dict:
    """TP, FP, FN, TN over evaluated voxels and P = TP/(TP+FP), R = TP/(TP+FN),
    F1 = 2TP/(2TP+FP+FN), IoU = TP/(TP+FP+FN); 0/0 is NaN."""
    if _bm is not None and hasattr(_bm, "confusion_metrics"):
        d = dict(_bm.confusion_metrics(mask, truth, evaluated))
        return {k: d[k] for k in ("tp", "fp", "fn", "tn", "precision", "recall", "f1", "iou") if k in d}
    mask = np.asarray(mask, bool)
    truth = np.asarray(truth, bool)
    ev = np.asarray(evaluated, bool)
    m, t = mask & ev, truth & ev
    tp = int(np.count_nonzero(m & t))
    fp = int(np.count_nonzero(m & ~t))
    fn = int(np.count_nonzero(~m & t))
    tn = int(np.count_nonzero(ev)) - tp - fp - fn
    return {"tp": tp, "fp": fp, "fn": fn, "tn": tn, "precision": _div(tp, tp + fp), "recall": _div(tp, tp + fn),
            "f1": _div(2 * tp, 2 * tp + fp + fn), "iou": _div(tp, tp + fp + fn)}


def pr_curve(scores: np.ndarray, truth: np.ndarray, evaluated: np.ndarray, *, max_points: int = 400) -> dict:
    """Precision-recall curve of ``score >= t`` over evaluated voxels.

    Returns precision, recall, thresholds (decimated to at most ``max_points`` for plotting),
    ``ap`` (step-wise area sum_k (R_k - R_{k-1}) P_k, as scikit-learn's average_precision_score),
    the F1-optimal threshold and its F1, all on the full-resolution curve.
    """
    s = np.asarray(scores, np.float64)[np.asarray(evaluated, bool)]
    t = np.asarray(truth, bool)[np.asarray(evaluated, bool)]
    n_pos = int(t.sum())
    out = {"n_pos": n_pos, "n_neg": int(len(t) - n_pos)}
    if n_pos == 0 or len(s) == 0:
        return {**out, "precision": [], "recall": [], "thresholds": [], "ap": math.nan,
                "best_threshold": math.nan, "best_f1": math.nan}
    order = np.argsort(-s, kind="stable")
    s, t = s[order], t[order]
    last = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1]  # last index of each distinct score
    tp = np.cumsum(t)[last].astype(np.float64)
    fp = (last + 1) - tp
    precision = tp / (tp + fp)
    recall = tp / n_pos
    thr = s[last]
    ap = float(np.sum(np.diff(np.r_[0.0, recall]) * precision))
    f1 = 2 * tp / (tp + fp + n_pos)
    k = int(np.argmax(f1))
    if len(thr) > max_points:
        keep = np.unique(np.r_[np.linspace(0, len(thr) - 1, max_points).round().astype(int), k])
    else:
        keep = np.arange(len(thr))
    return {**out, "precision": precision[keep].tolist(), "recall": recall[keep].tolist(),
            "thresholds": thr[keep].tolist(), "ap": ap, "best_threshold": float(thr[k]),
            "best_f1": float(f1[k]), "best_precision": float(precision[k]), "best_recall": float(recall[k])}


def otsu(scores: np.ndarray, *, bins: int = 256) -> float:
    """Otsu's threshold: the histogram split maximising the between-class variance."""
    s = np.asarray(scores, np.float64)
    s = s[np.isfinite(s)]
    if s.size == 0 or s.min() == s.max():
        return math.nan
    hist, edges = np.histogram(s, bins=bins)
    centres = (edges[:-1] + edges[1:]) / 2
    w0 = np.cumsum(hist).astype(np.float64)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * centres)
    mu0 = np.divide(m0, w0, out=np.zeros_like(m0), where=w0 > 0)
    mu1 = np.divide(m0[-1] - m0, w1, out=np.zeros_like(m0), where=w1 > 0)
    between = w0 * w1 * (mu0 - mu1) ** 2
    k = int(np.argmax(between[:-1]))
    return float(edges[k + 1])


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
