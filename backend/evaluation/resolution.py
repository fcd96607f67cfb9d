"""Resolution stage (methods.md §6): the queryability rows of every map at each cell size of the
sweep, and the ``resolution`` table (one row per method, encoder, cell size, mode).

At a size where the run was given a map of the same scene, method and encoder built at that size
(:func:`built_versions`), the sweep evaluates that map (``source = built``, as the paper compares
maps built at each size); elsewhere it re-voxelises the map (``source = revoxelised``), which can
only average features that were computed at the finer size."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import LSMError
from ..latent_map import LatentMap
from ..metrics import aggregate_by
from ..progress import Progress, scaled
from ..pages import ReleasingRows
from ..resolution import cell_factor, map_bits, revoxelise
from .options import EvalOptions, Query
from .queryability import query_rows

SUMMARY_COLUMNS = ("n_rows", "f1", "precision", "recall", "iou", "micro_f1", "micro_precision", "micro_recall",
                   "micro_iou", "n_nan_f1", "mean_ap")  # copied from the aggregation of each level


SOURCES = ("built", "revoxelised")  # how a level of the sweep was made; "mixed" in a table row of both


@dataclass
class Level:
    """One map at one cell size: its size, its queryability rows and how it was made (:data:`SOURCES`)."""

    cell_size: float
    n_voxels: int
    map_bits: int
    rows: list[dict]
    source: str = "built"


def built_versions(maps: Sequence[LatentMap], names: Sequence[str]) -> tuple[list[int], dict[int, dict[float, int]],
                                                                               list[str]]:
    """Which maps are the evaluated maps and which are other-size versions of them.

    Maps with the same scene, method and encoder (``MapMeta``) and different cell sizes are one
    map built at several sizes: the finest is evaluated (queryability, distinctness) and the others
    are levels of its resolution sweep. Returns (indices of the evaluated maps, {evaluated index:
    {cell size: index of the map built at that size}}, notes). Maps without a scene, and groups where
    two maps share a cell size (ambiguous), are all evaluated on their own (and the latter noted).
    """
    groups: dict[tuple, list[int]] = {}
    for i, m in enumerate(maps):
        key = (m.meta.scene, m.meta.method, m.meta.encoder) if m.meta.scene else ("", i)
        groups.setdefault(key, []).append(i)
    primary, versions, notes = [], {}, []
    for key, idx in groups.items():
        sizes = [round(maps[i].cell_size, 9) for i in idx]
        if len(set(sizes)) < len(sizes):
            notes.append(f"{', '.join(names[i] for i in idx)}: same scene, method and encoder at the same cell size; "
                         "each evaluated on its own, none used as a built level of another's resolution sweep")
            primary.extend(idx)
            continue
        idx = sorted(idx, key=lambda i: maps[i].cell_size)
        primary.append(idx[0])
        if len(idx) > 1:
            versions[idx[0]] = {float(maps[i].cell_size): i for i in idx[1:]}
    return sorted(primary), versions, notes


@dataclass
class Sweep:
    """The levels of one map (its own cell size first) and the sizes it could not be revoxelised to."""

    levels: list[Level]
    skipped: list[str]


def sweep(m: LatentMap, name: str, queries: Sequence[Query], enc, opts: EvalOptions, force: bool,
          native_rows: list[dict], progress: Progress = None, *,
          built: dict[float, tuple[LatentMap, str]] | None = None) -> Sweep:
    """Queryability rows of ``m`` at every cell size of ``opts.resolutions`` (``native_rows``: the
    rows at its own cell size, already computed). At a size in ``built`` ({cell size: (map, name)},
    the same scene built at that size) that map is evaluated; otherwise ``m`` is re-voxelised, and
    sizes that are not an integer multiple of its cell size are skipped (and said so). Built maps
    at sizes outside the sweep are not used (and said so)."""
    built = dict(built or {})
    levels = [Level(m.cell_size, m.n, map_bits(m), native_rows, "built")]
    skipped = []
    sizes = [r for r in opts.resolutions if abs(r - m.cell_size) > 1e-9 * m.cell_size]
    for si, r in enumerate(sizes):
        sub = scaled(progress, si / len(sizes), (si + 1) / len(sizes))
        hit = next((c for c in built if abs(c - r) <= 1e-9 * r), None)
        if hit is not None:
            mb, nb = built.pop(hit)
            levels.append(Level(float(r), mb.n, map_bits(mb), query_rows(mb, nb, queries, enc, opts, force, sub),
                                "built"))
            continue
        try:
            cell_factor(m, r)
        except LSMError:
            skipped.append(f"{name}: resolution {r:g} m is not an integer multiple of the map's "
                           f"{m.cell_size:g} m (skipped)")
            continue
        mv = revoxelise(_ReleasingMap(m), r)
        levels.append(Level(float(r), mv.n, map_bits(mv), query_rows(mv, name, queries, enc, opts, force, sub),
                            "revoxelised"))
    for c, (_, nb) in sorted(built.items()):
        skipped.append(f"{nb}: its cell size {c:g} m is not in the resolution sweep (not used)")
    return Sweep(levels, skipped)


class _ReleasingMap:
    """``m`` for :func:`revoxelise`, whose features are read in blocks through a
    :class:`~backend.pages.ReleasingRows`: of a memory-mapped map, each block's pages are dropped
    once summed, so the pass holds a block of the matrix, not all of it (2.56 GB of a 2.5M x 512
    map, on top of the coarser map's sums). Everything else is ``m``'s."""

    def __init__(self, m: LatentMap) -> None:
        self._m = m
        self.features = ReleasingRows(m.features)

    def __getattr__(self, name: str):
        return getattr(self._m, name)


def resolution_table(sweeps: Sequence[Sweep], modes: Sequence[str], *, absent: str) -> list[dict]:
    """One row per (method, encoder, cell size, mode): the rows of every map at that size
    aggregated, with the mean map size (voxels, bits) and ``source``: ``built`` (maps built at that
    size), ``revoxelised`` or ``mixed`` (some of each)."""
    acc: dict[tuple, dict] = {}
    for s in sweeps:
        for lvl in s.levels:
            for mode in modes:
                rows = [r for r in lvl.rows if r["mode"] == mode]
                if not rows:
                    continue
                key = (rows[0]["method"], rows[0]["encoder"], round(lvl.cell_size, 9), mode)
                a = acc.setdefault(key, {"rows": [], "n_voxels": [], "bits": [], "sources": set()})
                a["sources"].add(lvl.source)
                a["rows"].extend(rows)
                a["n_voxels"].append(lvl.n_voxels)
                a["bits"].append(lvl.map_bits)
    out = []
    order = sorted(acc, key=lambda k: (k[0], k[1], k[3], k[2]))  # method, encoder, mode, cell size
    for method, enc_id, cs, mode in order:
        a = acc[(method, enc_id, cs, mode)]
        agg = aggregate_by(a["rows"], ["method"], absent=absent, extra_means=["ap"])[0]
        bits = float(np.mean(a["bits"]))
        source = next(iter(a["sources"])) if len(a["sources"]) == 1 else "mixed"
        out.append({"method": method, "encoder": enc_id, "cell_size": cs, "mode": mode, "source": source,
                    "n_maps": len(a["n_voxels"]), "n_voxels": float(np.mean(a["n_voxels"])),
                    "map_bits": bits, "map_gb": bits / 1e9, **{k: agg[k] for k in SUMMARY_COLUMNS}})
    return out
