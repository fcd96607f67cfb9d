"""Ground truth of a query (methods.md §3.2): which voxels should match, which are evaluated.

:class:`TruthParams` says where the truth comes from (``auto``: the query's own label when the
text is a label name; ``labels``: a given label set; ``none``), :func:`resolve_truth` turns it
into masks on one map.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import LSMError
from ..labels import UNLABELED, VOID
from ..latent_map import LatentMap
from .options import TRUTH_OPTIONS, check_known, flatten, option

GT = "gt."  # schema names of the truth options start with this


@dataclass(frozen=True)
class TruthParams:
    """Where the ground truth of a query comes from (schema names ``gt.mode``, ``gt.labels``,
    ``gt.include_void``); checked on construction like :class:`~backend.query.QueryParams`."""

    mode: str = option("gt.mode").default
    labels: tuple[str, ...] = option("gt.labels").default
    include_void: bool = option("gt.include_void").default

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Check (and normalise) every value; raises :class:`LSMError` naming the option."""
        for o in TRUTH_OPTIONS:
            object.__setattr__(self, o.key, o.check(getattr(self, o.key)))
        if self.mode == "labels" and not self.labels:
            raise LSMError("ground truth 'labels' needs at least one label", field="gt.labels")

    def to_dict(self) -> dict:
        return {"mode": self.mode, "labels": list(self.labels), "include_void": self.include_void}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> "TruthParams":
        """From a :meth:`to_dict`-shaped mapping (keys without the ``gt.`` prefix); None or missing
        keys take the defaults; an unknown key is an :class:`LSMError` naming it."""
        flat = flatten(d or {}, what="gt")
        check_known(flat, [o.key for o in TRUTH_OPTIONS], what="ground-truth", prefix=GT)
        return cls(**{k: v for k, v in flat.items() if v is not None})

    def replace(self, **kw) -> "TruthParams":
        return replace(self, **kw)


@dataclass(frozen=True)
class Truth:
    """Ground truth of one query on one map: ``truth`` and ``evaluated`` (N,) bool masks, and the
    label ids of the truth set."""

    truth: np.ndarray
    evaluated: np.ndarray
    label_ids: tuple[int, ...]


def _label_ids(m: LatentMap, labels: Sequence[str | int]) -> list[int]:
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
    return ids


def truth_mask(m: LatentMap, labels: Sequence[str | int], *,
               include_void: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth of a query given as a set of labels (names or ids).

    Returns ``(truth, evaluated)``: truth = label in the set; evaluated excludes void and
    unlabeled voxels unless ``include_void`` (then they count as negatives).
    """
    if m.labels is None:
        raise LSMError("the map has no ground-truth labels", path=m.path, field="labels")
    ids = _label_ids(m, labels)
    truth = np.isin(m.labels, ids)
    evaluated = np.ones(m.n, bool) if include_void else ~np.isin(m.labels, [VOID, UNLABELED])
    return truth & evaluated, evaluated


def default_truth(m: LatentMap, text: str) -> list[int] | None:
    """The GT label set of a query that is a label name, else None."""
    lab = m.label_set.find(text)
    return None if lab is None or lab in (VOID, UNLABELED) else [lab]


def resolve_truth(m: LatentMap, text: str, tp: TruthParams | None = None) -> Truth | None:
    """The ground truth of query ``text`` on ``m`` under ``tp`` (default: auto), or None when
    there is none: mode ``none``, a map without labels, or (auto) a text that is not a label name."""
    tp = tp or TruthParams()
    if tp.mode == "none" or m.labels is None:
        return None
    ids = default_truth(m, text) if tp.mode == "auto" else _label_ids(m, tp.labels)
    if not ids:
        return None
    truth, evaluated = truth_mask(m, ids, include_void=tp.include_void)
    return Truth(truth, evaluated, tuple(ids))
