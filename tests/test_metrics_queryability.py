"""Queryability metrics against scikit-learn and hand-computed cases (methods.md §3)."""

import math

import numpy as np
import pytest
from sklearn.metrics import (average_precision_score, jaccard_score, precision_recall_curve,
                             precision_recall_fscore_support)

from backend.errors import LSMError
from backend.metrics import (aggregate, aggregate_by, average_precision, best_f1_threshold, confusion_counts,
                             confusion_metrics, otsu_threshold, pr_curve, ratios, threshold_free)


def _random_case(rng, n=500, p_true=0.3, p_pred=0.4, p_eval=0.9):
    truth = rng.random(n) < p_true
    pred = rng.random(n) < p_pred
    ev = rng.random(n) < p_eval
    return pred, truth, ev


@pytest.mark.parametrize("seed", range(8))
def test_confusion_metrics_match_sklearn(seed):
    rng = np.random.default_rng(seed)
    pred, truth, ev = _random_case(rng, p_true=rng.uniform(0.05, 0.6), p_pred=rng.uniform(0.05, 0.6))
    m = confusion_metrics(pred, truth, ev)
    p, r, f, _ = precision_recall_fscore_support(truth[ev], pred[ev], average="binary", zero_division=np.nan)
    assert m["precision"] == pytest.approx(p, rel=1e-12)
    assert m["recall"] == pytest.approx(r, rel=1e-12)
    assert m["f1"] == pytest.approx(f, rel=1e-12)
    assert m["iou"] == pytest.approx(jaccard_score(truth[ev], pred[ev]), rel=1e-12)
    assert m["tp"] + m["fp"] + m["fn"] + m["tn"] == ev.sum()
    assert m["tp"] == np.sum(pred & truth & ev)


def test_unevaluated_voxels_do_not_count():
    pred = np.array([1, 1, 0, 0, 1], bool)
    truth = np.array([1, 0, 1, 0, 0], bool)
    ev = np.array([1, 1, 1, 1, 0], bool)  # the last voxel (a FP) is void
    c = confusion_counts(pred, truth, ev)
    assert c == {"tp": 1, "fp": 1, "fn": 1, "tn": 1}
    assert confusion_counts(pred, truth)["fp"] == 2


def test_hand_computed_empty_cases():
    # empty truth and empty prediction: every ratio is 0/0
    m = confusion_metrics(np.zeros(5, bool), np.zeros(5, bool))
    assert m["tp"] == m["fp"] == m["fn"] == 0 and m["tn"] == 5
    assert all(math.isnan(m[k]) for k in ("precision", "recall", "f1", "iou"))
    # empty prediction, non-empty truth: precision undefined, recall/F1/IoU 0
    m = confusion_metrics(np.zeros(4, bool), np.array([1, 1, 0, 0], bool))
    assert math.isnan(m["precision"]) and m["recall"] == 0 and m["f1"] == 0 and m["iou"] == 0
    # empty truth, some prediction: recall undefined, precision 0
    m = confusion_metrics(np.array([1, 0, 0], bool), np.zeros(3, bool))
    assert m["precision"] == 0 and math.isnan(m["recall"]) and m["f1"] == 0 and m["iou"] == 0
    # nothing evaluated
    m = confusion_metrics(np.ones(3, bool), np.ones(3, bool), np.zeros(3, bool))
    assert math.isnan(m["f1"]) and m["tn"] == 0
    # 3 TP, 1 FP, 2 FN by hand
    r = ratios(3, 1, 2)
    assert r["precision"] == 0.75 and r["recall"] == 0.6
    assert r["f1"] == pytest.approx(6 / 9) and r["iou"] == pytest.approx(3 / 6)


def test_bad_inputs_raise_lsm_error():
    with pytest.raises(LSMError, match="length"):
        confusion_counts(np.zeros(3, bool), np.zeros(4, bool))
    with pytest.raises(LSMError, match="boolean"):
        confusion_counts(np.array([0.5, 1.0]), np.zeros(2, bool))
    with pytest.raises(LSMError, match="NaN"):
        average_precision(np.array([0.1, np.nan]), np.array([True, False]))


