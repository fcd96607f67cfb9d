"""The registry of query modes: one :class:`QueryMode` entry per mode (the entries themselves are
in backend/query/modes.py). ``mode_names()`` and everything derived from it (``MODES``, the schema,
the CLI choices, the page's mode menu) read this registry, so a new mode is one
:func:`register_mode` call.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..encoders import TextEncoder, check_compatible, check_texts
from ..errors import LSMError
from ..latent_map import LatentMap
from .options import OPTIONS, option


@dataclass
class QueryResult:
    """Scores and mask of one query on one map.

    ``scores`` may be given as a function: it is then called (once, thread-safely) when the scores
    are first read, so a caller that needs the mask and counts only never pays for the full product
    the scores need (the masks of the fast path, backend/query/fastpath.py, docs/methods.md §2.5).
    """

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


def _get_scores(self) -> np.ndarray:
    s = self.__dict__["_scores"]
    if callable(s):
        with self.__dict__["_scores_lock"]:  # one lock per result: a lazy score may read another result's
            s = self.__dict__["_scores"]
            if callable(s):
                s = self.__dict__["_scores"] = np.asarray(s(), dtype=np.float32)
    return s


def _set_scores(self, value) -> None:
    if callable(value):
        self.__dict__["_scores_lock"] = threading.Lock()
        self.__dict__["_scores"] = value
    else:
        self.__dict__["_scores"] = np.asarray(value, dtype=np.float32)


QueryResult.scores = property(_get_scores, _set_scores, doc="(N,) float32 scores, computed when first read")


@dataclass(frozen=True)
class Scored:
    """What a mode computes: per-voxel ``scores`` (an array, or a function computing it when first
    read), the ``mask``, and mode-specific extras."""

    scores: np.ndarray
    mask: np.ndarray
    raw_mask: np.ndarray | None = None
    predicted: np.ndarray | None = None


@dataclass(frozen=True)
class QueryMode:
    """One query mode.

    - ``name``, ``title``, ``help``: how the CLI and the page name and explain it.
    - ``options``: the schema names of the :class:`QueryParams` options it reads (the page shows
      exactly these; the CLI marks their flags with the mode's name).
    - ``score_name``: what its scores are.
    - ``compute(m, text, encoder, params, cache) -> Scored``: text already checked, encoder
      already compatible with the map; ``cache`` a SegmentationCache or None.
    - ``movable`` / ``mask_at``: the option that moves the mask without new scores (a threshold)
      and ``mask_at(scores, value, m) -> mask``, the same formula ``compute`` uses.
    - ``prepare(m, encoder, params, texts, cache)``: optional work shared by the queries ``texts``
      of one map, done once before them (segmentation: segment the map into ``cache``).
    """

    name: str
    title: str
    help: str
    options: tuple[str, ...]
    score_name: str
    compute: Callable[..., Scored]
    movable: str | None = None
    mask_at: Callable[[np.ndarray, float, LatentMap], np.ndarray] | None = None
    prepare: Callable[..., None] | None = None

    def __post_init__(self):
        if (self.movable is None) != (self.mask_at is None):
            raise ValueError(f"mode {self.name}: movable and mask_at go together")
        if self.movable is not None and self.movable not in self.options:
            raise ValueError(f"mode {self.name}: the movable option {self.movable!r} is not one of its options")

    def run(self, m: LatentMap, params, encoder: TextEncoder, *, force_encoder: bool = False,
            cache=None) -> QueryResult:
        """Run ``params`` (a QueryParams whose mode is this one) on map ``m``."""
        if params.mode != self.name:
            raise LSMError(f"parameters of mode {params.mode!r} given to mode {self.name!r}", field="mode")
        (text,) = check_texts([params.text])
        check_compatible(m.meta.encoder, m.dim, encoder, force=force_encoder, map_name=str(m.path or m.name))
        out = self.compute(m, text, encoder, params, cache)
        return QueryResult(text, self.name, out.scores, out.mask, self.score_name,
                           raw_mask=out.raw_mask, predicted=out.predicted, options=params.options_of(self.options))

    def prepare_map(self, m: LatentMap, params, encoder: TextEncoder, texts, *, cache=None) -> None:
        """Do the per-map work this mode's queries ``texts`` share (nothing for most modes)."""
        if self.prepare is not None:
            self.prepare(m, encoder, params, list(texts), cache)

    def remask(self, result: QueryResult, value: float, m: LatentMap) -> np.ndarray:
        """The mask of ``result`` with the movable option at ``value`` (no new scores)."""
        if self.movable is None:
            movable = ", ".join(d.name for d in modes() if d.movable) or "none"
            raise LSMError(f"the {self.name} mode has no threshold to move (modes that have one: {movable})",
                           field="mode")
        return self.mask_at(result.scores, option(self.movable).check(value), m)

    def to_dict(self) -> dict:
        """The schema entry of this mode."""
        return {"name": self.name, "title": self.title, "help": self.help, "options": list(self.options),
                "movable": self.movable, "score_name": self.score_name}


_LOCK = threading.Lock()
_REGISTRY: dict[str, QueryMode] = {}


def register_mode(mode: QueryMode) -> QueryMode:
    """Add ``mode`` (its options must be known options); returns it. A name is registered once."""
    known = [o.name for o in OPTIONS]
    unknown = [o for o in mode.options if o not in known]
    if unknown:
        raise ValueError(f"mode {mode.name}: unknown options {unknown}; expected some of {known}")
    with _LOCK:
        if mode.name in _REGISTRY:
            raise ValueError(f"mode {mode.name!r} is already registered")
        _REGISTRY[mode.name] = mode
    return mode


def unregister_mode(name: str) -> None:
    """Remove a registered mode (for tests that register a temporary one)."""
    with _LOCK:
        _REGISTRY.pop(name, None)


def modes() -> tuple[QueryMode, ...]:
    """Every registered mode, in registration order."""
    with _LOCK:
        return tuple(_REGISTRY.values())


def mode_names() -> tuple[str, ...]:
    """The names of the registered modes, in registration order."""
    return tuple(d.name for d in modes())


def get_mode(name: str) -> QueryMode:
    """The registered mode ``name``; :class:`LSMError` (field ``mode``) naming the known ones otherwise."""
    with _LOCK:
        mode = _REGISTRY.get(name) if isinstance(name, str) else None
    if mode is None:
        raise LSMError(f"unknown mode {name!r}; expected one of {', '.join(mode_names())}", field="mode")
    return mode
