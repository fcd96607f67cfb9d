"""Resolution stage (methods.md §6): the queryability rows of every map re-voxelised at each cell
size of the sweep, and the ``resolution`` table (one row per method, encoder, cell size, mode)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import LSMError
from ..latent_map import LatentMap
from ..metrics import aggregate_by
from ..progress import Progress, scaled
from ..resolution import cell_factor, map_bits, revoxelise
from .options import EvalOptions, Query
from .queryability import query_rows

SUMMARY_COLUMNS = ("n_rows", "f1", "precision", "recall", "iou", "micro_f1", "micro_precision", "micro_recall",
                   "micro_iou", "n_nan_f1", "mean_ap")  # copied from the aggregation of each level


@dataclass
class Level:
    """One map at one cell size: its size and its queryability rows."""

    cell_size: float
    n_voxels: int
    map_bits: int
    rows: list[dict]


@dataclass
class Sweep:
    """The levels of one map (its own cell size first) and the sizes it could not be revoxelised to."""

    levels: list[Level]
    skipped: list[str]


def sweep(m: LatentMap, name: str, queries: Sequence[Query], enc, opts: EvalOptions, force: bool,
          native_rows: list[dict], progress: Progress = None) -> Sweep:
    """Queryability rows of ``m`` at every cell size of ``opts.resolutions`` (``native_rows``: the
    rows at its own cell size, already computed). Sizes that are not an integer multiple of the
    map's cell size are skipped (and said so)."""
    levels = [Level(m.cell_size, m.n, map_bits(m), native_rows)]
    skipped = []
    sizes = [r for r in opts.resolutions if abs(r - m.cell_size) > 1e-9 * m.cell_size]
    for si, r in enumerate(sizes):
        try:
            cell_factor(m, r)
        except LSMError:
            skipped.append(f"{name}: resolution {r:g} m is not an integer multiple of the map's "
                           f"{m.cell_size:g} m (skipped)")
            continue
        mv = revoxelise(m, r)
        rows = query_rows(mv, name, queries, enc, opts, force, scaled(progress, si / len(sizes), (si + 1) / len(sizes)))
        levels.append(Level(float(r), mv.n, map_bits(mv), rows))
    return Sweep(levels, skipped)


def resolution_table(sweeps: Sequence[Sweep], modes: Sequence[str], *, absent: str) -> list[dict]:
    """One row per (method, encoder, cell size, mode): the rows of every map at that size
    aggregated, with the mean map size (voxels, bits)."""
    acc: dict[tuple, dict] = {}
    for s in sweeps:
        for lvl in s.levels:
            for mode in modes:
                rows = [r for r in lvl.rows if r["mode"] == mode]
                if not rows:
                    continue
                key = (rows[0]["method"], rows[0]["encoder"], round(lvl.cell_size, 9), mode)
                a = acc.setdefault(key, {"rows": [], "n_voxels": [], "bits": []})
                a["rows"].extend(rows)
                a["n_voxels"].append(lvl.n_voxels)
                a["bits"].append(lvl.map_bits)
    out = []
    order = sorted(acc, key=lambda k: (k[0], k[1], k[3], k[2]))  # method, encoder, mode, cell size
    for method, enc_id, cs, mode in order:
        a = acc[(method, enc_id, cs, mode)]
        agg = aggregate_by(a["rows"], ["method"], absent=absent, extra_means=["ap"])[0]
        bits = float(np.mean(a["bits"]))
        out.append({"method": method, "encoder": enc_id, "cell_size": cs, "mode": mode,
                    "n_maps": len(a["n_voxels"]), "n_voxels": float(np.mean(a["n_voxels"])),
                    "map_bits": bits, "map_gb": bits / 1e9, **{k: agg[k] for k in SUMMARY_COLUMNS}})
    return out
