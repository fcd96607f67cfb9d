"""Products of raw map features with float32 vectors, and their row norms, at memory speed.

``dot(features, vectors)`` and ``row_norms(features)`` take (N, D) float16 or float32 arrays
(also read-only memory maps) and return float32. Row blocks are spread over one worker thread per
core; float16 rows are converted to float32 in registers by small native kernels where a C compiler
is available (see the section "Native kernels"), else in L2-sized buffers by torch. The right-hand
side is never rounded to float16 and all sums are float32. Passes over read-only memory-mapped
features drop each finished block's pages from the process (:data:`STREAM_RELEASE`, backend/pages.py):
a pass holds about one block per worker of the matrix, not all of it.
"""

from __future__ import annotations

import ctypes
import hashlib
import itertools
import logging
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from importlib import resources
from pathlib import Path
from string import Template
from typing import Any

import numpy as np
import torch

from .errors import LSMError
from .pages import releaser
from .threads import single_thread_worker
from .userdirs import private_dir, user_cache_dir

# Bytes of one block of a product with the raw features once in float32: float16 blocks are converted
# into a per-thread buffer of this size, which stays in the L2 cache (2 MB per core on the reference
# machine) while it is multiplied, so the matrix is read from memory once and no memory is allocated
# per block (fresh allocations cost page faults that cost more than the product).
DOT_BLOCK_BYTES = 1 << 20
# Float32 features are multiplied in place (no conversion); blocks only balance the threads.
DOT_BLOCK_BYTES_F32 = 4 << 20
# Streaming release: every pass over read-only memory-mapped features drops each finished block's pages
# from this process (backend/pages.py), so a pass holds about one block per worker, not the matrix; the
# pages stay in the page cache and the next pass maps them again as minor faults (measured by
# bench/release.py). False (LSM_RELEASE_PAGES=0) keeps them mapped: a little faster from the second
# pass on, for a machine with memory to spare (bench/release.py compares both).
STREAM_RELEASE = os.environ.get("LSM_RELEASE_PAGES", "1").strip().lower() not in ("0", "false", "no", "off")
# The pages of a pass are dropped about this many bytes at a time (one madvise per run of blocks:
# per 2 MB block the calls cost more, each one flushing the other workers' TLBs)
RELEASE_BYTES = 64 << 20
# dot_rows of a mapped matrix gathers the rows of one span of this many bytes of it at a time
GATHER_SPAN_BYTES = 16 << 20

log = logging.getLogger(__name__)

_POOL: ThreadPoolExecutor | None = None
_NWORKERS = 0  # 0: not started yet
_POOL_LOCK = threading.Lock()
_TLS = threading.local()


def _init_worker() -> None:
    # Each worker runs torch single-threaded: the workers are the parallelism (one per core), and
    # torch's own intra-op threads inside them would oversubscribe the cores. torch.set_num_threads
    # sets this thread's OpenMP and MKL thread counts (and a process default that _pool() restores);
    # get_num_threads() first runs torch's once-per-thread initialisation, which would undo it later.
    torch.get_num_threads()
    single_thread_worker()
    _TLS.buffers = {}


def _pool() -> tuple[ThreadPoolExecutor | None, int]:
    """The product workers and their number: one per core torch may use; (None, 1) for one core."""
    global _POOL, _NWORKERS
    if _NWORKERS == 0:
        with _POOL_LOCK:
            if _NWORKERS == 0:
                main = torch.get_num_threads()
                try:
                    cores = len(os.sched_getaffinity(0))
                except (AttributeError, OSError):
                    cores = os.cpu_count() or 1
                nw = max(1, min(8, main, cores))
                if nw > 1:
                    pool = ThreadPoolExecutor(max_workers=nw, thread_name_prefix="lsm-dot",
                                              initializer=_init_worker)
                    barrier = threading.Barrier(nw, timeout=60)  # start every worker now (all initialised)
                    try:
                        list(pool.map(lambda _: barrier.wait(), range(nw)))
                    except threading.BrokenBarrierError:
                        pass
                    torch.set_num_threads(main)  # the process default that the workers changed
                    _POOL = pool
                _NWORKERS = nw
    return _POOL, _NWORKERS


