"""Products of raw map features with float32 vectors, and their row norms, at memory speed.

``dot(features, vectors)`` and ``row_norms(features)`` take (N, D) float16 or float32 arrays
(also read-only memory maps) and return float32. Row blocks are spread over one worker thread per
core; float16 rows are converted to float32 in registers by small native kernels where a C compiler
is available (see the section "Native kernels"), else in L2-sized buffers by torch. The right-hand
side is never rounded to float16 and all sums are float32.
"""

from __future__ import annotations

import itertools
import os
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch

# Rows per chunk when converting features: 4096 x 768 x 4 B = 12 MB of float32 at a time, so reading a
# map needs little beyond the feature matrix itself.
CHUNK_ROWS = 4096
# Bytes of one block of a product with the raw features once in float32: float16 blocks are converted
# into a per-thread buffer of this size, which stays in the L2 cache (2 MB per core on the reference
# machine) while it is multiplied, so the matrix is read from memory once and no memory is allocated
# per block (fresh allocations cost page faults that cost more than the product).
DOT_BLOCK_BYTES = 1 << 20
# Float32 features are multiplied in place (no conversion); blocks only balance the threads.
DOT_BLOCK_BYTES_F32 = 4 << 20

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
    torch.set_num_threads(1)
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


def _run_blocks(n: int, rows: int, job) -> None:
    """``job(start, stop)`` over row blocks of ``rows``, spread over the workers (dynamically: a worker
    whose core is busy with something else simply takes fewer blocks)."""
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


def float32_chunks(features: np.ndarray):
    """Yield (start, float32 torch chunk) over rows; no copy for float32 input."""
    n = features.shape[0]
    for s in range(0, n, CHUNK_ROWS):
        t = _as_tensor(features[s:s + CHUNK_ROWS])
        yield s, (t if t.dtype == torch.float32 else t.float())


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
    k = 1 if v.ndim == 1 else v.shape[1]
    nat = _native_for(features)
    if nat is not None and k > NATIVE_MAX_K:
        if nat.mm16 is not None:
            return _native_gemm(nat, features, v)
        nat = None
    if nat is not None:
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
        _run_blocks(n, rows, job)
        return out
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
    _run_blocks(n, rows, job)
    return out


def row_norms(features: np.ndarray) -> np.ndarray:
    """(N,) float32 L2 norms of the rows (float32 accumulation), in blocks over the workers."""
    n, d = features.shape
    out = np.empty(n, np.float32)
    nat = _native_for(features)
    if nat is not None:
        a, lda = features.ctypes.data, features.strides[0] // features.itemsize
        po = out.ctypes.data
        ss = nat.ss16 if features.dtype == np.float16 else nat.ss32
        _run_blocks(n, _native_rows(features), lambda s, e: ss(a, lda, po, s, e, d))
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
    _run_blocks(n, rows, job)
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

_NATIVE_SRC = r"""
#include <immintrin.h>
#include <stdint.h>

#define PF 4096 /* bytes ahead to prefetch */

int lsm_level(void) {
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx512f")) return 2;
    if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) return 1; /* every AVX2 CPU has F16C */
    return 0;
}

#define T512 __attribute__((target("avx512f,f16c,fma")))
#define T256 __attribute__((target("avx2,f16c,fma")))

T512 static inline __m512 ldh_512(const uint16_t *p) { return _mm512_cvtph_ps(_mm256_loadu_si256((const __m256i *)p)); }
T512 static inline __m512 ldf_512(const float *p) { return _mm512_loadu_ps(p); }
T512 static inline void stf_512(float *p, __m512 x) { _mm512_storeu_ps(p, x); }
T512 static inline __m512 fma_512(__m512 a, __m512 b, __m512 c) { return _mm512_fmadd_ps(a, b, c); }
T512 static inline __m512 add_512(__m512 a, __m512 b) { return _mm512_add_ps(a, b); }
T512 static inline __m512 zero_512(void) { return _mm512_setzero_ps(); }
T512 static inline float hsum_512(__m512 x) { return _mm512_reduce_add_ps(x); }
T512 static inline float h2f_512(uint16_t h) { return _cvtsh_ss(h); }

T256 static inline __m256 ldh_256(const uint16_t *p) { return _mm256_cvtph_ps(_mm_loadu_si128((const __m128i *)p)); }
T256 static inline __m256 ldf_256(const float *p) { return _mm256_loadu_ps(p); }
T256 static inline void stf_256(float *p, __m256 x) { _mm256_storeu_ps(p, x); }
T256 static inline __m256 fma_256(__m256 a, __m256 b, __m256 c) { return _mm256_fmadd_ps(a, b, c); }
T256 static inline __m256 add_256(__m256 a, __m256 b) { return _mm256_add_ps(a, b); }
T256 static inline __m256 zero_256(void) { return _mm256_setzero_ps(); }
T256 static inline float hsum_256(__m256 x) {
    __m128 s = _mm_add_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps(x, 1));
    s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    return _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)));
}
T256 static inline float h2f_256(uint16_t h) { return _cvtsh_ss(h); }
"""

