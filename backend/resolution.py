"""Resolution (methods.md §6): re-voxelise a map to a coarser cell and measure its size in bits."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from .errors import LSMError
from .latent_map import LatentMap
from .voxels import bin_cells, group_means, majority, mean_rgb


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


def feature_bits(n: int, dim: int, dtype) -> int:
    """Size in bits of N x D feature values of ``dtype`` (methods.md §6)."""
    return int(n) * int(dim) * int(np.dtype(dtype).itemsize) * 8


def map_bits(m: LatentMap) -> int:
    """Map size in bits = N * D * bits per stored feature value (methods.md §6)."""
    return feature_bits(m.n, m.dim, m.features.dtype)


def revoxelise(m: LatentMap, cell_size: float) -> LatentMap:
    """The map at a coarser cell size r' = k r (k a positive integer), methods.md §6.

    - new index = floor(c r / r') = floor(c / k); the origin is unchanged (index 0's corner);
      occupancy is the union of the member voxels.
    - feature = weighted mean of the member features, weights from the map (else 1); a cell whose
      weights sum to 0 takes the plain mean. Summed in float32 (backend.voxels.group_means), stored
      in the map's feature dtype.
    - GT label and instance = majority of the members (ties: the lowest id); RGB = mean (rounded).
    - weights = sum of the member weights (the member count when the map has none), so
      re-voxelising twice equals re-voxelising once.

    k = 1 returns ``m`` itself.
    """
    k = cell_factor(m, cell_size)
    if k == 1:
        return m
    bins = bin_cells(np.floor_divide(m.indices.astype(np.int64), k))
    inv, G = bins.inverse, bins.n
    w = np.ones(m.n, np.float64) if m.weights is None else m.weights.astype(np.float64)
    wsum = np.bincount(inv, weights=w, minlength=G)
    count = bins.counts().astype(np.float64)
    plain = wsum == 0
    feats = group_means(inv, m.features, G, weights=None if m.weights is None else np.where(plain[inv], 1.0, w),
                        denominators=np.where(plain, count, wsum), dtype=m.features.dtype)
    labels = None if m.labels is None else majority(inv, m.labels, G).astype(np.int16)
    instances = None if m.instances is None else majority(inv, m.instances, G).astype(np.int32)
    rgb = None if m.rgb is None else mean_rgb(inv, m.rgb, G)
    weights = (wsum if m.weights is not None else count).astype(np.float32)
    extra = dict(m.meta.extra)
    extra["revoxelised_from"] = float(m.cell_size)
    meta = replace(m.meta, extra=extra)
    return LatentMap(bins.cells.astype(np.int32), feats, float(cell_size), m.origin.copy(), labels, instances, rgb,
                     weights, meta, None)
