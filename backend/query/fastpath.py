"""The exact low-rank fast path of masks and counts (docs/methods.md §2.5).

Real feature matrices have most of their energy in a few dozen directions. Per map, an orthonormal
basis ``B`` (D x k, the top eigenvectors of the second moment of a seeded sample of rows) and per
voxel its coordinates ``c = B^T x`` (k float32) and two bounds, ``resid >= ||x - B c||`` and
``leak >= ||B^T (x - B c)|| + gamma_k ||c||``, give every product ``x . t`` within an interval from a
k-dimensional product:

    x . t = c . y + e . (t - B y) + (B^T e) . y      (e = x - B c, y = B^T t rounded to float32)

so ``|dot(x, t) - fl(c . y)| <= resid p + leak ||y|| + gamma_D ||x|| ||t||`` with ``p = ||t - B y||``
(Cauchy-Schwarz; the last term covers the float32 rounding of the full product itself, in any
summation order). A voxel whose interval decides the mask (above or below the threshold, the query
clearly best or clearly beaten) takes that answer; the others are recomputed with the full
product's own kernel on those rows only (:func:`backend.products.dot_rows`, bit for bit), so masks
are identical to the full product's, ties included.

Used by the query modes for masks and predicted labels (threshold, vlmaps, segmentation); scores
that are shown (per-voxel colours, PR curves) are computed by the full product when first asked
for (:class:`backend.query.registry.QueryResult` holds them lazily).

The basis is built in the background after the first query of a map (one pass over the features;
that query and those until it is ready use the full product) and kept on the map and, for a map
read from a file, in the user cache (``$LSM_CACHE_DIR`` or
``~/.cache/lsm-inspector``, folder ``fastpath``) keyed by the file's identity (device, inode, size,
modification time) and :data:`BASIS_VERSION`; a cache file that does not match, fails its
checksum or fails a spot check against the map's rows is rebuilt, never trusted.

Public entry points (stable; bench/scale.py calls them): :func:`basis`, :func:`threshold_mask`,
:func:`positive_mask`, :func:`best_mask`, :func:`argmax_columns`, :func:`last_stats`.
"""

from __future__ import annotations

import atexit
import hashlib
import json
import logging
import os
import threading
import warnings
import zlib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .. import products
from ..errors import LSMError
from ..io.atomic import atomic_path
from ..latent_map import LatentMap
from ..pages import gather, releaser
from ..userdirs import private_dir, user_cache_dir

log = logging.getLogger(__name__)

BASIS_VERSION = 1
# Maps with fewer feature values than this use the full product (it is fast enough; no basis is made).
MIN_VALUES = 1 << 27  # 134M values (262k x 512); the sample maps (135k x 384 = 52M) are faster without it
MAX_RANK, MIN_RANK = 64, 8
# The basis keeps this fraction of the sample's energy (capped by MAX_RANK).
ENERGY = 0.997
SAMPLE_ROWS = 16384
SEED = 0
CHUNK_ROWS = 32768  # rows per block of the interval pass (a few MB of float32 per block)
BUILD_BLOCK_BYTES = 64 << 20  # features per block of the basis's pass (its coordinates go to the cache per block)
# Above this fraction of unsure rows, they are read from one full product rather than gathered.
RECHECK_FULL = 0.12
PILOT_ROWS = 4096  # rows of the pilot block that estimates the unsure fraction
FULL_ROWS = 1 << 17  # rows per block where the full product decides (its (rows, K) values, never (N, K))
REDUCE_ROWS = 4096  # rows per block where it decides every row: each worker reduces its own blocks
SPOT_ROWS = 64  # rows of a cached basis checked against the map when it is loaded
_U = 2.0 ** -24  # unit roundoff of float32


def _gamma(n: int) -> float:
    """Higham's gamma_n = n u / (1 - n u) for float32 (a bound on the relative error of a sum of
    n products in any order), with a 1 % safety factor."""
    return 1.01 * (n + 4) * _U / (1 - (n + 4) * _U)


@dataclass(eq=False)
class Basis:
    """A map's basis ``B`` (D, k) float32, coordinates ``coords`` (N, k) float32 and the per-voxel
    bound columns ``bounds`` (N, 3) float32: resid, leak and gamma_D * (upper bound of ||x||)."""

    B: np.ndarray
    coords: np.ndarray
    bounds: np.ndarray
    source: str = "built"  # "built", "cache", "memory"

    @property
    def rank(self) -> int:
        return int(self.B.shape[1])


