"""Resolution (methods.md §6): re-voxelise a map to a coarser cell and measure its size in bits."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch

from .errors import LSMError
from .latent_map import LatentMap

CHUNK = 16384


def cell_factor(m: LatentMap, cell_size: float) -> int:
    """k = cell_size / m.cell_size when it is a positive integer (to 1e-6 relative), else LSMError."""
    try:
        r = float(cell_size)
    except (TypeError, ValueError):
        raise LSMError(f"expected a cell size in metres, got {cell_size!r}", path=m.path, field="cell_size") from None
    if not (r > 0 and math.isfinite(r)):
        raise LSMError(f"expected a positive cell size, got {cell_size!r}", path=m.path, field="cell_size")
    q = r / m.cell_size
    k = int(round(q))
    if k < 1 or abs(q - k) > 1e-6 * q:
        raise LSMError(f"cell size {r:g} m is not an integer multiple of the map's {m.cell_size:g} m",
                       path=m.path, field="cell_size")
    return k


def map_bits(m: LatentMap) -> int:
    """Map size in bits = N * D * bits per stored feature value (methods.md §6)."""
    return int(m.n) * int(m.dim) * int(m.features.dtype.itemsize) * 8


def _majority(groups: np.ndarray, values: np.ndarray, n_groups: int) -> np.ndarray:
    """Most frequent value per group; ties go to the lowest value. No Python loop over voxels."""
    v = values.astype(np.int64)
    order = np.lexsort((v, groups))
    g, v = groups[order], v[order]
    new = np.r_[True, (g[1:] != g[:-1]) | (v[1:] != v[:-1])]
    starts = np.flatnonzero(new)
    counts = np.diff(np.r_[starts, len(g)])
    rg, rv = g[starts], v[starts]
    # per group: the largest count, then the smallest value (rows are sorted by value within a group)
    o = np.lexsort((rv, -counts, rg))
    first = np.r_[True, rg[o][1:] != rg[o][:-1]]
    out = np.empty(n_groups, np.int64)
    out[rg[o][first]] = rv[o][first]
    return out


def revoxelise(m: LatentMap, cell_size: float) -> LatentMap:
    """The map at a coarser cell size r' = k r (k a positive integer), methods.md §6.

    - new index = floor(c r / r') = floor(c / k); the origin is unchanged (index 0's corner);
      occupancy is the union of the member voxels.
    - feature = weighted mean of the member features, weights from the map (else 1); a cell whose
      weights sum to 0 takes the plain mean. Stored in the map's feature dtype.
    - GT label and instance = majority of the members (ties: the lowest id); RGB = mean (rounded).
    - weights = sum of the member weights (the member count when the map has none), so
      re-voxelising twice equals re-voxelising once.

    k = 1 returns ``m`` itself.
    """
    k = cell_factor(m, cell_size)
    if k == 1:
        return m
    new_idx = np.floor_divide(m.indices.astype(np.int64), k)
    lo = new_idx.min(axis=0)
    span = new_idx.max(axis=0) - lo + 1
    loc = new_idx - lo
    key = (loc[:, 0] * span[1] + loc[:, 1]) * span[2] + loc[:, 2]
    uniq, inv = np.unique(key, return_inverse=True)
    G = len(uniq)
    cells = np.stack([uniq // (span[1] * span[2]), (uniq // span[2]) % span[1], uniq % span[2]], axis=1) + lo

    w = np.ones(m.n, np.float64) if m.weights is None else m.weights.astype(np.float64)
    wsum = np.bincount(inv, weights=w, minlength=G)
    count = np.bincount(inv, minlength=G).astype(np.float64)
    plain = wsum == 0
    wt = torch.from_numpy(np.where(plain[inv], 1.0, w))
    acc = torch.zeros(G, m.dim, dtype=torch.float64)
    inv_t = torch.from_numpy(inv.astype(np.int64))
    for s in range(0, m.n, CHUNK):
        block = torch.from_numpy(np.asarray(m.features[s:s + CHUNK], dtype=np.float64))
        acc.index_add_(0, inv_t[s:s + CHUNK], block * wt[s:s + CHUNK, None])
    denom = torch.from_numpy(np.where(plain, count, wsum))
    feats = (acc / denom[:, None]).numpy().astype(m.features.dtype)

    labels = None if m.labels is None else _majority(inv, m.labels, G).astype(np.int16)
    instances = None if m.instances is None else _majority(inv, m.instances, G).astype(np.int32)
    rgb = None
    if m.rgb is not None:
        sums = np.stack([np.bincount(inv, weights=m.rgb[:, c].astype(np.float64), minlength=G) for c in range(3)], 1)
        rgb = np.clip(np.rint(sums / count[:, None]), 0, 255).astype(np.uint8)
    weights = (wsum if m.weights is not None else count).astype(np.float32)
    extra = dict(m.meta.extra)
    extra["revoxelised_from"] = float(m.cell_size)
    meta = replace(m.meta, extra=extra)
    return LatentMap(cells.astype(np.int32), feats, float(cell_size), m.origin.copy(), labels, instances, rgb,
                     weights, meta, None)
