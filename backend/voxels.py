"""Point -> voxel binning and per-voxel reductions: the one copy used by the importers and by
re-voxelisation (backend.resolution).

- :func:`cell_of`: the cell of each point, ``floor((p - origin) / cell_size)``.
- :func:`bin_cells` / :func:`bin_points`: the unique cells (sorted by x, then y, then z) and the
  bin of every input row (the inverse), as :class:`Bins`.
- :func:`majority`: the most frequent value per bin (ties: the lowest value).
- :class:`GroupSums`: float32 per-bin sums of feature rows, added block by block with torch
  ``index_add_``, and their means (:meth:`GroupSums.means`); :func:`group_means` for one array.
- :func:`mean_rgb`: the rounded mean colour per bin.

Nothing here is dense over the bounding box: cells are packed into one int64 key per row and
sorted, so the cost follows the number of points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .errors import LSMError

__all__ = ["Bins", "cell_of", "bin_cells", "bin_points", "majority", "GroupSums", "group_means", "mean_rgb",
           "BLOCK_ROWS"]

# Feature rows per block of the group sums: 32768 x 768 x 4 B = 96 MB of float32 at most at a time.
BLOCK_ROWS = 32768


@dataclass(frozen=True)
class Bins:
    """Unique cells and the bin of every input row.

    ``cells`` (V, 3) int64 are sorted lexicographically (x, then y, then z); ``inverse`` (P,) int64
    gives the row of ``cells`` of every input row, so ``cells[inverse]`` are the input cells.
    """

    cells: np.ndarray
    inverse: np.ndarray

    @property
    def n(self) -> int:
        """Number of bins (unique cells)."""
        return int(self.cells.shape[0])

    def counts(self) -> np.ndarray:
        """(V,) int64 number of input rows in each bin."""
        return np.bincount(self.inverse, minlength=self.n)


def cell_of(points: np.ndarray, cell_size: float, origin=None) -> np.ndarray:
    """(P, 3) int64 cell index of each point: ``floor((p - origin) / cell_size)`` (origin 0 if None)."""
    p = np.asarray(points, dtype=np.float64)
    if origin is not None:
        p = p - np.asarray(origin, dtype=np.float64).reshape(3)
    return np.floor(p / float(cell_size)).astype(np.int64)


def bin_cells(cells: np.ndarray, *, cell_size: float | None = None) -> Bins:
    """Unique rows of the integer cells (P, 3) and the inverse (``cell_size`` only words the error).

    Raises:
        LSMError: the cells span more than int32 cells per axis or 2^62 cells in all (the
            coordinates or the cell size are wrong).
    """
    k = np.asarray(cells, dtype=np.int64)
    if k.ndim != 2 or k.shape[1] != 3:
        raise LSMError(f"expected integer cells (P, 3), got shape {k.shape}", field="cells")
    if k.shape[0] == 0:
        return Bins(np.zeros((0, 3), np.int64), np.zeros(0, np.int64))
    lo = k.min(axis=0)
    dims = k.max(axis=0) - lo + 1
    if np.any(dims > np.iinfo(np.int32).max) or float(np.prod(dims.astype(np.float64))) > 2.0 ** 62:
        of = f" of {cell_size:g} m" if cell_size is not None else ""
        raise LSMError(f"the points span {dims.tolist()} cells{of}; check the coordinates and the cell size",
                       field="cell_size")
    loc = k - lo
    key = (loc[:, 0] * dims[1] + loc[:, 1]) * dims[2] + loc[:, 2]
    del loc
    uniq, inv = np.unique(key, return_inverse=True)
    out = np.stack(np.unravel_index(uniq, tuple(int(d) for d in dims)), axis=1).astype(np.int64) + lo
    return Bins(out, inv.reshape(-1).astype(np.int64, copy=False))


def bin_points(points: np.ndarray, cell_size: float, origin=None) -> Bins:
    """:func:`bin_cells` of :func:`cell_of`: the occupied cells of a point cloud."""
    return bin_cells(cell_of(points, cell_size, origin), cell_size=cell_size)


def majority(inverse: np.ndarray, values: np.ndarray, n_bins: int) -> np.ndarray:
    """(n_bins,) int64 most frequent value per bin; ties go to the lowest value; empty bins get 0.

    One sort of (bin, value) pairs (a packed int64 key when it fits, else a two-key lexsort), no
    Python loop over bins.
    """
    g = np.asarray(inverse, dtype=np.int64).reshape(-1)
    v = np.asarray(values).astype(np.int64, copy=False).reshape(-1)
    if g.shape != v.shape:
        raise LSMError(f"expected one value per row ({g.size}), got {v.size}", field="values")
    out = np.zeros(int(n_bins), np.int64)
    if g.size == 0:
        return out
    vmin = int(v.min())
    span = int(v.max()) - vmin + 1
    if float(n_bins) * span < 2.0 ** 62:
        u, counts = np.unique(g * span + (v - vmin), return_counts=True)
        rg, rv = u // span, u % span + vmin
    else:
        order = np.lexsort((v, g))
        gs, vs = g[order], v[order]
        new = np.r_[True, (gs[1:] != gs[:-1]) | (vs[1:] != vs[:-1])]
        starts = np.flatnonzero(new)
        counts = np.diff(np.r_[starts, gs.size])
        rg, rv = gs[starts], vs[starts]
    # per bin: the largest count, then the smallest value
    o = np.lexsort((rv, -counts, rg))
    rg, rv = rg[o], rv[o]
    first = np.r_[True, rg[1:] != rg[:-1]]
    out[rg[first]] = rv[first]
    return out


class GroupSums:
    """Float32 sums of feature rows per bin, added block by block (torch ``index_add_``).

    Rows may be float16 or float32 (converted to float32 by torch block by block, so a float16
    matrix is never converted whole); sums are float32, as are the means.

        acc = GroupSums(bins.n, dim)
        for s in range(0, n, BLOCK_ROWS):
            acc.add(bins.inverse[s:s + BLOCK_ROWS], features[s:s + BLOCK_ROWS])
        means = acc.means(bins.counts())
    """

    def __init__(self, n_bins: int, dim: int) -> None:
        self.sums = torch.zeros((int(n_bins), int(dim)), dtype=torch.float32)

    def add(self, bins: np.ndarray, rows, weights: np.ndarray | None = None) -> None:
        """Add ``rows`` (M, D) (array or tensor) to ``sums[bins]``, each times ``weights`` (M,) if given."""
        if not isinstance(rows, torch.Tensor):
            a = np.asarray(rows)
            if not (a.flags.c_contiguous and a.flags.writeable):  # e.g. a slice of a read-only memory map
                a = np.array(a)
            rows = torch.from_numpy(a)
        block = rows.float()  # torch converts float16 faster than numpy
        if weights is not None:
            block = block * torch.from_numpy(np.asarray(weights, dtype=np.float32))[:, None]
        self.sums.index_add_(0, torch.from_numpy(np.asarray(bins, dtype=np.int64)), block)

    def means(self, denominators: np.ndarray, keep: np.ndarray | None = None, dtype=np.float32) -> np.ndarray:
        """``sums[keep] / denominators[keep]`` as ``dtype`` (float16 or float32), in blocks.

        ``keep`` (sorted row numbers, default all) selects the bins to return. For float32 the
        result reuses the sums' memory (the object is spent afterwards).
        """
        n_bins = self.sums.shape[0]
        kept = np.arange(n_bins) if keep is None else np.asarray(keep, dtype=np.int64)
        n_keep = kept.size
        all_kept = n_keep == n_bins
        kt = torch.from_numpy(kept)
        den = torch.from_numpy(np.asarray(denominators, dtype=np.float32))
        out = self.sums if np.dtype(dtype) == np.float32 else torch.empty((n_keep, self.sums.shape[1]),
                                                                            dtype=torch.float16)
        for s in range(0, n_keep, BLOCK_ROWS):
            e = min(n_keep, s + BLOCK_ROWS)
            # kept[j] >= j: moving rows forward in place never overwrites rows still to be read
            block = self.sums[s:e] if all_kept else self.sums[kt[s:e]]
            out[s:e] = block.div_(den[kt[s:e], None])
        return out[:n_keep].numpy()


def group_means(inverse: np.ndarray, rows: np.ndarray, n_bins: int, *, weights: np.ndarray | None = None,
                denominators: np.ndarray | None = None, dtype=np.float32) -> np.ndarray:
    """(n_bins, D) float32 sums of ``rows`` (times ``weights``) per bin divided by ``denominators``.

    ``denominators`` default: the weight sums (or the row counts without weights), i.e. the
    (weighted) mean. Rows are read in blocks of :data:`BLOCK_ROWS` (memory maps stay on disk).
    """
    inv = np.asarray(inverse, dtype=np.int64)
    acc = GroupSums(n_bins, rows.shape[1])
    for s in range(0, rows.shape[0], BLOCK_ROWS):
        acc.add(inv[s:s + BLOCK_ROWS], rows[s:s + BLOCK_ROWS], None if weights is None else weights[s:s + BLOCK_ROWS])
    if denominators is None:
        denominators = np.bincount(inv, weights=weights, minlength=n_bins)
    return acc.means(denominators, dtype=dtype)


def mean_rgb(inverse: np.ndarray, rgb: np.ndarray, n_bins: int) -> np.ndarray:
    """(n_bins, 3) uint8 mean colour of the rows of each bin (float64 sums, rounded, clipped to 0..255)."""
    inv = np.asarray(inverse, dtype=np.int64)
    count = np.bincount(inv, minlength=n_bins).astype(np.float64)
    sums = np.stack([np.bincount(inv, weights=np.asarray(rgb[:, c], dtype=np.float64), minlength=n_bins)
                     for c in range(3)], axis=1)
    return np.clip(np.rint(sums / count[:, None]), 0, 255).astype(np.uint8)