# One body per instruction set: $S names the helpers above, $V is their vector type, $W its width.
# A (rows, stride lda), w (d,), wt (k, d) (the columns of the right-hand side), y (rows, k) dense.
_NATIVE_BODY = r"""
/* y[i] = A[i] . w */
$T void lsm_mv16_$S(const uint16_t *A, int64_t lda, const float *w, float *y, int64_t r0, int64_t r1, int64_t d) {
    for (int64_t i = r0; i < r1; i++) {
        const uint16_t *a = A + i * lda;
        $V c0 = zero_$S(), c1 = zero_$S();
        int64_t j = 0;
        for (; j + 2 * $W <= d; j += 2 * $W) {
            _mm_prefetch((const char *)(a + j) + PF, _MM_HINT_T0);
            c0 = fma_$S(ldh_$S(a + j), ldf_$S(w + j), c0);
            c1 = fma_$S(ldh_$S(a + j + $W), ldf_$S(w + j + $W), c1);
        }
        float s = hsum_$S(add_$S(c0, c1));
        for (; j < d; j++) s += h2f_$S(a[j]) * w[j];
        y[i] = s;
    }
}
$T void lsm_mv32_$S(const float *A, int64_t lda, const float *w, float *y, int64_t r0, int64_t r1, int64_t d) {
    for (int64_t i = r0; i < r1; i++) {
        const float *a = A + i * lda;
        $V c0 = zero_$S(), c1 = zero_$S();
        int64_t j = 0;
        for (; j + 2 * $W <= d; j += 2 * $W) {
            _mm_prefetch((const char *)(a + j) + PF, _MM_HINT_T0);
            _mm_prefetch((const char *)(a + j + $W) + PF, _MM_HINT_T0);
            c0 = fma_$S(ldf_$S(a + j), ldf_$S(w + j), c0);
            c1 = fma_$S(ldf_$S(a + j + $W), ldf_$S(w + j + $W), c1);
        }
        float s = hsum_$S(add_$S(c0, c1));
        for (; j < d; j++) s += a[j] * w[j];
        y[i] = s;
    }
}
/* y[i] = |A[i]|^2 */
$T void lsm_ss16_$S(const uint16_t *A, int64_t lda, float *y, int64_t r0, int64_t r1, int64_t d) {
    for (int64_t i = r0; i < r1; i++) {
        const uint16_t *a = A + i * lda;
        $V c0 = zero_$S(), c1 = zero_$S();
        int64_t j = 0;
        for (; j + 2 * $W <= d; j += 2 * $W) {
            _mm_prefetch((const char *)(a + j) + PF, _MM_HINT_T0);
            $V x0 = ldh_$S(a + j), x1 = ldh_$S(a + j + $W);
            c0 = fma_$S(x0, x0, c0);
            c1 = fma_$S(x1, x1, c1);
        }
        float s = hsum_$S(add_$S(c0, c1));
        for (; j < d; j++) { float x = h2f_$S(a[j]); s += x * x; }
        y[i] = s;
    }
}
$T void lsm_ss32_$S(const float *A, int64_t lda, float *y, int64_t r0, int64_t r1, int64_t d) {
    for (int64_t i = r0; i < r1; i++) {
        const float *a = A + i * lda;
        $V c0 = zero_$S(), c1 = zero_$S();
        int64_t j = 0;
        for (; j + 2 * $W <= d; j += 2 * $W) {
            _mm_prefetch((const char *)(a + j) + PF, _MM_HINT_T0);
            _mm_prefetch((const char *)(a + j + $W) + PF, _MM_HINT_T0);
            $V x0 = ldf_$S(a + j), x1 = ldf_$S(a + j + $W);
            c0 = fma_$S(x0, x0, c0);
            c1 = fma_$S(x1, x1, c1);
        }
        float s = hsum_$S(add_$S(c0, c1));
        for (; j < d; j++) s += a[j] * a[j];
        y[i] = s;
    }
}
/* y[i, c] = A[i] . wt[c], c < k: the row is read once (converted into tmp, d floats, for float16) */
$T static inline float dot_$S(const float *a, const float *w, int64_t d) {
    $V c0 = zero_$S(), c1 = zero_$S();
    int64_t j = 0;
    for (; j + 2 * $W <= d; j += 2 * $W) {
        c0 = fma_$S(ldf_$S(a + j), ldf_$S(w + j), c0);
        c1 = fma_$S(ldf_$S(a + j + $W), ldf_$S(w + j + $W), c1);
    }
    float s = hsum_$S(add_$S(c0, c1));
    for (; j < d; j++) s += a[j] * w[j];
    return s;
}
$T void lsm_mk16_$S(const uint16_t *A, int64_t lda, const float *wt, float *y, int64_t r0, int64_t r1, int64_t d,
                    int64_t k, float *tmp) {
    for (int64_t i = r0; i < r1; i++) {
        const uint16_t *a = A + i * lda;
        int64_t j = 0;
        for (; j + 2 * $W <= d; j += 2 * $W) {
            _mm_prefetch((const char *)(a + j) + PF, _MM_HINT_T0);
            stf_$S(tmp + j, ldh_$S(a + j));
            stf_$S(tmp + j + $W, ldh_$S(a + j + $W));
        }
        for (; j < d; j++) tmp[j] = h2f_$S(a[j]);
        for (int64_t c = 0; c < k; c++) y[i * k + c] = dot_$S(tmp, wt + c * d, d);
    }
}
$T void lsm_mk32_$S(const float *A, int64_t lda, const float *wt, float *y, int64_t r0, int64_t r1, int64_t d,
                    int64_t k, float *tmp) {
    (void)tmp;
    for (int64_t i = r0; i < r1; i++) {
        const float *a = A + i * lda;
        for (int64_t j = 0; j < d; j += 16) _mm_prefetch((const char *)(a + j) + PF, _MM_HINT_T0);
        for (int64_t c = 0; c < k; c++) y[i * k + c] = dot_$S(a, wt + c * d, d);
    }
}
"""
# K > NATIVE_MAX_K on AVX-512: a register-blocked GEMM (MR rows x up to 64 columns of accumulators,
# W in KC-row slices that stay in L1), on float16 rows converted into an L2-sized buffer first.
# ~1.2x faster than conversion + MKL for K = 40 (MKL packs every block again before multiplying).
_NATIVE_GEMM = r"""
#include <string.h>
#define KC 256
#define MRS 8 /* rows per micro-panel for up to 48 columns; 6 for 64 (24 accumulators of 32 registers) */

#define MICRO(NV, M)                                                                                \
T512 static void micro_##NV(const float *a, int64_t lda, const float *wp, int64_t ldw, int64_t kc,     \
                            float *y, int64_t ldy, int64_t rows, int64_t cols, int acc_in) {          \
    __m512 acc[M][NV];                                                                              \
    for (int r = 0; r < M; r++) for (int v = 0; v < NV; v++) {                                     \
        int64_t left = cols - 16 * v;                                                               \
        __mmask16 mk = left >= 16 ? (__mmask16)0xffff : (__mmask16)((1u << left) - 1);              \
        acc[r][v] = (acc_in && r < rows) ? _mm512_maskz_loadu_ps(mk, y + r * ldy + 16 * v) : _mm512_setzero_ps(); \
    }                                                                                               \
    for (int64_t j = 0; j < kc; j++) {                                                              \
        __m512 w[NV];                                                                               \
        for (int v = 0; v < NV; v++) w[v] = _mm512_loadu_ps(wp + j * ldw + 16 * v);                 \
        for (int r = 0; r < M; r++) {                                                               \
            __m512 b = _mm512_set1_ps(a[r * lda + j]);                                              \
            for (int v = 0; v < NV; v++) acc[r][v] = _mm512_fmadd_ps(b, w[v], acc[r][v]);          \
        }                                                                                           \
    }                                                                                               \
    for (int r = 0; r < rows; r++)                                                                  \
        for (int v = 0; v < NV; v++) {                                                              \
            int64_t left = cols - 16 * v;                                                           \
            if (left >= 16) _mm512_storeu_ps(y + r * ldy + 16 * v, acc[r][v]);                      \
            else if (left > 0) _mm512_mask_storeu_ps(y + r * ldy + 16 * v, (__mmask16)((1u << left) - 1), acc[r][v]); \
        }                                                                                           \
}
MICRO(1, MRS) MICRO(2, MRS) MICRO(3, MRS) MICRO(4, 6)

/* y (rows, k) = a (rows, d; stride lda) @ W, wp = W zero-padded to (d, kp); pad: MRS * KC floats */
T512 static void panel_512(const float *a, int64_t lda, const float *wp, int64_t kp, int64_t d, float *y, int64_t k,
                           int64_t rows, float *pad) {
    for (int64_t c = 0; c < k; c += 64) {
        int64_t cols = k - c < 64 ? k - c : 64;
        int nv = (int)((cols + 15) / 16);
        int64_t mr = nv == 4 ? 6 : MRS;
        for (int64_t j0 = 0; j0 < d; j0 += KC) {
            int64_t kc = d - j0 < KC ? d - j0 : KC;
            const float *wc = wp + j0 * kp + c;
            for (int64_t i = 0; i < rows; i += mr) {
                int64_t m = rows - i < mr ? rows - i : mr;
                const float *ai = a + i * lda + j0;
                int64_t la = lda;
                if (m < mr) { /* the last rows, zero-padded to a full micro-panel */
                    memset(pad, 0, sizeof(float) * mr * kc);
                    for (int64_t r = 0; r < m; r++) memcpy(pad + r * kc, ai + r * lda, sizeof(float) * kc);
                    ai = pad; la = kc;
                }
                float *yc = y + i * k + c;
                switch (nv) {
                    case 1: micro_1(ai, la, wc, kp, kc, yc, k, m, cols, j0 > 0); break;
                    case 2: micro_2(ai, la, wc, kp, kc, yc, k, m, cols, j0 > 0); break;
                    case 3: micro_3(ai, la, wc, kp, kc, yc, k, m, cols, j0 > 0); break;
                    default: micro_4(ai, la, wc, kp, kc, yc, k, m, cols, j0 > 0); break;
                }
            }
        }
    }
}
T512 void lsm_mm16_512(const uint16_t *A, int64_t lda, const float *wp, int64_t kp, float *y, int64_t r0, int64_t r1,
                       int64_t d, int64_t k, float *buf, int64_t rb, float *pad) {
    for (int64_t s = r0; s < r1; s += rb) {
        int64_t rows = r1 - s < rb ? r1 - s : rb;
        for (int64_t i = 0; i < rows; i++) {
            const uint16_t *a = A + (s + i) * lda;
            float *o = buf + i * d;
            int64_t j = 0;
            for (; j + 32 <= d; j += 32) {
                _mm_prefetch((const char *)(a + j) + PF, _MM_HINT_T0);
                _mm512_storeu_ps(o + j, ldh_512(a + j));
                _mm512_storeu_ps(o + j + 16, ldh_512(a + j + 16));
            }
            for (; j < d; j++) o[j] = h2f_512(a[j]);
        }
        panel_512(buf, d, wp, kp, d, y + s * k, k, rows, pad);
    }
}
T512 void lsm_mm32_512(const float *A, int64_t lda, const float *wp, int64_t kp, float *y, int64_t r0, int64_t r1,
                       int64_t d, int64_t k, float *buf, int64_t rb, float *pad) {
    (void)buf; (void)rb;
    panel_512(A + r0 * lda, lda, wp, kp, d, y + r0 * k, k, r1 - r0, pad);
}
"""
# Rows of float16 converted at a time for the GEMM kernel (about 384 KB of float32: L2-resident).
NATIVE_GEMM_BUF_BYTES = 384 << 10
_NATIVE_GEMM_KC, _NATIVE_GEMM_MR = 256, 8