@dataclass
class Stats:
    """What the last fast-path call did: rows, rows recomputed in full, columns, basis rank."""

    rows: int = 0
    rechecked: int = 0
    columns: int = 0
    rank: int = 0
    basis: str = ""

    @property
    def fraction(self) -> float:
        return self.rechecked / self.rows if self.rows else 0.0


_STATS = threading.local()
_BUILD_LOCK = threading.Lock()
_SUSPENDED = threading.local()
_NO_BUILD = threading.local()  # see without_build
_BUILDS: set[threading.Thread] = set()  # background builds running
_STOP = threading.Event()  # set at exit: a background build stops at its next block


class _Stopped(Exception):
    pass


@contextmanager
def _raised(flag: threading.local):
    """A block within which ``flag.depth`` (per thread) is one higher: nested blocks count."""
    depth = getattr(flag, "depth", 0)
    flag.depth = depth + 1
    try:
        yield
    finally:
        flag.depth = depth


def without_build():
    """Within this block (in this thread), masks use a basis already made or cached but never start
    making one: for a one-shot `lsm query`, which would exit before the basis is done, having spent a
    core and the memory of a pass on it (the dashboard and bench/fastpath.py make it)."""
    return _raised(_NO_BUILD)


@atexit.register
def _stop_builds() -> None:
    """At exit, stop a background build at its next block and wait for it: a daemon thread left inside a
    BLAS call (the basis's eigendecomposition) when the process exits hangs the exit in OpenBLAS's
    shutdown (seen with `lsm query`, whose build thread was still running)."""
    _STOP.set()
    for t in list(_BUILDS):
        t.join(timeout=60)


def suspended():
    """Within this block (in this thread), :func:`applies` is False: masks come from the full product
    and no basis is made. For callers that compute every query's full scores anyway (the
    queryability stage of `lsm eval`): there the basis, its build and its coordinates are pure cost."""
    return _raised(_SUSPENDED)


def last_stats() -> Stats:
    """The :class:`Stats` of this thread's last fast-path mask (recheck fraction and so on)."""
    return getattr(_STATS, "value", Stats())


# ---------------------------------------------------------------------------------- when it applies
def applies(m: LatentMap, columns: int = 1) -> bool:
    """Whether masks of ``m`` with ``columns`` query vectors go through the fast path: the product of
    ``m`` is row-independent (the native kernels, :func:`backend.products.row_independent`), D > MAX_RANK,
    and the map has at least MIN_VALUES feature values. ``LSM_FASTPATH=0`` switches it off (so does
    :func:`suspended`, in its thread), ``LSM_FASTPATH=always`` drops the size condition (tests, benchmarks)."""
    mode = os.environ.get("LSM_FASTPATH", "1").strip().lower()
    if mode in ("0", "false", "no", "off") or getattr(_SUSPENDED, "depth", 0):
        return False
    if m.dim <= MAX_RANK or (m.features.size < MIN_VALUES and mode != "always"):
        return False
    return products.row_independent(m.features, columns)


# ---------------------------------------------------------------------------------- the basis
def basis(m: LatentMap, *, use_cache: bool = True, wait: bool = True) -> Basis | None:
    """The basis of ``m``: kept on the map after the first call; else loaded from the user cache
    when a valid one matches the file, else built (one pass over the features) and cached.

    ``wait=False`` (what the masks use) never makes the caller wait for a build: it returns a basis
    already made or loaded from the cache, else None after starting the build in a background thread
    (the query then uses the full product; the next one the basis), unless :func:`without_build`
    is in force (a one-shot `lsm query`: the dashboard and bench/fastpath.py make the bases that
    later `lsm query` runs load). At exit, a build still running stops at its next block.
    """
    b = m._fastpath
    if b is not None or not wait and not _BUILD_LOCK.acquire(blocking=False):
        return b  # (no wait: another build runs; this query uses the full product)
    if not wait:
        try:
            key = _file_key(m) if use_cache else None
            b = _load(m, key) if key is not None else None
            if b is not None:
                m._fastpath = b
                return b
        finally:
            _BUILD_LOCK.release()
        if not getattr(_NO_BUILD, "depth", 0) and not _STOP.is_set():
            t = threading.Thread(target=_background, args=(m, use_cache), name="lsm-fastpath-basis", daemon=True)
            _BUILDS.add(t)
            t.start()
        return None
    with _BUILD_LOCK:
        if m._fastpath is not None:
            return m._fastpath
        key = _file_key(m) if use_cache else None
        b = _load(m, key) if key is not None else None
        if b is None and key is not None:
            try:
                b = _build_stored(m, key)
            except (OSError, LSMError) as e:  # a cache that cannot be written is only slower
                log.info("fast-path basis not cached (%s)", e)
        if b is None:
            b = _build(m)
            b.source = "memory"
        m._fastpath = b
        return b


