"""Pages of read-only memory-mapped arrays: dropping them from this process once a pass is done with them.

A matrix mapped from a file (``np.memmap`` mode ``"r"``, e.g. a map's features with ``read_map(mmap=True)``
or the fast path's cached coordinates) is read through the page cache: the pages a pass touches stay
mapped into the process and count in its resident memory (RSS, PSS) until the mapping is closed, so
after one pass the whole matrix is resident, and whatever the next step allocates comes on top of it.
``madvise(MADV_DONTNEED)`` on a range of a read-only shared file mapping only unmaps its pages from this
process: they stay in the page cache (shared with every other reader of the file), the values are
unchanged, and the next access maps them again as minor faults, without reading the disk.

:func:`releaser` gives a function that drops the pages of rows ``start:stop`` of such an array, so a
chunked pass (backend/products.py) keeps about one block per worker resident instead of the matrix;
:func:`release` drops all of an array's pages. Arrays in memory and mappings not opened read-only are
left alone (DONTNEED on a copy-on-write mapping would throw away its private changes).

No torch or model code is imported here: header reads use :mod:`backend.latent_map`, which uses this.
"""

from __future__ import annotations

import mmap
from typing import Callable

import numpy as np

PAGE = mmap.PAGESIZE


def _mapping(a: np.ndarray) -> tuple[mmap.mmap, int] | None:
    """(the read-only mmap under ``a``, the byte offset of ``a``'s first element in it), or None."""
    if not isinstance(a, np.ndarray) or not hasattr(mmap, "MADV_DONTNEED"):
        return None
    b = a
    while b is not None and not isinstance(getattr(b, "_mmap", None), mmap.mmap):
        b = getattr(b, "base", None)
    if b is None or getattr(b, "mode", None) != "r":
        return None
    mm = b._mmap
    try:
        start = np.frombuffer(mm, np.uint8).ctypes.data  # the mapping's first byte (page-aligned)
    except (ValueError, TypeError, BufferError):  # closed
        return None
    off = a.ctypes.data - start
    if off < 0 or off + (a.nbytes if a.size else 0) > len(mm):
        return None
    return mm, off


def _drop(mm: mmap.mmap, lo: int, hi: int) -> None:
    """DONTNEED the whole pages inside bytes lo:hi of ``mm`` (pages shared with a neighbour stay)."""
    try:
        lo = -(-lo // PAGE) * PAGE
        hi = min(hi, len(mm)) // PAGE * PAGE
        if hi > lo:
            mm.madvise(mmap.MADV_DONTNEED, lo, hi - lo)
    except (OSError, ValueError):  # closed or not supported: only the memory accounting differs
        pass


def releaser(a: np.ndarray) -> Callable[[int, int], None] | None:
    """A function ``(start, stop)`` that drops the pages of rows ``start:stop`` of ``a`` (a 1-d or
    n-d array whose rows are its first axis) from this process; None when ``a`` is not a read-only
    memory map (nothing to drop). Pages that rows outside ``start:stop`` share are kept."""
    if a.ndim == 0 or a.shape[0] == 0:
        return None
    found = _mapping(a)
    if found is None:
        return None
    mm, off = found
    st = a.strides[0]
    if st <= 0:
        return None
    row_bytes = a[0].nbytes if a.ndim > 1 else a.itemsize

    def release(start: int, stop: int) -> None:
        if stop > start:
            _drop(mm, off + start * st, off + (stop - 1) * st + row_bytes)
    return release


def release(a: np.ndarray) -> bool:
    """Drop every page of ``a`` from this process; False (nothing done) when ``a`` is not a
    read-only memory map."""
    r = releaser(a) if isinstance(a, np.ndarray) else None
    if r is None:
        return False
    r(0, a.shape[0])
    return True


GATHER_SPAN_BYTES = 16 << 20  # a gather reads the rows of this many bytes of the matrix at a time


def gather(a: np.ndarray, rows) -> np.ndarray:
    """``a[rows]`` for a 1-d integer array ``rows`` (any order, repeats allowed). Of a read-only memory
    map, the rows are read span by span of :data:`GATHER_SPAN_BYTES` in file order and each span's
    pages dropped after it: scattered rows would otherwise map most of the matrix, since the kernel
    maps the pages around a fault with it (a whole 2 MB folio where the page cache holds large ones)."""
    rows = np.asarray(rows)
    drop = releaser(a) if rows.ndim == 1 and rows.dtype.kind in "iu" and len(rows) else None
    if drop is None:
        return a[rows]
    rows = rows.astype(np.int64, copy=False)
    rows = np.where(rows < 0, rows + a.shape[0], rows)
    if rows.min() < 0 or rows.max() >= a.shape[0]:
        return a[rows]  # numpy's own IndexError
    out = np.empty((len(rows),) + a.shape[1:], a.dtype)
    order = np.argsort(rows, kind="stable")
    srt = rows[order]
    span = max(1, GATHER_SPAN_BYTES // max(1, a.strides[0]))
    cuts = np.searchsorted(srt, np.arange(int(srt[0]) // span * span, int(srt[-1]) + span, span))
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        if hi > lo:
            out[order[lo:hi]] = a[srt[lo:hi]]
            drop(int(srt[lo]), int(srt[hi - 1]) + 1)
    return out


class ReleasingRows:
    """A read-only view of an (N, ...) array for code that reads its rows by indexing: ``view[rows]``
    (a 1-d integer array) is :func:`gather`, ``view[start:stop]`` a copy of those rows whose pages
    are then dropped (of a read-only memory map), so the distinctness sets' samples and a re-voxelising
    pass in blocks hold a span or a block of the matrix at a time, not most of it. Other indexing
    goes to the array as it is."""

    def __init__(self, a: np.ndarray) -> None:
        self.array = a
        self.shape, self.ndim, self.dtype = a.shape, a.ndim, a.dtype

    def __len__(self) -> int:
        return len(self.array)

    def __getitem__(self, key):
        if isinstance(key, np.ndarray) and key.ndim == 1 and key.dtype.kind in "iu":
            return gather(self.array, key)
        if isinstance(key, slice) and key.step in (None, 1):
            drop = releaser(self.array)
            if drop is not None:
                start, stop, _ = key.indices(len(self.array))
                out = np.array(self.array[key])
                drop(start, stop)
                return out
        return self.array[key]

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self.array, dtype=dtype)