def _buffer(rows: int, d: int) -> torch.Tensor:
    """This thread's reusable float32 (rows, d) block buffer."""
    bufs = getattr(_TLS, "buffers", None)
    if bufs is None:
        bufs = _TLS.buffers = {}
    b = bufs.get((rows, d))
    if b is None:
        if len(bufs) >= 4:
            bufs.clear()
        b = bufs[(rows, d)] = torch.empty((rows, d), dtype=torch.float32)
    return b


def _run_blocks(n: int, rows: int, job, *sources: np.ndarray) -> None:
    """``job(start, stop)`` over row blocks of ``rows``, spread over the workers (dynamically: a worker
    whose core is busy with something else simply takes fewer blocks). ``sources``: the (n, ...)
    arrays the jobs read; those that are read-only memory maps have their pages dropped from this
    process as the pass goes (:data:`STREAM_RELEASE`): a worker takes a run of consecutive blocks
    (about :data:`RELEASE_BYTES` of the largest source, fewer for a small matrix) and drops the run's
    pages in one call when it is done, so a pass holds about one run per worker."""
    drops = [d for d in (releaser(a) for a in sources) if d is not None] if STREAM_RELEASE else []
    if not drops:
        _run_plain(n, rows, job)
        return
    row_bytes = max(a.strides[0] for a in sources if a.ndim and a.strides[0] > 0)
    nblocks = -(-n // rows)
    per_run = max(1, min(RELEASE_BYTES // max(1, row_bytes * rows), -(-nblocks // (8 * _pool()[1]))))

    def run(s: int, e: int) -> None:
        for b in range(s, e, rows):
            job(b, min(e, b + rows))
        for d in drops:  # one madvise per run, not per block: each call interrupts the other workers
            d(s, e)      # (their TLBs are flushed)
    try:
        _run_plain(n, rows * per_run, run)
    finally:
        for d in drops:
            d(0, n)  # the pages two runs shared


def _run_plain(n: int, rows: int, job) -> None:
    nblocks = -(-n // rows)
    pool, nw = _pool()
    if pool is None or nblocks == 1:
        for s in range(0, n, rows):
            job(s, min(n, s + rows))
        return
    nxt = itertools.count()

    def loop() -> None:
        while (b := next(nxt)) < nblocks:  # next() on a count is atomic under the GIL
            s = b * rows
            job(s, min(n, s + rows))

    futures = [pool.submit(loop) for _ in range(min(nw, nblocks))]
    errors = [e for e in (f.exception() for f in futures) if e is not None]  # waits for all of them
    if errors:
        raise errors[0]


def _forget_pool() -> None:
    # A forked child has none of the parent's threads: start a new pool there when needed.
    global _POOL, _NWORKERS
    _POOL, _NWORKERS = None, 0
    _TLS.__dict__.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _torch_rows(features: np.ndarray):
    """A function (start, stop) -> torch tensor of those rows, without copying where numpy allows."""
    try:
        with warnings.catch_warnings():  # read-only memory maps: we never write through the tensor
            warnings.simplefilter("ignore", UserWarning)
            t = torch.from_numpy(features)
        return lambda s, e: t[s:e]
    except (ValueError, TypeError):  # e.g. negative strides
        return lambda s, e: _as_tensor(features[s:e])


def _block_rows(features: np.ndarray) -> int:
    per_row = 4 * features.shape[1]
    size = DOT_BLOCK_BYTES_F32 if features.dtype == np.float32 else DOT_BLOCK_BYTES
    return max(16, size // per_row)


def _as_tensor(block: np.ndarray) -> torch.Tensor:
    block = np.ascontiguousarray(block)
    with warnings.catch_warnings():  # read-only memory maps: we never write through the tensor
        warnings.simplefilter("ignore", UserWarning)
        return torch.from_numpy(block)


def dot(features: np.ndarray, v: np.ndarray) -> np.ndarray:
    """features (N, D) float16/float32 @ v (D,) or (D, K) float32 -> float32 (N,) or (N, K).

    Row blocks spread over the workers. With the native kernels, each row is read once and
    converted in registers (K <= NATIVE_MAX_K: row-wise dot products), or converted into an
    L2-sized buffer and multiplied by a register-blocked GEMM (larger K, AVX-512), all with float32
    accumulation. Otherwise float16 blocks are converted into the worker's L2-sized float32 buffer
    and multiplied there by MKL (single-threaded in each worker), and float32 blocks are
    multiplied where they are.
    """
    n, d = features.shape
    v = np.ascontiguousarray(v, dtype=np.float32)  # the kernels take its address
    out = np.empty((n,) + v.shape[1:], np.float32)
    if out.size == 0:
        return out
    nat = _native_kernel(features, v)
    if nat is not None:
        return _native_dot(nat, features, v, out)
    vt, ot = torch.from_numpy(v), torch.from_numpy(out)
    rows_of = _torch_rows(features)
    rows = _block_rows(features)
    mul = torch.mv if v.ndim == 1 else torch.mm
    if features.dtype == np.float32:
        def job(s: int, e: int) -> None:
            mul(rows_of(s, e), vt, out=ot[s:e])
    else:
        def job(s: int, e: int) -> None:
            buf = _buffer(rows, d)[:e - s]
            buf.copy_(rows_of(s, e))
            mul(buf, vt, out=ot[s:e])
    _run_blocks(n, rows, job, features)
    return out



def _native_kernel(features: np.ndarray, v: np.ndarray, *, any_size: bool = False) -> _Kernels | None:
    """The native kernels :func:`dot` uses for ``features @ v``, or None when it uses torch (a small
    map, no compiler, or more than NATIVE_MAX_K columns without the AVX-512 GEMM)."""
    nat = _native_for(features, any_size=any_size)
    k = 1 if v.ndim == 1 else v.shape[1]
    if nat is not None and k > NATIVE_MAX_K and nat.mm16 is None:
        return None
    return nat


def _native_dot(nat: _Kernels, features: np.ndarray, v: np.ndarray, out: np.ndarray, *,
                serial: bool = False) -> np.ndarray:
    """``features @ v`` into ``out`` with the native kernels. Every output value is one row's sum
    in a fixed order that depends on D and K only (not on the row's position or its block), which
    is what makes :func:`dot_rows` exact. ``serial``: in this thread (a caller already on the
    workers)."""
    n, d = features.shape
    k = 1 if v.ndim == 1 else v.shape[1]
    if k > NATIVE_MAX_K:
        return _native_gemm(nat, features, v, out=out, serial=serial)
    a, lda = features.ctypes.data, features.strides[0] // features.itemsize
    po = out.ctypes.data
    rows = _native_rows(features)
    if k == 1:
        mv = nat.mv16 if features.dtype == np.float16 else nat.mv32
        pw = v.ctypes.data

        def job(s: int, e: int) -> None:
            mv(a, lda, pw, po, s, e, d)
    else:
        wt = np.ascontiguousarray(v.T)  # (K, D): each column of v contiguous
        pw = wt.ctypes.data
        mk = nat.mk16 if features.dtype == np.float16 else nat.mk32

        def job(s: int, e: int) -> None:
            tmp = _buffer(1, d)  # held while the kernel writes into it
            mk(a, lda, pw, po, s, e, d, k, tmp.data_ptr())
    if serial:
        job(0, n)
    else:
        _run_blocks(n, rows, job, features)
    return out


def row_independent(features: np.ndarray, k: int) -> bool:
    """Whether :func:`dot` of ``features`` with ``k`` columns computes every row on its own in a
    fixed order (the native kernels), so :func:`dot_rows` gives exactly its values."""
    return _native_kernel(features, np.empty((features.shape[1], k) if k > 1 else features.shape[1],
                                             np.float32)) is not None


def dot_rows(features: np.ndarray, v: np.ndarray, rows: np.ndarray) -> np.ndarray | None:
    """``dot(features, v)[rows]``, bit for bit, reading only those rows; None where :func:`dot`
    is not row-independent (:func:`row_independent`: then only the full product gives its values).

    The rows are gathered into a contiguous block and multiplied by the same native kernel with
    the same right-hand side as the full product would use (docs/methods.md §2.5).
    """
    v = np.ascontiguousarray(v, dtype=np.float32)
    nat = _native_kernel(features, v)
    if nat is None:
        return None
    rows = np.asarray(rows, dtype=np.int64)
    out = np.empty((len(rows),) + v.shape[1:], np.float32)
    if out.size == 0:
        return out
    drop = releaser(features) if STREAM_RELEASE else None
    if drop is None:
        return _native_dot(nat, np.take(features, rows, axis=0), v, out)
    # a mapped matrix: the rows of one span of GATHER_SPAN_BYTES at a time, whose pages are dropped
    # after (scattered rows map most of the matrix's pages otherwise: the kernel maps the pages
    # around a fault too); each row's value is the same in any block (row-independent)
    order = np.argsort(rows, kind="stable")
    srt = rows[order]
    span = max(1, GATHER_SPAN_BYTES // max(1, features.strides[0]))
    cuts = np.searchsorted(srt, np.arange(int(srt[0]) // span * span, int(srt[-1]) + span, span))
    spans = [(a, b) for a, b in zip(cuts[:-1].tolist(), cuts[1:].tolist()) if b > a]

    def job(i0: int, i1: int) -> None:  # spans over the workers: each writes its own rows of out
        for a, b in spans[i0:i1]:
            part = np.empty((b - a,) + v.shape[1:], np.float32)
            out[order[a:b]] = _native_dot(nat, np.take(features, srt[a:b], axis=0), v, part, serial=True)
            drop(int(srt[a]), int(srt[b - 1]) + 1)
    _run_plain(len(spans), 1, job)
    return out


def dot_reduce(features: np.ndarray, v: np.ndarray, rows: int, fn) -> bool:
    """``fn(start, stop, values of rows start:stop of dot(features, v))`` for blocks of ``rows`` rows,
    run on the product workers (each block's product in its worker's thread, then its reduction
    there: a mask, an argmax; ``fn`` must only write rows start:stop of its outputs). The same
    values bit for bit as :func:`dot`; pages of a mapped matrix are dropped as in :func:`dot`. False
    (nothing run) where :func:`dot` is not row-independent."""
    v = np.ascontiguousarray(v, dtype=np.float32)
    nat = _native_kernel(features, v)
    if nat is None:
        return False

    def job(s: int, e: int) -> None:
        fn(s, e, _native_dot(nat, features[s:e], v, np.empty((e - s,) + v.shape[1:], np.float32), serial=True))
    _run_blocks(features.shape[0], rows, job, features)
    return True


def dot_blocks(features: np.ndarray, v: np.ndarray, rows: int):
    """``dot(features, v)`` as (start, stop, values of rows start:stop) blocks of ``rows`` rows, bit
    for bit, so a caller that reduces each block (a mask, an argmax) never holds the whole (N, K)
    product; None where :func:`dot` is not row-independent (:func:`row_independent`)."""
    v = np.ascontiguousarray(v, dtype=np.float32)
    nat = _native_kernel(features, v)
    if nat is None:
        return None
    n = features.shape[0]

    def blocks():
        for s in range(0, n, rows):
            e = min(n, s + rows)
            yield s, e, _native_dot(nat, features[s:e], v, np.empty((e - s,) + v.shape[1:], np.float32))
    return blocks()


def parallel_blocks(n: int, rows: int, job, *sources: np.ndarray) -> None:
    """``job(start, stop)`` over row blocks of ``rows`` rows, spread over the product workers (each
    runs torch single-threaded); for the chunked passes of backend/query/fastpath.py. ``sources``:
    the (n, ...) arrays the jobs read, whose pages are dropped block by block where they are
    read-only memory maps (as in :func:`dot`)."""
    _run_blocks(n, rows, job, *sources)


def row_norms(features: np.ndarray) -> np.ndarray:
    """(N,) float32 L2 norms of the rows (float32 accumulation), in blocks over the workers."""
    n, d = features.shape
    out = np.empty(n, np.float32)
    nat = _native_for(features)
    if nat is not None:
        a, lda = features.ctypes.data, features.strides[0] // features.itemsize
        po = out.ctypes.data
        ss = nat.ss16 if features.dtype == np.float16 else nat.ss32
        _run_blocks(n, _native_rows(features), lambda s, e: ss(a, lda, po, s, e, d), features)
        return np.sqrt(out, out=out)
    ot = torch.from_numpy(out)
    rows_of = _torch_rows(features)
    rows = _block_rows(features)
    if features.dtype == np.float32:
        def job(s: int, e: int) -> None:
            torch.linalg.vector_norm(rows_of(s, e), dim=1, out=ot[s:e])
    else:
        def job(s: int, e: int) -> None:
            buf = _buffer(rows, d)[:e - s]
            buf.copy_(rows_of(s, e))
            torch.linalg.vector_norm(buf, dim=1, out=ot[s:e])
    _run_blocks(n, rows, job, features)
    return out


# ---------------------------------------------------------------------------------------------------
# Native kernels. torch has no product of float16 data with float32 weights and a float32 result
# (its float16 kernels round the weights and the result to float16), and converting blocks first
# costs a second pass over every block: ~2x the time of reading the matrix once. These few loops
# convert each row in registers while it streams in (with software prefetch: the hardware
# prefetcher alone leaves a row-wise dot product ~1.5x slower than a plain read). They are
# compiled on first use with the system C compiler (~0.5 s of compiler time, a few seconds on a
# busy machine) into $LSM_CACHE_DIR or ~/.cache/lsm-inspector, reused from there by later processes,
# and called through ctypes, which releases the GIL during a call. Without a compiler, on other
# CPUs, or with LSM_NATIVE_DOT=0, everything goes through torch as above (same results to ~1e-7).

# Maps smaller than this many values are multiplied by torch (fast enough; no compile for them).
NATIVE_MIN_VALUES = 1 << 20
# Up to this many right-hand columns, the native row-wise kernels beat conversion + MKL; above it,
# MKL's GEMM does (measured on the reference machine: K=8 1.4x faster native, K=16 1.2x slower).
NATIVE_MAX_K = 8
# Input bytes per block of the native kernels (only balances the workers).
NATIVE_BLOCK_BYTES = 2 << 20

# The kernels' C source ships as package data (backend/kernels/*.c) and is compiled as one file:
# - dot_common.c: CPU detection and the load/FMA helpers of each instruction set;
# - dot_rows.c, once per instruction set (a string.Template): $S names the helpers above, $V is their
#   vector type, $W its width. A (rows, stride lda), w (d,), wt (k, d) (the columns of the right-hand
#   side), y (rows, k) dense;
# - dot_gemm.c, for K > NATIVE_MAX_K on AVX-512: a register-blocked GEMM (MR rows x up to 64 columns of
#   accumulators, W in KC-row slices of 768 rows that stay in L2, so a 512- or 768-d row is read once, and
#   the next micro-panel's rows prefetched), on float16 rows converted into an L2-sized buffer first.
#   For K = 40 on 768-d float32 rows: 111 GFLOP/s a core against MKL's 74 (a 2048^2 product: 160-167).
_KERNEL_FILES = ("dot_common.c", "dot_rows.c", "dot_gemm.c")
# Rows of float16 converted at a time for the GEMM kernel (about 384 KB of float32: L2-resident).
NATIVE_GEMM_BUF_BYTES = 384 << 10
_NATIVE_GEMM_KC, _NATIVE_GEMM_MR = 768, 8

_NATIVE_ISAS = {2: dict(S="512", T="T512", V="__m512", W="16"), 1: dict(S="256", T="T256", V="__m256", W="8")}

_NATIVE: Any = None  # None: not tried yet; False: unavailable; else the kernels
_NATIVE_LOCK = threading.Lock()


def _native_source() -> str:
    """The kernels' C source: the common part, the row kernels once per instruction set, the GEMM."""
    common, rows, gemm = (resources.files("backend").joinpath(f"kernels/{name}").read_text(encoding="utf-8")
                          for name in _KERNEL_FILES)
    return common + "".join(Template(rows).substitute(isa) for isa in _NATIVE_ISAS.values()) + gemm


def _native_cache_dir() -> Path:
    d = os.environ.get("LSM_CACHE_DIR")
    return Path(d) if d else user_cache_dir()


def _native_build() -> Path | None:
    """The compiled kernels (cached per source, compiler and flags); None if they cannot be built."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return None
    return _compiled("dot", _native_source())


def native_library(name: str, src: str):
    """The ctypes library compiled from C source ``src`` (:func:`_compiled`), loaded; None when it
    cannot be built. A private build's folder is removed once the library is loaded. Also the 3d
    post-processing's loops (backend/query/postprocess.py)."""
    path = _compiled(name, src)
    if path is None:
        return None
    lib = ctypes.CDLL(str(path))
    if path.parent.name.startswith("lsm-native-"):  # a private build: loaded, so no longer needed
        shutil.rmtree(path.parent, ignore_errors=True)
    return lib


def _compiled(name: str, src: str) -> Path | None:
    """The shared library compiled from C source ``src`` with the system C compiler, cached as
    ``{name}-{hash of source, compiler, flags and platform}.so`` in $LSM_CACHE_DIR or the user cache
    (a private temporary folder when that is not writable); None without a compiler or on a
    non-POSIX system."""
    if os.name != "posix":
        return None
    cc = shlex.split(os.environ.get("CC", "")) or [shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")]
    if not cc[0]:
        return None
    flags = ["-O3", "-shared", "-fPIC"]  # -O3: the GEMM micro-kernel needs its loops unrolled into registers
    key = hashlib.sha256("\0".join([src, *cc, *flags, platform.platform()]).encode()).hexdigest()[:16]
    for attempt in ("cache", "private"):
        try:
            # a private temporary directory when the cache is not writable (or HOME is unknown)
            # the library is loaded from there: the folder must be one only this user can write
            base = (private_dir(_native_cache_dir(), create=True, field="kernel cache") if attempt == "cache"
                    else Path(tempfile.mkdtemp(prefix="lsm-native-")))
            target = base / f"{name}-{key}.so"
            if target.is_file():
                return target
            work = Path(tempfile.mkdtemp(prefix=".build-", dir=base))
            try:
                (work / "k.c").write_text(src)
                subprocess.run([*cc, *flags, "-o", str(work / "k.so"), str(work / "k.c")], check=True,
                               capture_output=True, timeout=120, stdin=subprocess.DEVNULL)
                os.replace(work / "k.so", target)  # atomic: concurrent builders all end up with one file
            finally:
                shutil.rmtree(work, ignore_errors=True)
            return target
        except (OSError, RuntimeError, subprocess.SubprocessError, LSMError):
            continue
    return None


class _Kernels:
    """The native kernels of one instruction set, with their ctypes signatures."""

    def __init__(self, lib, suffix: str) -> None:
        p, i = ctypes.c_void_p, ctypes.c_int64
        sig = {"mv16": [p, i, p, p, i, i, i], "mv32": [p, i, p, p, i, i, i],
               "ss16": [p, i, p, i, i, i], "ss32": [p, i, p, i, i, i],
               "mk16": [p, i, p, p, i, i, i, i, p], "mk32": [p, i, p, p, i, i, i, i, p]}
        if suffix == "512":  # the GEMM kernel exists for AVX-512 only
            sig["mm16"] = sig["mm32"] = [p, i, p, i, p, i, i, i, i, p, i, p]
        self.mm16 = self.mm32 = None
        for name, args in sig.items():
            f = getattr(lib, f"lsm_{name}_{suffix}")
            f.argtypes, f.restype = args, None
            setattr(self, name, f)


def _native() -> _Kernels | None:
    """The native kernels for this CPU, built and checked on first use; None if unavailable."""
    global _NATIVE
    if _NATIVE is None:
        with _NATIVE_LOCK:
            if _NATIVE is None:
                _NATIVE = _native_load() or False
    return _NATIVE or None


def _native_load() -> _Kernels | None:
    if os.environ.get("LSM_NATIVE_DOT", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    try:
        lib = native_library("dot", _native_source()) if platform.machine().lower() in ("x86_64", "amd64") else None
        if lib is None:
            log.info("native dot kernels unavailable (no C compiler or not x86-64); using torch")
            return None
        lib.lsm_level.restype = ctypes.c_int
        level = lib.lsm_level()
        forced = os.environ.get("LSM_NATIVE_ISA", "").strip()  # "256" forces AVX2 (tests)
        if forced == "256" and level >= 1:
            level = 1
        if level not in _NATIVE_ISAS:
            return None
        ker = _Kernels(lib, _NATIVE_ISAS[level]["S"])
        if not _native_selftest(ker):
            log.warning("native dot kernels failed their self-test; using torch")
            return None
        return ker
    except Exception as e:  # never fatal: torch computes the same products
        log.warning("native dot kernels not loaded (%s); using torch", e)
        return None


def _native_selftest(ker: _Kernels) -> bool:
    rng = np.random.default_rng(0)
    for dt in (np.float16, np.float32):
        f = (rng.standard_normal((37, 45)) * 3).astype(dt)
        f[5] = 0
        ref = f.astype(np.float64)
        for k in (1, 3):
            v = rng.standard_normal((45, k)).astype(np.float32)
            out = np.full((37, k), np.nan, np.float32)
            a, po = f.ctypes.data, out.ctypes.data
            if k == 1:
                (ker.mv16 if dt == np.float16 else ker.mv32)(a, 45, v.ctypes.data, po, 0, 37, 45)
            else:
                wt = np.ascontiguousarray(v.T)
                tmp = np.empty(45, np.float32)
                (ker.mk16 if dt == np.float16 else ker.mk32)(a, 45, wt.ctypes.data, po, 0, 37, 45, k,
                                                             tmp.ctypes.data)
            if not np.allclose(out, ref @ v, rtol=1e-5, atol=1e-4):
                return False
        out = np.full(37, np.nan, np.float32)
        (ker.ss16 if dt == np.float16 else ker.ss32)(f.ctypes.data, 45, out.ctypes.data, 0, 37, 45)
        if not np.allclose(out, (ref ** 2).sum(1), rtol=1e-5, atol=1e-4):
            return False
        if ker.mm16 is not None:
            g = (rng.standard_normal((37, 300)) * 3).astype(dt)  # 300: several KC slices
            for k in (20, 70):  # a masked column vector; two column panels
                v = rng.standard_normal((300, k)).astype(np.float32)
                if not np.allclose(_native_gemm(ker, g, v, rows=16), g.astype(np.float64) @ v, rtol=1e-5, atol=1e-3):
                    return False
    return True


def _native_gemm(ker: _Kernels, features: np.ndarray, v: np.ndarray, rows: int | None = None,
                 out: np.ndarray | None = None, serial: bool = False) -> np.ndarray:
    """features @ v (D, K) with the AVX-512 GEMM kernel, row blocks over the workers."""
    n, d = features.shape
    k = v.shape[1]
    kp = -(-k // 16) * 16
    wp = np.zeros((d, kp), np.float32)
    wp[:, :k] = v
    out = np.empty((n, k), np.float32) if out is None else out
    a, lda = features.ctypes.data, features.strides[0] // features.itemsize
    pw, po = wp.ctypes.data, out.ctypes.data
    rb = max(_NATIVE_GEMM_MR, NATIVE_GEMM_BUF_BYTES // (4 * d))
    mm = ker.mm16 if features.dtype == np.float16 else ker.mm32

    def job(s: int, e: int) -> None:
        # hold the tensors (not just their addresses) while the kernel writes into them
        buf = _buffer(rb, d) if features.dtype == np.float16 else None
        pad = _buffer(_NATIVE_GEMM_MR, _NATIVE_GEMM_KC)
        mm(a, lda, pw, kp, po, s, e, d, k, None if buf is None else buf.data_ptr(), rb, pad.data_ptr())

    step = rows or _native_rows(features)
    if serial:
        for s in range(0, n, step):
            job(s, min(n, s + step))
    else:
        _run_blocks(n, step, job, features)
    return out


def _native_for(features: np.ndarray, *, any_size: bool = False) -> _Kernels | None:
    """The native kernels if they apply to this matrix (large enough unless ``any_size``, rows of
    contiguous values)."""
    if (features.size < NATIVE_MIN_VALUES and not any_size) or features.dtype not in (np.float16, np.float32):
        return None
    st = features.strides
    if st[1] != features.itemsize or st[0] <= 0 or st[0] % features.itemsize or not features.dtype.isnative:
        return None
    return _native()


def _native_rows(features: np.ndarray) -> int:
    return max(16, NATIVE_BLOCK_BYTES // (features.shape[1] * features.itemsize))
