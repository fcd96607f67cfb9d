"""The query options, each described once: type, default, range, help (methods.md §2).

:data:`OPTIONS` are the options of :class:`backend.query.QueryParams` (the modes' parameters),
:data:`TRUTH_OPTIONS` those of :class:`backend.query.TruthParams` (the ground truth of a query).
The dataclasses take their defaults from here; the JSON schema (``query_schema()``), the CLI
flags (app/commands/params.py), the server's request model and the page's widgets are generated
from these entries, and ``from_dict`` / ``validate`` check values with :meth:`Option.check`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..encoders import check_texts
from ..errors import LSMError
from ..labels import CANDIDATE_SETS, template_sets

TYPES = ("choice", "float", "bool", "texts")


@dataclass(frozen=True)
class Option:
    """One option: ``name`` (dotted when nested: ``postprocess.closing``), ``type`` (one of
    :data:`TYPES`), ``default``, ``title`` and ``help`` (shown by the CLI and the page).

    - ``choice``: ``choices`` lists the accepted strings.
    - ``float``: ``min`` / ``max`` (inclusive), ``min_exclusive`` (value must be above it), ``step``
      (a slider's step on the page).
    - ``texts``: a list of phrases (each checked like a query), ``min_items`` .. ``max_items``.
    - ``cli``: the CLI spelling without ``--`` when it differs from the name (for a bool whose
      default is True the flag is ``--no-<cli>``).
    """

    name: str
    type: str
    default: Any
    title: str
    help: str
    choices: tuple[str, ...] | None = None
    min: float | None = None
    max: float | None = None
    min_exclusive: float | None = None
    step: float | None = None
    min_items: int | None = None
    max_items: int | None = None
    cli: str | None = None

    def __post_init__(self):
        if self.type not in TYPES:
            raise ValueError(f"option {self.name}: unknown type {self.type!r}")

    @property
    def key(self) -> str:
        """The field name inside its dataclass (the last part of a dotted name)."""
        return self.name.rpartition(".")[2]

    def range_text(self) -> str:
        """The accepted values in words, e.g. ``in [-1, 1]`` or ``one of none, openscene, vlmaps``."""
        if self.type == "choice":
            return f"one of {', '.join(self.choices or ())}"
        if self.type == "float":
            lo = (f"({self.min_exclusive:g}" if self.min_exclusive is not None else
                  f"[{self.min:g}" if self.min is not None else "(-inf")
            hi = f"{self.max:g}]" if self.max is not None else "inf)"
            return f"in {lo}, {hi}"
        if self.type == "texts":
            return f"{self.min_items or 0} to {self.max_items} phrases" if self.max_items else "phrases"
        return "true or false"

    def check(self, value: Any) -> Any:
        """``value`` normalised (tuples for texts, float for numbers); None gives the default.

        Raises :class:`LSMError` with ``field`` = the option name when the value is not accepted.
        """
        if value is None:
            return self.default
        bad = LSMError(f"expected {self.range_text()}, got {value!r}", field=self.name)
        if self.type == "choice":
            if not isinstance(value, str) or value not in (self.choices or ()):
                raise bad
            return value
        if self.type == "bool":
            if not isinstance(value, (bool, np.bool_)):
                raise bad
            return bool(value)
        if self.type == "float":
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise bad
            v = float(value)
            if not math.isfinite(v):
                raise LSMError(f"expected a finite number {self.range_text()}, got {value!r}", field=self.name)
            if ((self.min is not None and v < self.min) or (self.max is not None and v > self.max)
                    or (self.min_exclusive is not None and v <= self.min_exclusive)):
                raise bad
            return v
        # texts: a list of phrases, or one comma-separated string (as on the command line)
        if isinstance(value, str):
            value = [t for t in (s.strip() for s in value.split(",")) if t]
        if not isinstance(value, (list, tuple)):
            raise bad
        if not all(isinstance(t, str) for t in value):
            raise LSMError(f"expected a list of phrases, got {value!r}", field=self.name)
        try:
            texts = tuple(check_texts(list(value))) if value else ()
        except LSMError as e:
            raise LSMError(e.detail, field=self.name) from None
        if self.min_items is not None and len(texts) < self.min_items:
            raise LSMError(f"expected at least {self.min_items} phrase(s), got {len(texts)}", field=self.name)
        if self.max_items is not None and len(texts) > self.max_items:
            raise LSMError(f"expected at most {self.max_items} phrases, got {len(texts)}", field=self.name)
        return texts

    def to_dict(self) -> dict:
        """The JSON schema entry (fields that are not set are left out)."""
        d: dict[str, Any] = {"name": self.name, "title": self.title, "type": self.type,
                             "default": list(self.default) if isinstance(self.default, tuple) else self.default,
                             "help": self.help}
        for k in ("choices", "min", "max", "min_exclusive", "step", "min_items", "max_items", "cli"):
            v = getattr(self, k)
            if v is not None:
                d[k] = list(v) if isinstance(v, tuple) else v
        return d


def flatten(d: Mapping, *, what: str, groups: set[str] = frozenset()) -> dict[str, Any]:
    """A nested mapping as dotted names: ``{"postprocess": {"closing": False}}`` ->
    ``{"postprocess.closing": False}``. Dotted keys are accepted as they are; a group given as
    None (``"postprocess": None``) means its defaults. ``what`` names the mapping in errors."""
    if not isinstance(d, Mapping):
        raise LSMError(f"expected an object of {what} options, got {type(d).__name__}", field=what)
    out: dict[str, Any] = {}
    for k, v in d.items():
        if not isinstance(k, str):
            raise LSMError(f"option names are strings, got {k!r}", field=what)
        if isinstance(v, Mapping):
            for kk, vv in flatten(v, what=f"{what}.{k}").items():
                out[f"{k}.{kk}"] = vv
        elif v is None and k in groups:
            continue
        else:
            out[k] = v
    return out


def check_known(flat: Mapping[str, Any], known: list[str], *, what: str, prefix: str = "") -> None:
    """Raise :class:`LSMError` naming the first key of ``flat`` that is not in ``known``."""
    for k in flat:
        if k not in known:
            raise LSMError(f"unknown {what} option {k!r}; expected some of {', '.join(known)}", field=prefix + k)


# VLMaps post-processing (methods.md §2.2). The reference code's step sizes in cells, kept by the
# ``3d-dense`` and ``topdown`` ways; ``3d`` takes its sizes in metres from the options below, whose
# defaults are these at the VLMaps cell of 0.05 m (3 cells = 0.15 m, 0.8 cells = 0.04 m, 1 cell).
CLOSING_ITERATIONS = 3
SIGMA = 0.8
TRUNCATE = 3.0
DILATION_ITERATIONS = 1
VLMAPS_CELL = 0.05
WHERE = ("3d", "3d-dense", "topdown", "none")  # the ways of postprocess.where, the first the default
CANDIDATES = CANDIDATE_SETS  # the candidate label sets (methods.md §2.2, §2.3), the first the default

OPTIONS: tuple[Option, ...] = (
    Option("templates", "choice", "none", "Templates", "prompt template set averaged into the text embedding",
           choices=tuple(template_sets())),
    Option("threshold", "float", 0.25, "Threshold",
           "mask = cosine similarity >= tau", min=-1.0, max=1.0, step=0.005),
    Option("negatives", "choice", "other", "Negatives",
           "compare against 'other', or against every candidate label name plus 'other'", choices=("other", "labels")),
    Option("candidates", "choice", CANDIDATES[0], "Candidate labels",
           "the label names that compete in segmentation and in vlmaps with negatives 'labels': mpcat40 (the 40 "
           "labels wall..misc), mpcat40+void (all 42 ids, void and unlabeled included, as the reference code's "
           "segmentation), mp3dcat38 (the 38 names wall..clothes of the reference code's VLMaps benchmark)",
           choices=CANDIDATES),
    Option("unlisted", "choice", "compete", "Query not a candidate",
           "a query that is not one of the candidate labels: compete (it joins the candidates) or empty (no voxel "
           "matches, as the reference code's category lookup for void, objects, misc and unlabeled)",
           choices=("compete", "empty")),
    Option("similarity", "choice", "cosine", "Similarity (vlmaps)",
           "cosine: template embeddings averaged and renormalised, cosine scores; raw-dot: averaged without "
           "renormalising and scored by the raw dot product with the stored feature, ties to the first candidate "
           "(the reference code)", choices=("cosine", "raw-dot")),
    Option("postprocess.where", "choice", WHERE[0], "Post-processing",
           "3d: on the occupied voxels (blur normalised by occupancy, sizes in metres: one-voxel-thick surfaces "
           "survive); 3d-dense: on the dense grid around the mask with the reference code's sizes in cells "
           "(before issue 14); topdown: in 2D over height, as the reference code; none", choices=WHERE,
           cli="postprocess"),
    Option("postprocess.topdown_pad", "bool", True, "Pad top-down image",
           "topdown: pad the image with zeros before the steps (off: the image is the occupied box cropped with no "
           f"padding, as the reference code, so closing erases whatever lies within {CLOSING_ITERATIONS} cells of "
           "its border)", cli="topdown-pad"),
    Option("postprocess.closing", "bool", True, "Closing",
           f"binary closing with the 6-connected cross (3d: 'Closing size' in metres; 3d-dense, topdown: "
           f"{CLOSING_ITERATIONS} iterations)", cli="closing"),
    Option("postprocess.closing_m", "float", round(CLOSING_ITERATIONS * VLMAPS_CELL, 6), "Closing size (m)",
           f"3d: closing iterations = this size in metres / the cell size, rounded to the nearest whole number "
           f"(halves up); {CLOSING_ITERATIONS * VLMAPS_CELL:g} m = {CLOSING_ITERATIONS} cells at "
           f"{VLMAPS_CELL:g} m", min=0.0, max=1.0, step=0.01, cli="closing-m"),
    Option("postprocess.blur", "bool", True, "Blur",
           f"Gaussian blur of the mask (3d: divided by the same blur of the occupied voxels, sigma 'Blur sigma' "
           f"in metres; 3d-dense, topdown: sigma {SIGMA:g} cells), truncated at {TRUNCATE:g} sigma", cli="blur"),
    Option("postprocess.sigma_m", "float", round(SIGMA * VLMAPS_CELL, 6), "Blur sigma (m)",
           f"3d: blur sigma in metres (sigma in cells = this / the cell size, not rounded); "
           f"{SIGMA * VLMAPS_CELL:g} m = {SIGMA:g} cells at {VLMAPS_CELL:g} m", min_exclusive=0.0, max=0.5,
           step=0.005, cli="sigma-m"),
    Option("postprocess.threshold", "bool", True, "Threshold 0.5",
           "threshold the blurred mask at 0.5 (off: every blurred value > 0 matches)", cli="thr"),
    Option("postprocess.dilation", "bool", True, "Dilation",
           f"binary dilation with the cross (3d: 'Dilation size' in metres, over occupied voxels; 3d-dense, "
           f"topdown: {DILATION_ITERATIONS} iteration)", cli="dilation"),
    Option("postprocess.dilation_m", "float", round(DILATION_ITERATIONS * VLMAPS_CELL, 6), "Dilation size (m)",
           f"3d: dilation iterations = this size in metres / the cell size, rounded to the nearest whole number "
           f"(halves up); {DILATION_ITERATIONS * VLMAPS_CELL:g} m = {DILATION_ITERATIONS} cell at "
           f"{VLMAPS_CELL:g} m", min=0.0, max=0.5, step=0.01, cli="dilation-m"),
    Option("relevancy_negatives", "texts", ("object", "things", "stuff", "texture"), "Negatives",
           "canonical negative phrases", min_items=1, max_items=32),
    Option("temperature", "float", 0.1, "Temperature", "softmax temperature T", min_exclusive=0.0, max=100.0,
           step=0.01),
    Option("cutoff", "float", 0.5, "Cut-off", "mask = relevancy >= cut-off", min=0.0, max=1.0, step=0.005),
)

# the schema names of the post-processing options (the fields of PostProcess), in table order
POSTPROCESS_OPTIONS: tuple[str, ...] = tuple(o.name for o in OPTIONS if o.name.startswith("postprocess."))

TRUTH_OPTIONS: tuple[Option, ...] = (
    Option("gt.mode", "choice", "auto", "Ground truth",
           "auto: the query's label when the text is a label name; labels: the given labels; none",
           choices=("auto", "labels", "none")),
    Option("gt.labels", "texts", (), "Ground-truth labels",
           "label names of the ground truth (default: the query's own label when it is a label name)",
           max_items=64, cli="gt"),
    Option("gt.include_void", "bool", False, "Include void", "count void/unlabeled voxels as negatives",
           cli="include-void"),
)

_BY_NAME = {o.name: o for o in OPTIONS + TRUTH_OPTIONS}


def option(name: str) -> Option:
    """The option of schema name ``name`` (KeyError for an unknown name)."""
    return _BY_NAME[name]
