"""Distinctness stages (methods.md §4-5): per map, the (subsampled) embedding set of every label,
its intra-map dispersion ratio and its Gaussian fit; across the maps of each (method, encoder)
group, the W2 of every pair of sets from different maps and their summaries.

Owns the tables ``intra``, ``inter_pairs`` (columnar) and ``inter_summary``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..labels import UNLABELED, VOID
from ..latent_map import LatentMap
from ..pages import ReleasingRows, gather
from ..metrics import (GaussianFit, all_pairs_w2, count_above_one, fit_gaussian, intra_map, label_kruskal,
                       separation, subsample_labels)
from ..progress import Progress, scaled
from .options import EvalOptions
from .tables import COLUMNS

TEXT_PAIR_COLUMNS = ("method", "encoder", "map_a", "map_b", "label_a", "label_b")


@dataclass(frozen=True)
class LabelFit:
    """The Gaussian fit of one label's sampled embeddings in one map."""

    label: int
    n: int  # sampled voxels
    fit: GaussianFit


@dataclass
class LabelSets:
    """One map's distinctness inputs: ``intra`` rows, ``fits`` of the labels with >= 2 sampled
    voxels, and what was ``skipped`` (labels with fewer)."""

    intra: list[dict]
    fits: list[LabelFit]
    skipped: list[str]


def label_sets(m: LatentMap, name: str, opts: EvalOptions) -> LabelSets:
    """Intra rows and Gaussian fits of the (subsampled) label sets of one map (§4.1, §5)."""
    ls = m.label_set
    exclude = () if opts.void_sets else (VOID, UNLABELED)  # the reference code keeps void and unlabeled sets
    samples = subsample_labels(m.labels, ratio=opts.subsample, minimum=opts.subsample_min, seed=opts.seed,
                               exclude=exclude)
    # scattered sampled rows of a mapped map: read span by span, each span's pages dropped after
    # (backend/pages.py), so the stage holds a span of the matrix, not most of it
    rows = intra_map(ReleasingRows(m.features), m.labels, samples=samples, normalise=opts.normalise)
    base = {"map": name, "method": m.meta.method, "encoder": m.meta.encoder}
    intra = [{**base, **r, "label": ls.names[r["label"]]} for r in rows]
    fits, skipped = [], []
    for lab, idx in samples.items():
        if len(idx) < 2:
            skipped.append(f"{name}: label {ls.names[lab]} has {len(idx)} sampled voxel(s); "
                           f"a Gaussian fit needs 2 (set skipped)")
            continue
        X = gather(m.features, idx)  # the sampled rows only, in the map's dtype: fit_gaussian widens them chunk by chunk
        if opts.normalise:
            X = np.asarray(X, dtype=np.float64)
            nrm = np.linalg.norm(X, axis=1, keepdims=True)
            X = np.where(nrm > 0, X / np.maximum(nrm, 1e-300), X)
        fits.append(LabelFit(lab, len(idx), fit_gaussian(X)))
    return LabelSets(intra, fits, skipped)


@dataclass(frozen=True)
class GroupSet:
    """One (map, label) set of a (method, encoder) group; ``map_index`` into the run's maps."""

    map_index: int
    fit: LabelFit


@dataclass
class InterMap:
    """The inter-map tables: ``pairs`` (columnar, :data:`COLUMNS` ``inter_pairs``), ``summary``
    (``inter_summary`` rows), what was ``skipped``, and the seconds spent on W2."""

    pairs: dict[str, np.ndarray]
    summary: list[dict]
    skipped: list[str]
    w2_seconds: float


def pair_work(ranks: Sequence[int], map_index: Sequence[int], dim: int) -> float:
    """The work (about the flops) of every W2 pair of sets from different maps: a GEMM of the two
    factors and the eigenproblem of the smaller Gram matrix, as :func:`all_pairs_w2` costs it. Used to
    weigh the groups of a run (and the W2 stage against the others) before any pair is computed."""
    r = np.asarray(ranks, np.float64)
    g = np.asarray(map_index)
    if len(r) < 2:
        return 0.0
    diff = g[:, None] != g[None, :]
    work = 2 * np.outer(r, r) * dim + 6 * np.minimum.outer(r, r) ** 3
    return float(np.triu(work * diff, 1).sum())


