"""Intra- and inter-map distinctness of label embeddings (methods.md §4-5).

Intra-map (§4): per label l of a map, the dispersion ratio c_l = d(E_l) / d(E_map) with
d(E) = (1/|E|) sum_e |1 - cos(e, mean(E))|.

Inter-map (§5): every (map, label) set E is summarised by its mean mu and unbiased covariance P;
every pair of sets from different maps gets the exact squared 2-Wasserstein distance between
N(mu1, P1) and N(mu2, P2):

    W2^2 = |mu1 - mu2|^2 + tr P1 + tr P2 - 2 tr((P2^1/2 P1 P2^1/2)^1/2).

How it is computed (float64 throughout, no regularisation): each set is factorised once,
P = F F^T with F = W diag(s) / sqrt(n - 1) (D x r), where X_c = U diag(s) W^T is the thin SVD of
the centred data matrix (for n > D through a QR of X_c, so only a D x D SVD is needed). Singular
values at rounding level (s <= s_max max(n, D) eps) are exact zeros of the centred data and are
dropped, so r = rank. Then

    tr((P2^1/2 P1 P2^1/2)^1/2) = ||P1^1/2 P2^1/2||_* = ||F1^T F2||_*,

which for n < D is the data-matrix identity ||X1 X2^T||_* / sqrt((n1-1)(n2-1)) of methods.md §5
(F^T is X_c rotated by U^T), costs O(r1 r2 D) and never forms a D x D matrix, and for n > D is
the trace term through the once-per-set factorisation. The nuclear norm of C = F1^T F2 is the sum
of the square roots of the eigenvalues (clipped at 0) of the smaller Gram matrix C C^T; when that
could lose accuracy (eigenvalues near the rounding level of the Gram matrix), it is recomputed
from the singular values of C directly, so the result is accurate to a few ulps of the trace.
Large pairs (both ranks >= ``SVD_RANK``), which nearly always need that, take the singular values
at once.
"""

from __future__ import annotations

import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np
import torch

from ..errors import Cancelled, LSMError
from ..labels import UNLABELED, VOID
from ..progress import Progress
from ..threads import single_thread_worker, torch_threads

CHUNK = 8192
EPS = float(np.finfo(np.float64).eps)


# ============================================================================================ subsampling
def sample_size(n: int, ratio: float | None = 0.1, minimum: int = 10) -> int:
    """Voxels drawn from a label with n voxels: max(round(ratio * n), min(n, minimum)), at most n.

    ``ratio=None`` (or 1) means every voxel. ``round`` is Python's (halves to even).
    """
    if ratio is None or ratio >= 1:
        return int(n)
    return int(min(n, max(round(ratio * n), min(n, minimum))))


def subsample_labels(labels, *, ratio: float | None = 0.1, minimum: int = 10, seed: int = 0,
                     exclude: Sequence[int] = (VOID, UNLABELED)) -> dict[int, np.ndarray]:
    """Seeded per-label subsample (methods.md §4.1): {label id: sorted row indices}.

    For each label present (ascending id, ``exclude`` skipped), :func:`sample_size` rows are drawn
    without replacement with one ``numpy.random.default_rng(seed)`` for the whole map, so the same
    seed gives the same samples. The union of the samples is the map set E_m.
    """
    labels = np.asarray(labels)
    if labels.ndim != 1 or not np.issubdtype(labels.dtype, np.integer):
        raise LSMError(f"expected a 1-D integer array of label ids, got {labels.dtype} {labels.shape}", field="labels")
    if ratio is not None and not (0 < ratio):
        raise LSMError(f"subsample ratio must be > 0, got {ratio}", field="subsample")
    if minimum < 0:
        raise LSMError(f"minimum sample size must be >= 0, got {minimum}", field="minimum")
    rng = np.random.default_rng(seed)
    order = np.argsort(labels, kind="stable")
    sorted_l = labels[order]
    ids, starts, counts = np.unique(sorted_l, return_index=True, return_counts=True)
    out: dict[int, np.ndarray] = {}
    for lab, s, c in zip(ids.tolist(), starts.tolist(), counts.tolist()):
        if lab in exclude:
            continue
        rows = order[s:s + c]
        k = sample_size(c, ratio, minimum)
        if k < c:
            rows = rng.choice(rows, size=k, replace=False)
        out[int(lab)] = np.sort(rows)
    return out