def _background(m: LatentMap, use_cache: bool) -> None:
    """:func:`basis` in a background thread: a failure (the process exiting under it, no memory)
    only means the full product is used a while longer."""
    try:
        basis(m, use_cache=use_cache)
    except _Stopped:
        pass
    except Exception as e:  # noqa: BLE001 - never fatal: masks fall back to the full product
        log.info("fast-path basis not made (%s)", e)
    finally:
        _BUILDS.discard(threading.current_thread())


def _build(m: LatentMap, start: Callable | None = None) -> Basis:
    """PCA of a seeded sample, then one pass: coordinates and rigorous residual bounds.

    The pass goes in blocks of :data:`BUILD_BLOCK_BYTES` of features. ``start(B)``, if given, returns
    a function that takes each block's coordinates in row order (written to the cache file by
    :func:`_build_stored`: the (N, k) coordinates are then never all in memory) and the basis
    returned has ``coords`` None; else they are collected in memory.

    With Z = fl(X B) from the product kernel, |Z - X B| <= gamma_D ||x|| per column, so with
    eps = gamma_D sqrt(k) ||x||, c = Z and dG >= ||B^T B - I||_2 (the Frobenius norm, float64):
    ||x - B c||^2 = ||x||^2 - 2 c . B^T x + c^T B^T B c <= nx^2 - ||c||^2 + 2 ||c|| eps + dG ||c||^2 and
    ||B^T (x - B c)|| = ||(B^T x - c) + (I - B^T B) c|| <= eps + dG ||c||, evaluated in float64, rounded up.
    """
    f = m.features
    n, d = f.shape
    rng = np.random.default_rng(SEED)
    rows = np.sort(rng.choice(n, size=min(n, SAMPLE_ROWS), replace=False))
    xs = np.asarray(gather(f, rows), dtype=np.float64)  # span by span: scattered rows would map most of the matrix
    w, v = np.linalg.eigh(xs.T @ xs)
    w, v = np.maximum(w[::-1], 0), v[:, ::-1]
    total = float(w.sum()) or 1.0
    k = int(np.searchsorted(np.cumsum(w) / total, ENERGY) + 1)
    k = max(MIN_RANK, min(MAX_RANK, k, d))
    B = np.ascontiguousarray(v[:, :k], dtype=np.float32)
    B64 = B.astype(np.float64)
    dG = float(np.linalg.norm(B64.T @ B64 - np.eye(k))) * (1 + 1e-6) + 1e-15 * k
    write = start(B) if start is not None else None
    coords = np.empty((n, k), np.float32) if write is None else None
    g_d, g_k = _gamma(d), _gamma(k)
    col = float(np.sqrt(np.max(np.einsum("ij,ij->j", B64, B64))))  # largest column norm (~1)
    nx = m.norms.astype(np.float64) * (1 + 2 * _gamma(d)) * (1 + 1e-7)  # >= ||x||
    bounds = np.empty((n, 3), np.float32)
    zero = m.norms == 0
    block: list = [0, None]  # first row and coordinates of the block being bounded

    def job(s: int, e: int) -> None:
        s0, cb = block
        c = cb[s - s0:e - s0].astype(np.float64)
        x = nx[s:e]
        eps = g_d * col * np.sqrt(k) * x
        cc = np.einsum("ij,ij->i", c, c)
        cn = np.sqrt(cc)
        r2 = x * x - cc + 2 * cn * eps + dG * cc + 1e-12 * (x * x + cc)  # the last: the float64 evaluation
        resid = np.sqrt(np.maximum(r2, 0)) * (1 + 1e-9)
        leak = (eps + dG * cn) * (1 + 1e-9) + 1e-12 * x + g_k * cn
        for j, a in enumerate((resid, leak, g_d * x)):
            a32 = a.astype(np.float32)
            bounds[s:e, j] = np.where(a32 < a, np.nextafter(a32, np.float32(np.inf)), a32)
    # coords are Z itself: c . y is then computed in float32 from exactly these values
    step = max(1, BUILD_BLOCK_BYTES // (d * f.itemsize * CHUNK_ROWS)) * CHUNK_ROWS
    for s0 in range(0, n, step):
        if _STOP.is_set() and threading.current_thread() in _BUILDS:
            raise _Stopped  # the process exits (see _stop_builds)
        e0 = min(n, s0 + step)
        cb = products.dot(f[s0:e0], B)  # (rows, k) float32: the same kernel as every product
        block[:] = [s0, cb]
        products.parallel_blocks(e0 - s0, CHUNK_ROWS, lambda s, e: job(s0 + s, s0 + e))
        cb[zero[s0:e0]] = 0  # a zero row: c = 0 and every product is exactly 0
        if write is None:
            coords[s0:e0] = cb
        else:
            write(cb)
    bounds[zero] = 0
    return Basis(B, coords, bounds)


# ---------------------------------------------------------------------------------- the cache
def _cache_dir() -> Path:
    d = os.environ.get("LSM_CACHE_DIR")
    return (Path(d) if d else user_cache_dir()) / "fastpath"


def _file_key(m: LatentMap) -> dict | None:
    """The identity of the map's file (None for a map not read from a regular file)."""
    if m.path is None:
        return None
    try:
        st = os.stat(m.path)
    except OSError:
        return None
    if not os.path.isfile(m.path):
        return None
    return {"version": BASIS_VERSION, "path": str(Path(m.path).resolve()), "dev": st.st_dev, "ino": st.st_ino,
            "size": st.st_size, "mtime_ns": st.st_mtime_ns, "n": m.n, "d": m.dim, "dtype": str(m.features.dtype)}


def _name(key: dict) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:32]


