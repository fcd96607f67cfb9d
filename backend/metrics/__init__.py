"""Metrics of LSM Inspector (methods.md §3-5): pure functions over arrays.

Queryability (§3): :func:`confusion_counts`, :func:`ratios`, :func:`confusion_metrics`,
:func:`aggregate`, :func:`aggregate_by`, :func:`pr_curve`, :func:`average_precision`,
:func:`best_f1_threshold`, :func:`otsu_threshold`, :func:`threshold_free`.

Distinctness (§4-5): :func:`subsample_labels`, :func:`sample_size`, :func:`dispersion`,
:func:`intra_map`, :func:`count_above_one`, :class:`GaussianFit`, :func:`fit_gaussian`,
:func:`fit_from_covariance`, :func:`w2_fitted`, :func:`gaussian_w2`, :func:`w2_samples`,
:func:`all_pairs_w2`, :func:`separation`, :func:`label_kruskal`.
"""

from .distinctness import (GaussianFit, all_pairs_w2, count_above_one, dispersion, fit_from_covariance,
                           fit_gaussian, gaussian_w2, intra_map, label_kruskal, sample_size, separation,
                           subsample_labels, w2_fitted, w2_samples)
from .queryability import (METRICS, aggregate, aggregate_by, average_precision, best_f1_threshold,
                           confusion_counts, confusion_metrics, otsu_threshold, pr_curve, ratios, threshold_free)

__all__ = [
    "METRICS", "aggregate", "aggregate_by", "average_precision", "best_f1_threshold", "confusion_counts",
    "confusion_metrics", "otsu_threshold", "pr_curve", "ratios", "threshold_free",
    "GaussianFit", "all_pairs_w2", "count_above_one", "dispersion", "fit_from_covariance", "fit_gaussian",
    "gaussian_w2", "intra_map", "label_kruskal", "sample_size", "separation", "subsample_labels", "w2_fitted",
    "w2_samples",
]
