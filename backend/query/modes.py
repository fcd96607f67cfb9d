"""The query modes (methods.md §2), one registry entry each, and :func:`run` that dispatches to them.

- ``segmentation`` (default): predicted label = argmax over the label set (plus q if it is free
  text); mask = predicted == q; score = cos(f, t_q) - max over the other candidates.
- ``threshold``: score = cos(f, t_q); mask = score >= threshold.
- ``vlmaps``: score = cos(f, t_q) - max_n cos(f, t_n) over the negatives ("other", or every label
  name plus "other"); mask = score > 0, then the post-processing (closing, blur, threshold,
  dilation; on the occupied voxels in 3D, on the dense grid, or top-down in 2D as the reference
  code does: backend/query/postprocess.py).
- ``relevancy``: LERF-style r = min_n exp(s_q/T) / (exp(s_q/T) + exp(s_n/T)); mask = r >= cutoff.

Zero feature vectors have similarity 0 with everything and are never predicted as any label.
Masks of threshold, vlmaps and segmentation on large maps come from the exact fast path
(backend/query/fastpath.py, docs/methods.md §2.5); their scores are computed by the full product
when first read (``QueryResult.scores``).
A new mode is one :func:`register_mode` call with its options (names of backend/query/options.py
entries); the CLI, the server and the page pick it up from the registry.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..encoders import TextEncoder, cache_id, embed_texts
from ..labels import get_templates, readable
from ..latent_map import LatentMap
from .fastpath import applies as fast_applies, argmax_columns, best_mask, positive_mask, threshold_mask
from .options import POSTPROCESS_OPTIONS
from .params import DEFAULT_MODE, QueryParams
from .postprocess import postprocess
from .registry import QueryMode, QueryResult, Scored, get_mode, mode_names, register_mode
from .segmentation import SCORE_NAME, SegmentationCache, label_candidates, label_of, segment


# ---------------------------------------------------------------------------------- segmentation
def _empty(m: LatentMap) -> Scored:
    """No voxel matches (``unlisted=empty``: the query is not a candidate); every score is 0."""
    return Scored(np.zeros(m.n, np.float32), np.zeros(m.n, bool))


def _segmentation(m: LatentMap, text: str, encoder: TextEncoder, p: QueryParams, cache) -> Scored:
    if cache is not None:
        hit = cache.query(m, text, encoder, p.templates, p.candidates)
        if hit is not None:
            return Scored(lambda: hit.scores, hit.mask, predicted=hit.predicted)
    lab = label_of(m, text, p.candidates)
    if lab is None and p.unlisted == "empty":
        return _empty(m)
    extra = [] if lab is not None else [text]
    pred = segment(m, encoder, templates=p.templates, extra=extra, candidates=p.candidates, force_encoder=True)
    target = lab if not extra else -2

    def scores() -> np.ndarray:
        cos = segment(m, encoder, templates=p.templates, extra=extra, candidates=p.candidates, force_encoder=True,
                      return_scores=True)[1]
        col = label_candidates(m, p.candidates)[0].index(lab) if not extra else cos.shape[1] - 1
        return cos[:, col] - np.delete(cos, col, axis=1).max(axis=1)

    return Scored(scores, pred == target, predicted=pred)


def _segment_once(m: LatentMap, encoder: TextEncoder, p: QueryParams, texts: list[str], cache) -> None:
    if cache is not None and any(label_of(m, t, p.candidates) is not None for t in texts):
        cache.predicted(m, encoder, p.templates, p.candidates)


register_mode(QueryMode(
    "segmentation", "Segmentation",
    "every voxel gets its best-matching label (the query itself competes when it is not a label name); "
    "matches = voxels labelled with the query", options=("templates", "candidates", "unlisted"),
    score_name=SCORE_NAME, compute=_segmentation, prepare=_segment_once))


# ---------------------------------------------------------------------------------- threshold
def _at_threshold(scores: np.ndarray, tau: float, m: LatentMap) -> np.ndarray:
    return scores >= tau


def _threshold(m: LatentMap, text: str, encoder: TextEncoder, p: QueryParams, cache) -> Scored:
    t = embed_texts(encoder, [text], p.templates)[0]
    if fast_applies(m):
        return Scored(lambda: m.cosine(t), threshold_mask(m, t, lambda s: _at_threshold(s, p.threshold, m)))
    s = m.cosine(t)
    return Scored(s, _at_threshold(s, p.threshold, m))


register_mode(QueryMode(
    "threshold", "Threshold", "matches = voxels whose cosine similarity with the query is >= the threshold",
    options=("templates", "threshold"), score_name="cosine similarity", compute=_threshold,
    movable="threshold", mask_at=_at_threshold))


# ---------------------------------------------------------------------------------- vlmaps
def _vlmaps(m: LatentMap, text: str, encoder: TextEncoder, p: QueryParams, cache) -> Scored:
    col = 0
    if p.negatives == "other":
        texts = [text, "other"]
    else:  # "labels": the candidate label names (the query at its own place) plus "other"
        ids, names = label_candidates(m, p.candidates)
        lab = label_of(m, text, p.candidates)
        if lab is None and p.unlisted == "empty":
            return _empty(m)
        col = ids.index(lab) if lab is not None else len(names)
        texts = names + ([] if lab is not None else [text]) + ["other"]
    fast = fast_applies(m, 1 if p.negatives == "other" and p.similarity != "raw-dot" else len(texts))
    if p.similarity == "raw-dot":  # the reference code: unrenormalised template means, raw dot products
        v = raw_template_means(encoder, texts, p.templates).T

        def scores() -> np.ndarray:
            d = m.dot(v)
            return d[:, col] - np.delete(d, col, axis=1).max(axis=1)
        if fast:
            raw = argmax_columns(m, v) == col
        else:
            d = m.dot(v)
            scores = d[:, col] - np.delete(d, col, axis=1).max(axis=1)
            raw = np.argmax(d, axis=1) == col  # ties go to the first candidate (a zero feature vector: the first)
    elif p.negatives == "other":
        tq, to = embed_texts(encoder, texts, p.templates)
        # cos(f,q) > cos(f,o)  <=>  f.(q - o) > 0 : one matrix-vector product on raw features
        w = tq - to
        if fast:
            scores, raw = (lambda: m.dot(w) * m.inv_norms), positive_mask(m, w)
        else:
            d = m.dot(w)
            scores, raw = d * m.inv_norms, (d > 0) & (m.norms > 0)
    else:
        v = embed_texts(encoder, texts, p.templates).T

        def scores() -> np.ndarray:
            c = m.cosine(v)
            return c[:, col] - np.delete(c, col, axis=1).max(axis=1)
        if fast:
            raw = best_mask(m, v, col)
        else:
            scores = scores()
            raw = (scores > 0) & (m.norms > 0)  # argmax is q (ties are not q)
    return Scored(scores, postprocess(m, raw, p.postprocess), raw_mask=raw)


def raw_template_means(encoder: TextEncoder, texts: list[str], templates: str) -> np.ndarray:
    """(K, D) float32: per text, the mean of its unit template embeddings, NOT renormalised (the
    reference code's text side for ``similarity=raw-dot``; methods.md §8). Label spellings are
    embedded readably, as :func:`backend.encoders.embed_texts` does."""
    tpl = get_templates(templates)
    key = cache_id(encoder)
    vals = {t: _RAW_MEANS.get((key, templates, t)) for t in dict.fromkeys(texts)}
    todo = [t for t, v in vals.items() if v is None]
    if todo:
        v = np.asarray(encoder.encode([f.format(readable(t)) for t in todo for f in tpl]), np.float64)
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)
        if len(_RAW_MEANS) > 4096:  # a bounded cache (free-text queries are unbounded)
            _RAW_MEANS.clear()
        for t, mean in zip(todo, v.reshape(len(todo), len(tpl), -1).mean(axis=1)):
            vals[t] = _RAW_MEANS[(key, templates, t)] = mean.astype(np.float32)
    return np.stack([vals[t] for t in texts]).astype(np.float32, copy=False)


_RAW_MEANS: dict[tuple, np.ndarray] = {}  # (encoder cache id, template set, text) -> unrenormalised mean


register_mode(QueryMode(
    "vlmaps", "VLMaps",
    "matches = voxels more similar to the query than to the negatives, then the VLMaps post-processing",
    options=("templates", "negatives", "candidates", "unlisted", "similarity") + POSTPROCESS_OPTIONS,
    score_name="cos(q) - max cos(negatives)", compute=_vlmaps))


# ---------------------------------------------------------------------------------- relevancy
def _at_cutoff(scores: np.ndarray, cutoff: float, m: LatentMap) -> np.ndarray:
    return (scores >= cutoff) & (m.norms > 0)


def _relevancy(m: LatentMap, text: str, encoder: TextEncoder, p: QueryParams, cache) -> Scored:
    c = m.cosine(embed_texts(encoder, [text, *p.relevancy_negatives], p.templates).T)
    # min_n sigmoid((s_q - s_n)/T) = sigmoid((s_q - max_n s_n)/T)
    z = (c[:, 0] - c[:, 1:].max(axis=1)) / p.temperature
    r = (1.0 / (1.0 + np.exp(-z.astype(np.float64)))).astype(np.float32)
    return Scored(r, _at_cutoff(r, p.cutoff, m))


register_mode(QueryMode(
    "relevancy", "Relevancy (LERF)",
    "matches = voxels whose relevancy against canonical negative phrases is >= the cut-off",
    options=("templates", "relevancy_negatives", "temperature", "cutoff"), score_name="relevancy",
    compute=_relevancy, movable="cutoff", mask_at=_at_cutoff))


# ---------------------------------------------------------------------------------- dispatch
def run(m: LatentMap, params: QueryParams, encoder: TextEncoder, *, force_encoder: bool = False,
        cache: SegmentationCache | None = None) -> QueryResult:
    """Run ``params`` on map ``m`` with its mode's registry entry (see the module docstring)."""
    return get_mode(params.mode).run(m, params, encoder, force_encoder=force_encoder, cache=cache)


def run_query(m: LatentMap, text: str, encoder: TextEncoder, *, mode: str = DEFAULT_MODE, templates: str | None = None,
              threshold: float | None = None, negatives: str | None = None, postprocess_opts=None,
              relevancy_negatives: Sequence[str] | None = None, temperature: float | None = None,
              cutoff: float | None = None, force_encoder: bool = False,
              cache: SegmentationCache | None = None) -> QueryResult:
    """Keyword form of :func:`run`: builds :class:`QueryParams` (None keeps a default) and runs it."""
    kw = dict(templates=templates, threshold=threshold, negatives=negatives, postprocess=postprocess_opts,
              relevancy_negatives=relevancy_negatives, temperature=temperature, cutoff=cutoff)
    params = QueryParams(text=text, mode=mode, **{k: v for k, v in kw.items() if v is not None})
    return run(m, params, encoder, force_encoder=force_encoder, cache=cache)


def __getattr__(name: str):
    if name == "MODES":  # computed on access: a mode registered later is listed too
        return mode_names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
