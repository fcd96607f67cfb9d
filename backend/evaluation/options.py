"""Every choice an evaluation run makes: :class:`EvalOptions`, its two presets, its validation,
and the queries (query sets, query files)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from ..errors import LSMError
from ..labels import LabelSet
from ..metrics.distinctness import ORDERS
from ..metrics.queryability import ABSENT
from ..query import PostProcess, QueryParams, mode_names

PRESETS = ("paper", "reference")
QUERY_SETS = ("mpcat40", "mpcat40+void")


@dataclass(frozen=True)
class Query:
    """A query text and the label ids that are its ground truth."""

    text: str
    labels: tuple[int, ...]


@dataclass(frozen=True)
class EvalOptions:
    """Every choice an evaluation run makes. :func:`make_options` builds the two presets.

    - ``modes``: query modes evaluated (methods.md §2).
    - ``queries``: ``"mpcat40"`` (the 40 labels wall..misc), ``"mpcat40+void"`` (all 42 labels,
      void and unlabeled included, as the reference code averages) or a tuple of :class:`Query`.
    - ``templates``: template set of the text embeddings for threshold / vlmaps / relevancy;
      ``segmentation_templates`` the one for segmentation (None: the same).
    - ``threshold``: tau of ``threshold`` mode. Threshold-free summaries use the same scores.
    - ``negatives``, ``postprocess``: vlmaps mode (``other`` / ``labels``; ``3d`` (on the occupied
      voxels, sizes in metres) / ``3d-dense`` (the dense grid, sizes in cells, before issue 14) /
      ``topdown`` / ``none``; methods.md §2.2).
    - ``segmentation_candidates``, ``vlmaps_candidates``: the candidate label sets of segmentation
      and of vlmaps with ``negatives=labels`` (``mpcat40``, ``mpcat40+void``, ``mp3dcat38``);
      ``unlisted``: a query that is not a candidate competes (``compete``) or matches nothing
      (``empty``); ``similarity`` (vlmaps): ``cosine`` or ``raw-dot``; ``topdown_pad``: pad the
      top-down image (``postprocess=topdown``).
    - ``absent``: ``skip`` (paper: rows with an empty truth are not averaged), ``zero`` or ``eps``
      (the reference code's +1e-6 denominators: every row averaged, a 0/0 is 0).
    - ``include_void``: void/unlabeled voxels count as negatives instead of being excluded.
    - ``subsample`` (ratio, None = every voxel), ``subsample_min``, ``seed``: §4.1 sampling of the
      embedding sets; ``normalise``: L2-normalise embeddings before dispersions and W2;
      ``void_sets``: the label sets of §4-5 include void and unlabeled.
    - ``w2_mean_term``: ``squared`` (paper) or ``norm`` (reference code).
    - ``separability_order``: the rank of the per-label rows and box plots, ``signed-h`` (paper)
      or ``mannwhitney`` (reference code).
    - ``resolutions``: cell sizes of the sweep (§6); sizes that are not an integer multiple of a
      map's cell size are skipped for that map and listed in ``EvalResult.skipped``.
    """

    preset: str = "paper"
    modes: tuple[str, ...] = ("segmentation", "vlmaps", "threshold")
    queries: str | tuple[Query, ...] = "mpcat40"
    templates: str = "none"
    segmentation_templates: str | None = None
    threshold: float = 0.25
    negatives: str = "other"
    postprocess: str = "3d"
    segmentation_candidates: str = "mpcat40"
    vlmaps_candidates: str = "mpcat40"
    unlisted: str = "compete"
    similarity: str = "cosine"
    topdown_pad: bool = True
    absent: str = "skip"
    include_void: bool = False
    subsample: float | None = 0.1
    subsample_min: int = 10
    seed: int = 0
    normalise: bool = False
    void_sets: bool = False
    w2_mean_term: str = "squared"
    separability_order: str = "signed-h"
    resolutions: tuple[float, ...] = (0.05, 0.1, 0.2)
    otsu_bins: int = 256

    def to_dict(self) -> dict:
        d = asdict(self)
        if not isinstance(self.queries, str):
            d["queries"] = [{"text": q.text, "labels": list(q.labels)} for q in self.queries]
        d["modes"] = list(self.modes)
        d["resolutions"] = list(self.resolutions)
        return d

    def query_params(self, text: str, mode: str) -> QueryParams:
        """The query of ``text`` in ``mode`` under these options (segmentation may have its own
        template set: ``segmentation_templates``)."""
        seg = mode == "segmentation"
        templates = (seg and self.segmentation_templates) or self.templates
        return QueryParams(text, mode=mode, templates=templates, threshold=self.threshold, negatives=self.negatives,
                           candidates=self.segmentation_candidates if seg else self.vlmaps_candidates,
                           unlisted=self.unlisted, similarity=self.similarity,
                           postprocess=PostProcess(where=self.postprocess, topdown_pad=self.topdown_pad))


@dataclass(frozen=True)
class Convention:
    """One option on which the two presets differ (methods.md §8): the :class:`EvalOptions` field
    ``name``, its ``paper`` and ``reference`` values, what it decides (``title``) and where the
    authors' released code does it (``source``: a file of :data:`REF` and the line or function)."""

    name: str
    paper: Any
    reference: Any
    title: str
    source: str


REF = "aalto-intelligent-robotics/latent_semantics"  # the authors' code (methods.md §8)
CONVENTIONS: tuple[Convention, ...] = (
    Convention("queries", "mpcat40", "mpcat40+void", "queries: the 40 labels, or all 42 ids",
               "vlmaps/vlmaps/application/measure_classification.py:63 (a query per label of the class file)"),
    Convention("include_void", False, True, "void/unlabeled voxels excluded, or counted as negatives",
               "vlmaps/vlmaps/utils/classification.py classify_one (truth = gt == label over every voxel)"),
    Convention("segmentation_candidates", "mpcat40", "mpcat40+void",
               "segmentation argmax over the 40 labels, or over all 42 ids (void and unlabeled win voxels)",
               "vlmaps/vlmaps/application/map_classification.py classifyMap (argmax over every class-file name)"),
    Convention("segmentation_templates", None, "none", "segmentation templates: as `templates`, or bare names",
               "vlmaps/vlmaps/application/map_classification.py main (get_text_embedding(names[i]))"),
    Convention("templates", "none", "vlmaps", "templates of vlmaps / threshold: none, or the 63 VLMaps templates",
               "vlmaps/vlmaps/vlmaps/utils/clip_utils.py:10 (multiple_templates)"),
    Convention("negatives", "other", "labels", "vlmaps negatives: 'other', or the candidate labels + 'other'",
               "vlmaps/vlmaps/vlmaps/map/vlmap.py init_categories (get_lseg_score(..., add_other=True))"),
    Convention("vlmaps_candidates", "mpcat40", "mp3dcat38",
               "vlmaps candidate labels: the 40 labels, or the 38 names wall..clothes (mp3dcat[1:-1])",
               "vlmaps/vlmaps/application/measure_classification.py:58 (init_categories(mp3dcat[1:-1]))"),
    Convention("unlisted", "compete", "empty",
               "a query that is not a candidate (void, objects, misc, unlabeled): competes, or matches nothing",
               "vlmaps/vlmaps/vlmaps/utils/index_utils.py:7-21 (find_similar_category_id_static: line 21 drops the index)"),
    Convention("similarity", "cosine", "raw-dot",
               "vlmaps scores: renormalised template means and cosine, or unrenormalised means and raw dot "
               "products (ties to the first candidate)",
               "vlmaps/vlmaps/vlmaps/utils/clip_utils.py get_lseg_score (np.mean, then map_feats @ text_feats.T)"),
    Convention("postprocess", "3d", "topdown", "vlmaps post-processing: on the occupied voxels in 3D, or top-down",
               "vlmaps/vlmaps/vlmaps/map/vlmap.py get_pos (pool_3d_label_to_2d, closing, blur, dilation)"),
    Convention("topdown_pad", True, False,
               "top-down image padded, or the occupied box with no padding (closing erodes its border)",
               "vlmaps/vlmaps/vlmaps/map/vlmap.py get_pos (mask_2d[rmin:rmax+1, cmin:cmax+1]); "
               "vlmaps/vlmaps/vlmaps/map/map.py generate_cropped_obstacle_map"),
    Convention("absent", "skip", "eps",
               "macro averages: rows of absent labels and 0/0 ratios skipped, or +1e-6 denominators (0/0 = 0)",
               "vlmaps/vlmaps/utils/classification.py macro_precision, macro_recall, macro_f1, macro_iou"),
    Convention("subsample", 0.1, None, "distinctness sets: 10 % per label (at least 10), or every voxel",
               "vlmaps/analysis/analyzer.py (every voxel of a label)"),
    Convention("void_sets", False, True, "intra-map statistics and W2 label sets without, or with void/unlabeled",
               "vlmaps/analysis/analyzer.py (every label of the class file present in the map)"),
    Convention("w2_mean_term", "squared", "norm", "W2 mean term: |mu1 - mu2|^2, or |mu1 - mu2|",
               "vlmaps/analysis/analyzer.py parametric_wsd"),
    Convention("separability_order", "signed-h", "mannwhitney",
               "per-label order: Kruskal-Wallis H with worse-than-chance labels last, or the one-sided "
               "Mann-Whitney U p-value",
               "vlmaps/analysis/consistency_analysis.py plotMainBoxplot (BoxplotSorting.pval; void rows dropped)"),
)


def make_options(name: str = "paper", **overrides) -> EvalOptions:
    """Options of a preset with explicit ``overrides`` (None values are ignored).

    ``paper``: the paper's text (methods.md §2-7), the defaults of :class:`EvalOptions`.
    ``reference``: the authors' released code, every :data:`CONVENTIONS` entry set to its
    ``reference`` value (methods.md §8).
    """
    if name == "paper":
        base = EvalOptions()
    elif name == "reference":
        base = EvalOptions(preset="reference", **{c.name: c.reference for c in CONVENTIONS})
    else:
        raise LSMError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}", field="preset")
    opts = replace(base, **{k: v for k, v in overrides.items() if v is not None})
    validate(opts)
    return opts


