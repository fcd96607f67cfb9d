"""Benchmark: all-pairs inter-map Gaussian W2 (methods.md §5) against a naive scipy.linalg.sqrtm evaluation.

10 maps x 40 labels, D = 512, set sizes log-normal (median 300, sigma 1.4, clipped to [10, 20000]),
which gives about 72,000 cross-map pairs. Prints, in one process:

- the time of the full run (fitting every set once + every cross-map pair), and per pair;
- the time per pair of the naive evaluation on a sample of pairs: with the two covariances given,
  S = sqrtm(P2), then tr sqrtm(S P1 S) (two D x D scipy.linalg.sqrtm calls per pair);
- the speed-up ratio and the maximum relative difference on the sample.

The naive float64 sqrtm evaluation is itself only accurate to about 1e-8 when a covariance is
rank-deficient (n <= D: sqrtm of the zero eigenvalues returns rounding noise of size sqrt(eps));
the sample is therefore split: pairs of two full-rank sets (n > D) are compared with sqrtm, and
pairs with a rank-deficient set are also compared with the data-matrix identity evaluated directly
(numpy SVD of X1c X2c^T, an independent exact float64 evaluation).

Usage: python bench/inter_map.py [--maps 10] [--labels 40] [--dim 512] [--jobs 2] [--sample 6]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import scipy.linalg as sl

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from backend.metrics import all_pairs_w2, fit_gaussian  # noqa: E402
from backend.threads import torch_threads  # noqa: E402


def make_sizes(rng, n_sets: int, median: float = 300, sigma: float = 1.4, lo: int = 10, hi: int = 20000):
    return np.clip(np.round(np.exp(rng.normal(np.log(median), sigma, n_sets))), lo, hi).astype(int)


def make_set(seed: int, k: int, label: int, n: int, D: int, label_means: np.ndarray) -> np.ndarray:
    """Embeddings of one (map, label) set: the label's mean plus a map offset plus anisotropic noise."""
    r = np.random.default_rng([seed, k])
    scale = np.exp(r.normal(0, 0.5, D)) * 0.3
    mu = label_means[label] + 0.2 * r.normal(size=D)
    return (mu + r.standard_normal((n, D)) * scale).astype(np.float32)


def _one_blas_thread():
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn (test extra)
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(1)


def naive_w2(X1: np.ndarray, X2: np.ndarray, one_thread: bool = True) -> tuple[float, float]:
    """Squared W2 by the textbook formula with scipy.linalg.sqrtm; returns (value, seconds of the
    per-pair part, i.e. excluding the covariance estimates). ``one_thread``: scipy's BLAS limited
    to one thread (its fastest setting on these shared cores); else the process default."""
    import contextlib

    X1 = X1.astype(np.float64)
    X2 = X2.astype(np.float64)
    m1, m2 = X1.mean(0), X2.mean(0)
    P1, P2 = np.cov(X1.T), np.cov(X2.T)
    t = time.perf_counter()
    with _one_blas_thread() if one_thread else contextlib.nullcontext():
        S = sl.sqrtm(P2)
        T = sl.sqrtm(S @ P1 @ S)
    v = float(np.sum((m1 - m2) ** 2) + np.trace(P1) + np.trace(P2) - 2 * np.trace(T).real)
    return v, time.perf_counter() - t


def identity_w2(X1: np.ndarray, X2: np.ndarray) -> float:
    """Squared W2 through ||X1c X2c^T||_* / sqrt((n1-1)(n2-1)), numpy SVD (exact for any n)."""
    X1 = X1.astype(np.float64)
    X2 = X2.astype(np.float64)
    m1, m2 = X1.mean(0), X2.mean(0)
    A, B = X1 - m1, X2 - m2
    n1, n2 = len(A), len(B)
    nuc = np.linalg.svd(A @ B.T, compute_uv=False).sum() / np.sqrt((n1 - 1) * (n2 - 1))
    return float(np.sum((m1 - m2) ** 2) + (A * A).sum() / (n1 - 1) + (B * B).sum() / (n2 - 1) - 2 * nuc)


def machine_floor(ranks: np.ndarray, I: np.ndarray, J: np.ndarray, D: int) -> tuple[float, float, float]:
    """Time this machine needs, at its measured float64 GEMM rate and eigvalsh speed, for the work
    every exact method of this kind must do per pair: the cross product F_i^T F_j (2 r_i r_j D flops),
    the smaller Gram matrix (2 r_min^2 r_max) and its eigenvalues (r_min x r_min). One thread."""
    import torch

    torch.set_num_threads(1)
    A = torch.randn(1024, 1024, dtype=torch.float64)
    A @ A
    t = time.perf_counter()
    for _ in range(4):
        A @ A
    rate = 4 * 2 * 1024 ** 3 / (time.perf_counter() - t)
    sizes = np.array([8, 16, 32, 64, 128, 256, 384, 512])
    times = []
    for r in sizes:
        X = torch.randn(r, r, dtype=torch.float64)
        G = X @ X.T
        torch.linalg.eigvalsh(G)
        k = max(3, int(2000 / r))
        t = time.perf_counter()
        for _ in range(k):
            torch.linalg.eigvalsh(G)
        times.append((time.perf_counter() - t) / k)
    ri, rj = ranks[I].astype(np.float64), ranks[J].astype(np.float64)
    rmin, rmax = np.minimum(ri, rj), np.maximum(ri, rj)
    flops = float(np.sum(2 * ri * rj * D + 2 * rmin ** 2 * rmax))
    eig = float(np.sum(np.exp(np.interp(np.log(np.maximum(rmin, 8)), np.log(sizes), np.log(times)))))
    return flops / rate + eig, rate, eig