# ============================================================================================ intra-map
def _rows64(features: np.ndarray, rows: np.ndarray, normalise: bool):
    """Yield float64 torch blocks of the given rows (chunked; L2-normalised if asked)."""
    for s in range(0, len(rows), CHUNK):
        block = torch.from_numpy(np.asarray(features[rows[s:s + CHUNK]], dtype=np.float64))
        if normalise:
            nrm = torch.linalg.vector_norm(block, dim=1, keepdim=True)
            block = torch.where(nrm > 0, block / nrm.clamp_min(1e-300), block)
        yield block


def _cos_to(block: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """cos(e, mean) per row; 0 where either vector is zero."""
    mn = float(torch.linalg.vector_norm(mean))
    en = torch.linalg.vector_norm(block, dim=1)
    d = block @ mean
    den = en * mn
    return torch.where(den > 0, d / den.clamp_min(1e-300), torch.zeros_like(d))


def dispersion(E, *, normalise: bool = False) -> float:
    """d(E) = (1/|E|) sum_{e in E} |1 - cos(e, mean(E))| (methods.md §4.2), in float64.

    ``mean`` is the arithmetic mean of the raw rows (of the L2-normalised rows if ``normalise``).
    A zero vector has cosine 0 with everything. NaN for an empty set.
    """
    E = np.asarray(E)
    if E.ndim != 2:
        raise LSMError(f"expected an (n, D) array, got shape {E.shape}", field="embeddings")
    if E.shape[0] == 0:
        return math.nan
    rows = np.arange(E.shape[0])
    total = torch.zeros(E.shape[1], dtype=torch.float64)
    for b in _rows64(E, rows, normalise):
        total += b.sum(0)
    mean = total / E.shape[0]
    acc = 0.0
    for b in _rows64(E, rows, normalise):
        acc += float((1 - _cos_to(b, mean)).abs().sum())
    return acc / E.shape[0]


def intra_map(features, labels, *, ratio: float | None = 0.1, minimum: int = 10, seed: int = 0,
              normalise: bool = False, exclude: Sequence[int] = (VOID, UNLABELED),
              samples: Mapping[int, np.ndarray] | None = None) -> list[dict]:
    """Intra-map dispersion ratios of one map (methods.md §4).

    ``features`` (N, D) raw embeddings (any float dtype; read in chunks), ``labels`` (N,) ids.
    E_l is the subsample of label l (:func:`subsample_labels`, or ``samples`` if given), E_m their
    union. Returns one row per label: ``label`` (id), ``n`` (voxels of the label), ``n_sampled``,
    ``d_label`` = d(E_l), ``d_map`` = d(E_m), ``ratio`` = d_label / d_map (NaN if d_map == 0).
    """
    features = np.asarray(features) if not hasattr(features, "shape") else features
    labels = np.asarray(labels)
    if features.ndim != 2 or labels.shape != (features.shape[0],):
        raise LSMError(f"expected features (N, D) and labels (N,), got {features.shape} and {labels.shape}",
                       field="features")
    if samples is None:
        samples = subsample_labels(labels, ratio=ratio, minimum=minimum, seed=seed, exclude=exclude)
    if not samples:
        return []
    D = features.shape[1]
    counts = np.bincount(labels.astype(np.int64), minlength=max(samples) + 1)
    sums, sizes = {}, {}
    total = torch.zeros(D, dtype=torch.float64)
    for lab, rows in samples.items():
        s = torch.zeros(D, dtype=torch.float64)
        for b in _rows64(features, rows, normalise):
            s += b.sum(0)
        sums[lab], sizes[lab] = s, len(rows)
        total += s
    n_all = sum(sizes.values())
    mean_map = total / n_all
    disp_l, acc_map = {}, 0.0
    for lab, rows in samples.items():
        mean_l = sums[lab] / sizes[lab]
        a_l = 0.0
        for b in _rows64(features, rows, normalise):
            a_l += float((1 - _cos_to(b, mean_l)).abs().sum())
            acc_map += float((1 - _cos_to(b, mean_map)).abs().sum())
        disp_l[lab] = a_l / sizes[lab]
    d_map = acc_map / n_all
    return [{"label": int(lab), "n": int(counts[lab]), "n_sampled": int(sizes[lab]), "d_label": disp_l[lab],
             "d_map": d_map, "ratio": disp_l[lab] / d_map if d_map > 0 else math.nan}
            for lab in sorted(samples)]


def count_above_one(ratios: Iterable[float]) -> int:
    """Number of labels whose dispersion ratio is > 1 (NaN ignored)."""
    r = np.asarray(list(ratios), np.float64)
    return int(np.sum(r > 1))


# ============================================================================================ Gaussian fits
@dataclass
class GaussianFit:
    """Mean, trace and factor of the unbiased covariance of one embedding set: P = F F^T.

    ``factor`` is a (D, r) float64 tensor with orthogonal columns, r = rank(P).
    """

    mean: np.ndarray  # (D,) float64
    trace: float
    factor: torch.Tensor  # (D, r) float64
    n: int

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    @property
    def rank(self) -> int:
        return int(self.factor.shape[1])

    @property
    def covariance(self) -> np.ndarray:
        """P = F F^T (D, D); for checks, never used by the pair computation."""
        return (self.factor @ self.factor.T).numpy()


def fit_gaussian(X) -> GaussianFit:
    """Fit mean and unbiased covariance (divide by n - 1) of the rows of ``X`` (n >= 2), in float64.

    Rows are read in chunks, so ``X`` may be a float16 memory map. The factor comes from the thin
    SVD of the centred data (through a chunked QR when n > D); see the module docstring.
    """
    if not hasattr(X, "shape") or len(X.shape) != 2:
        X = np.asarray(X)
    n, D = int(X.shape[0]), int(X.shape[1])
    if X.ndim != 2 or n < 2:
        raise LSMError(f"a Gaussian fit needs an (n >= 2, D) array, got shape {tuple(X.shape)}", field="embeddings")
    rows = np.arange(n)
    total = torch.zeros(D, dtype=torch.float64)
    for b in _rows64(X, rows, False):
        total += b.sum(0)
    mu = total / n
    if not torch.isfinite(mu).all():
        raise LSMError("embeddings contain NaN or Inf", field="embeddings")
    ssq = 0.0
    if n <= 2 * D and n <= CHUNK:
        Xc = torch.from_numpy(np.asarray(X, dtype=np.float64)) - mu
        ssq = float((Xc * Xc).sum())
        if n > D:
            Xc = torch.linalg.qr(Xc, mode="r")[1]
        _, s, Wt = torch.linalg.svd(Xc, full_matrices=False)
    else:  # chunked TSQR: R of [R; next chunk] is the R of the stacked data
        R = torch.zeros(0, D, dtype=torch.float64)
        for b in _rows64(X, rows, False):
            b = b - mu
            ssq += float((b * b).sum())
            R = torch.linalg.qr(torch.cat([R, b]), mode="r")[1]
        _, s, Wt = torch.linalg.svd(R, full_matrices=False)
    scale = 1.0 / math.sqrt(n - 1)
    keep = s > (s[0] * max(n, D) * EPS if s.numel() else 0)
    F = (Wt[keep].T * (s[keep] * scale)).contiguous()
    return GaussianFit(mu.numpy(), ssq / (n - 1), F, n)


def fit_from_covariance(mean, cov) -> GaussianFit:
    """A :class:`GaussianFit` from an explicit mean (D,) and symmetric PSD covariance (D, D).

    Factor from ``eigh`` with eigenvalues clipped at 0 and those at rounding level
    (<= lambda_max D eps) treated as 0.
    """
    mu = np.asarray(mean, np.float64).ravel()
    P = np.asarray(cov, np.float64)
    D = mu.shape[0]
    if P.shape != (D, D):
        raise LSMError(f"expected a ({D}, {D}) covariance, got {P.shape}", field="covariance")
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(mu))):
        raise LSMError("mean or covariance contains NaN or Inf", field="covariance")
    lam, V = torch.linalg.eigh(torch.from_numpy((P + P.T) / 2))
    lmax = float(lam[-1]) if lam.numel() else 0.0
    keep = lam > max(lmax, 0.0) * D * EPS
    F = (V[:, keep] * lam[keep].sqrt()).contiguous()
    return GaussianFit(mu, float(np.trace(P)), F, -1)


