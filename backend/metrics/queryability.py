"""Queryability metrics (methods.md §3): confusion counts, P/R/F1/IoU, aggregation, threshold-free summaries.

Every function takes plain arrays. Boolean masks are (N,) over the voxels of one map; ``evaluated``
(optional, default all True) selects the voxels that count (void/unlabeled are usually excluded).
An undefined ratio (0/0) is NaN, never 0.
"""

from __future__ import annotations

import math
from typing import Iterable, Mapping, Sequence

import numpy as np

from ..errors import LSMError

METRICS = ("precision", "recall", "f1", "iou")
ABSENT = ("skip", "zero", "eps")  # the policies of aggregate() for absent labels and 0/0 ratios


# ---------------------------------------------------------------------------------------- validation
def _mask(a, name: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 1:
        raise LSMError(f"expected a 1-D boolean array, got shape {a.shape}", field=name)
    if a.dtype != np.bool_:
        if not (np.issubdtype(a.dtype, np.integer) and (a.size == 0 or (a.min() >= 0 and a.max() <= 1))):
            raise LSMError(f"expected booleans (or 0/1), got {a.dtype}", field=name)
        a = a.astype(bool)
    if n is not None and a.shape[0] != n:
        raise LSMError(f"expected length {n}, got {a.shape[0]}", field=name)
    return a


def _inputs(pred, truth, evaluated):
    truth = _mask(truth, "truth")
    n = truth.shape[0]
    pred = _mask(pred, "pred", n)
    ev = np.ones(n, bool) if evaluated is None else _mask(evaluated, "evaluated", n)
    return pred, truth, ev


def _scores(scores, truth, evaluated):
    truth = _mask(truth, "truth")
    s = np.asarray(scores)
    if s.ndim != 1 or s.shape[0] != truth.shape[0]:
        raise LSMError(f"expected scores of shape ({truth.shape[0]},), got {s.shape}", field="scores")
    if not np.issubdtype(s.dtype, np.number):
        raise LSMError(f"expected numbers, got {s.dtype}", field="scores")
    s = s.astype(np.float64)
    ev = np.ones(truth.shape[0], bool) if evaluated is None else _mask(evaluated, "evaluated", truth.shape[0])
    s, t = s[ev], truth[ev]
    if not np.all(np.isfinite(s)):
        raise LSMError("scores contain NaN or Inf", field="scores")
    return s, t


def _div(a, b):
    """a / b elementwise, NaN where b == 0 (works on scalars and arrays)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(b != 0, a / np.where(b != 0, b, 1.0), np.nan)
    return float(out) if out.ndim == 0 else out


# ---------------------------------------------------------------------------------------- counts and ratios
def confusion_counts(pred, truth, evaluated=None) -> dict[str, int]:
    """TP, FP, FN, TN of ``pred`` against ``truth`` over the ``evaluated`` voxels.

    TP = |pred & truth|, FP = |pred & ~truth|, FN = |~pred & truth|, TN = |~pred & ~truth|, each
    restricted to evaluated voxels.
    """
    pred, truth, ev = _inputs(pred, truth, evaluated)
    p, t = pred & ev, truth & ev
    tp = int(np.count_nonzero(p & t))
    n_p = int(np.count_nonzero(p))
    n_t = int(np.count_nonzero(t))
    n_ev = int(np.count_nonzero(ev))
    return {"tp": tp, "fp": n_p - tp, "fn": n_t - tp, "tn": n_ev - n_p - n_t + tp}


def ratios(tp, fp, fn) -> dict:
    """precision = TP/(TP+FP), recall = TP/(TP+FN), F1 = 2TP/(2TP+FP+FN), IoU = TP/(TP+FP+FN).

    Scalars or arrays; a 0/0 is NaN (an empty prediction has undefined precision, an empty truth
    undefined recall; F1 and IoU are undefined only when both are empty).
    """
    tp = np.asarray(tp, np.float64)
    fp = np.asarray(fp, np.float64)
    fn = np.asarray(fn, np.float64)
    if np.any(tp < 0) or np.any(fp < 0) or np.any(fn < 0):
        raise LSMError("confusion counts must be >= 0", field="counts")
    return {"precision": _div(tp, tp + fp), "recall": _div(tp, tp + fn),
            "f1": _div(2 * tp, 2 * tp + fp + fn), "iou": _div(tp, tp + fp + fn)}


EPS = 1e-6  # the reference code's denominator offset (absent="eps")


def eps_ratios(tp, fp, fn) -> dict:
    """The reference code's per-label ratios (methods.md §8): P = TP/(TP+FP+1e-6), R = TP/(TP+FN+1e-6),
    F1 = 2PR/(P+R+1e-6), IoU = TP/(TP+FP+FN+1e-6). Never NaN: a 0/0 is 0 (a label that is absent,
    or present but never predicted, scores 0 on every metric)."""
    tp = np.asarray(tp, np.float64)
    fp = np.asarray(fp, np.float64)
    fn = np.asarray(fn, np.float64)
    if np.any(tp < 0) or np.any(fp < 0) or np.any(fn < 0):
        raise LSMError("confusion counts must be >= 0", field="counts")
    p = tp / (tp + fp + EPS)
    r = tp / (tp + fn + EPS)
    return {"precision": p, "recall": r, "f1": 2 * p * r / (p + r + EPS), "iou": tp / (tp + fp + fn + EPS)}


def eps_micro(tp: int, fp: int, fn: int) -> dict:
    """The reference code's micro averages over summed counts: P, R and IoU with the +1e-6
    denominators, F1 = 2TP/(2TP+FP+FN) without it (NaN when that is 0/0)."""
    e = eps_ratios(tp, fp, fn)
    return {"precision": float(e["precision"]), "recall": float(e["recall"]),
            "f1": _div(2 * tp, 2 * tp + fp + fn), "iou": float(e["iou"])}


def confusion_metrics(pred, truth, evaluated=None) -> dict:
    """Counts (tp, fp, fn, tn) and the four ratios of :func:`ratios` for one (map, query)."""
    c = confusion_counts(pred, truth, evaluated)
    return {**c, **ratios(c["tp"], c["fp"], c["fn"])}


# ---------------------------------------------------------------------------------------- aggregation
def aggregate(rows: Iterable[Mapping], *, absent: str = "skip", metrics: Sequence[str] = METRICS) -> dict:
    """Macro and micro aggregation of per-(map, query) rows (methods.md §3.4).

    Each row needs ``tp``, ``fp``, ``fn`` and ``n_true`` (the size of the true mask; defaults to
    TP + FN); ratios are recomputed from the counts.

    - ``absent="skip"`` (paper): only rows with ``n_true > 0`` are used. Macro metric = mean over
      those rows of the row's metric; rows where it is NaN (0/0) are skipped and counted in
      ``n_nan_<metric>``.
    - ``absent="zero"``: rows with ``n_true == 0`` are kept and count as 0 for every metric; NaN
      rows with a non-empty truth are still skipped and counted.
    - ``absent="eps"`` (the reference code): every row is kept and its ratios are
      :func:`eps_ratios` (+1e-6 denominators, so a 0/0 is 0 and nothing is skipped); micro by
      :func:`eps_micro`.
    - micro: TP, FP, FN summed over the used rows, then the formulas of :func:`ratios`.

    Returns ``{"n_rows", "n_absent", <metric> (macro), "micro_<metric>", "n_nan_<metric>", "tp", "fp", "fn"}``;
    a macro mean over no rows is NaN.
    """
    if absent not in ABSENT:
        raise LSMError(f"unknown absent policy {absent!r}; expected one of {', '.join(ABSENT)}", field="absent")
    tp, fp, fn, nt = [], [], [], []
    for r in rows:
        tp.append(int(r["tp"]))
        fp.append(int(r["fp"]))
        fn.append(int(r["fn"]))
        v = r.get("n_true")
        nt.append(int(r["tp"]) + int(r["fn"]) if v is None or (isinstance(v, float) and math.isnan(v)) else int(v))
    tp, fp, fn, nt = (np.asarray(x, np.int64) for x in (tp, fp, fn, nt))
    present = nt > 0
    use = present if absent == "skip" else np.ones(len(nt), bool)
    per_row = eps_ratios if absent == "eps" else ratios
    per = per_row(tp[use], fp[use], fn[use]) if len(nt) else {k: np.zeros(0) for k in METRICS}
    out: dict = {"n_rows": int(use.sum()), "n_absent": int((~present).sum())}
    for k in metrics:
        v = np.atleast_1d(np.asarray(per[k], np.float64))
        if absent == "zero":
            v = np.where(present[use], v, 0.0)
        ok = ~np.isnan(v)
        out[k] = float(v[ok].mean()) if ok.any() else math.nan
        out[f"n_nan_{k}"] = int((~ok).sum())
    T, F, N = int(tp[use].sum()), int(fp[use].sum()), int(fn[use].sum())
    micro = eps_micro(T, F, N) if absent == "eps" else ratios(T, F, N)
    for k in metrics:
        out[f"micro_{k}"] = micro[k]
    out.update(tp=T, fp=F, fn=N)
    return out


def aggregate_by(rows: Sequence[Mapping], keys: Sequence[str], *, absent: str = "skip",
                 extra_means: Sequence[str] = ()) -> list[dict]:
    """:func:`aggregate` per group of rows sharing the values of ``keys`` (e.g. per map, per class).

    ``extra_means``: other numeric columns averaged over the used rows, NaN skipped (e.g. ``ap``).
    Groups are returned in first-seen order.
    """
    groups: dict[tuple, list[Mapping]] = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in keys), []).append(r)
    out = []
    for key, rs in groups.items():
        agg = aggregate(rs, absent=absent)
        for c in extra_means:
            vals = np.array([float(r[c]) if r.get(c) is not None else math.nan for r in rs
                             if absent != "skip" or _n_true(r) > 0], np.float64)
            vals = vals[~np.isnan(vals)]
            agg[f"mean_{c}"] = float(vals.mean()) if vals.size else math.nan
        out.append({**dict(zip(keys, key)), **agg})
    return out


def _n_true(r: Mapping) -> int:
    v = r.get("n_true")
    return int(r["tp"]) + int(r["fn"]) if v is None else int(v)


# ---------------------------------------------------------------------------------------- threshold-free
def pr_curve(scores, truth, evaluated=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Precision-recall curve of the masks ``score >= t`` over evaluated voxels.

    Same convention as scikit-learn's ``precision_recall_curve``: ``thresholds`` are the distinct
    scores in increasing order; ``precision[k]``, ``recall[k]`` belong to ``thresholds[k]``; a final
    point (precision 1, recall 0) is appended. With no positive voxel recall is undefined:
    ValueError-free, the curve is returned with NaN recall.
    """
    s, t = _scores(scores, truth, evaluated)
    tps, fps, thr = _cumulative(s, t)
    precision = _div(tps, tps + fps)
    recall = _div(tps, np.full_like(tps, tps[-1] if tps.size else 0.0))
    precision = np.atleast_1d(precision)[::-1]
    recall = np.atleast_1d(recall)[::-1]
    return np.r_[precision, 1.0], np.r_[recall, 0.0], thr[::-1]


def _cumulative(s: np.ndarray, t: np.ndarray):
    """Cumulative TP and FP counts at each distinct score, scores descending."""
    if s.size == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    order = np.argsort(-s, kind="stable")
    s, t = s[order], t[order]
    last = np.r_[np.flatnonzero(np.diff(s)), s.size - 1]  # last position of each distinct value
    tps = np.cumsum(t, dtype=np.int64)[last].astype(np.float64)
    fps = (last + 1) - tps
    return tps, fps, s[last]


def average_precision(scores, truth, evaluated=None) -> float:
    """AP = sum_k (R_k - R_{k-1}) P_k over the distinct thresholds in decreasing order (R_0 = 0).

    The step-wise area of scikit-learn's ``average_precision_score`` (no interpolation).
    NaN when there is no positive voxel.
    """
    s, t = _scores(scores, truth, evaluated)
    n_pos = int(t.sum())
    if n_pos == 0:
        return math.nan
    tps, fps, _ = _cumulative(s, t)
    precision = tps / (tps + fps)
    recall = tps / n_pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def best_f1_threshold(scores, truth, evaluated=None) -> tuple[float, float]:
    """(t*, F1(t*)): the threshold t among the distinct scores maximising F1 of ``score >= t``.

    F1(t) = 2 TP(t) / (TP(t) + FP(t) + P), P = number of positives. Ties: the highest threshold.
    (NaN, NaN) when there is no positive voxel.
    """
    s, t = _scores(scores, truth, evaluated)
    n_pos = int(t.sum())
    if n_pos == 0:
        return math.nan, math.nan
    tps, fps, thr = _cumulative(s, t)
    f1 = 2 * tps / (tps + fps + n_pos)
    k = int(np.argmax(f1))
    return float(thr[k]), float(f1[k])


def otsu_threshold(scores, bins: int = 256) -> float:
    """Otsu's threshold of the score histogram (``bins`` equal bins over [min, max]).

    With bin counts h_b and centres c_b, the split after bin k gives classes {0..k} and {k+1..};
    w0, w1 are their counts and mu0, mu1 their mean centres. k* maximises the between-class
    variance w0 w1 (mu0 - mu1)^2 (first maximum); the threshold is the upper edge of bin k*, so that
    ``score >= threshold`` is the upper class. NaN for no finite scores; the value itself when
    every score is equal.
    """
    s = np.asarray(scores, np.float64).ravel()
    s = s[np.isfinite(s)]
    if int(bins) < 2:
        raise LSMError(f"bins must be >= 2, got {bins}", field="bins")
    if s.size == 0:
        return math.nan
    lo, hi = float(s.min()), float(s.max())
    if lo == hi:
        return lo
    hist, edges = np.histogram(s, bins=int(bins), range=(lo, hi))
    centres = (edges[:-1] + edges[1:]) / 2
    h = hist.astype(np.float64)
    w0 = np.cumsum(h)[:-1]
    w1 = h.sum() - w0
    m0 = np.cumsum(h * centres)[:-1]
    mtot = float((h * centres).sum())
    with np.errstate(divide="ignore", invalid="ignore"):
        mu0 = np.where(w0 > 0, m0 / np.where(w0 > 0, w0, 1), 0.0)
        mu1 = np.where(w1 > 0, (mtot - m0) / np.where(w1 > 0, w1, 1), 0.0)
    between = w0 * w1 * (mu0 - mu1) ** 2
    k = int(np.argmax(between))
    return float(edges[k + 1])


def threshold_free(scores, truth, evaluated=None, *, bins: int = 256) -> dict:
    """AP, the F1-optimal threshold and its F1, and Otsu's threshold with the F1 it gives
    (Otsu over the scores of the evaluated voxels)."""
    s, t = _scores(scores, truth, evaluated)
    ap = average_precision(s, t)
    bt, bf = best_f1_threshold(s, t)
    ot = otsu_threshold(s, bins)
    of = math.nan
    if not math.isnan(ot):
        c = confusion_counts(s >= ot, t)
        of = ratios(c["tp"], c["fp"], c["fn"])["f1"]
    return {"ap": ap, "best_threshold": bt, "best_f1": bf, "otsu_threshold": ot, "otsu_f1": of}
