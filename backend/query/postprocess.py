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

import ctypes
import functools
import itertools
import logging
import os
import threading
from importlib import resources

import numpy as np
from scipy import ndimage

from ..errors import LSMError
from ..latent_map import LatentMap
from ..products import native_library, parallel_blocks
from .params import PostProcess, Steps

_MAX_KEY = 2 ** 62  # linear keys of a box must fit in int64
_CHUNK = 100_000  # blur sources per batch of tiles (bounds the row arrays to some tens of MB)
_TABLE = 4_000_000  # row-table cells per batch of tiles
_LUT_CELLS = 64_000_000  # tile boxes up to this size are looked up in a table
# Grown tiles of up to this many cells (side p = 8 radius <= 161: sigma <= ~7 cells) are blurred by
# the native loops in a dense buffer per worker (2 x 8 + 2 x 4 bytes a cell: 100 MB at the limit).
_NATIVE_MAX_CELLS = 1 << 22

log = logging.getLogger(__name__)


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
        return _occupied(m, mask, st, pp.truncate)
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
def _occupied(m: LatentMap, mask: np.ndarray, st: Steps, truncate: float) -> np.ndarray:
    """Closing, normalised blur, threshold and dilation on the occupied voxels of ``m``."""
    out = np.zeros(len(mask), dtype=bool)
    if not mask.any():
        return out
    g = _graph(m)
    x = mask[g.order]
    if st.closing:
        x = _close(g, x, st.closing)
    if st.sigma > 0:
        r = g.blur(x, st.sigma, st.radius, truncate)
        x = r > 0.5 if st.threshold else r > 0
    if st.dilation:
        x = _spread(g, x, None, st.dilation) >= 0
    out[g.order] = x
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
        raise LSMError(f"the map's occupied voxels span {tuple(int(d) for d in dims)} cells, too large to index",
                       field="postprocess")


