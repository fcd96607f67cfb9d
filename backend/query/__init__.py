"""Query engine: text query -> per-voxel scores and a boolean mask (methods.md §2-3.1).

    >>> from backend.query import QueryParams, run
    >>> res = run(m, QueryParams("sofa"), encoder)                    # default mode: segmentation
    >>> res = run(m, QueryParams("sofa", mode="threshold", threshold=0.3), encoder)
    >>> res = run_query(m, "sofa", encoder, mode="vlmaps")            # the keyword form

- backend/query/options.py: every option once (type, default, range, help);
- backend/query/params.py: :class:`QueryParams`, :class:`PostProcess`, :func:`query_schema`;
- backend/query/registry.py + modes.py: one :class:`QueryMode` entry per mode, :func:`run`;
- backend/query/postprocess.py: the VLMaps steps; segmentation.py: :func:`segment` and
  :class:`SegmentationCache`; truth.py: :class:`TruthParams`, ground-truth masks.

``MODES`` is the tuple of registered mode names (computed on access).
"""

from __future__ import annotations

from .modes import run, run_query
from .options import OPTIONS, TRUTH_OPTIONS, Option, option
from .params import DEFAULT_MODE, PostProcess, QueryParams, query_schema
from .postprocess import postprocess
from .postprocess import prepare as prepare_postprocess
from .registry import QueryMode, QueryResult, Scored, get_mode, mode_names, modes, register_mode, unregister_mode
from .segmentation import SegmentationCache, label_candidates, segment
from .truth import Truth, TruthParams, default_truth, resolve_truth, truth_mask

DEFAULT_RELEVANCY_NEGATIVES = option("relevancy_negatives").default


def __getattr__(name: str):
    if name == "MODES":  # computed on access: a mode registered later is listed too
        return mode_names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["DEFAULT_MODE", "DEFAULT_RELEVANCY_NEGATIVES", "MODES", "OPTIONS", "TRUTH_OPTIONS", "Option",
           "PostProcess", "QueryMode", "QueryParams", "QueryResult", "Scored", "SegmentationCache", "Truth",
           "TruthParams", "default_truth", "get_mode", "label_candidates", "mode_names", "modes", "option",
           "postprocess", "prepare_postprocess", "query_schema", "register_mode", "resolve_truth", "run", "run_query", "segment",
           "truth_mask", "unregister_mode"]
