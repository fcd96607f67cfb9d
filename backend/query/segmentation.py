"""Open-vocabulary segmentation of a map (methods.md §2.3) and the cache of it.

The predicted labels do not depend on the query when the query is a candidate label name (argmax
over the candidate set: L' by default, all 42 ids as the reference code), so a map is segmented once
per (encoder, template set, candidate set) and every label query is a comparison:
:class:`SegmentationCache`, used by ``lsm eval`` and the dashboard. Free-text queries add
themselves as a candidate and are segmented on their own.
"""

from __future__ import annotations

import threading
import weakref
from collections import OrderedDict
from typing import Sequence

import numpy as np

from ..encoders import TextEncoder, cache_id, check_compatible, check_texts, embed_texts
from ..labels import candidate_ids
from ..latent_map import LatentMap
from .fastpath import applies as fast_applies, argmax_columns
from .registry import QueryResult

SCORE_NAME = "cos(q) - max cos(other labels)"


def label_candidates(m: LatentMap, candidates: str = "mpcat40") -> tuple[list[int], list[str]]:
    """Ids and raw names of a candidate label set (default L' of methods.md §2.3: no void/unlabeled)."""
    ls = m.label_set
    ids = candidate_ids(ls, candidates)
    return ids, [ls.names[i] for i in ids]


def label_of(m: LatentMap, text: str, candidates: str = "mpcat40") -> int | None:
    """The id of ``text`` when it is a label name of the candidate set, else None (free text, or a
    label that is not a candidate)."""
    lab = m.label_set.find(text)
    return lab if lab is not None and lab in candidate_ids(m.label_set, candidates) else None


def segment(m: LatentMap, encoder: TextEncoder, *, templates: str = "none", extra: Sequence[str] = (),
            candidates: str = "mpcat40", force_encoder: bool = False, return_scores: bool = False):
    """Predicted label id per voxel: argmax over the ``candidates`` (plus ``extra`` free texts, ids
    -2, -3, ...; ties go to the first candidate, as numpy's argmax).

    One GEMM for all candidates; the per-voxel norm does not change an argmax, so raw features
    are used directly. Zero feature vectors get -1 (no prediction).
    Returns ``pred`` (N,) int16, or ``(pred, cos)`` with cos (N, K) float32 if ``return_scores``.
    """
    check_compatible(m.meta.encoder, m.dim, encoder, force=force_encoder, map_name=str(m.path or m.name))
    ids, names = label_candidates(m, candidates)
    texts = names + list(extra)
    cand_ids = np.array(ids + [-2 - k for k in range(len(extra))], dtype=np.int16)
    t = embed_texts(encoder, texts, templates)
    if not return_scores and fast_applies(m, len(texts)):  # the same argmax (docs/methods.md §2.5)
        pred = cand_ids[argmax_columns(m, t.T)]
        pred[m.norms == 0] = -1
        return pred
    d = m.dot(t.T)
    pred = cand_ids[np.argmax(d, axis=1)]
    pred[m.norms == 0] = -1
    if return_scores:
        return pred, d * m.inv_norms[:, None]
    return pred


class _Entry:
    """One map's segmentation: predictions (from the fast path where it applies) and, when a score
    is first read, the cosines per candidate (K, N; a row per label, so a query reads one
    contiguous row) and the best two cosines of every voxel, so a query's score is one comparison
    per voxel."""

    def __init__(self, m: LatentMap, pred: np.ndarray, cosines):
        self.map_ref = weakref.ref(m)
        self.pred = pred
        self._cosines = cosines  # () -> (N, K) float32 cosines, called once
        self._cos_t: np.ndarray | None = None
        self.top: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.lock = threading.Lock()

    @property
    def cos_t(self) -> np.ndarray:
        with self.lock:
            if self._cos_t is None:
                self._cos_t = np.ascontiguousarray(self._cosines().T)
                self._cosines = None
            return self._cos_t

    def best_two(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(argmax, best, second best) cosine of every voxel over the candidates."""
        c = self.cos_t
        with self.lock:
            if self.top is None:
                best = c[0].copy()
                second = np.full_like(best, -np.inf)
                for row in c[1:]:
                    np.maximum(second, np.minimum(best, row), out=second)
                    np.maximum(best, row, out=best)
                self.top = (np.argmax(c, axis=0), best, second)
            return self.top

    def scores(self, col: int) -> np.ndarray:
        """cos(q) - max cos(other candidates) of candidate ``col`` (float32 like the cosines)."""
        arg1, best1, best2 = self.best_two()
        return self.cos_t[col] - np.where(arg1 == col, best2, best1)


class SegmentationCache:
    """Thread-safe LRU of map segmentations keyed by (map, encoder id, template set, candidate set).

    :meth:`query` answers a label-name query in segmentation mode from the cached segmentation
    (the same result as running the mode: same ``segment`` call, same scores, computed by the
    full product when first read) and returns None
    for free text; :meth:`predicted` gives the predicted label of every voxel. A map is held by
    a weak reference: a map that is gone is never mistaken for a new one at the same address.
    """

    def __init__(self, max_entries: int = 4):
        self.max_entries = max(1, int(max_entries))
        self._entries: OrderedDict[tuple, _Entry] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()

    def _entry(self, m: LatentMap, encoder: TextEncoder, templates: str, candidates: str) -> _Entry:
        key = (id(m), cache_id(encoder), templates, candidates)
        with self._lock:
            hit = self._entries.get(key)
            if hit is not None and hit.map_ref() is m:
                self._entries.move_to_end(key)
                return hit
        # the encoder's id is the caller's check (a mode checks it); the dimension is checked here
        pred = segment(m, encoder, templates=templates, candidates=candidates, force_encoder=True)
        ref = weakref.ref(m)  # the entry must not keep its map alive

        def cosines() -> np.ndarray:
            return segment(ref(), encoder, templates=templates, candidates=candidates, force_encoder=True,
                           return_scores=True)[1]
        entry = _Entry(m, pred, cosines)
        with self._lock:
            self._entries[key] = entry
            self._entries.move_to_end(key)
            while len(self._entries) > self.max_entries:
                self._entries.popitem(last=False)
        return entry

    def predicted(self, m: LatentMap, encoder: TextEncoder, templates: str = "none",
                  candidates: str = "mpcat40") -> np.ndarray:
        """(N,) int16 predicted label id of every voxel (-1: zero feature vector)."""
        return self._entry(m, encoder, templates, candidates).pred

    def query(self, m: LatentMap, text: str, encoder: TextEncoder, templates: str = "none",
              candidates: str = "mpcat40") -> QueryResult | None:
        """The segmentation-mode result of a candidate label-name query, or None when ``text`` is
        not a candidate (free text, or a label outside the candidate set)."""
        (text,) = check_texts([text])
        lab = label_of(m, text, candidates)
        if lab is None:
            return None
        entry = self._entry(m, encoder, templates, candidates)
        col = label_candidates(m, candidates)[0].index(lab)
        return QueryResult(text, "segmentation", lambda: entry.scores(col), entry.pred == lab, SCORE_NAME,
                           predicted=entry.pred,
                           options={"templates": templates, "candidates": candidates})