def _ranges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The concatenation of ``arange(lo[i], hi[i])`` over i (int64)."""
    n = hi - lo
    nz = n > 0
    lo, hi, n = lo[nz], hi[nz], n[nz]
    if not len(n):
        return np.zeros(0, dtype=np.int64)
    step = np.ones(int(n.sum()), dtype=np.int64)
    step[0] = lo[0]
    step[np.cumsum(n)[:-1]] = lo[1:] - hi[:-1] + 1
    return np.cumsum(step)


def _graph(m: LatentMap) -> "_Graph":
    """The post-processing structures of ``m``'s occupied voxels (made once per map and kept on it:
    they depend on the voxels only, never on a mask or a query; several sessions share them)."""
    g = getattr(m, "_postprocess_graph", None)
    if g is None:
        with m.__dict__.setdefault("_postprocess_lock", threading.Lock()):  # setdefault is atomic
            g = getattr(m, "_postprocess_graph", None)
            if g is None:
                g = _Graph(m)
                m._postprocess_graph = g
    return g


class _Graph:
    """A map's occupied voxels sorted by linear key in their box (one empty cell of margin, so a
    neighbour key never wraps), their 6-neighbour table (so each step of a spread is a gather) and,
    per kernel radius, a cut of space into tiles (:class:`_Tiles`) with, per blur, the occupancy
    term G*O of the normalised blur of every tile a query has reached so far (it depends on the
    voxels only: a query computes the mask's term G*C and reads G*O from here)."""

    _KEEP = 3  # tile cuts and occupancy blurs kept (sizes in metres can change between queries)

    def __init__(self, m: LatentMap):
        keys, order, off, shape = m._index  # sorted keys of the map's box, and their rows
        self.order = order
        dims = np.asarray(shape, dtype=np.int64) + 2
        _check_box(dims)
        loc = m.indices[order].astype(np.int64) - (off - 1)
        if dims.max() < 2 ** 31:
            loc = loc.astype(np.int32)  # half the memory; keys are made in int64
        self.loc = loc  # coordinates >= 1, sorted by key (C order: the same order as the map's keys)
        keys = _linear(loc, dims)
        n = len(keys)
        # nbr[i, j]: the row of voxel i's neighbour along +x, +y, +z (j = 0, 1, 2) and -x, -y, -z (3, 4, 5), or -1
        lib = _native()
        if lib is not None and n < 2 ** 31:  # one merge walk per axis
            self.nbr = np.empty((n, 6), dtype=np.int32)
            keys = np.ascontiguousarray(keys, dtype=np.int64)
            lib.lsm_neighbours(keys.ctypes.data, n, int(dims[1] * dims[2]), int(dims[2]), self.nbr.ctypes.data)
        else:  # two binary searches of the sorted keys, the z neighbours by adjacency
            self.nbr = nbr = np.full((n, 6), -1, dtype=np.int32 if n < 2 ** 31 else np.int64)
            if n > 1:
                src = np.flatnonzero(keys[1:] == keys[:-1] + 1)  # +z: the next key when it is adjacent
                nbr[src, 2], nbr[src + 1, 5] = src + 1, src
            for j, s in ((0, int(dims[1] * dims[2])), (1, int(dims[2]))):
                q = keys + s
                i = np.minimum(np.searchsorted(keys, q), n - 1)
                src = np.flatnonzero(keys[i] == q)
                nbr[src, j], nbr[i[src], j + 3] = i[src], src
        self._lock = threading.Lock()
        self._tiles: dict[int, _Tiles] = {}
        self._occ: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def neighbours(self, rows: np.ndarray) -> np.ndarray:
        """The occupied 6-neighbours of voxels ``rows`` (with repeats)."""
        found = self.nbr[rows].ravel()
        return found[found >= 0]

    def tiles(self, radius: int) -> "_Tiles":
        with self._lock:
            t = self._tiles.get(radius)
        if t is None:
            t = _Tiles(self.loc, radius)
            with self._lock:
                t = self._tiles.setdefault(radius, t)
                while len(self._tiles) > self._KEEP:
                    self._tiles.pop(next(iter(self._tiles)))
        return t

    def blur(self, x: np.ndarray, sigma: float, radius: int, truncate: float) -> np.ndarray:
        """r = G*x / G*occupied at every voxel (sorted order), G the Gaussian of ``sigma`` cells
        truncated at ``radius`` cells per axis, zero outside the occupied set: what
        scipy.ndimage.gaussian_filter(mode="constant") gives on the dense grid, divided. 0 where no
        voxel of ``x`` is within ``radius``.

        Space is cut into tiles of side B = max(16, 6 radius); a tile holding a voxel within
        ``radius`` of the mask is blurred from the voxels of its tile grown by ``radius`` (the
        sources), separably: a pass along one axis over the rows of that grown tile that hold a
        non-zero value (keeping the tile's interior along that axis), then along a second, then the
        sums along the third read at the tile's voxels only. The axis along which the tile's voxels
        fill the most rows (a surface's normal) goes last, so a surface stays a surface until the
        final sums and the work follows the occupied voxels, not the tiles' volume. A tile whose
        sources all lie in the mask has ratio 1. The mask's term G*mask is made from the mask's
        voxels only, or, in a tile where most sources are in the mask, as G*occupied - G*(occupied
        outside the mask) from the others; the occupancy term G*occupied depends on the voxels alone
        and is made once per map, blur size and tile (:meth:`occupancy`), so later queries do not pay
        it again.
        """
        n = len(x)
        r = np.zeros(n)
        if radius == 0 or not x.any():
            r[x] = 1.0
            return r
        t = self.tiles(radius)
        w = _weights(sigma, radius)
        ins = x[t.row]  # each source entry: in the mask?
        cnt = np.bincount(t.slot, weights=ins, minlength=t.k)
        active = cnt > 0
        full = active & (cnt == t.count)  # every source of the grown tile is in the mask: the same sums
        r[full[t.own]] = 1.0
        part = active & ~full
        if not part.any():
            return r
        den = self.occupancy(sigma, radius, truncate, part)
        # G*x = G*O - G*(O \ x): where most of a tile's sources are in x, blur the few that are not
        flip = part & (2 * cnt > t.count)
        num = np.zeros(n)
        t.sums(part & ~flip, x, w, sigma, truncate, num, cnt)
        if flip.any():
            t.sums(flip, ~x, w, sigma, truncate, num, t.count - cnt)
            sel = flip[t.own]
            num[sel] = den[sel] - num[sel]
        sel = part[t.own]
        r[sel] = num[sel] / den[sel]  # den >= w[radius]^3 > 0: a voxel is its own source
        return r

    def occupancy(self, sigma: float, radius: int, truncate: float, tiles: np.ndarray | None = None) -> np.ndarray:
        """G*O at every voxel (sorted order) of the ``tiles`` (bool per tile of :meth:`tiles`;
        None: all), made for the tiles no query has reached yet (one query at a time fills them)."""
        t = self.tiles(radius)
        key = (float(sigma), int(radius), float(truncate))
        with self._lock:
            occ = self._occ.get(key)
            if occ is None:
                occ = self._occ[key] = (np.zeros(len(self.order)), np.zeros(t.k, dtype=bool))
                while len(self._occ) > self._KEEP:
                    self._occ.pop(next(iter(self._occ)))
            den, done = occ
            need = ~done if tiles is None else tiles & ~done
            if need.any():
                t.sums(need, None, _weights(sigma, radius), sigma, truncate, den)
                done |= need
        return den


def prepare(m: LatentMap, pp: PostProcess) -> None:
    """Make what ``pp`` on ``m`` needs whatever the mask (the voxel graph, the tile cut and the
    occupancy term of the blur), so that the first query does not wait for it: the dashboard calls
    this when a map has loaded. A no-op unless ``pp`` runs in ``3d``."""
    if not pp.active or pp.where != "3d":
        return
    st = pp.in_cells(m.cell_size)
    g = _graph(m)
    if st.sigma > 0 and st.radius > 0:
        g.occupancy(st.sigma, st.radius, pp.truncate)


def _weights(sigma: float, radius: int) -> np.ndarray:
    x = np.arange(-radius, radius + 1)
    w = np.exp(-0.5 / (sigma * sigma) * x ** 2)  # scipy.ndimage's Gaussian weights
    return w / w.sum()


_BITS = 21  # bits per axis of a packed position (a grown tile's side p < 2^21)


def _pack(rem: np.ndarray, shift) -> np.ndarray:
    """Positions ``rem + shift`` (n, 3), each in [0, 2^21), packed into one int64 (one gather
    instead of three when they are sorted)."""
    r = rem.astype(np.int64) + np.asarray(shift, dtype=np.int64)
    return (r[:, 0] << (2 * _BITS)) | (r[:, 1] << _BITS) | r[:, 2]


def _unpack(k: np.ndarray) -> np.ndarray:
    """The (n, 3) int64 positions of :func:`_pack`."""
    mask = (1 << _BITS) - 1
    return np.stack([k >> (2 * _BITS), (k >> _BITS) & mask, k & mask], axis=1)


class _Tiles:
    """Space cut into tiles of side B = max(16, 6 radius) over a map's occupied voxels ``loc``
    (coordinates >= 1): each tile's sources (the voxels of the tile grown by ``radius``: its own,
    and its neighbours' within ``radius`` of it) sorted by tile, with their positions in the grown
    tile, and the pass order of each tile (see :meth:`_Graph.blur`). Mask-independent."""

    def __init__(self, loc: np.ndarray, radius: int):
        self.radius = radius
        self.b = b = max(16, 6 * radius)
        self.p = b + 2 * radius
        hi = loc.max(axis=0).astype(np.int64) if len(loc) else np.zeros(3, np.int64)
        tdims = (hi + b) // b + 2  # tile indices >= 1 (coordinates + b), one empty tile beyond the last
        _check_box(tdims)
        small = int(hi.max()) + b < 2 ** 31  # int32 arithmetic is several times faster
        lib = _native()
        if (lib is not None and loc.dtype == np.int32 and small and b < 2 ** 15 and len(loc) < 2 ** 31
                and float(np.prod(tdims.astype(np.float64))) <= _LUT_CELLS):
            self._native_sources(lib, loc, tdims)
            return
        loc = loc.astype(np.int32 if small else np.int64) + b  # tile indices >= 1: neighbours' indices >= 0
        tile = loc // b
        rem = (loc - tile * b).astype(np.int16 if b < 2 ** 15 else np.int64)
        del loc
        tkey = _linear(tile, tdims)
        tiles = np.unique(tkey)
        self.k = k = len(tiles)
        slot_of = _lookup(tiles, tdims)
        sdt = np.uint16 if k < 2 ** 16 else np.int32 if k < 2 ** 31 else np.int64  # uint16: a radix sort
        self.own = own = slot_of(tkey).astype(sdt)
        self.tpos = rem + np.int16(radius)  # each voxel's position in its own grown tile
        n = len(rem)
        rdt = np.int32 if n < 2 ** 31 else np.int64
        near = {0: None, -1: rem < radius, 1: rem >= b - radius}  # per offset, per axis
        slots, packs, rows = [], [], []
        for o in itertools.product((0, -1, 1), repeat=3):
            ok = [near[o[a]][:, a] for a in range(3) if o[a]]
            if ok:
                rw = np.flatnonzero(np.logical_and.reduce(ok)).astype(rdt)
                sl = slot_of(tkey[rw] + int((o[0] * tdims[1] + o[1]) * tdims[2] + o[2]))
                hit = sl >= 0
                rw, sl = rw[hit], sl[hit].astype(sdt)
                r3 = rem[rw]
            else:
                rw, sl, r3 = np.arange(n, dtype=rdt), own, rem
            slots.append(sl)
            packs.append(_pack(r3, radius - b * np.array(o)))  # positions in the grown tile, in [0, p)
            rows.append(rw)
        del near, tkey
        slot = np.concatenate(slots)
        del slots
        by = np.argsort(slot, kind="stable")
        self.slot = slot[by]
        del slot
        self.pack = np.concatenate(packs)[by]
        del packs
        self.row = np.concatenate(rows)[by]
        del rows, by
        self.starts = np.searchsorted(self.slot, np.arange(k + 1))
        self.count = np.diff(self.starts)
        self._finish()

    def _native_sources(self, lib, loc: np.ndarray, tdims: np.ndarray) -> None:
        """The same arrays as the numpy constructor, in the same order, from passes in C (the tiles
        that hold voxels, counts per tile and offset, then the sources written in place: no sort)."""
        n = len(loc)
        loc = np.ascontiguousarray(loc, dtype=np.int32)
        lut = np.zeros(int(np.prod(tdims)), dtype=np.int64)
        td = np.ascontiguousarray(tdims, dtype=np.int64)
        args = (loc.ctypes.data, n, self.b, self.radius, td.ctypes.data, lut.ctypes.data)
        if lib.lsm_tile_sources(*args, -1, None, None, None, None, None, None, None) != 0:
            raise LSMError("post-processing: a voxel's tile falls outside the tile box", field="postprocess")
        tiles = np.flatnonzero(lut)
        self.k = k = len(tiles)
        lut[:] = -1
        lut[tiles] = np.arange(k)
        counts = np.zeros(k * 27, dtype=np.int64)
        self.own = np.empty(n, dtype=np.int32)
        self.tpos = np.empty((n, 3), dtype=np.int16)
        if lib.lsm_tile_sources(*args, 0, counts.ctypes.data, self.own.ctypes.data, self.tpos.ctypes.data,
                                None, None, None, None) != 0:
            raise LSMError("post-processing: a voxel's tile falls outside the tile box", field="postprocess")
        cursor = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        total = int(counts.sum())
        self.slot = np.empty(total, dtype=np.int32)
        self.pack = np.empty(total, dtype=np.int64)
        self.row = np.empty(total, dtype=np.int32)
        lib.lsm_tile_sources(*args, 1, counts.ctypes.data, self.own.ctypes.data, self.tpos.ctypes.data,
                             cursor.ctypes.data, self.slot.ctypes.data, self.pack.ctypes.data, self.row.ctypes.data)
        self.count = counts.reshape(k, 27).sum(axis=1)
        self.starts = np.concatenate([[0], np.cumsum(self.count)]).astype(np.int64)
        self._finish()

    def _finish(self) -> None:
        """The voxels by their own tile, and each tile's pass order from its sources."""
        k, p = self.k, self.p
        own = self.own.astype(np.uint16) if k < 2 ** 16 else self.own  # uint16: a radix sort
        self.targets = np.argsort(own, kind="stable")  # voxels by their own tile
        self.tstarts = np.concatenate([[0], np.cumsum(np.bincount(own, minlength=k))]).astype(np.int64)
        # the pass order of each tile, from its sources (in batches: the row tables are k p^2 cells)
        lib = _native()
        if lib is not None and p < 2 ** 15:
            fill = np.zeros((k, 3), dtype=np.int64)
            if lib.lsm_tile_fill(self.starts.ctypes.data, self.pack.ctypes.data, k, p, fill.ctypes.data) == 0:
                self.perm = _perm_index(np.argsort(fill, axis=1, kind="stable"))
                return
        self.perm = np.zeros(k, dtype=np.int64)
        most = max(1, _TABLE // (p * p))
        for t0 in range(0, k, most):
            t1 = min(k, t0 + most)
            e0, e1 = self.starts[t0], self.starts[t1]
            self.perm[t0:t1] = _pass_orders(self.slot[e0:e1].astype(np.int64) - t0, _unpack(self.pack[e0:e1]),
                                            t1 - t0, p)

    def sums(self, tiles: np.ndarray, within: np.ndarray | None, w: np.ndarray, sigma: float, truncate: float,
             out: np.ndarray, sizes: np.ndarray | None = None) -> None:
        """G * (the sources of ``within``, every source if None) at the voxels of the ``tiles``
        (bool per tile), written into ``out`` (per voxel); batches of whole tiles of about
        :data:`_CHUNK` sources, spread over the product workers (disjoint tiles, disjoint voxels)."""
        sel = np.flatnonzero(tiles)
        if not len(sel):
            return
        p, b, radius = self.p, self.b, self.radius
        most = max(1, _TABLE // (p * p))
        if sizes is None:  # sources of ``within`` per tile (the caller may know them)
            sizes = self.count if within is None else np.bincount(self.slot, weights=within[self.row],
                                                                  minlength=self.k)
        size = sizes[sel]
        acc = np.concatenate([[0], np.cumsum(size)])
        lib = _native()
        native = lib is not None and p ** 3 <= _NATIVE_MAX_CELLS and self.row.dtype == np.int32
        cut = [0]
        for i in range(1, len(sel) + 1):
            if acc[i] - acc[cut[-1]] >= _CHUNK or (i - cut[-1] >= most and not native) or i == len(sel):
                cut.append(i)
        if native:
            wi = None if within is None else np.ascontiguousarray(within, dtype=bool).view(np.uint8)
            wc = np.ascontiguousarray(w, dtype=np.float64)
            args = [self.starts.ctypes.data, self.pack.ctypes.data, self.row.ctypes.data,
                    None if wi is None else wi.ctypes.data, self.tstarts.ctypes.data, self.targets.ctypes.data,
                    self.tpos.ctypes.data, self.perm.ctypes.data, wc.ctypes.data, radius, b, p, out.ctypes.data]

            def native_job(j0: int, j1: int) -> None:
                for j in range(j0, j1):
                    if lib.lsm_blur_tiles(sel.ctypes.data, cut[j], cut[j + 1], *args) != 0:
                        raise MemoryError("post-processing: no memory for a tile's blur buffers")

            parallel_blocks(len(cut) - 1, 1, native_job)
            return
        blur = dict(sigma=sigma, truncate=truncate, p=p, b=b, radius=radius)

        def batch(i0: int, i1: int) -> None:
            tl = sel[i0:i1]
            k = len(tl)
            e = _ranges(self.starts[tl], self.starts[tl + 1])
            if within is not None:
                e = e[within[self.row[e]]]
            s = np.searchsorted(tl, self.slot[e])  # local tile numbers
            ps = _unpack(self.pack[e])
            v = np.ones((len(e), 1))
            tg = self.targets[_ranges(self.tstarts[tl], self.tstarts[tl + 1])]
            ts = np.searchsorted(tl, self.own[tg])
            perms = self.perm[tl]
            for perm in np.unique(perms):
                mine = perms == perm
                keep = mine[s]
                axes = _PERMS[perm]
                gs, gp, gv = s[keep], ps[keep], v[keep]
                for axis in axes[:2]:
                    gs, gp, gv = _blur_rows(gs, gp, gv, axis, k, **blur)
                at = mine[ts]
                out[tg[at]] = _sums_at(gs, gp, gv, axes[2], k, p, ts[at], self.tpos[tg[at]].astype(np.int64), w)[:, 0]

        def job(j0: int, j1: int) -> None:
            for j in range(j0, j1):
                batch(cut[j], cut[j + 1])

        parallel_blocks(len(cut) - 1, 1, job)


def _native():
    """The native loops (backend/kernels/postprocess.c), built on first use; None if unavailable or
    switched off (``LSM_NATIVE_POSTPROCESS=0``; then numpy runs the same steps, same masks)."""
    if os.environ.get("LSM_NATIVE_POSTPROCESS", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    return _native_load()


@functools.cache  # once per process (two first callers at once may both load it: the same library)
def _native_load():
    try:
        src = resources.files("backend").joinpath("kernels/postprocess.c").read_text(encoding="utf-8")
        lib = native_library("postprocess", src)
        if lib is None:
            log.info("native post-processing loops unavailable (no C compiler); using numpy")
            return None
        ptr, i64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int32
        lib.lsm_spread.argtypes = [ptr, i64, ptr, ptr, i32, ptr]
        lib.lsm_spread.restype = ctypes.c_int
        lib.lsm_blur_tiles.argtypes = [ptr, i64, i64] + [ptr] * 9 + [i32, i32, i32, ptr]
        lib.lsm_blur_tiles.restype = ctypes.c_int
        lib.lsm_neighbours.argtypes = [ptr, i64, i64, i64, ptr]
        lib.lsm_neighbours.restype = None
        lib.lsm_tile_sources.argtypes = [ptr, i64, i32, i32, ptr, ptr, ctypes.c_int] + [ptr] * 7
        lib.lsm_tile_sources.restype = ctypes.c_int
        lib.lsm_tile_fill.argtypes = [ptr, ptr, i64, i32, ptr]
        lib.lsm_tile_fill.restype = ctypes.c_int
        return lib
    except Exception as e:  # never fatal: numpy computes the same steps
        log.warning("native post-processing loops not loaded (%s); using numpy", e)
        return None


def _spread(g: _Graph, seeds: np.ndarray, within: np.ndarray | None, depth: int) -> np.ndarray:
    """Cross steps from ``seeds`` over occupied voxels (only into ``within`` if given), at most
    ``depth``: the number of steps to each voxel, -1 where not reached. ``>= 0`` is ``depth``
    iterations of the cross's dilation restricted to the occupied voxels."""
    lib = _native()
    if lib is not None and g.nbr.dtype == np.int32:
        dist = np.empty(len(seeds), dtype=np.int32)
        sd = np.ascontiguousarray(seeds, dtype=bool).view(np.uint8)
        wi = None if within is None else np.ascontiguousarray(within, dtype=bool).view(np.uint8)
        if lib.lsm_spread(g.nbr.ctypes.data, len(sd), sd.ctypes.data, None if wi is None else wi.ctypes.data,
                          int(depth), dist.ctypes.data) == 0:
            return dist
        raise MemoryError("post-processing: no memory for the spread's fronts")
    dist = np.full(len(seeds), -1, dtype=np.int32)
    dist[seeds] = 0
    front = np.flatnonzero(seeds)
    slot = None  # scratch: the last write to a voxel wins, so one copy of each repeated neighbour is kept
    for d in range(1, depth + 1):
        if not len(front):
            break
        nb = g.neighbours(front)
        nb = nb[dist[nb] < 0]
        if within is not None:
            nb = nb[within[nb]]
        dist[nb] = d
        if 8 * len(nb) > len(dist):
            front = np.flatnonzero(dist == d)
        else:  # the distinct neighbours without a sort (order does not matter: the next step is a gather)
            if slot is None:
                slot = np.empty(len(dist), dtype=np.int64)
            at = np.arange(len(nb))
            slot[nb] = at
            front = nb[slot[nb] == at]
    return dist


def _close(g: _Graph, m: np.ndarray, k: int) -> np.ndarray:
    """``k`` dilations then ``k`` erosions with the cross on the occupied voxels: dilation adds
    occupied neighbours; erosion removes a voxel with an occupied neighbour outside the set
    (empty cells do not erode). The erosions of the grown set Y remove exactly the voxels within k
    steps, through Y, of its occupied outside neighbours (those k + 1 steps from the mask), so one
    spread from that rim does them. Contains ``m``."""
    d = _spread(g, m, None, k + 1)
    grown = (d >= 0) & (d <= k)
    return grown & (_spread(g, d == k + 1, grown, k) < 0)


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
    number = np.cumsum(table, dtype=np.int32 if len(table) < 2 ** 31 else np.int64) - 1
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
    ri, ci = np.nonzero(rows[:, :, 0])  # rows hold one channel (the mask's or the occupancy's term)
    key = ukey[ri]
    out = np.empty((len(ri), 3), dtype=np.int64)
    out[:, axis] = ci + radius
    out[:, u] = (key // p) % p
    out[:, w] = key % p
    return key // (p * p), out, rows[ri, ci]


def _sums_at(slot, pos, vals, axis, k, p, t_slot, t_pos, w):
    """The last pass along ``axis``: the weighted sums ``w`` along it at the targets (tile slot,
    position), per channel (n_targets, channels)."""
    number, _, rows = _rows(slot, pos, vals, axis, k, p)
    i = number[_row_keys(t_slot, t_pos, axis, p)]
    got = i >= 0
    radius = len(w) // 2
    span = t_pos[got, axis][:, None] + np.arange(-radius, radius + 1)
    sums = np.zeros((len(i), vals.shape[1]))
    sums[got] = np.einsum("tdc,d->tc", rows[i[got][:, None], span], w)
    return sums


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