def _checksum(a: np.ndarray) -> str:
    """A fast checksum of a float32 array: the wrapping sum of its 64-bit words per 1 MiB block,
    and the CRC-32 of those sums (any changed word changes its block's sum; the CRC orders blocks).
    Read in 64 MiB pieces whose pages are dropped after each, where ``a`` is a read-only memory map
    (the cache file: checking it need not leave it resident)."""
    flat = a.reshape(-1).view(np.uint32)
    even = flat[:len(flat) // 2 * 2].view(np.uint64)
    step = 1 << 17
    piece = 64 * step  # a whole number of blocks: the same block sums as in one go
    drop = releaser(even)
    parts = []
    for s in range(0, len(even), piece):
        e = min(len(even), s + piece)
        parts.append(np.add.reduceat(even[s:e], np.arange(0, e - s, step)))
        if drop is not None:
            drop(s, e)
    sums = np.concatenate(parts) if parts else np.zeros(0, np.uint64)
    tail = int(flat[-1]) if len(flat) % 2 else 0
    return f"{zlib.crc32(sums.tobytes()):08x}-{int(sums.sum(dtype=np.uint64)):016x}-{tail:08x}-{len(flat)}"


def _layout(n: int, d: int, k: int) -> tuple[int, int, int]:
    return d * k, d * k + n * k, d * k + n * k + 3 * n


def _build_stored(m: LatentMap, key: dict) -> Basis:
    """:func:`_build` straight into the cache (B, coordinates and bounds as one flat float32 .npy,
    written block by block with plain writes, then the .json that commits it), and the basis used
    from the file's read-only mapping: the coordinates (0.64 GB for 2.5M voxels at rank 64) are
    pages of the page cache that every pass drops as it goes, never memory of this process."""
    folder = private_dir(_cache_dir(), create=True, field="fast-path cache")
    n, d = m.n, m.dim
    name = _name(key)
    with atomic_path(folder / f"{name}.npy", suffix=".npy", field="fast-path cache") as tmp:
        with open(tmp, "wb") as fh:
            def start(B: np.ndarray):
                np.lib.format.write_array_header_1_0(fh, {"descr": np.dtype(np.float32).str, "fortran_order": False,
                                                         "shape": (_layout(n, d, B.shape[1])[2],)})
                fh.write(np.ascontiguousarray(B, np.float32).tobytes())
                return lambda c: fh.write(np.ascontiguousarray(c, np.float32).tobytes())
            b = _build(m, start)
            fh.write(np.ascontiguousarray(b.bounds, np.float32).tobytes())
        flat = np.load(tmp, mmap_mode="r", allow_pickle=False)
        check = _checksum(flat)
        del flat
    k = b.rank
    meta = dict(key=key, k=k, checksum=check)
    with atomic_path(folder / f"{name}.json", field="fast-path cache") as tmp:  # written last: the commit
        tmp.write_text(json.dumps(meta))
    i1, i2, _ = _layout(n, d, k)
    flat = np.load(folder / f"{name}.npy", mmap_mode="r", allow_pickle=False)
    b.coords, b.bounds = flat[i1:i2].reshape(n, k), flat[i2:].reshape(n, 3)
    b.source = "built"
    _forget_older(folder, name)
    return b


def _forget_older(folder: Path, keep: str) -> None:
    """Remove the cached bases whose map file is gone or has changed since (earlier versions of the
    same file, maps of deleted temporary folders), so the cache follows the maps that exist."""
    for js in folder.glob("*.json"):
        if js.stem == keep:
            continue
        try:
            old = json.loads(js.read_text()).get("key", {})
            st = os.stat(old["path"])
            if (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns) == (old["dev"], old["ino"], old["size"],
                                                                     old["mtime_ns"]):
                continue  # still the cache of an existing file
        except FileNotFoundError:
            pass
        except (OSError, ValueError, AttributeError, KeyError, TypeError):
            continue
        for f in (js, js.with_suffix(".npy")):
            try:
                f.unlink()
            except OSError:
                pass


def _load(m: LatentMap, key: dict) -> Basis | None:
    """The cached basis of ``m`` if one matches its file and passes the checks, else None."""
    folder = _cache_dir()
    name = _name(key)
    try:
        meta = json.loads((folder / f"{name}.json").read_text())
        if meta.get("key") != key:
            return None
        k = int(meta["k"])
        n, d = m.n, m.dim
        flat = np.load(folder / f"{name}.npy", mmap_mode="r", allow_pickle=False)
        if flat.dtype != np.float32 or flat.shape != (_layout(n, d, k)[2],) or not 1 <= k <= min(d, MAX_RANK):
            return None
        if _checksum(flat) != meta.get("checksum"):
            log.warning("fast-path cache %s fails its checksum; rebuilding", name)
            return None
        i1, i2, _ = _layout(n, d, k)
        b = Basis(np.array(flat[:i1]).reshape(d, k), flat[i1:i2].reshape(n, k), flat[i2:].reshape(n, 3),
                  source="cache")
    except (OSError, ValueError, KeyError, TypeError, json.JSONDecodeError):
        return None
    return b if _spot_check(m, b) else None


def _spot_check(m: LatentMap, b: Basis) -> bool:
    """Random rows of the map against the cached bounds (a cache of another file's rows fails)."""
    rng = np.random.default_rng()
    rows = np.sort(rng.choice(m.n, size=min(m.n, SPOT_ROWS), replace=False))
    x = np.asarray(gather(m.features, rows), dtype=np.float64)
    c = np.asarray(gather(b.coords, rows), dtype=np.float64)
    B = b.B.astype(np.float64)
    e = x - c @ B.T
    resid = np.sqrt(np.einsum("ij,ij->i", e, e))
    leak = np.sqrt(((e @ B) ** 2).sum(axis=1))
    bd = np.asarray(b.bounds[rows], dtype=np.float64)
    nx = np.sqrt(np.einsum("ij,ij->i", x, x))
    ok = (resid <= bd[:, 0] * (1 + 1e-6) + 1e-30) & (leak <= bd[:, 1] * (1 + 1e-6) + 1e-30)
    ok &= np.abs(bd[:, 2] - _gamma(m.dim) * nx) <= 1e-3 * _gamma(m.dim) * nx + 1e-30
    return bool(ok.all())


# ---------------------------------------------------------------------------------- intervals
def _query_side(b: Basis, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """y = B^T v rounded to float32 (k, K) and the (3,) multipliers of the bound columns, the
    largest over the K columns and rounded up: max ||v - B y||, max ||y||, max ||v||."""
    v32 = np.asarray(v, np.float32).reshape(v.shape[0], -1)
    B = b.B.astype(np.float64)
    y = np.ascontiguousarray((B.T @ v32.astype(np.float64)).astype(np.float32))
    perp = v32.astype(np.float64) - B @ y.astype(np.float64)
    mult = np.array([np.linalg.norm(perp, axis=0).max(), np.linalg.norm(y.astype(np.float64), axis=0).max(),
                     np.linalg.norm(v32.astype(np.float64), axis=0).max()]) * (1 + 1e-9)
    return y, (mult.astype(np.float32) * np.float32(1 + 1e-6)).reshape(3, 1)


def _decide(m: LatentMap, v: np.ndarray, certain: Callable, exact: Callable, out: np.ndarray) -> np.ndarray:
    """Fill ``out`` block by block: ``certain(est, mar, s, e) -> (value, unsure)`` with ``est`` the
    low-rank products of rows s:e (n, K) (or (n,) for one vector) and ``mar`` (n,) a bound of
    |full product - est| valid for every column; then ``exact(d, rows)`` with the full product's
    values ``d`` of the rows that were unsure. Returns ``out``."""
    b = basis(m, wait=False)
    one = v.ndim == 1
    k = 1 if one else int(v.shape[1])
    if b is None:  # being made in the background: this time the full product
        _full(m, v, exact, out)
        _STATS.value = Stats(m.n, m.n, k, 0, "building, full product")
        return out
    y, mult = _query_side(b, v)
    yt, mt = torch.from_numpy(y), torch.from_numpy(mult)
    parts: list[np.ndarray] = []
    lock = threading.Lock()
    factor = np.float32(1 + 1e-5)  # the float32 evaluation of the margin (a sum of 3 products)
    rows_per = 65536 if one else max(1024, (1 << 18) // v.shape[1])

    def job(s: int, e: int) -> None:
        est = torch.mm(_tensor(b.coords[s:e]), yt).numpy()
        mar = torch.mm(_tensor(b.bounds[s:e]), mt).numpy()[:, 0]
        mar *= factor
        value, unsure = certain(est[:, 0] if one else est, mar, s, e)
        out[s:e] = value
        if unsure.any():
            with lock:
                parts.append(np.flatnonzero(unsure) + s)

    # a pilot block first: when most rows would be unsure, one full product is cheaper than the pass
    pilot = min(m.n, PILOT_ROWS)
    start = int(np.random.default_rng(SEED).integers(0, m.n - pilot + 1))
    job(start, start + pilot)
    if parts and len(parts[0]) > RECHECK_FULL * pilot:
        _full(m, v, exact, out)
        _STATS.value = Stats(m.n, m.n, k, b.rank, b.source + ", full product (pilot)")
        return out
    parts.clear()
    products.parallel_blocks(m.n, rows_per, job, b.coords, b.bounds)  # cached ones: their pages dropped per block
    rows = np.sort(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
    if len(rows) > RECHECK_FULL * m.n:  # gathering that many scattered rows costs more than one pass
        _full(m, v, exact, out, rows)
    elif len(rows):
        out[rows] = exact(products.dot_rows(m.features, v, rows), rows)
    _STATS.value = Stats(m.n, int(len(rows)), k, b.rank, b.source)
    return out


def _full(m: LatentMap, v: np.ndarray, exact: Callable, out: np.ndarray, rows: np.ndarray | None = None) -> None:
    """``out[rows] = exact(dot(features, v)[rows], rows)`` (every row when ``rows`` is None) from the
    full product in blocks of :data:`FULL_ROWS` rows (the same values, bit for bit: the product is
    row-independent wherever the fast path applies), so no (N, K) matrix is held: 410 MB for
    segmentation's 41 candidates on 2.5M voxels."""
    if rows is None:  # each worker multiplies its blocks and reduces them (no serial reduction between blocks)
        def reduce(s: int, e: int, d: np.ndarray) -> None:
            out[s:e] = exact(d, slice(s, e))
        if not products.dot_reduce(m.features, v, REDUCE_ROWS, reduce):  # not row-independent: one product
            out[:] = exact(products.dot(m.features, v), slice(None))
        return
    blocks = products.dot_blocks(m.features, v, FULL_ROWS)
    if blocks is None:  # not row-independent (never where applies() holds): one product
        out[rows] = exact(products.dot(m.features, v)[rows], rows)
        return
    for s, e, d in blocks:
        r = rows[np.searchsorted(rows, s):np.searchsorted(rows, e)]
        if len(r):
            out[r] = exact(d[r - s], r)


def _tensor(a: np.ndarray) -> torch.Tensor:
    with warnings.catch_warnings():  # a read-only memory map of the cache: never written through
        warnings.simplefilter("ignore", UserWarning)
        return torch.from_numpy(np.ascontiguousarray(a))


_DOWN, _UP = np.float32(-np.inf), np.float32(np.inf)


def _interval(est: np.ndarray, mar: np.ndarray, zero: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float32 bounds lo <= d <= hi of one product per row (rounded outwards; a zero row: 0)."""
    lo = np.nextafter(est - mar, _DOWN)
    hi = np.nextafter(est + mar, _UP)
    lo[zero] = 0
    hi[zero] = 0
    return lo, hi


def _gap(a: np.ndarray, b: np.ndarray, mar: np.ndarray) -> np.ndarray:
    """a - b > 2 mar + slack, where the slack covers the float32 rounding of the difference and of
    a later multiplication by 1/||x|| (a strict order of d survives as a strict order of cosines)."""
    slack = np.float32(8 * _U) * (np.abs(a) + np.abs(b)) + np.float32(1e-30)
    return (a - b) * np.float32(1 - 4 * _U) > mar * np.float32(2) + slack


# ---------------------------------------------------------------------------------- masks
def threshold_mask(m: LatentMap, t: np.ndarray, at: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """``at(m.cosine(t))`` for a predicate ``at`` that is monotone (True at s implies True above s),
    e.g. ``lambda s: s >= tau``: the threshold mode's mask. fl(d / ||x||) is monotone in d, so the
    predicate at the ends of d's interval decides it when both ends agree."""
    inv = m.inv_norms

    def certain(est, mar, s, e):
        lo, hi = _interval(est, mar, inv[s:e] == 0)
        a = at(lo * inv[s:e])
        return a, a != at(hi * inv[s:e])

    return _decide(m, np.ascontiguousarray(t, np.float32), certain, lambda d, rows: at(d * inv[rows]),
                   np.empty(m.n, bool))


def positive_mask(m: LatentMap, w: np.ndarray) -> np.ndarray:
    """``(m.dot(w) > 0) & (m.norms > 0)``: the vlmaps mask against one negative (w = t_q - t_o)."""
    nz = m.norms > 0

    def certain(est, mar, s, e):
        lo, hi = _interval(est, mar, ~nz[s:e])
        a = lo > 0
        return a, a != (hi > 0)

    return _decide(m, np.ascontiguousarray(w, np.float32), certain, lambda d, rows: (d > 0) & nz[rows],
                   np.empty(m.n, bool))


def _best_other(est: np.ndarray, col: int) -> tuple[np.ndarray, np.ndarray]:
    """(est[:, col], max over the other columns)."""
    a = est[:, col].copy()
    est[:, col] = -np.inf
    return a, est.max(axis=1)


def best_mask(m: LatentMap, v: np.ndarray, col: int) -> np.ndarray:
    """``(c[:, col] - max_{j != col} c[:, j] > 0) & (m.norms > 0)`` with ``c = m.cosine(v)``: column
    ``col`` strictly best (the vlmaps mask against the label names)."""
    nz = m.norms > 0
    inv = m.inv_norms

    def certain(est, mar, s, e):
        a, o = _best_other(est, col)
        yes, no = _gap(a, o, mar), _gap(o, a, mar)
        return yes & nz[s:e], ~(yes | no) & nz[s:e]

    def exact(d, rows):
        c = d * inv[rows][:, None]
        return ((c[:, col] - np.delete(c, col, axis=1).max(axis=1)) > 0) & nz[rows]

    return _decide(m, np.ascontiguousarray(v, np.float32), certain, exact, np.empty(m.n, bool))


def argmax_columns(m: LatentMap, v: np.ndarray) -> np.ndarray:
    """``np.argmax(m.dot(v), axis=1)`` (ties to the first column) as int64: segmentation and the
    raw-dot vlmaps mask. A row whose best column beats every other beyond the margin takes it;
    zero rows take 0 (all products 0), as argmax does."""
    nz = m.norms > 0

    def certain(est, mar, s, e):
        j = np.argmax(est, axis=1)
        r = np.arange(len(j))
        a = est[r, j].copy()
        est[r, j] = -np.inf
        sure = _gap(a, est.max(axis=1), mar) | ~nz[s:e]
        j[~nz[s:e]] = 0
        return j, ~sure

    return _decide(m, np.ascontiguousarray(v, np.float32), certain, lambda d, rows: np.argmax(d, axis=1),
                   np.empty(m.n, np.int64))
