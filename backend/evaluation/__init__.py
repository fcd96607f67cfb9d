"""Evaluation runs: every metric of methods.md §3-6 over a set of maps, as tables.

    >>> from backend.evaluation import evaluate, write_results
    >>> res = evaluate(maps)                      # the paper's choices (preset "paper")
    >>> res = evaluate(maps, preset="reference")  # the authors' released code (methods.md §8)
    >>> write_results(res, "results/")

Maps are grouped by their (method, encoder) metadata: aggregation, distinctness pairs and
resolution curves are per group. The package:

- options.py: :class:`EvalOptions`, the presets, validation, query sets and query files;
- run.py: :func:`evaluate`, which orders the stages;
- queryability.py, distinctness.py, resolution.py: one stage each, owning its tables;
- tables.py: :data:`COLUMNS`, :data:`FILES`, :class:`EvalResult` and the one writer.
"""

from __future__ import annotations

from .options import (PRESETS, QUERY_SETS, EvalOptions, Query, label_queries, load_queries, make_options,
                      query_set, resolve_options, validate)
from .run import evaluate, map_names
from .tables import COLUMNS, FILES, EvalResult, staged_output, summary_dict, versions, write_results

__all__ = ["COLUMNS", "FILES", "PRESETS", "QUERY_SETS", "EvalOptions", "EvalResult", "Query", "evaluate",
           "label_queries", "load_queries", "make_options", "map_names", "query_set", "resolve_options",
           "staged_output", "summary_dict", "validate", "versions", "write_results"]