def test_ratios_vectorised_nan_for_zero_division():
    r = ratios(np.array([0, 1, 0]), np.array([0, 1, 3]), np.array([0, 0, 0]))
    assert math.isnan(r["precision"][0]) and r["precision"][1] == 0.5 and r["precision"][2] == 0
    assert math.isnan(r["recall"][0]) and r["recall"][1] == 1 and math.isnan(r["recall"][2])


def _rows():
    # (n_true, tp, fp, fn): a normal row, a row with no prediction (precision NaN), an absent label
    return [
        {"map": "a", "query": "chair", "n_true": 10, "tp": 6, "fp": 2, "fn": 4},
        {"map": "a", "query": "sofa", "n_true": 5, "tp": 0, "fp": 0, "fn": 5},
        {"map": "b", "query": "chair", "n_true": 0, "tp": 0, "fp": 3, "fn": 0},
        {"map": "b", "query": "sofa", "n_true": 8, "tp": 8, "fp": 8, "fn": 0},
    ]


def test_macro_micro_hand_computed():
    a = aggregate(_rows())
    # used rows: 1, 2, 4 (row 3's truth is empty)
    assert a["n_rows"] == 3 and a["n_absent"] == 1
    assert a["precision"] == pytest.approx((6 / 8 + 8 / 16) / 2)  # row 2 is NaN: skipped, counted
    assert a["n_nan_precision"] == 1
    assert a["recall"] == pytest.approx((0.6 + 0 + 1) / 3) and a["n_nan_recall"] == 0
    assert a["f1"] == pytest.approx((12 / 18 + 0 + 16 / 24) / 3)
    assert a["iou"] == pytest.approx((6 / 12 + 0 + 8 / 16) / 3)
    tp, fp, fn = 14, 10, 9
    assert (a["tp"], a["fp"], a["fn"]) == (tp, fp, fn)
    assert a["micro_precision"] == pytest.approx(tp / (tp + fp))
    assert a["micro_recall"] == pytest.approx(tp / (tp + fn))
    assert a["micro_f1"] == pytest.approx(2 * tp / (2 * tp + fp + fn))
    assert a["micro_iou"] == pytest.approx(tp / (tp + fp + fn))


def test_absent_zero_counts_absent_rows_as_zero():
    a = aggregate(_rows(), absent="zero")
    assert a["n_rows"] == 4
    assert a["f1"] == pytest.approx((12 / 18 + 0 + 0 + 16 / 24) / 4)
    assert a["precision"] == pytest.approx((6 / 8 + 0 + 8 / 16) / 3)  # row 2 still NaN
    assert a["fp"] == 13
    with pytest.raises(LSMError):
        aggregate(_rows(), absent="maybe")


def test_aggregate_empty_and_by_group():
    a = aggregate([])
    assert a["n_rows"] == 0 and math.isnan(a["f1"]) and math.isnan(a["micro_f1"])
    rows = _rows()
    for r, ap in zip(rows, [0.5, 0.1, float("nan"), 0.9]):
        r["ap"] = ap
    per_map = aggregate_by(rows, ["map"], extra_means=["ap"])
    assert [g["map"] for g in per_map] == ["a", "b"]
    assert per_map[1]["n_rows"] == 1 and per_map[1]["f1"] == pytest.approx(16 / 24)
    assert per_map[0]["mean_ap"] == pytest.approx(0.3) and per_map[1]["mean_ap"] == pytest.approx(0.9)
    per_class = aggregate_by(rows, ["query"])
    assert per_class[0]["query"] == "chair" and per_class[0]["n_rows"] == 1