# ============================================================================================ W2
def _check_mean_term(mean_term: str) -> None:
    if mean_term not in ("squared", "norm"):
        raise LSMError(f"unknown w2_mean_term {mean_term!r}; expected 'squared' or 'norm'", field="w2_mean_term")


SVD_RANK = 100  # pairs whose smaller factor rank is at least this go to the singular values directly


def _nuclear(C: torch.Tensor, w2_rest: float) -> float:
    """||C||_* (float64). Uses the eigenvalues of the smaller Gram matrix G unless their rounding
    error could exceed 1e-10 of the final W2 (``w2_rest`` = the other terms of W2); then the
    singular values of C itself. When both sides of C are at least :data:`SVD_RANK`, the singular
    values are taken at once: on the sample maps (384-d embedding sets) such pairs needed them in
    84 % of cases (every pair above rank 150), and the SVD alone costs less than the Gram matrix,
    its eigenvalues and then the SVD (W2 of all pairs: 35 % less time).

    An eigenvalue mu of G is computed with an absolute error of about delta = c eps mu_max
    (backward-stable eigensolver, c = 8 + sqrt(a + b) covering the forming of G); its square root
    is then off by at most min(sqrt(delta), delta / (2 sqrt(mu))).
    """
    a, b = C.shape
    if a == 0 or b == 0:
        return 0.0
    if min(a, b) >= SVD_RANK:
        return float(torch.linalg.svdvals(C).sum())
    G = C @ C.T if a <= b else C.T @ C
    mu = torch.linalg.eigvalsh(G).numpy()
    mmax = float(mu[-1])
    if mmax <= 0:
        return 0.0
    sq = np.sqrt(np.maximum(mu, 0.0))
    nuc = float(sq.sum())
    delta = (8 + math.sqrt(a + b)) * EPS * mmax
    err = float(np.minimum(math.sqrt(delta), delta / (2 * np.maximum(sq, 1e-300))).sum())
    w2 = w2_rest - 2 * nuc
    if 2 * err > 1e-10 * max(abs(w2), EPS * abs(w2_rest)):
        nuc = float(torch.linalg.svdvals(C).sum())
    return nuc