def inter_map(maps: Sequence[LatentMap], names: Sequence[str], sets: Sequence[LabelSets], opts: EvalOptions, *,
              jobs: int = 1, progress: Progress = None, partial=None, partial_seconds: float = 10.0) -> InterMap:
    """W2 of every pair of sets from different maps of a (method, encoder) group (§5), their
    separation (matching vs non-matching medians, §5.2) and the per-label Kruskal-Wallis test (§5.3),
    ranked once here by ``opts.separability_order`` (the figures and the dashboard use this rank).

    ``partial(InterMap)``, if given, gets the tables of the pairs finished so far (the groups done,
    and the sets of the running group that are done: :func:`all_pairs_w2`'s ``partial``), at most
    every ``partial_seconds`` and after each group but the last. ``progress`` moves with the work of
    the pairs (:func:`pair_work`), so a big group takes its share of the bar."""
    ls = maps[0].label_set
    intra = [r for s in sets for r in s.intra]
    groups: dict[tuple[str, str], list[int]] = {}
    for k, m in enumerate(maps):
        groups.setdefault((m.meta.method, m.meta.encoder), []).append(k)
    done = _Tables()
    skipped: list[str] = []
    t_w2 = 0.0
    members = {key: [GroupSet(k, f) for k in ks for f in sets[k].fits] for key, ks in groups.items()}
    work = [pair_work([s.fit.fit.rank for s in g], [s.map_index for s in g], maps[ks[0]].dim) if len(ks) >= 2 else 0.0
            for g, ks in zip(members.values(), groups.values())]
    bounds = np.r_[0, np.cumsum(work)] / (sum(work) or 1.0)
    for gi, ((method, enc_id), ks) in enumerate(groups.items()):
        group = members[(method, enc_id)]
        n_skipped = sum(len(sets[k].skipped) for k in ks)

        def tables(I, J, W) -> _Tables:
            return _group_tables(maps, names, ls, method, enc_id, ks, group, n_skipped, intra, opts, I, J, W)

        if len(ks) >= 2 and group:
            t = time.perf_counter()
            sub = scaled(progress, bounds[gi], bounds[gi + 1], f"{method}: ")
            emit = None if partial is None else (
                lambda I, J, W: partial(done.plus(tables(I, J, W)).inter(skipped, 0.0)))
            I, J, W = all_pairs_w2([s.fit.fit for s in group], [s.map_index for s in group],
                                   mean_term=opts.w2_mean_term, jobs=jobs, progress=sub, partial=emit,
                                   partial_seconds=partial_seconds)
            t_w2 += time.perf_counter() - t
        else:
            I = J = np.zeros(0, np.int64)
            W = np.zeros(0)
        done = done.plus(tables(I, J, W))
        if len(ks) < 2:
            skipped.append(f"{method} / {enc_id}: only one map, so no inter-map W2 pairs")
        if partial is not None and gi + 1 < len(groups):
            partial(done.inter(skipped, t_w2))
    return done.inter(skipped, t_w2)


@dataclass(frozen=True)
class _Tables:
    """Inter-map rows of some groups: pair columns (lists) and summary rows."""

    cols: tuple = ()  # ((column, values), ...) in COLUMNS["inter_pairs"] order
    summary: tuple = ()

    def plus(self, other: "_Tables") -> "_Tables":
        if not self.cols:
            return other
        return _Tables(tuple((c, a + b) for (c, a), (_, b) in zip(self.cols, other.cols)), self.summary + other.summary)

    def inter(self, skipped: list[str], w2_seconds: float) -> InterMap:
        pairs = {c: np.asarray(v) for c, v in self.cols}
        if not pairs or not len(pairs["w2"]):
            pairs = {c: np.asarray([], dtype=object if c in TEXT_PAIR_COLUMNS else np.float64)
                     for c in COLUMNS["inter_pairs"]}
        return InterMap(pairs, list(self.summary), list(skipped), w2_seconds)