def resolve_options(options: EvalOptions | None, *, preset: str | None, subsample, **overrides) -> EvalOptions:
    """The options of a run: ``options`` or ``preset`` (default "paper"), with the keyword
    ``overrides`` of :func:`backend.evaluation.evaluate` (None: not given) and ``subsample``
    ("default": the preset's; None: every voxel)."""
    over = {k: v for k, v in overrides.items() if v is not None}
    if "modes" in over:
        over["modes"] = tuple(over["modes"])
    if "queries" in over and not isinstance(over["queries"], str):
        over["queries"] = tuple(over["queries"])
    if "seed" in over:
        over["seed"] = int(over["seed"])
    if "resolutions" in over:
        over["resolutions"] = tuple(float(r) for r in over["resolutions"])
    if options is None:
        opts = make_options(preset or "paper", **over)
    else:
        if preset is not None and preset != options.preset:
            raise LSMError(f"options are of preset {options.preset!r} but preset {preset!r} was asked", field="preset")
        opts = replace(options, **over)
    if subsample != "default":
        opts = replace(opts, subsample=subsample)
    validate(opts)
    return opts


def validate(o: EvalOptions) -> None:
    """Raise :class:`LSMError` naming the first option that is not valid."""
    known = mode_names()
    bad = [m for m in o.modes if m not in known]
    if bad or not o.modes:
        raise LSMError(f"unknown mode {', '.join(bad) or '(none)'}; expected some of {', '.join(known)}", field="modes")
    if o.absent not in ABSENT:
        raise LSMError(f"unknown absent policy {o.absent!r}; expected one of {', '.join(ABSENT)}", field="absent")
    if o.separability_order not in ORDERS:
        raise LSMError(f"unknown separability order {o.separability_order!r}; expected one of {', '.join(ORDERS)}",
                       field="separability_order")
    if o.w2_mean_term not in ("squared", "norm"):
        raise LSMError(f"unknown w2_mean_term {o.w2_mean_term!r}; expected squared or norm", field="w2_mean_term")
    if o.subsample is not None and not (0 < o.subsample <= 1):
        raise LSMError(f"subsample ratio must be in (0, 1], got {o.subsample}", field="subsample")
    if not all(r > 0 and math.isfinite(r) for r in o.resolutions):
        raise LSMError(f"resolutions must be positive cell sizes in metres, got {list(o.resolutions)}",
                       field="resolutions")
    try:  # the query options, checked as every query of the run will be
        for mode in o.modes:
            o.query_params("", mode)
    except LSMError as e:
        field = {"postprocess.where": "postprocess", "postprocess.topdown_pad": "topdown_pad",
                 "candidates": "segmentation_candidates or vlmaps_candidates"}.get(e.field, e.field)
        raise LSMError(e.detail, field=field) from None