def w2_fitted(a: GaussianFit, b: GaussianFit, *, mean_term: str = "squared") -> float:
    """Squared Gaussian 2-Wasserstein distance between two fits (see the module docstring).

    ``mean_term="squared"`` (paper): |mu1 - mu2|^2; ``"norm"`` (reference code): |mu1 - mu2|.
    Values below 0 from rounding are clipped to 0.
    """
    _check_mean_term(mean_term)
    if a.dim != b.dim:
        raise LSMError(f"dimension mismatch: {a.dim} vs {b.dim}", field="embeddings")
    dm = float(np.sum((a.mean - b.mean) ** 2))
    if mean_term == "norm":
        dm = math.sqrt(dm)
    rest = dm + a.trace + b.trace
    C = a.factor.T @ b.factor
    return max(rest - 2 * _nuclear(C, rest), 0.0)


def gaussian_w2(mu1, P1, mu2, P2, *, mean_term: str = "squared") -> float:
    """Squared W2 between N(mu1, P1) and N(mu2, P2) given explicitly (float64, eigh factorisation)."""
    return w2_fitted(fit_from_covariance(mu1, P1), fit_from_covariance(mu2, P2), mean_term=mean_term)


def w2_samples(X1, X2, *, mean_term: str = "squared") -> float:
    """Squared W2 between the Gaussians fitted to two sample sets (rows)."""
    return w2_fitted(fit_gaussian(X1), fit_gaussian(X2), mean_term=mean_term)