def problem_args(ap: argparse.ArgumentParser) -> None:
    """The options that describe the benchmark's sets (shared with bench/ray_eval.py)."""
    ap.add_argument("--maps", type=int, default=10)
    ap.add_argument("--labels", type=int, default=40)
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--seed", type=int, default=0)


def make_problem(args) -> tuple[np.random.Generator, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rng, set sizes, map of each set, label of each set, label means) of ``--maps`` x ``--labels`` sets."""
    rng = np.random.default_rng(args.seed)
    n_sets = args.maps * args.labels
    sizes = make_sizes(rng, n_sets)
    groups = np.repeat(np.arange(args.maps), args.labels)
    labels = np.tile(np.arange(args.labels), args.maps)
    return rng, sizes, groups, labels, rng.normal(size=(args.labels, args.dim))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    problem_args(ap)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--sample", type=int, default=6, help="pairs evaluated naively (half full-rank)")
    args = ap.parse_args()
    rng, sizes, groups, labels, label_means = make_problem(args)
    D = args.dim
    n_sets = args.maps * args.labels
    n_pairs = n_sets * (n_sets - 1) // 2 - args.maps * args.labels * (args.labels - 1) // 2
    print(f"{args.maps} maps x {args.labels} labels, D = {D}: {n_sets} sets, sizes median {np.median(sizes):.0f}, "
          f"max {sizes.max()}, {np.sum(sizes > D)} sets with n > D; {n_pairs:,} cross-map pairs; jobs = {args.jobs}")

    # ---- full run: fit every set once (data generated on the fly, not timed), then all pairs
    t_fit = 0.0
    fits = []
    for k in range(n_sets):
        X = make_set(args.seed, k, labels[k], sizes[k], D, label_means)
        t = time.perf_counter()
        with torch_threads(1):  # as backend.evaluation runs it
            fits.append(fit_gaussian(X))
        t_fit += time.perf_counter() - t
    t = time.perf_counter()
    I, J, W = all_pairs_w2(fits, groups, jobs=args.jobs)
    t_pairs = time.perf_counter() - t
    assert len(W) == n_pairs
    total = t_fit + t_pairs
    print(f"full run: {total:.1f} s (fits {t_fit:.1f} s + pairs {t_pairs:.1f} s) = {total / n_pairs * 1e3:.3f} ms per pair")
    ranks = np.array([f.rank for f in fits])
    floor, rate, eig = machine_floor(ranks, I, J, D)
    print(f"machine floor for the pairs (one thread, measured now: float64 GEMM {rate / 1e9:.0f} GFLOP/s, "
          f"eigenvalues {eig:.0f} s of it): {floor:.1f} s; pairs took {t_pairs / floor:.2f}x that with {args.jobs} jobs")

    # ---- naive sqrtm on a sample of pairs
    big = sizes > D
    full_pairs = np.flatnonzero(big[I] & big[J])
    def_pairs = np.flatnonzero(~(big[I] & big[J]))
    nh = max(1, args.sample // 2)
    pick = np.r_[rng.choice(full_pairs, min(nh, len(full_pairs)), replace=False),
                 rng.choice(def_pairs, min(args.sample - nh, len(def_pairs)), replace=False)].astype(int)
    times, times_default, rel_full, rel_def_sqrtm, rel_def_exact = [], [], [], [], []
    for p in pick:
        i, j = int(I[p]), int(J[p])
        Xi = make_set(args.seed, i, labels[i], sizes[i], D, label_means)
        Xj = make_set(args.seed, j, labels[j], sizes[j], D, label_means)
        v, dt = naive_w2(Xi, Xj)
        times.append(dt)
        times_default.append(naive_w2(Xi, Xj, one_thread=False)[1])
        r = abs(W[p] - v) / abs(v)
        if big[i] and big[j]:
            rel_full.append(r)
            kind = "both full rank"
        else:
            rel_def_sqrtm.append(r)
            e = identity_w2(Xi, Xj)
            rel_def_exact.append(abs(W[p] - e) / abs(e))
            kind = "rank-deficient"
        print(f"  pair ({i}, {j}) n = ({sizes[i]}, {sizes[j]}) {kind}: ours {W[p]:.12g}  sqrtm {v:.12g}  "
              f"rel {r:.2e}  naive {dt:.2f} s")
    naive = float(np.mean(times))
    naive_d = float(np.mean(times_default))
    ours = total / n_pairs
    print(f"naive sqrtm per pair (mean of {len(times)}): {naive:.3f} s with scipy's BLAS on one thread, {naive_d:.3f} s "
          f"with the process default; ours {ours * 1e3:.3f} ms per pair (fits included)")
    print(f"speed-up {naive / ours:.0f}x against the one-thread naive evaluation ({naive_d / ours:.0f}x against the "
          f"default-threads one); a naive full run would take about {naive * n_pairs / 3600:.1f} h")
    print(f"max relative difference vs sqrtm, full-rank pairs: {max(rel_full, default=float('nan')):.2e}")
    if rel_def_sqrtm:
        print(f"rank-deficient pairs: max rel diff vs sqrtm {max(rel_def_sqrtm):.2e} (sqrtm's own rounding noise), "
              f"vs the exact data-matrix identity {max(rel_def_exact):.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