def _group_tables(maps, names, ls, method: str, enc_id: str, ks: list[int], group: list[GroupSet], n_skipped: int,
                  intra: list[dict], opts: EvalOptions, I, J, W) -> _Tables:
    """The pair columns and the summary rows (method row, per-label Kruskal-Wallis rows) of one
    group from its pairs ``I``, ``J`` (indices into ``group``) and W2 values ``W``."""
    la = np.array([group[i].fit.label for i in I], np.int64)
    lb = np.array([group[j].fit.label for j in J], np.int64)
    match = la == lb
    cols = {"method": [method] * len(W), "encoder": [enc_id] * len(W),
            "map_a": [names[group[i].map_index] for i in I], "label_a": [ls.names[x] for x in la],
            "n_a": [group[i].fit.n for i in I], "map_b": [names[group[j].map_index] for j in J],
            "label_b": [ls.names[x] for x in lb], "n_b": [group[j].fit.n for j in J],
            "w2": W.tolist(), "matching": match.tolist()}
    summary = [_method_row(method, enc_id, group, n_skipped, W, match, intra)]
    counts = np.zeros(len(ls), np.int64)
    for k in ks:
        counts += np.bincount(maps[k].labels.astype(np.int64), minlength=len(ls))
    present = sorted({s.fit.label for s in group})
    for r in label_kruskal(la, lb, W, labels=present, order=opts.separability_order, names=ls.names,
                           unranked=(VOID,)):  # the reference code's box plots drop void
        summary.append(_label_row(method, enc_id, ls.names[r["label"]], r, group, int(counts[r["label"]])))
    return _Tables(tuple((c, cols[c]) for c in COLUMNS["inter_pairs"]), tuple(summary))


def _method_row(method: str, enc_id: str, group: list[GroupSet], n_skipped: int, W: np.ndarray,
                match: np.ndarray, intra: list[dict]) -> dict:
    """The ``kind=method`` row of a group: W2 separation and the intra ratios above 1."""
    ratios = [r["ratio"] for r in intra if r["method"] == method and r["encoder"] == enc_id]
    finite = [x for x in ratios if not math.isnan(x)]
    return {"kind": "method", "method": method, "encoder": enc_id, "label": "", "rank": None,
            "n_sets": len(group), "n_skipped_sets": n_skipped, "n_voxels": None,
            "n_pairs": len(W), **separation(W, match), "H": None, "p": None, "n_labels": len(ratios),
            "n_above_one": count_above_one(ratios),
            "mean_intra_ratio": float(np.mean(finite)) if finite else math.nan}


def _label_row(method: str, enc_id: str, label: str, r: dict, group: list[GroupSet], n_voxels: int) -> dict:
    """The ``kind=label`` row of one label of a group (``r``: its Kruskal-Wallis result)."""
    mm, mn = r["median_matching"], r["median_non_matching"]
    return {"kind": "label", "method": method, "encoder": enc_id, "label": label,
            "rank": r["rank"], "n_sets": sum(1 for s in group if s.fit.label == r["label"]),
            "n_skipped_sets": None, "n_voxels": n_voxels,
            "n_pairs": r["n_matching"] + r["n_non_matching"], "n_matching": r["n_matching"],
            "n_non_matching": r["n_non_matching"], "median_matching": mm,
            "median_non_matching": mn, "ratio": mn / mm if mm > 0 else math.nan,
            "H": r["H"], "p": r["p"], "worse_than_chance": r["worse_than_chance"], "n_labels": None,
            "n_above_one": None,
            "mean_intra_ratio": None}