def column_blocks(offs: np.ndarray, j0: int, n: int) -> list[tuple[int, int]]:
    """The partner column blocks ``(a, b)`` of a set whose partners are the sorted-order sets ``j0:n``
    (``offs``: their factors' column offsets): about :data:`CHUNK` factor columns each, at least one
    set; one GEMM per block in :func:`all_pairs_w2` and in the Ray executor's W2 blocks."""
    out = []
    a = j0
    while a < n:
        b = a + 1
        while b < n and offs[b + 1] - offs[a] <= CHUNK:
            b += 1
        out.append((a, b))
        a = b
    return out


def assemble_pairs(results: Sequence[np.ndarray], perm: np.ndarray, first: np.ndarray,
                   sets: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(I, J, W) of the pairs of sorted-order ``sets`` (``results[i]``: W2 of set ``perm[i]`` against
    its partners ``perm[first[i]:]``), I < J, in the order of :func:`all_pairs_w2`'s result (also the
    Ray executor's, which computes ``results`` in block tasks)."""
    n = len(perm)
    sets = sorted(sets)
    I = np.concatenate([np.full(n - first[i], perm[i], np.int64) for i in sets] or [np.zeros(0, np.int64)])
    J = np.concatenate([perm[first[i]:].astype(np.int64) for i in sets] or [np.zeros(0, np.int64)])
    W = np.concatenate([results[i] for i in sets] or [np.zeros(0)])
    lo, hi = np.minimum(I, J), np.maximum(I, J)
    o = np.lexsort((hi, lo))
    return lo[o], hi[o], W[o]


def all_pairs_w2(fits: Sequence[GaussianFit], groups: Sequence, *, mean_term: str = "squared", jobs: int = 1,
                 progress: Progress = None, partial=None,
                 partial_seconds: float = 10.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Squared W2 for every unordered pair (i < j) of fits with different ``groups`` (e.g. maps).

    Returns ``(i, j, w2)``: int64, int64, float64 arrays, ordered by i then j. Work for set i is
    one GEMM of F_i^T against the factors of all its partners, then one small symmetric
    eigenproblem per pair; ``jobs`` threads share the sets (torch releases the GIL).
    ``progress(fraction, message)`` is called as sets finish; returning False cancels.
    ``partial(i, j, w2)``, if given, gets the pairs of the sets finished so far (the same arrays,
    values and order as the final result restricted to those sets), at most every
    ``partial_seconds`` and never for the last block (that is the return value): a page can draw
    them while the rest runs. Calls are one at a time, from the worker that finished a block.
    Runs with one torch thread per job (see :func:`backend.threads.torch_threads`).
    """
    _check_mean_term(mean_term)
    n = len(fits)
    groups = np.asarray(groups)
    if groups.shape != (n,):
        raise LSMError(f"expected one group per fit ({n}), got shape {groups.shape}", field="groups")
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    dims = {f.dim for f in fits}
    if len(dims) > 1:
        raise LSMError(f"all sets must have the same dimension, got {sorted(dims)}", field="embeddings")
    D = dims.pop()
    # Sets sorted by group: the partners of a set are then every set of the later groups, whose
    # factors are one contiguous block of columns.
    _, ginv = np.unique(groups, return_inverse=True)
    perm = np.argsort(ginv, kind="stable")
    g = ginv[perm]
    fs = [fits[k] for k in perm]
    means = np.stack([f.mean for f in fs])
    traces = np.array([f.trace for f in fs])
    ranks = np.array([f.rank for f in fs], np.int64)
    offs = np.r_[0, np.cumsum(ranks)]
    F_all = torch.empty(D, int(offs[-1]), dtype=torch.float64)
    for k, f in enumerate(fs):
        F_all[:, offs[k]:offs[k + 1]] = f.factor
    first = np.searchsorted(g, g, side="right")  # first partner of each set
    r3 = ranks.astype(np.float64)
    work = np.array([r3[i] * r3[first[i]:].sum() * D + (np.minimum(r3[first[i]:], r3[i]) ** 3).sum()
                     for i in range(n)])
    total_work = float(work.sum()) or 1.0
    results: list[np.ndarray] = [np.zeros(0)] * n
    done = [0.0]
    finished: list[int] = []  # sets whose pairs are in ``results``
    last_partial = [time.monotonic()]
    lock = threading.Lock()
    partial_lock = threading.Lock()
    cancelled = threading.Event()
    mt_norm = mean_term == "norm"

    def do_set(i: int) -> None:
        if cancelled.is_set():
            return
        j0 = int(first[i])
        out = np.empty(n - j0)
        if j0 < n:
            Fi = fs[i].factor
            dm = np.sum((means[j0:] - means[i]) ** 2, axis=1)
            if mt_norm:
                dm = np.sqrt(dm)
            rest = dm + traces[i] + traces[j0:]
            for a, b in column_blocks(offs, j0, n):  # partner factors in column blocks: one GEMM each
                B = Fi.T @ F_all[:, offs[a]:offs[b]]
                for j in range(a, b):
                    C = B[:, offs[j] - offs[a]:offs[j + 1] - offs[a]]
                    k = j - j0
                    out[k] = max(rest[k] - 2 * _nuclear(C, float(rest[k])), 0.0)
        results[i] = out
        with lock:
            done[0] += work[i]
            frac = done[0] / total_work
            finished.append(i)
            now = time.monotonic()
            snapshot = None
            if partial is not None and len(finished) < n and now - last_partial[0] >= partial_seconds:
                last_partial[0] = now
                snapshot = list(finished)
        if snapshot is not None:
            with partial_lock:
                partial(*assemble(snapshot))
        if progress is not None:
            r = progress(frac, f"W2 pairs: set {i + 1}/{n}")
            if r is False:
                cancelled.set()

    def assemble(sets: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pairs of ``sets`` (sorted-order indices) in the order of the final result."""
        return assemble_pairs(results, perm, first, sets)

    order = [int(i) for i in np.argsort(-work, kind="stable")]  # biggest first balances the threads
    jobs = max(1, int(jobs))
    if jobs == 1:
        with torch_threads(1):
            for i in order:
                do_set(i)
                if cancelled.is_set():
                    break
    else:
        # each worker sets its own OpenMP thread count: the setting is per thread, and a worker left
        # at the default runs every LAPACK call on all cores at once (3x slower on 2 shared cores)
        with torch_threads(1), ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="lsm-w2",
                                                  initializer=single_thread_worker) as ex:
            futs = [ex.submit(do_set, i) for i in order]
            try:
                for f in futs:
                    f.result()
            except BaseException:  # an error or Ctrl-C: stop the other workers at their next set
                cancelled.set()
                for f in futs:
                    f.cancel()
                raise
    if cancelled.is_set():
        raise Cancelled("W2 computation cancelled")
    return assemble(range(n))


# ============================================================================================ summaries
def separation(w2, matching) -> dict:
    """Median W2 of matching and of non-matching pairs and the ratio median(non) / median(match).

    NaN for a group without pairs (and for the ratio when the matching median is 0 or NaN).
    """
    w = np.asarray(w2, np.float64)
    m = np.asarray(matching, bool)
    if w.shape != m.shape:
        raise LSMError(f"w2 {w.shape} and matching {m.shape} differ in shape", field="matching")
    med_m = float(np.median(w[m])) if m.any() else math.nan
    med_n = float(np.median(w[~m])) if (~m).any() else math.nan
    ratio = med_n / med_m if med_m > 0 else math.nan
    return {"n_matching": int(m.sum()), "n_non_matching": int((~m).sum()), "median_matching": med_m,
            "median_non_matching": med_n, "ratio": ratio}


ORDERS = ("signed-h", "mannwhitney")  # separability orders of the per-label rows (methods.md §5, §8)


def label_kruskal(label_a, label_b, w2, labels: Sequence[int] | None = None, *, order: str = "signed-h",
                  names: Sequence[str] | None = None, unranked: Sequence[int] = ()) -> list[dict]:
    """Per label l: Kruskal-Wallis H and p between its matching pairs (both sides l) and its
    non-matching pairs (exactly one side l), scipy.stats.kruskal (NaN when a group is empty or
    every value is equal), the two medians, ``worse_than_chance`` (the matching median is not below
    the non-matching median: H has no direction), and ``rank`` (1 = most separable) by ``order``:

    - ``signed-h`` (the paper preset, our reading of the paper): by H, most separable first, but
      every label that is worse than chance after every other (those by -H: the most clearly worse
      last); NaN H last of all.
    - ``mannwhitney`` (the reference code's box plots, methods.md §8): :func:`mannwhitney_order`.

    ``names`` (label names by id) order the reference code's items; ``unranked`` labels get no rank
    in ``mannwhitney`` (the reference code drops void from its box plots). Rows come in rank order,
    unranked rows (rank None) last.
    """
    from scipy import stats

    if order not in ORDERS:
        raise LSMError(f"unknown separability order {order!r}; expected one of {', '.join(ORDERS)}",
                       field="separability_order")
    la = np.asarray(label_a)
    lb = np.asarray(label_b)
    w = np.asarray(w2, np.float64)
    if not (la.shape == lb.shape == w.shape):
        raise LSMError("label_a, label_b and w2 must have the same shape", field="pairs")
    if labels is None:
        labels = sorted(set(la.tolist()) | set(lb.tolist()))
    rows, groups = [], {}
    for lab in labels:
        ia, ib = la == lab, lb == lab
        match = w[ia & ib]
        non = w[ia ^ ib]
        groups[lab] = (match, non)
        H = p = math.nan
        if match.size and non.size and np.ptp(np.r_[match, non]) > 0:
            res = stats.kruskal(match, non)
            H, p = float(res.statistic), float(res.pvalue)
        mm = float(np.median(match)) if match.size else math.nan
        mn = float(np.median(non)) if non.size else math.nan
        rows.append({"label": lab, "n_matching": int(match.size), "n_non_matching": int(non.size),
                     "median_matching": mm, "median_non_matching": mn, "H": H, "p": p,
                     "worse_than_chance": bool(mm >= mn) if not (math.isnan(mm) or math.isnan(mn)) else None})
    if order == "signed-h":
        def key(r):
            if math.isnan(r["H"]):
                return (2, 0.0)
            return (1, r["H"]) if r["worse_than_chance"] else (0, -r["H"])
        rows.sort(key=key)
        for k, r in enumerate(rows):
            r["rank"] = k + 1
        return rows
    key_of = (lambda lab: names[lab]) if names is not None else str
    ranked = mannwhitney_order({lab: g for lab, g in groups.items() if lab not in set(unranked)}, key_of)
    rank = {lab: k + 1 for k, lab in enumerate(ranked)}
    for r in rows:
        r["rank"] = rank.get(r["label"])
    rows.sort(key=lambda r: (r["rank"] is None, r["rank"] or 0))
    return rows


def mannwhitney_order(groups: Mapping[int, tuple[np.ndarray, np.ndarray]], name_of) -> list[int]:
    """The reference code's box-plot order (methods.md §8): the labels that have matching pairs, in
    the order of their names; for each with more than one matching and more than one non-matching
    value, the one-sided Mann-Whitney U p-value (scipy.stats.mannwhitneyu, alternative "less": the
    matching W2 are smaller); the items are then taken at the positions that sort those p-values
    (numpy's argsort). A label without enough values has no p-value, so the positions shift past it
    and the last labels drop out: the reference code's behaviour, kept (a bug)."""
    from scipy import stats

    items = sorted((lab for lab, (match, _) in groups.items() if match.size), key=name_of)
    pvals = []
    for lab in items:
        match, non = groups[lab]
        if match.size <= 1 or non.size <= 1:
            continue
        pvals.append(float(stats.mannwhitneyu(match, non, alternative="less").pvalue))
    return [items[i] for i in np.argsort(np.asarray(pvals, np.float64))]
