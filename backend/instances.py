"""Ground-truth instances (methods.md §7): connected components of same-label voxels."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .errors import LSMError
from .labels import UNLABELED, VOID
from .latent_map import LatentMap


def _offsets(k: int) -> np.ndarray:
    """Half of the Chebyshev ball of radius k (lexicographically positive offsets)."""
    r = np.arange(-k, k + 1)
    o = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    pos = (o[:, 0] > 0) | ((o[:, 0] == 0) & (o[:, 1] > 0)) | ((o[:, 0] == 0) & (o[:, 1] == 0) & (o[:, 2] > 0))
    return o[pos]


def connected_instances(indices, labels, *, link_radius: int = 1, min_size: int = 10,
                        exclude=(VOID, UNLABELED)) -> np.ndarray:
    """Instance id per voxel: connected components of voxels with the same label.

    Two voxels are linked when they have the same label and their grid indices are within
    Chebyshev distance ``link_radius`` (1 = 26-connectivity; k > 1 joins voxels up to k cells
    apart, what region growing with that reach converges to). Components with fewer than
    ``min_size`` voxels, and voxels whose label is in ``exclude`` (void, unlabeled), get -1.
    Ids 0, 1, ... are numbered by (label, first voxel row). Built as a sparse graph over the
    occupied voxels (one vectorised neighbour lookup per offset) and solved with
    scipy.sparse.csgraph.connected_components.
    """
    idx = np.asarray(indices)
    lab = np.asarray(labels)
    if idx.ndim != 2 or idx.shape[1] != 3 or not np.issubdtype(idx.dtype, np.integer):
        raise LSMError(f"expected integer indices (N, 3), got {idx.dtype} {idx.shape}", field="indices")
    n = idx.shape[0]
    if lab.shape != (n,) or not np.issubdtype(lab.dtype, np.integer):
        raise LSMError(f"expected integer labels ({n},), got {lab.dtype} {lab.shape}", field="labels")
    k = int(link_radius)
    if k < 1:
        raise LSMError(f"link radius must be >= 1 voxel, got {link_radius}", field="link_radius")
    if min_size < 1:
        raise LSMError(f"minimum size must be >= 1, got {min_size}", field="min_size")
    out = np.full(n, -1, np.int32)
    if n == 0:
        return out
    off = idx.min(axis=0).astype(np.int64)
    loc = idx.astype(np.int64) - off
    shape = loc.max(axis=0) + 1 + 2 * k  # padded so every neighbour lookup is in range
    loc += k
    vol = np.full(tuple(shape.tolist()), -1, np.int32)
    vol[loc[:, 0], loc[:, 1], loc[:, 2]] = np.arange(n)
    keep = ~np.isin(lab, list(exclude))
    rows_a, rows_b = [], []
    for o in _offsets(k):
        nb = vol[loc[:, 0] + o[0], loc[:, 1] + o[1], loc[:, 2] + o[2]]
        ok = nb >= 0
        a = np.flatnonzero(ok)
        b = nb[ok]
        same = (lab[a] == lab[b]) & keep[a]
        rows_a.append(a[same])
        rows_b.append(b[same])
    a = np.concatenate(rows_a)
    b = np.concatenate(rows_b)
    g = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n, n)).tocsr()
    _, comp = connected_components(g, directed=False)
    size = np.bincount(comp)
    valid = keep & (size[comp] >= min_size)
    if valid.any():
        # number components by (label, first row)
        first = np.full(size.shape[0], n, np.int64)
        np.minimum.at(first, comp[valid], np.flatnonzero(valid))
        comps = np.unique(comp[valid])
        order = np.lexsort((first[comps], lab[first[comps]]))
        new_id = np.full(size.shape[0], -1, np.int32)
        new_id[comps[order]] = np.arange(len(comps), dtype=np.int32)
        out[valid] = new_id[comp[valid]]
    return out


def label_instances(m: LatentMap, *, link_radius: int = 1, min_size: int = 10, exclude=(VOID, UNLABELED)) -> np.ndarray:
    """:func:`connected_instances` of a map's voxels and ground-truth labels."""
    if m.labels is None:
        raise LSMError("the map has no ground-truth labels to build instances from", path=m.path, field="labels")
    return connected_instances(m.indices, m.labels, link_radius=link_radius, min_size=min_size, exclude=exclude)
