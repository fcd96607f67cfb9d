"""The tables of an evaluation run: their columns and files, :class:`EvalResult`, and the one
writer (CSV tables, ``summary.json``, staged into the output folder).

Tables are lists of dicts (one dict per row, the CSV columns of :data:`COLUMNS`); the pairs of the
inter-map W2 are columnar (a dict of numpy arrays) because there are tens of thousands.
"""

from __future__ import annotations

import contextlib
import csv
import gzip
import io
import json
import math
import os
import platform
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import scipy
import torch

from .. import __version__
from ..io.atomic import atomic_path, check_target, follow_umask, make_temp
from ..jsonsafe import clean
from .options import EvalOptions

COLUMNS = {
    "queryability": ["map", "method", "encoder", "cell_size", "mode", "query", "n_true", "n_pred", "tp", "fp", "fn",
                     "tn", "precision", "recall", "f1", "iou", "ap", "best_threshold", "best_f1", "otsu_threshold",
                     "otsu_f1"],
    "queryability_summary": ["method", "encoder", "mode", "n_maps", "n_rows", "n_absent", "f1", "precision", "recall",
                             "iou", "micro_f1", "micro_precision", "micro_recall", "micro_iou", "n_nan_f1",
                             "n_nan_precision", "n_nan_recall", "n_nan_iou", "tp", "fp", "fn", "mean_ap",
                             "mean_best_f1"],
    "intra": ["map", "method", "encoder", "label", "n", "n_sampled", "d_label", "d_map", "ratio"],
    "inter_pairs": ["method", "encoder", "map_a", "label_a", "n_a", "map_b", "label_b", "n_b", "w2", "matching"],
    "inter_summary": ["kind", "method", "encoder", "label", "rank", "n_sets", "n_skipped_sets", "n_voxels", "n_pairs",
                      "n_matching", "n_non_matching", "median_matching", "median_non_matching", "ratio", "H", "p",
                      "worse_than_chance", "n_labels", "n_above_one", "mean_intra_ratio"],
    "resolution": ["method", "encoder", "cell_size", "mode", "source", "n_maps", "n_voxels", "map_bits", "map_gb",
                   "n_rows", "f1", "precision", "recall", "iou", "micro_f1", "micro_precision", "micro_recall", "micro_iou",
                   "n_nan_f1", "mean_ap"],
}
FILES = {"queryability": "queryability.csv", "queryability_summary": "queryability_summary.csv",
         "intra": "intra.csv", "inter_pairs": "inter_pairs.csv.gz", "inter_summary": "inter_summary.csv",
         "resolution": "resolution.csv"}


@dataclass
class EvalResult:
    """Tables of one evaluation run (see :data:`COLUMNS` for each table's columns).

    - ``queryability``: one row per (map, mode, query) at the maps' own cell size.
    - ``queryability_summary``: Table I, one row per (method, encoder, mode): macro and micro.
    - ``per_map`` / ``per_class``: the same aggregation per (map, mode) / (method, encoder, mode, query).
    - ``intra``: one row per (map, label); ``inter_pairs``: columnar, one entry per W2 pair;
      ``inter_summary``: ``kind`` = ``method`` rows (median matching / non-matching, ratio, count of
      intra ratios above 1) and ``label`` rows (Kruskal-Wallis H, p, rank by H).
    - ``resolution``: one row per (method, encoder, cell size, mode).
    - ``maps``: a summary of each map; ``skipped``: what could not be computed and why.
    """

    options: EvalOptions
    maps: list[dict]
    queryability: list[dict]
    queryability_summary: list[dict]
    per_map: list[dict]
    per_class: list[dict]
    intra: list[dict]
    inter_pairs: dict[str, np.ndarray]
    inter_summary: list[dict]
    resolution: list[dict]
    skipped: list[str] = field(default_factory=list)
    versions: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    encoders: dict = field(default_factory=dict)

    @property
    def simulated(self) -> bool:
        """True when any evaluated map is simulated (every page and file says so)."""
        return any(m.get("simulated") for m in self.maps)