_NATIVE_ISAS = {2: dict(S="512", T="T512", V="__m512", W="16"), 1: dict(S="256", T="T256", V="__m256", W="8")}

_NATIVE: Any = None  # None: not tried yet; False: unavailable; else the kernels
_NATIVE_LOCK = threading.Lock()


def _native_source() -> str:
    from string import Template

    return (_NATIVE_SRC + "".join(Template(_NATIVE_BODY).substitute(isa) for isa in _NATIVE_ISAS.values())
            + _NATIVE_GEMM)


def _native_cache_dir() -> Path:
    d = os.environ.get("LSM_CACHE_DIR")
    if d:
        return Path(d)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "lsm-inspector"


def _native_build() -> Path | None:
    """The compiled kernels (cached per source, compiler and flags); None if they cannot be built."""
    import hashlib
    import platform
    import shlex
    import shutil
    import subprocess
    import tempfile

    if platform.machine().lower() not in ("x86_64", "amd64") or os.name != "posix":
        return None
    cc = shlex.split(os.environ.get("CC", "")) or [shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")]
    if not cc[0]:
        return None
    src = _native_source()
    flags = ["-O3", "-shared", "-fPIC"]  # -O3: the GEMM micro-kernel needs its loops unrolled into registers
    key = hashlib.sha256("\0".join([src, *cc, *flags, platform.platform()]).encode()).hexdigest()[:16]
    for attempt in ("cache", "private"):
        try:
            # a private temporary directory when the cache is not writable (or HOME is unknown)
            base = _native_cache_dir() if attempt == "cache" else Path(tempfile.mkdtemp(prefix="lsm-native-"))
            target = base / f"dot-{key}.so"
            if target.is_file():
                return target
            base.mkdir(parents=True, exist_ok=True)
            work = Path(tempfile.mkdtemp(prefix=".build-", dir=base))
            try:
                (work / "k.c").write_text(src)
                subprocess.run([*cc, *flags, "-o", str(work / "k.so"), str(work / "k.c")], check=True,
                               capture_output=True, timeout=120, stdin=subprocess.DEVNULL)
                os.replace(work / "k.so", target)  # atomic: concurrent builders all end up with one file
            finally:
                shutil.rmtree(work, ignore_errors=True)
            return target
        except (OSError, RuntimeError, subprocess.SubprocessError):
            continue
    return None


class _Kernels:
    """The native kernels of one instruction set, with their ctypes signatures."""

    def __init__(self, lib, suffix: str) -> None:
        import ctypes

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
    import ctypes
    import logging

    log = logging.getLogger(__name__)
    if os.environ.get("LSM_NATIVE_DOT", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    try:
        path = _native_build()
        if path is None:
            log.info("native dot kernels unavailable (no C compiler or not x86-64); using torch")
            return None
        lib = ctypes.CDLL(str(path))
        if path.parent.name.startswith("lsm-native-"):  # a private build: loaded, so no longer needed
            import shutil

            shutil.rmtree(path.parent, ignore_errors=True)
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


def _native_gemm(ker: _Kernels, features: np.ndarray, v: np.ndarray, rows: int | None = None) -> np.ndarray:
    """features @ v (D, K) with the AVX-512 GEMM kernel, row blocks over the workers."""
    n, d = features.shape
    k = v.shape[1]
    kp = -(-k // 16) * 16
    wp = np.zeros((d, kp), np.float32)
    wp[:, :k] = v
    out = np.empty((n, k), np.float32)
    a, lda = features.ctypes.data, features.strides[0] // features.itemsize
    pw, po = wp.ctypes.data, out.ctypes.data
    rb = max(_NATIVE_GEMM_MR, NATIVE_GEMM_BUF_BYTES // (4 * d))
    mm = ker.mm16 if features.dtype == np.float16 else ker.mm32

    def job(s: int, e: int) -> None:
        # hold the tensors (not just their addresses) while the kernel writes into them
        buf = _buffer(rb, d) if features.dtype == np.float16 else None
        pad = _buffer(_NATIVE_GEMM_MR, _NATIVE_GEMM_KC)
        mm(a, lda, pw, kp, po, s, e, d, k, None if buf is None else buf.data_ptr(), rb, pad.data_ptr())

    _run_blocks(n, rows or _native_rows(features), job)
    return out


def _native_for(features: np.ndarray) -> _Kernels | None:
    """The native kernels if they apply to this matrix (large enough, rows of contiguous values)."""
    if features.size < NATIVE_MIN_VALUES or features.dtype not in (np.float16, np.float32):
        return None
    st = features.strides
    if st[1] != features.itemsize or st[0] <= 0 or st[0] % features.itemsize or not features.dtype.isnative:
        return None
    return _native()


def _native_rows(features: np.ndarray) -> int:
    return max(16, NATIVE_BLOCK_BYTES // (features.shape[1] * features.itemsize))
