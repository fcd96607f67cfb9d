"""The VLMaps post-processing of a mask (methods.md §2.2): closing, blur, threshold, dilation.

Where the steps run (``PostProcess.where``):

- ``3d`` (default; the ``paper`` preset): on the occupied voxels only, sizes in metres
  (:meth:`PostProcess.in_cells`). Closing and dilation are the cross's morphology on the graph of
  occupied voxels (two occupied 6-neighbours are linked; an empty cell is never added and never
  erodes), the blur is normalised by occupancy: the Gaussian of the closed mask divided by the same
  Gaussian of the occupied set, so empty space does not dilute a surface. A matched plane, rod or
  corner one voxel thick keeps ratio 1; a lone false positive among unmatched occupied voxels is
  diluted as before. Cost follows the occupied voxels near the mask: a sorted index of them for
  the graph steps, the blur as rows of small tiles around the closed mask; never a dense grid of
  the map's box.
- ``3d-dense``: the same steps on the dense grid around the mask with the reference code's sizes
  in cells (the behaviour before issue 14; empty cells count as unmatched, which erases surfaces
  one voxel thick).
- ``topdown``: pooled over height and processed as an image, as the reference code does; with
  ``topdown_pad`` off the image is the occupied box with no padding (the reference code's crop), so
  closing erodes whatever lies within its iterations of the border.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy import ndimage

from ..errors import LSMError
from ..latent_map import LatentMap
from ..products import parallel_blocks
from .params import PostProcess, Steps

_MAX_KEY = 2 ** 62  # linear keys of a box must fit in int64
_CHUNK = 100_000  # blur sources per batch of tiles (bounds the row arrays to some tens of MB)
_TABLE = 4_000_000  # row-table cells per batch of tiles
_LUT_CELLS = 64_000_000  # tile boxes up to this size are looked up in a table


def postprocess(m: LatentMap, mask: np.ndarray, pp: PostProcess) -> np.ndarray:
    """Apply the VLMaps post-processing ``pp`` to a voxel mask of ``m``; returns the new mask.

    ``3d``: see the module docstring (tested against a dense scipy.ndimage evaluation of the same
    definitions). ``3d-dense``: the steps run on the dense grid around the mask. Every step has a
    bounded reach, so the grid is the mask's bounding box grown by that reach (zeros beyond it):
    the result equals the steps on the map's whole bounding box padded so that closing is not
    eroded at its border (closing of X contains X); read back on occupied voxels. ``topdown``: the
    mask is pooled over height (OR per column), processed as an image and written back to every
    occupied voxel of each column (the reference code's ``postprocess=topdown``).
    """
    mask = np.asarray(mask, dtype=bool)
    if not pp.active:
        return mask.copy()
    st = pp.in_cells(m.cell_size)
    if pp.where == "3d":
        return _occupied(m.indices, mask, st, pp.truncate)
    if pp.where == "3d-dense":
        if not mask.any():
            return mask.copy()
        reach = _dense_reach(st)
        sel = m.indices[mask]
        lo = sel.min(axis=0) - reach
        hi = sel.max(axis=0) + reach + 1
        g = np.zeros(tuple((hi - lo).tolist()), dtype=bool)
        loc = sel - lo
        g[loc[:, 0], loc[:, 1], loc[:, 2]] = True
        g = _grid_ops(g, st, pp.truncate)
        inside = np.all((m.indices >= lo) & (m.indices < hi), axis=1)
        out = np.zeros(m.n, dtype=bool)
        li = m.indices[inside] - lo
        out[inside] = g[li[:, 0], li[:, 1], li[:, 2]]
        return out
    if pp.where == "topdown":
        off = m.offset
        loc = m.indices - off
        shape2 = tuple(int(x) for x in loc[:, :2].max(axis=0) + 1)
        img = np.zeros(shape2, dtype=bool)
        np.logical_or.at(img, (loc[:, 0], loc[:, 1]), mask)
        if pp.topdown_pad:
            reach = _dense_reach(st)
            out = _grid_ops(np.pad(img, reach), st, pp.truncate)[reach:-reach, reach:-reach]
        else:  # the reference code: the occupied box with no padding; the blur in float64, reflected at the border
            out = _grid_ops(img, st, pp.truncate, dtype=np.float64)
        return out[loc[:, 0], loc[:, 1]]
    raise LSMError(f"unknown postprocess {pp.where!r}; expected 3d, 3d-dense, topdown or none", field="postprocess")


# ---------------------------------------------------------------------------------- 3d: occupied voxels
def _occupied(indices: np.ndarray, mask: np.ndarray, st: Steps, truncate: float) -> np.ndarray:
    """Closing, normalised blur, threshold and dilation on the occupied voxels ``indices``."""
    out = np.zeros(len(mask), dtype=bool)
    if not mask.any():
        return out
    rows = _near(indices, mask, st.reach)
    vox = _Voxels(indices[rows])
    rows = rows[vox.order]
    m = mask[rows]
    if st.closing:
        m = _close(vox, m, st.closing)
    if st.sigma > 0:
        r = _normalised_blur(vox.loc, m, st.sigma, st.radius, truncate)
        m = r > 0.5 if st.threshold else r > 0
    if st.dilation:
        m = _spread(vox, m, None, st.dilation) >= 0
    out[rows] = m
    return out


def _linear(c: np.ndarray, dims) -> np.ndarray:
    """Linear int64 keys of integer coordinates ``c`` (n, 3) in a box of ``dims`` (C order)."""
    c = c.astype(np.int64, copy=False)
    return (c[:, 0] * int(dims[1]) + c[:, 1]) * int(dims[2]) + c[:, 2]


def _member(sorted_keys: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Position of each of ``q`` in ``sorted_keys``, -1 where absent."""
    if not len(sorted_keys):
        return np.full(len(q), -1, dtype=np.int64)
    i = np.searchsorted(sorted_keys, q)
    i[i == len(sorted_keys)] = 0
    return np.where(sorted_keys[i] == q, i, -1)


def _distinct(keys: np.ndarray, dims) -> np.ndarray:
    """The sorted distinct ``keys`` of a box of ``dims`` (through a table when the box is small)."""
    cells = int(np.prod(np.asarray(dims, dtype=np.float64)))
    if cells > _LUT_CELLS:
        return np.unique(keys)
    table = np.zeros(cells, dtype=bool)
    table[keys] = True
    return np.flatnonzero(table)


def _present(keys: np.ndarray, q: np.ndarray, dims) -> np.ndarray:
    """Whether each of ``q`` is one of ``keys`` (keys of a box of ``dims``)."""
    cells = int(np.prod(np.asarray(dims, dtype=np.float64)))
    if cells > _LUT_CELLS:
        return _member(np.unique(keys), q) >= 0
    table = np.zeros(cells, dtype=bool)
    table[keys] = True
    return table[q]


def _lookup(sorted_keys: np.ndarray, dims):
    """A function giving the position of keys in ``sorted_keys`` (-1 where absent): a table over
    the box of ``dims`` when it is small (coarse tiles), else binary search."""
    cells = int(np.prod(np.asarray(dims, dtype=np.float64)))
    if cells > _LUT_CELLS:
        return lambda q: _member(sorted_keys, q)
    table = np.full(cells, -1, dtype=np.int64)
    table[sorted_keys] = np.arange(len(sorted_keys))
    return lambda q: table[q]


def _check_box(dims) -> None:
    if float(np.prod(np.asarray(dims, dtype=np.float64))) >= _MAX_KEY:
        raise LSMError(f"the mask's neighbourhood spans {tuple(int(d) for d in dims)} cells, too large to index",
                       field="postprocess")


def _near(indices: np.ndarray, mask: np.ndarray, reach: int) -> np.ndarray:
    """Rows of the occupied voxels within Chebyshev distance ``reach`` of the mask (and some more):
    those in the blocks of side >= reach that hold a mask voxel or touch one. Every voxel the steps
    read or write is among them; one pass over the voxel list, no dense grid."""
    q = max(16, int(reach))
    blk = np.floor_divide(indices.astype(np.int64), q)
    blk -= blk.min(axis=0) - 1
    dims = blk.max(axis=0) + 2
    _check_box(dims)
    key = _linear(blk, dims)
    mb = np.unique(key[mask])
    mc = np.stack(np.unravel_index(mb, tuple(int(d) for d in dims)), axis=1)
    cand = np.unique(np.concatenate([_linear(mc + np.array(o), dims)
                                     for o in itertools.product((-1, 0, 1), repeat=3)]))
    return np.flatnonzero(_present(cand, key, dims))


class _Voxels:
    """A set of occupied voxels sorted by linear key in their box (one empty cell of margin, so a
    neighbour key never wraps) and their 6-neighbour table (made once: two binary searches of
    sorted keys, the z neighbours by adjacency), so each step of a spread is a gather."""

    def __init__(self, idx: np.ndarray):
        loc = idx.astype(np.int64) - (idx.min(axis=0).astype(np.int64) - 1)
        dims = loc.max(axis=0) + 2
        _check_box(dims)
        keys = _linear(loc, dims)
        self.order = np.argsort(keys, kind="stable")
        self.keys = keys = keys[self.order]
        self.loc = loc[self.order]  # coordinates >= 1
        n = len(keys)
        # nbr[i, j]: the row of voxel i's neighbour along +x, +y, +z (j = 0, 1, 2) and -x, -y, -z (3, 4, 5), or -1
        self.nbr = nbr = np.full((n, 6), -1, dtype=np.int32 if n < 2 ** 31 else np.int64)
        if n > 1:
            src = np.flatnonzero(keys[1:] == keys[:-1] + 1)  # +z: the next key when it is adjacent
            nbr[src, 2], nbr[src + 1, 5] = src + 1, src
        for j, s in ((0, int(dims[1] * dims[2])), (1, int(dims[2]))):
            q = keys + s
            i = np.minimum(np.searchsorted(keys, q), n - 1)
            src = np.flatnonzero(keys[i] == q)
            nbr[src, j], nbr[i[src], j + 3] = i[src], src

    def neighbours(self, rows: np.ndarray) -> np.ndarray:
        """The occupied 6-neighbours of voxels ``rows`` (with repeats)."""
        found = self.nbr[rows].ravel()
        return found[found >= 0]


def _spread(vox: _Voxels, seeds: np.ndarray, within: np.ndarray | None, depth: int) -> np.ndarray:
    """Cross steps from ``seeds`` over occupied voxels (only into ``within`` if given), at most
    ``depth``: the number of steps to each voxel, -1 where not reached. ``>= 0`` is ``depth``
    iterations of the cross's dilation restricted to the occupied voxels."""
    dist = np.full(len(seeds), -1, dtype=np.int32)
    dist[seeds] = 0
    front = np.flatnonzero(seeds)
    for d in range(1, depth + 1):
        if not len(front):
            break
        nb = vox.neighbours(front)
        nb = nb[dist[nb] < 0]
        if within is not None:
            nb = nb[within[nb]]
        dist[nb] = d
        front = np.flatnonzero(dist == d) if 8 * len(nb) > len(dist) else np.unique(nb)
    return dist


def _close(vox: _Voxels, m: np.ndarray, k: int) -> np.ndarray:
    """``k`` dilations then ``k`` erosions with the cross on the occupied voxels: dilation adds
    occupied neighbours; erosion removes a voxel with an occupied neighbour outside the set
    (empty cells do not erode). The erosions of the grown set Y remove exactly the voxels within k
    steps, through Y, of its occupied outside neighbours (those k + 1 steps from the mask), so one
    spread from that rim does them. Contains ``m``."""
    d = _spread(vox, m, None, k + 1)
    grown = (d >= 0) & (d <= k)
    return grown & (_spread(vox, d == k + 1, grown, k) < 0)


def _normalised_blur(loc: np.ndarray, mask: np.ndarray, sigma: float, radius: int, truncate: float) -> np.ndarray:
    """r = G*mask / G*occupied at every voxel of ``loc`` (unique occupied voxels, coordinates
    >= 0), G the Gaussian of ``sigma`` cells truncated at ``radius`` cells per axis, zero outside
    the occupied set: what scipy.ndimage.gaussian_filter(mode="constant") gives on the dense grid,
    divided. 0 where no mask voxel is within ``radius``.

    Space is cut into tiles of side B = max(16, 6 radius); a tile holding a voxel within
    ``radius`` of the mask is blurred from the voxels of its tile grown by ``radius`` (the sources), separably: a
    pass along one axis over the rows of that grown tile that hold a non-zero value (keeping the
    tile's interior along that axis), then along a second, then the sums along the third read at
    the tile's voxels only. The axis along which the tile's voxels fill the most rows (a surface's
    normal) goes last, so a surface stays a surface until the final sums and the work follows the
    occupied voxels, not the tiles' volume. A tile whose sources all lie in the mask has ratio 1.
    """
    n = len(loc)
    r = np.zeros(n)
    if radius == 0 or not mask.any():
        r[mask] = 1.0
        return r
    b = max(16, 6 * radius)
    p = b + 2 * radius
    loc = loc.astype(np.int64) + b  # tile indices >= 1: a tile's neighbours have indices >= 0
    tile = loc // b
    rem = loc - tile * b
    tdims = tile.max(axis=0) + 2
    _check_box(tdims)
    tkey = _linear(tile, tdims)
    # the tiles the mask's kernels reach (per axis, the tiles of c - radius and c + radius)
    c = loc[mask]
    scale = np.array([tdims[1] * tdims[2], tdims[2], 1], dtype=np.int64)
    ends = [[(c[:, a] + e) // b * scale[a] for e in (-radius, radius)] for a in range(3)]
    reached = _distinct(np.concatenate([ends[0][i] + ends[1][j] + ends[2][k]
                                        for i, j, k in itertools.product((0, 1), repeat=3)]), tdims)
    act = reached[_present(tkey, reached, tdims)]  # reached tiles that hold voxels
    slot_of = _lookup(act, tdims)
    own = slot_of(tkey)  # each voxel's tile slot (-1: not blurred, r = 0)
    # sources: every voxel in each grown tile it lies in (its own, and a neighbour within radius)
    near = {0: None, -1: rem < radius, 1: rem >= b - radius}  # per offset, per axis
    slots, poss, srcs = [], [], []
    for o in itertools.product((0, -1, 1), repeat=3):
        ok = [near[o[a]][:, a] for a in range(3) if o[a]]
        rows = np.flatnonzero(np.logical_and.reduce(ok)) if ok else np.arange(n)
        s = slot_of(tkey[rows] + int((o[0] * tdims[1] + o[1]) * tdims[2] + o[2]))
        hit = s >= 0
        rows = rows[hit]
        slots.append(s[hit])
        poss.append((rem[rows] + (radius - b * np.array(o))).astype(np.int16))  # in [0, p)
        srcs.append(mask[rows])
    slot, pos, inmask = np.concatenate(slots), np.concatenate(poss), np.concatenate(srcs)
    del slots, poss, srcs
    by = np.argsort(slot, kind="stable")
    slot, pos, inmask = slot[by], pos[by], inmask[by]
    targets = np.flatnonzero(own >= 0)
    targets = targets[np.argsort(own[targets], kind="stable")]
    # batches of whole tiles: about _CHUNK sources, and row tables of at most _TABLE cells
    starts = np.searchsorted(slot, np.arange(len(act) + 1))
    tstarts = np.searchsorted(own[targets], np.arange(len(act) + 1))
    most = max(1, _TABLE // (p * p))
    cut = [0]
    for t in range(1, len(act) + 1):
        if starts[t] - starts[cut[-1]] >= _CHUNK or t - cut[-1] >= most or t == len(act):
            cut.append(t)
    x = np.arange(-radius, radius + 1)
    w = np.exp(-0.5 / (sigma * sigma) * x ** 2)  # scipy.ndimage's Gaussian weights
    w /= w.sum()
    blur = dict(sigma=sigma, truncate=truncate, p=p, b=b, radius=radius)

    def batch(t0: int, t1: int) -> None:
        k = t1 - t0
        s, ps, v = slot[starts[t0]:starts[t1]] - t0, pos[starts[t0]:starts[t1]], inmask[starts[t0]:starts[t1]]
        tg_all = targets[tstarts[t0]:tstarts[t1]]
        # a tile whose sources are all in the mask has ratio 1 (num and den are the same sums)
        full = np.bincount(s, weights=v, minlength=k) == np.bincount(s, minlength=k)
        r[tg_all[full[own[tg_all] - t0]]] = 1.0
        part = ~full[s]
        s, ps = s[part], ps[part]
        v = np.ones((len(s), 2))  # channels: the mask, the occupied set
        v[:, 0] = inmask[starts[t0]:starts[t1]][part]
        orders = _pass_orders(s, ps, k, p)
        for perm in np.unique(orders[~full]):
            tiles = (orders == perm) & ~full
            keep = tiles[s]
            axes = _PERMS[perm]
            gs, gp, gv = s[keep], ps[keep], v[keep]
            for axis in axes[:2]:
                gs, gp, gv = _blur_rows(gs, gp, gv, axis, k, **blur)
            tg = tg_all[tiles[own[tg_all] - t0]]
            num, den = _sums_at(gs, gp, gv, axes[2], k, p, own[tg] - t0, rem[tg] + radius, w)
            r[tg] = np.divide(num, den, out=np.zeros(len(tg)), where=den > 0)

    # the batches are independent (disjoint tiles, disjoint voxels of r): spread over the product workers
    def job(i0: int, i1: int) -> None:
        for i in range(i0, i1):
            batch(cut[i], cut[i + 1])

    parallel_blocks(len(cut) - 1, 1, job)
    return r


_PERMS = tuple(itertools.permutations(range(3)))


def _row_keys(slot: np.ndarray, pos: np.ndarray, axis: int, p: int) -> np.ndarray:
    """The key of the row along ``axis`` through each (tile slot, position): in [0, k p^2)."""
    u, w = [a for a in range(3) if a != axis]
    return (slot * p + pos[:, u]) * p + pos[:, w]


def _pass_orders(slot: np.ndarray, pos: np.ndarray, k: int, p: int) -> np.ndarray:
    """Per tile (``k`` of them), the index in :data:`_PERMS` of its pass order: the axis whose
    rows the tile's sources fill least first, the one they fill most last."""
    fill = np.zeros((3, k), dtype=np.int64)
    for a in range(3):
        table = np.zeros(k * p * p, dtype=bool)
        table[_row_keys(slot, pos, a, p)] = True
        fill[a] = np.count_nonzero(table.reshape(k, -1), axis=1)
    order = np.argsort(fill.T, axis=1, kind="stable")
    return _perm_index(order)


def _perm_index(order: np.ndarray) -> np.ndarray:
    """Index in :data:`_PERMS` of each row of ``order`` (k, 3)."""
    code = order[:, 0] * 9 + order[:, 1] * 3 + order[:, 2]
    lut = np.zeros(27, dtype=np.int64)
    for i, q in enumerate(_PERMS):
        lut[q[0] * 9 + q[1] * 3 + q[2]] = i
    return lut[code]


def _rows(slot, pos, vals, axis, k, p):
    """Values at (tile slot, position) scattered into the rows along ``axis`` that hold any:
    (row number of every row key or -1 (k p^2,), row keys, rows (n_rows, p, channels))."""
    key = _row_keys(slot, pos, axis, p)
    table = np.zeros(k * p * p, dtype=bool)
    table[key] = True
    ukey = np.flatnonzero(table)
    number = np.cumsum(table) - 1
    number[~table] = -1
    rows = np.zeros((len(ukey), p, vals.shape[1]))
    rows[number[key], pos[:, axis]] = vals
    return number, ukey, rows


def _blur_rows(slot, pos, vals, axis, k, *, sigma, truncate, p, b, radius):
    """One separable pass along ``axis``; returns the non-zero values in the tiles' interior along
    that axis (the only ones later passes read) as (slot, position, values)."""
    u, w = [a for a in range(3) if a != axis]
    _, ukey, rows = _rows(slot, pos, vals, axis, k, p)
    rows = ndimage.gaussian_filter1d(rows, sigma, axis=1, mode="constant", truncate=truncate)[:, radius:radius + b]
    ri, ci = np.nonzero(rows[:, :, 1])  # the occupied channel: non-zero wherever the mask's is
    key = ukey[ri]
    out = np.empty((len(ri), 3), dtype=np.int64)
    out[:, axis] = ci + radius
    out[:, u] = (key // p) % p
    out[:, w] = key % p
    return key // (p * p), out, rows[ri, ci]


def _sums_at(slot, pos, vals, axis, k, p, t_slot, t_pos, w):
    """The last pass along ``axis``: the weighted sums ``w`` along it at the targets (tile slot,
    position), as (num, den)."""
    number, _, rows = _rows(slot, pos, vals, axis, k, p)
    i = number[_row_keys(t_slot, t_pos, axis, p)]
    got = i >= 0
    radius = len(w) // 2
    span = t_pos[got, axis][:, None] + np.arange(-radius, radius + 1)
    sums = np.zeros((len(i), 2))
    sums[got] = np.einsum("tdc,d->tc", rows[i[got][:, None], span], w)
    return sums[:, 0], sums[:, 1]


# ---------------------------------------------------------------------------------- dense grid (3d-dense, topdown)
def _dense_reach(st: Steps) -> int:
    """How far (in cells) the enabled steps can move a mask's boundary, plus one."""
    return st.closing + st.dilation + st.radius + 1


def _dilate(a: np.ndarray) -> np.ndarray:
    """One binary dilation with the cross (6-connected in 3D, 4-connected in 2D); outside is False."""
    out = a.copy()
    for ax in range(a.ndim):
        lo = [slice(None)] * a.ndim
        hi = [slice(None)] * a.ndim
        lo[ax], hi[ax] = slice(1, None), slice(None, -1)
        out[tuple(lo)] |= a[tuple(hi)]
        out[tuple(hi)] |= a[tuple(lo)]
    return out


def _erode(a: np.ndarray) -> np.ndarray:
    """One binary erosion with the cross; cells beyond the array count as False (scipy's default)."""
    out = a.copy()
    for ax in range(a.ndim):
        lo = [slice(None)] * a.ndim
        hi = [slice(None)] * a.ndim
        lo[ax], hi[ax] = slice(1, None), slice(None, -1)
        out[tuple(lo)] &= a[tuple(hi)]
        out[tuple(hi)] &= a[tuple(lo)]
        edge = [slice(None)] * a.ndim
        for k in (0, -1):
            edge[ax] = k
            out[tuple(edge)] = False
    return out


def _grid_ops(g: np.ndarray, st: Steps, truncate: float, dtype=np.float32) -> np.ndarray:
    """Closing -> Gaussian blur -> > 0.5 -> dilation on a dense boolean grid, cells beyond it
    counting as False (on a grid whose mask lies at least ``_dense_reach(st)`` cells inside its
    border nothing is lost). Closing and dilation use the cross structuring element via array
    shifts (the same as scipy.ndimage's binary ops with border value 0); the blur is
    scipy.ndimage.gaussian_filter (its default reflecting border) in ``dtype``."""
    for _ in range(st.closing):
        g = _dilate(g)
    for _ in range(st.closing):
        g = _erode(g)
    if st.sigma > 0:
        b = ndimage.gaussian_filter(g.astype(dtype), sigma=st.sigma, truncate=truncate)
        g = b > 0.5 if st.threshold else b > 0
    for _ in range(st.dilation):
        g = _dilate(g)
    return g