@pytest.mark.parametrize("seed", range(6))
def test_pr_curve_and_ap_match_sklearn(seed):
    rng = np.random.default_rng(seed)
    n = 400
    truth = rng.random(n) < 0.25
    scores = rng.normal(size=n) + truth * rng.uniform(0, 2)
    if seed % 2:  # ties: quantised scores
        scores = np.round(scores, 1)
    ev = rng.random(n) < 0.85
    p, r, t = pr_curve(scores, truth, ev)
    sp, sr, st = precision_recall_curve(truth[ev], scores[ev])
    np.testing.assert_allclose(t, st)
    np.testing.assert_allclose(p, sp, rtol=1e-12)
    np.testing.assert_allclose(r, sr, rtol=1e-12)
    assert average_precision(scores, truth, ev) == pytest.approx(average_precision_score(truth[ev], scores[ev]),
                                                                  rel=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_best_f1_threshold_brute_force(seed):
    rng = np.random.default_rng(seed)
    truth = rng.random(300) < 0.3
    scores = np.round(rng.normal(size=300) + truth, 2)
    t, f = best_f1_threshold(scores, truth)
    brute = {u: confusion_metrics(scores >= u, truth)["f1"] for u in np.unique(scores)}
    best = max(brute.values())
    assert f == pytest.approx(best, rel=1e-12)
    assert brute[t] == pytest.approx(best, rel=1e-12)
    assert t == max(u for u, v in brute.items() if v == pytest.approx(best, rel=1e-12))


def test_threshold_free_without_positives_is_nan():
    s = np.array([0.1, 0.5, 0.9])
    t = np.zeros(3, bool)
    assert math.isnan(average_precision(s, t))
    assert all(math.isnan(v) for v in best_f1_threshold(s, t))
    d = threshold_free(s, t)
    assert math.isnan(d["ap"]) and not math.isnan(d["otsu_threshold"])


def _otsu_brute(s, bins=256):
    hist, edges = np.histogram(s, bins=bins, range=(s.min(), s.max()))
    centres = (edges[:-1] + edges[1:]) / 2
    q = np.repeat(centres, hist)  # every score replaced by its bin centre
    best, kbest = -1.0, None
    for k in range(bins - 1):
        lo, hi = q[q <= centres[k]], q[q > centres[k]]
        if len(lo) == 0 or len(hi) == 0:
            v = 0.0
        else:
            v = len(lo) * len(hi) * (lo.mean() - hi.mean()) ** 2
        if v > best * (1 + 1e-12):
            best, kbest = v, k
    return edges[kbest + 1]


@pytest.mark.parametrize("seed", range(4))
def test_otsu_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    s = np.r_[rng.normal(0.1, 0.05, 700), rng.normal(0.35 + 0.05 * seed, 0.04, 300)]
    t = otsu_threshold(s)
    assert t == pytest.approx(_otsu_brute(s), abs=1e-12)
    assert 0.15 < t < 0.4  # between the two modes
    assert otsu_threshold(np.full(5, 0.3)) == 0.3
    assert math.isnan(otsu_threshold(np.array([])))


def test_absent_eps_is_the_reference_codes_plus_1e6():
    """absent=eps: every row counts, ratios are x / (d + 1e-6); a label present but never
    predicted scores 0 (skip: its precision is NaN and left out), an absent label 0 too."""
    rows = [{"tp": 8, "fp": 2, "fn": 0, "n_true": 8},   # predicted well
            {"tp": 0, "fp": 0, "fn": 5, "n_true": 5},   # present, never predicted
            {"tp": 0, "fp": 3, "fn": 0, "n_true": 0}]   # absent, predicted
    e = aggregate(rows, absent="eps")
    p1, r1 = 8 / (10 + 1e-6), 8 / (8 + 1e-6)
    assert e["precision"] == pytest.approx(p1 / 3, abs=1e-15)
    assert e["recall"] == pytest.approx(r1 / 3, abs=1e-15)
    assert e["f1"] == pytest.approx(2 * p1 * r1 / (p1 + r1 + 1e-6) / 3, abs=1e-15)
    assert e["iou"] == pytest.approx(8 / (10 + 1e-6) / 3, abs=1e-15)
    assert e["n_rows"] == 3 and e["n_nan_precision"] == 0
    assert e["micro_f1"] == pytest.approx(16 / (16 + 5 + 5))
    s = aggregate(rows, absent="skip")
    assert s["precision"] == pytest.approx(0.8) and s["n_nan_precision"] == 1 and s["n_rows"] == 2