def versions() -> dict:
    """Versions of the software that computed a run (recorded in ``summary.json``)."""
    return {"lsm_inspector": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "torch": torch.__version__, "platform": platform.platform()}


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        return repr(v)
    return str(v)


def _csv_text(rows: Sequence[dict], cols: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in cols])
    return buf.getvalue()


def _pairs_csv(pairs: dict[str, np.ndarray]) -> str:
    cols = COLUMNS["inter_pairs"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    cols_vals = [pairs[c].tolist() for c in cols]
    for vals in zip(*cols_vals):
        w.writerow([_cell(v) for v in vals])
    return buf.getvalue()


def summary_dict(result: EvalResult) -> dict:
    """Everything of a run in one JSON-able object (NaN -> null)."""
    return clean({
        "simulated": result.simulated,
        "note": ("SIMULATED maps: numbers describe the simulated benchmark, not real scans"
                 if result.simulated else None),
        "versions": result.versions,
        "options": result.options.to_dict(),
        "encoders": result.encoders,
        "maps": result.maps,
        "columns": COLUMNS,
        "queryability": result.queryability,
        "queryability_summary": result.queryability_summary,
        "per_map": result.per_map,
        "per_class": result.per_class,
        "intra": result.intra,
        "inter_pairs": {c: result.inter_pairs[c] for c in COLUMNS["inter_pairs"]},
        "inter_summary": result.inter_summary,
        "resolution": result.resolution,
        "skipped": result.skipped,
        "timings": result.timings,
    })


def write_results(result: EvalResult, out_dir: str | Path) -> list[Path]:
    """Write the tables of :data:`FILES` and ``summary.json`` into ``out_dir``; returns the paths.

    Every file is written under a temporary name and renamed, so an interruption never leaves a
    partial file under a real name.
    """
    out = check_target(out_dir, field="--out", directory=True)
    out.mkdir(exist_ok=True)
    written = []
    for name, fname in FILES.items():
        target = out / fname
        if name == "inter_pairs":
            data = _pairs_csv(result.inter_pairs).encode("utf-8")
            with atomic_path(target) as tmp:
                with open(tmp, "wb") as fh, gzip.GzipFile(filename="", mode="wb", fileobj=fh, mtime=0) as gz:
                    gz.write(data)
        else:
            with atomic_path(target) as tmp:
                tmp.write_text(_csv_text(getattr(result, name), COLUMNS[name]), encoding="utf-8")
        written.append(target)
    target = out / "summary.json"
    with atomic_path(target) as tmp:
        tmp.write_text(json.dumps(summary_dict(result), indent=1, allow_nan=False), encoding="utf-8")
    written.append(target)
    return written


@contextlib.contextmanager
def staged_output(out_dir: str | Path):
    """A temporary folder beside ``out_dir`` for the files of a run: on success its files are
    moved into ``out_dir`` (each rename atomic, each file with the umask's mode) and the folder
    removed; on any error or Ctrl-C the folder is removed and ``out_dir`` is untouched.

    The folder is ``.{out}.{pid}.{random}.tmp`` (``backend.io.atomic.make_temp``): a run that was
    killed leaves it behind, and the next run into the same ``out_dir`` removes it."""
    out = Path(out_dir)
    tmp = make_temp(out, directory=True, field="--out")
    try:
        yield tmp
        out.mkdir(exist_ok=True)
        for src in sorted(tmp.rglob("*")):
            if src.is_dir():
                (out / src.relative_to(tmp)).mkdir(parents=True, exist_ok=True)
        for src in sorted(tmp.rglob("*")):
            if src.is_file():
                follow_umask(src)  # temporary files are private; results are not
                os.replace(src, out / src.relative_to(tmp))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
