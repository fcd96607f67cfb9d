"""Query engine: text query -> per-voxel scores and a boolean mask (methods.md §2-3.1).

Modes:

- ``threshold``: score = cos(f, t_q); mask = score >= threshold.
- ``vlmaps``: score = cos(f, t_q) - max_n cos(f, t_n) over the negatives ("other", or every label
  name plus "other"); mask = score > 0, then post-processing on the dense grid (closing, blur,
  threshold, dilation; in 3D, or top-down in 2D as the reference code does).
- ``segmentation``: predicted label = argmax over the label set (plus q if it is free text);
  mask = predicted == q; score = cos(f, t_q) - max over the other candidates.
- ``relevancy``: LERF-style r = min_n exp(s_q/T) / (exp(s_q/T) + exp(s_n/T)); mask = r >= cutoff.

Zero feature vectors have similarity 0 with everything and are never predicted as any label.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Sequence

import numpy as np
from scipy import ndimage

from .encoders import TextEncoder, check_compatible, check_texts, embed_texts
from .errors import LSMError
from .labels import UNLABELED, VOID
from .latent_map import LatentMap

MODES = ("threshold", "vlmaps", "segmentation", "relevancy")
Mode = Literal["threshold", "vlmaps", "segmentation", "relevancy"]
DEFAULT_RELEVANCY_NEGATIVES = ("object", "things", "stuff", "texture")
CROSS_3D = ndimage.generate_binary_structure(3, 1)  # 6-connected cross
CROSS_2D = ndimage.generate_binary_structure(2, 1)  # 4-connected cross


@dataclass
class PostProcess:
    """VLMaps post-processing steps (methods.md §2.2); each switchable."""

    where: Literal["3d", "topdown", "none"] = "3d"
    closing: bool = True
    closing_iterations: int = 3
    blur: bool = True
    sigma: float = 0.8
    truncate: float = 3.0
    threshold: bool = True
    dilation: bool = True
    dilation_iterations: int = 1

    @property
    def active(self) -> bool:
        """Whether the steps change a mask (top-down pooling always does)."""
        return self.where == "topdown" or (self.where == "3d" and (self.closing or self.blur or self.dilation))


@dataclass
class QueryResult:
    """Scores and mask of one query on one map."""

    text: str
    mode: str
    scores: np.ndarray  # (N,) float32; what it means depends on the mode (see ``score_name``)
    mask: np.ndarray  # (N,) bool
    score_name: str
    raw_mask: np.ndarray | None = None  # vlmaps: before post-processing
    predicted: np.ndarray | None = None  # segmentation: label id per voxel (-1 none, -2 the free-text query)
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def n_matches(self) -> int:
        return int(self.mask.sum())


def _check_encoder(m: LatentMap, encoder: TextEncoder, force: bool) -> None:
    check_compatible(m.meta.encoder, m.dim, encoder, force=force, map_name=str(m.path or m.name))


def label_candidates(m: LatentMap) -> tuple[list[int], list[str]]:
    """Ids and raw names of the label set without void/unlabeled (L' of methods.md §2.3)."""
    ls = m.label_set
    ids = ls.query_ids
    return ids, [ls.names[i] for i in ids]


def segment(m: LatentMap, encoder: TextEncoder, *, templates: str = "none", extra: Sequence[str] = (),
            force_encoder: bool = False, return_scores: bool = False):
    """Predicted label id per voxel: argmax over L' (plus ``extra`` free texts, ids -2, -3, ...).

    One GEMM for all candidates; the per-voxel norm does not change an argmax, so raw features
    are used directly. Zero feature vectors get -1 (no prediction).
    Returns ``pred`` (N,) int16, or ``(pred, cos)`` with cos (N, K) float32 if ``return_scores``.
    """
    _check_encoder(m, encoder, force_encoder)
    ids, names = label_candidates(m)
    texts = names + list(extra)
    cand_ids = np.array(ids + [-2 - k for k in range(len(extra))], dtype=np.int16)
    t = embed_texts(encoder, texts, templates)
    d = m.dot(t.T)
    pred = cand_ids[np.argmax(d, axis=1)]
    pred[m.norms == 0] = -1
    if return_scores:
        inv = np.where(m.norms > 0, 1.0 / np.maximum(m.norms, 1e-30), 0).astype(np.float32)
        return pred, d * inv[:, None]
    return pred


def _reach(pp: PostProcess) -> int:
    """How far (in cells) the enabled steps can move a mask's boundary, plus one."""
    radius = int(pp.truncate * pp.sigma + 0.5) if pp.blur else 0  # scipy's Gaussian kernel radius
    return (pp.closing_iterations if pp.closing else 0) + (pp.dilation_iterations if pp.dilation else 0) + radius + 1


def postprocess(m: LatentMap, mask: np.ndarray, pp: PostProcess) -> np.ndarray:
    """Apply the VLMaps post-processing to a voxel mask; returns the new mask on occupied voxels.

    3D: the steps run on the dense grid around the mask. Every step has a bounded reach, so the
    grid is the mask's bounding box grown by that reach (zeros beyond it): the result equals the
    steps on the map's whole bounding box padded so that closing is not eroded at its border
    (closing of X contains X), which tests check against scipy.ndimage. Top-down: the mask is
    pooled over height (OR per column), processed as an image and written back to every occupied
    voxel of each column (the reference code's ``postprocess=topdown``).
    """
    mask = np.asarray(mask, dtype=bool)
    if not pp.active:
        return mask.copy()
    if pp.where == "3d":
        if not mask.any():
            return mask.copy()
        reach = _reach(pp)
        sel = m.indices[mask]
        lo = sel.min(axis=0) - reach
        hi = sel.max(axis=0) + reach + 1
        g = np.zeros(tuple((hi - lo).tolist()), dtype=bool)
        loc = sel - lo
        g[loc[:, 0], loc[:, 1], loc[:, 2]] = True
        g = _grid_ops(g, pp)
        inside = np.all((m.indices >= lo) & (m.indices < hi), axis=1)
        out = np.zeros(m.n, dtype=bool)
        li = m.indices[inside] - lo
        out[inside] = g[li[:, 0], li[:, 1], li[:, 2]]
        return out
    if pp.where == "topdown":
        _, off = m.grid
        loc = m.indices - off
        shape2 = tuple(int(x) for x in loc[:, :2].max(axis=0) + 1)
        img = np.zeros(shape2, dtype=bool)
        np.logical_or.at(img, (loc[:, 0], loc[:, 1]), mask)
        reach = _reach(pp)
        out = _grid_ops(np.pad(img, reach), pp)[reach:-reach, reach:-reach]
        return out[loc[:, 0], loc[:, 1]]
    raise LSMError(f"unknown postprocess {pp.where!r}; expected 3d, topdown or none", field="postprocess")


def _dilate(a: np.ndarray) -> np.ndarray:
    """One binary dilation with the cross (6-connected in 3D, 4-connected in 2D); outside is False."""
    out = a.copy()
    for ax in range(a.ndim):
        lo = [slice(None)] * a.ndim
        hi = [slice(None)] * a.ndim
        lo[ax], hi[ax] = slice(1, None), slice(None, -1)
        out[tuple(lo)] |= a[tuple(hi)]
        out[tuple(hi)] |= a[tuple(lo)]
    return out


def _erode(a: np.ndarray) -> np.ndarray:
    """One binary erosion with the cross; cells beyond the array count as False (scipy's default)."""
    out = a.copy()
    for ax in range(a.ndim):
        lo = [slice(None)] * a.ndim
        hi = [slice(None)] * a.ndim
        lo[ax], hi[ax] = slice(1, None), slice(None, -1)
        out[tuple(lo)] &= a[tuple(hi)]
        out[tuple(hi)] &= a[tuple(lo)]
        edge = [slice(None)] * a.ndim
        for k in (0, -1):
            edge[ax] = k
            out[tuple(edge)] = False
    return out


def _grid_ops(g: np.ndarray, pp: PostProcess) -> np.ndarray:
    """Closing -> Gaussian blur -> > 0.5 -> dilation on a dense boolean grid whose mask lies at
    least ``_reach(pp)`` cells inside its border. Closing and dilation use the cross structuring
    element via array shifts (the same as scipy.ndimage's binary ops); the blur is
    scipy.ndimage.gaussian_filter."""
    if pp.closing:
        for _ in range(pp.closing_iterations):
            g = _dilate(g)
        for _ in range(pp.closing_iterations):
            g = _erode(g)
    if pp.blur:
        b = ndimage.gaussian_filter(g.astype(np.float32), sigma=pp.sigma, truncate=pp.truncate)
        g = b > 0.5 if pp.threshold else b > 0
    if pp.dilation:
        for _ in range(pp.dilation_iterations):
            g = _dilate(g)
    return g


def run_query(m: LatentMap, text: str, encoder: TextEncoder, *, mode: Mode = "threshold",
              templates: str = "none", threshold: float = 0.25, negatives: str | Sequence[str] = "other",
              postprocess_opts: PostProcess | None = None, relevancy_negatives: Sequence[str] = DEFAULT_RELEVANCY_NEGATIVES,
              temperature: float = 0.1, cutoff: float = 0.5, force_encoder: bool = False) -> QueryResult:
    """Run one text query on map ``m``; see the module docstring for the modes."""
    (text,) = check_texts([text])
    _check_encoder(m, encoder, force_encoder)
    if mode not in MODES:
        raise LSMError(f"unknown mode {mode!r}; expected one of {', '.join(MODES)}", field="mode")
    opts: dict[str, Any] = {"templates": templates}

    if mode == "threshold":
        if not np.isfinite(threshold):
            raise LSMError("threshold must be a finite number", field="threshold")
        tq = embed_texts(encoder, [text], templates)[0]
        s = m.cosine(tq)
        opts["threshold"] = float(threshold)
        return QueryResult(text, mode, s, s >= threshold, "cosine similarity", options=opts)

    if mode == "vlmaps":
        pp = postprocess_opts or PostProcess()
        if negatives == "other":
            tq, to = embed_texts(encoder, [text, "other"], templates)
            # cos(f,q) > cos(f,o)  <=>  f.(q - o) > 0 : one matrix-vector product on raw features
            d = m.dot(tq - to)
            inv = np.where(m.norms > 0, 1.0 / np.maximum(m.norms, 1e-30), 0).astype(np.float32)
            s = d * inv
            raw = d > 0
        elif negatives == "labels":
            lab = m.label_set.find(text)
            neg = [n for i, n in zip(*label_candidates(m)) if i != lab] + ["other"]
            t = embed_texts(encoder, [text] + neg, templates)
            c = m.cosine(t.T)
            s = c[:, 0] - c[:, 1:].max(axis=1)
            raw = s > 0  # argmax is q (ties are not q)
        else:
            raise LSMError(f"unknown negatives {negatives!r}; expected 'other' or 'labels'", field="negatives")
        raw &= m.norms > 0
        mask = postprocess(m, raw, pp)
        opts.update(negatives=negatives, postprocess=pp.__dict__.copy())
        return QueryResult(text, mode, s.astype(np.float32), mask, "cos(q) - max cos(negatives)",
                           raw_mask=raw, options=opts)

    if mode == "segmentation":
        lab = m.label_set.find(text)
        extra = [] if lab is not None and lab not in (VOID, UNLABELED) else [text]
        pred, cos = segment(m, encoder, templates=templates, extra=extra, force_encoder=True, return_scores=True)
        ids, _ = label_candidates(m)
        col = ids.index(lab) if not extra else cos.shape[1] - 1
        target = lab if not extra else -2
        others = np.delete(cos, col, axis=1)
        s = cos[:, col] - others.max(axis=1)
        return QueryResult(text, mode, s.astype(np.float32), pred == target, "cos(q) - max cos(other labels)",
                           predicted=pred, options=opts)

    # relevancy
    negs = check_texts(list(relevancy_negatives)) if relevancy_negatives else []
    if not negs:
        raise LSMError("relevancy needs at least one negative phrase", field="relevancy_negatives")
    if not (temperature > 0):
        raise LSMError("temperature must be > 0", field="temperature")
    t = embed_texts(encoder, [text] + negs, templates)
    c = m.cosine(t.T)
    # min_n sigmoid((s_q - s_n)/T) = sigmoid((s_q - max_n s_n)/T)
    z = (c[:, 0] - c[:, 1:].max(axis=1)) / temperature
    r = (1.0 / (1.0 + np.exp(-z.astype(np.float64)))).astype(np.float32)
    opts.update(relevancy_negatives=negs, temperature=float(temperature), cutoff=float(cutoff))
    return QueryResult(text, mode, r, (r >= cutoff) & (m.norms > 0), "relevancy", options=opts)


def truth_mask(m: LatentMap, labels: Sequence[str | int], *, include_void: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth of a query given as a set of labels (names or ids).

    Returns ``(truth, evaluated)``: truth = label in the set; evaluated excludes void and
    unlabeled voxels unless ``include_void`` (then they count as negatives).
    """
    if m.labels is None:
        raise LSMError("the map has no ground-truth labels", path=m.path, field="labels")
    ls = m.label_set
    ids = []
    for lab in labels:
        if isinstance(lab, (int, np.integer)):
            if not 0 <= int(lab) < len(ls):
                raise LSMError(f"label id {lab} out of range 0..{len(ls) - 1}", field="gt")
            ids.append(int(lab))
        else:
            ids.append(ls.id_of(lab))
    if not ids:
        raise LSMError("empty ground-truth label set", field="gt")
    truth = np.isin(m.labels, ids)
    evaluated = np.ones(m.n, bool) if include_void else ~np.isin(m.labels, [VOID, UNLABELED])
    return truth & evaluated, evaluated


def default_truth(m: LatentMap, text: str) -> list[int] | None:
    """The GT label set of a query that is a label name, else None."""
    lab = m.label_set.find(text)
    return None if lab is None or lab in (VOID, UNLABELED) else [lab]
