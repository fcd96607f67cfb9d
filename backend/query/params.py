"""The parameters of a query: :class:`QueryParams` (+ :class:`PostProcess`) and :func:`query_schema`.

One schema for every front end: the CLI flags, the server's request model and the page's option
widgets are generated from :func:`query_schema` (the modes of the registry and the options of
backend/query/options.py); a request body or a share link is read with
:meth:`QueryParams.from_dict`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

from ..encoders import MAX_TEXT_CHARS
from ..errors import LSMError
from .options import (CLOSING_ITERATIONS, DILATION_ITERATIONS, OPTIONS, POSTPROCESS_OPTIONS, SIGMA, TRUNCATE,
                      TRUTH_OPTIONS, Option, check_known, flatten, option)
from .registry import get_mode, modes

DEFAULT_MODE = "segmentation"  # an informative first picture (issue 8 §3: vlmaps against "other" is not)
PP = "postprocess."  # schema names of the PostProcess options start with this


@dataclass(frozen=True)
class PostProcess:
    """VLMaps post-processing steps (methods.md §2.2): where they run (``where``), which are switched
    on, and their sizes. ``3d`` takes the sizes in metres (``closing_m``, ``sigma_m``,
    ``dilation_m``; converted to each map's cells by :meth:`in_cells`); ``3d-dense`` and
    ``topdown`` keep the reference code's fixed sizes in cells (``closing_iterations``, ``sigma``,
    ``dilation_iterations``). ``truncate`` (kernel radius in sigmas) is shared."""

    where: str = option("postprocess.where").default
    topdown_pad: bool = option("postprocess.topdown_pad").default
    closing: bool = option("postprocess.closing").default
    closing_m: float = option("postprocess.closing_m").default
    blur: bool = option("postprocess.blur").default
    sigma_m: float = option("postprocess.sigma_m").default
    threshold: bool = option("postprocess.threshold").default
    dilation: bool = option("postprocess.dilation").default
    dilation_m: float = option("postprocess.dilation_m").default
    closing_iterations: int = CLOSING_ITERATIONS
    sigma: float = SIGMA
    truncate: float = TRUNCATE
    dilation_iterations: int = DILATION_ITERATIONS

    def __post_init__(self):
        for name in POSTPROCESS_OPTIONS:
            o = option(name)
            object.__setattr__(self, o.key, o.check(getattr(self, o.key)))

    @property
    def active(self) -> bool:
        """Whether the steps change a mask (top-down pooling always does)."""
        return self.where == "topdown" or (self.where in ("3d", "3d-dense")
                                           and (self.closing or self.blur or self.dilation))

    def in_cells(self, cell_size: float) -> "Steps":
        """The step sizes on a map of ``cell_size`` metres (methods.md §2.2). ``3d``: closing and
        dilation iterations = size / cell size rounded to the nearest whole number, halves up (a
        relative 1e-9 guards against 0.15 / 0.05 = 2.9999999999999996); sigma = sigma_m / cell size,
        not rounded. ``3d-dense``, ``topdown``: the fixed cells. Switched-off steps have size 0."""
        if self.where == "3d":
            kc, sigma, kd = _whole(self.closing_m / cell_size), self.sigma_m / cell_size, _whole(
                self.dilation_m / cell_size)
        else:
            kc, sigma, kd = self.closing_iterations, self.sigma, self.dilation_iterations
        sigma = float(sigma) if self.blur else 0.0
        return Steps(closing=int(kc) if self.closing else 0, sigma=sigma,
                     radius=int(self.truncate * sigma + 0.5) if self.blur else 0,  # scipy's kernel radius
                     threshold=self.threshold, dilation=int(kd) if self.dilation else 0)

    def to_dict(self) -> dict:
        """The options (switches and sizes in metres; the fixed sizes in cells are not options)."""
        return {option(name).key: getattr(self, option(name).key) for name in POSTPROCESS_OPTIONS}


def _whole(cells: float) -> int:
    """``cells`` rounded to the nearest whole number, halves up, with a 1e-9 relative guard."""
    return int(math.floor(cells * (1 + 1e-9) + 0.5))


@dataclass(frozen=True)
class Steps:
    """Post-processing step sizes in cells of one map (:meth:`PostProcess.in_cells`): closing and
    dilation iterations, the blur's sigma and kernel radius (0: that step is off), and whether the
    blurred mask is thresholded at 0.5 (else > 0)."""

    closing: int
    sigma: float
    radius: int
    threshold: bool
    dilation: int

    @property
    def reach(self) -> int:
        """How far (cells, Chebyshev) from the mask a voxel can matter: closing looks one cell past
        its iterations, the normalised blur reads a kernel radius around each voxel it writes,
        dilation grows the result."""
        return (self.closing + 1 if self.closing else 0) + 2 * self.radius + self.dilation


@dataclass(frozen=True)
class QueryParams:
    """Everything that defines a query: the text, the mode and every mode's options.

    Values are checked on construction (:class:`LSMError` whose ``field`` is the option's schema
    name); lists become tuples, so params are hashable and can key caches. Each mode reads the
    options its registry entry lists (``get_mode(mode).options``); the others are kept, so a page
    can switch modes without losing them.
    """

    text: str = ""
    mode: str = DEFAULT_MODE
    templates: str = option("templates").default
    threshold: float = option("threshold").default
    negatives: str = option("negatives").default
    candidates: str = option("candidates").default
    unlisted: str = option("unlisted").default
    similarity: str = option("similarity").default
    postprocess: PostProcess = PostProcess()
    relevancy_negatives: tuple[str, ...] = option("relevancy_negatives").default
    temperature: float = option("temperature").default
    cutoff: float = option("cutoff").default

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Check (and normalise) every value; raises :class:`LSMError` naming the option."""
        if not isinstance(self.text, str):
            raise LSMError(f"expected the query text as a string, got {type(self.text).__name__}", field="text")
        get_mode(self.mode)
        if not isinstance(self.postprocess, PostProcess):
            raise LSMError(f"expected PostProcess options, got {type(self.postprocess).__name__}", field="postprocess")
        for o in OPTIONS:
            if not o.name.startswith(PP):
                object.__setattr__(self, o.key, o.check(getattr(self, o.key)))

    def value(self, name: str) -> Any:
        """The value of the option of schema name ``name`` (``postprocess.closing`` is nested)."""
        if name.startswith(PP):
            return getattr(self.postprocess, name[len(PP):])
        return getattr(self, name)

    def options_of(self, names) -> dict[str, Any]:
        """The options ``names`` as a JSON-able dict (``postprocess.*`` nested, tuples as lists)."""
        out: dict[str, Any] = {}
        for name in names:
            v = self.value(name)
            v = list(v) if isinstance(v, tuple) else v
            if name.startswith(PP):
                out.setdefault("postprocess", {})[name[len(PP):]] = v
            else:
                out[name] = v
        return out

    def to_dict(self) -> dict:
        """Every field as JSON: ``{"text", "mode", ..., "postprocess": {...}, ...}``."""
        return {"text": self.text, "mode": self.mode, **self.options_of(o.name for o in OPTIONS)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "QueryParams":
        """Params from a :meth:`to_dict`-shaped mapping (dotted names such as ``postprocess.closing``
        are accepted too). Missing keys and None take the defaults; an unknown key is an
        :class:`LSMError` naming it."""
        flat = flatten(d, what="query", groups={"postprocess"})
        check_known(flat, ["text", "mode"] + [o.name for o in OPTIONS], what="query")
        kw = {o.key: flat.get(o.name) for o in OPTIONS if not o.name.startswith(PP)}
        kw = {k: v for k, v in kw.items() if v is not None}
        pp = PostProcess(**{o.key: flat.get(o.name) for o in OPTIONS if o.name.startswith(PP)})
        text = flat.get("text")
        return cls(text="" if text is None else text, mode=flat.get("mode") or DEFAULT_MODE, postprocess=pp, **kw)

    def replace(self, **kw) -> "QueryParams":
        """A copy with fields replaced (checked); dotted names (``**{"postprocess.blur": False}``)
        replace one post-processing switch."""
        pp = {k[len(PP):]: kw.pop(k) for k in [k for k in kw if k.startswith(PP)]}
        if pp:
            kw["postprocess"] = dataclasses.replace(kw.get("postprocess", self.postprocess), **pp)
        try:
            return dataclasses.replace(self, **kw)
        except TypeError as e:  # an unknown field name
            raise LSMError(f"unknown query option ({e})", field=next(iter(kw), None)) from None

    def options_key(self) -> tuple:
        """A hashable key of everything but the text (results of other texts with the same options)."""
        return (self.mode,) + tuple(self.value(o.name) for o in OPTIONS)


def query_schema() -> dict:
    """The JSON-able schema of queries: modes (from the registry), options, ground-truth options.

    ``{"default_mode", "text": {...}, "modes": [{"name", "title", "help", "options", "movable",
    "score_name"}], "options": [Option.to_dict()...], "truth": [...]}``. Dotted option names are
    nested (``postprocess.closing`` is ``QueryParams.postprocess.closing``; ``gt.*`` are the
    fields of :class:`~backend.query.truth.TruthParams`).
    """
    return {"default_mode": DEFAULT_MODE,
            "text": {"name": "text", "type": "text", "title": "Query", "max_length": MAX_TEXT_CHARS,
                     "help": "the query, e.g. 'sofa' or 'place to sit'"},
            "modes": [mode.to_dict() for mode in modes()],
            "options": [o.to_dict() for o in OPTIONS],
            "truth": [o.to_dict() for o in TRUTH_OPTIONS]}


__all__ = ["DEFAULT_MODE", "Option", "OPTIONS", "TRUTH_OPTIONS", "PostProcess", "QueryParams", "Steps", "option",
           "query_schema"]