def label_queries(ls: LabelSet, include_void: bool = False) -> tuple[Query, ...]:
    """One query per label of ``ls`` (1..40 for mpcat40; with ``include_void`` also 0 and 41)."""
    ids = list(range(len(ls))) if include_void else ls.query_ids
    return tuple(Query(ls.names[i], (i,)) for i in ids)


def query_set(o: EvalOptions, ls: LabelSet) -> tuple[Query, ...]:
    """The queries of a run: a named query set of ``ls`` or the explicit list of ``o.queries``."""
    if isinstance(o.queries, str):
        if o.queries not in QUERY_SETS:
            raise LSMError(f"unknown query set {o.queries!r}; expected {' or '.join(QUERY_SETS)} or a list of "
                           f"queries", field="queries")
        return label_queries(ls, include_void=o.queries.endswith("+void"))
    qs = tuple(o.queries)
    if not qs:
        raise LSMError("empty query list", field="queries")
    return qs


def load_queries(path: str | Path, ls: LabelSet) -> tuple[Query, ...]:
    """Read a query file: one query per line, ``text`` or ``text: label, label, ...``.

    A bare ``text`` must be a label name (its ground truth is that label); with ``:`` the labels
    after it are the ground truth (e.g. ``place to sit: chair, sofa, stool, seating``). Blank
    lines and lines starting with ``#`` are ignored.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise LSMError(f"cannot read the query file ({e.__class__.__name__}: {e})", path=p, field="queries") from None
    out = []
    for k, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        q, sep, gt = line.partition(":")
        q = q.strip()
        if not q:
            raise LSMError(f"line {k}: empty query text", path=p, field="queries")
        if sep:
            names = [g.strip() for g in gt.split(",") if g.strip()]
            if not names:
                raise LSMError(f"line {k}: no ground-truth labels after ':'", path=p, field="queries")
            ids = []
            for g in names:
                i = ls.find(g)
                if i is None:
                    raise LSMError(f"line {k}: unknown label {g!r}; expected {ls.name} names", path=p, field="queries")
                ids.append(i)
        else:
            i = ls.find(q)
            if i is None:
                raise LSMError(f"line {k}: {q!r} is not a {ls.name} label; give its ground truth as "
                               f"'{q}: label, label'", path=p, field="queries")
            ids = [i]
        out.append(Query(q, tuple(dict.fromkeys(ids))))
    if not out:
        raise LSMError("the query file has no queries", path=p, field="queries")
    return tuple(out)


__all__ = ["CONVENTIONS", "PRESETS", "QUERY_SETS", "Convention", "EvalOptions", "Query", "label_queries", "load_queries", "make_options",
           "query_set", "resolve_options", "validate"]
