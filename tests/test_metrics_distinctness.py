"""Distinctness metrics (methods.md §4-5) against direct evaluations: the dispersion formula written
out, scipy.linalg.sqrtm and POT for the Gaussian W2, scipy.stats.kruskal."""

import math

import numpy as np
import ot
import pytest
import scipy.linalg as sl
from scipy import stats

from backend.errors import LSMError
from backend.metrics import (all_pairs_w2, count_above_one, dispersion, fit_from_covariance, fit_gaussian, gaussian_w2,
                             intra_map, label_kruskal, sample_size, separation, subsample_labels, w2_fitted, w2_samples)



@pytest.fixture(autouse=True)
def _one_blas_thread():
    """scipy's OpenBLAS with several threads crawls on shared cores (sqrtm 8x slower)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        yield


# ============================================================================================ subsampling


def test_sample_size_rule():
    assert sample_size(5) == 5  # fewer than 10: all of them
    assert sample_size(10) == 10
    assert sample_size(99) == 10  # round(9.9) = 10
    assert sample_size(250) == 25
    assert sample_size(1234) == 123
    assert sample_size(1234, None) == 1234
    assert sample_size(40, 0.5, minimum=3) == 20
    assert sample_size(4, 0.1, minimum=0) == 0


def test_subsample_is_seeded_per_label_and_excludes_void():
    rng = np.random.default_rng(0)
    labels = rng.choice([0, 3, 5, 7, 41], size=3000, p=[0.1, 0.5, 0.3, 0.098, 0.002]).astype(np.int16)
    labels[:4] = 9  # a label with 4 voxels
    a = subsample_labels(labels, seed=0)
    b = subsample_labels(labels, seed=0)
    c = subsample_labels(labels, seed=1)
    assert set(a) == {3, 5, 7, 9}  # void (0) and unlabeled (41) are excluded
    for lab, rows in a.items():
        n = int(np.sum(labels == lab))
        assert len(rows) == max(round(0.1 * n), min(n, 10))
        assert np.all(labels[rows] == lab) and len(np.unique(rows)) == len(rows)
        np.testing.assert_array_equal(rows, b[lab])
    assert not np.array_equal(a[3], c[3])
    np.testing.assert_array_equal(a[9], np.arange(4))
    full = subsample_labels(labels, ratio=None)
    assert sum(len(v) for v in full.values()) == np.sum(~np.isin(labels, [0, 41]))
    with pytest.raises(LSMError):
        subsample_labels(labels.astype(float))


# ============================================================================================ intra-map


def _disp_direct(E):
    """d(E) written out: mean over e of |1 - e.m / (|e| |m|)|, cosine 0 for zero vectors."""
    E = np.asarray(E, np.float64)
    m = E.mean(axis=0)
    total = 0.0
    for e in E:
        den = np.linalg.norm(e) * np.linalg.norm(m)
        c = e @ m / den if den > 0 else 0.0
        total += abs(1 - c)
    return total / len(E)


def test_dispersion_formula_written_out():
    rng = np.random.default_rng(1)
    E = rng.normal(size=(50, 24)) + 2.0
    E[3] = 0  # a zero vector: cosine 0, contributes 1
    assert dispersion(E) == pytest.approx(_disp_direct(E), rel=1e-12)
    U = E / np.maximum(np.linalg.norm(E, axis=1, keepdims=True), 1e-300)
    assert dispersion(E, normalise=True) == pytest.approx(_disp_direct(U), rel=1e-12)
    assert dispersion(np.ones((4, 3))) == pytest.approx(0.0, abs=1e-15)
    assert math.isnan(dispersion(np.zeros((0, 3))))


def test_intra_map_ratios_match_the_formula():
    rng = np.random.default_rng(2)
    n, D = 2000, 16
    labels = rng.choice([0, 1, 2, 3, 41], size=n, p=[0.1, 0.5, 0.25, 0.149, 0.001]).astype(np.int16)
    centres = rng.normal(size=(42, D)) * 2
    spread = np.array([1.0] * 42)
    spread[2] = 3.0  # label 2 is more spread out
    feats = (centres[labels] + rng.normal(size=(n, D)) * spread[labels, None]).astype(np.float16)
    rows = intra_map(feats, labels, seed=0)
    samples = subsample_labels(labels, seed=0)
    union = np.concatenate([samples[k] for k in sorted(samples)])
    d_map = _disp_direct(feats[union])
    assert [r["label"] for r in rows] == sorted(samples)
    for r in rows:
        d_l = _disp_direct(feats[samples[r["label"]]])
        assert r["n"] == int(np.sum(labels == r["label"]))
        assert r["n_sampled"] == len(samples[r["label"]])
        assert r["d_label"] == pytest.approx(d_l, rel=1e-10)
        assert r["d_map"] == pytest.approx(d_map, rel=1e-10)
        assert r["ratio"] == pytest.approx(d_l / d_map, rel=1e-10)
    by = {r["label"]: r["ratio"] for r in rows}
    assert by[2] > by[1]
    assert count_above_one(by.values()) == sum(v > 1 for v in by.values())
    # normalised variant and no subsampling
    rows_n = intra_map(feats, labels, ratio=None, normalise=True)
    U = feats.astype(np.float64)
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    keep = ~np.isin(labels, [0, 41])
    assert rows_n[0]["d_map"] == pytest.approx(_disp_direct(U[keep]), rel=1e-10)
    assert rows_n[0]["n_sampled"] == rows_n[0]["n"]


# ============================================================================================ W2 references


def _moments(X):
    X = np.asarray(X, np.float64)
    return X.mean(0), np.cov(X.T)


def _w2_sqrtm_full(X1, X2):
    """Textbook float64 evaluation for full-rank covariances: tr sqrtm(P1 P2) (the principal square
    root of P1 P2 has the same trace as (P2^1/2 P1 P2^1/2)^1/2)."""
    m1, P1 = _moments(X1)
    m2, P2 = _moments(X2)
    return float(np.sum((m1 - m2) ** 2) + np.trace(P1) + np.trace(P2) - 2 * np.trace(sl.sqrtm(P1 @ P2)).real)


def _w2_reduced(X1, X2, use_pot=False):
    """Rank-deficient P1 (rank r1 <= rank P2): the exact same W2 evaluated in an orthonormal basis Q
    of range(P1), where both matrices are full rank, so the references are accurate:
    tr((P1^1/2 P2 P1^1/2)^1/2) = tr((M^1/2 B M^1/2)^1/2), M = Q^T P1 Q, B = Q^T P2 Q."""
    m1, P1 = _moments(X1)
    m2, P2 = _moments(X2)
    Xc = np.asarray(X1, np.float64) - m1
    U, s, Vt = np.linalg.svd(Xc, full_matrices=False)
    Q = Vt[s > s[0] * 1e-10].T
    M, B = Q.T @ P1 @ Q, Q.T @ P2 @ Q
    if use_pot:
        z = np.zeros(len(M))
        b2 = float(ot.gaussian.bures_wasserstein_distance(z, z, M, B)) ** 2  # tr M + tr B - 2 T
        T = (np.trace(M) + np.trace(B) - b2) / 2
    else:
        S = sl.sqrtm(M)
        T = np.trace(sl.sqrtm(S @ B @ S)).real
    return float(np.sum((m1 - m2) ** 2) + np.trace(P1) + np.trace(P2) - 2 * T)


def _w2_pot(X1, X2):
    m1, P1 = _moments(X1)
    m2, P2 = _moments(X2)
    return float(ot.gaussian.bures_wasserstein_distance(m1, m2, P1, P2)) ** 2


def _data(rng, n, D, rank=None, shift=0.0):
    if rank is None:
        X = rng.normal(size=(n, D)) * rng.uniform(0.2, 2.0, D)
    else:
        X = rng.normal(size=(n, rank)) @ rng.normal(size=(rank, D)) / np.sqrt(rank)
    return X + shift * rng.normal(size=D)


def _rel(a, b):
    return abs(a - b) / abs(b)


@pytest.mark.parametrize("D,n1,n2", [(512, 600, 900), (768, 800, 1000)])
def test_w2_full_rank_vs_sqrtm_and_pot(D, n1, n2):
    rng = np.random.default_rng(D)
    X1, X2 = _data(rng, n1, D, shift=0.3), _data(rng, n2, D, shift=0.3)
    v = w2_samples(X1, X2)
    assert _rel(v, _w2_sqrtm_full(X1, X2)) <= 1e-8
    assert _rel(v, _w2_pot(X1, X2)) <= 1e-8


@pytest.mark.parametrize("D,n1,n2,k1,k2", [
    (512, 100, 1200, None, None),  # n1 < D: rank n1 - 1 against a full-rank set
    (768, 300, 500, None, None),  # both n < D (the data-matrix identity on both sides)
    (512, 800, 900, 60, 150),  # n > D but the data lie in 60- and 150-dim subspaces
    (768, 40, 40, None, None),  # tiny sets
])
def test_w2_rank_deficient_vs_sqrtm_and_pot(D, n1, n2, k1, k2):
    rng = np.random.default_rng(n1 + n2)
    X1, X2 = _data(rng, n1, D, k1, 0.3), _data(rng, n2, D, k2, 0.3)
    v = w2_samples(X1, X2)
    assert fit_gaussian(X1).rank == (k1 or n1 - 1)
    assert _rel(v, _w2_reduced(X1, X2)) <= 1e-8
    assert _rel(v, _w2_reduced(X1, X2, use_pot=True)) <= 1e-8
    assert _rel(w2_samples(X2, X1), v) <= 1e-12  # symmetric


def _exact_set(rng, n, lam, V, mu):
    """n points whose sample mean is mu and sample covariance is exactly V diag(lam) V^T."""
    nz = np.flatnonzero(lam > 0)
    A = rng.normal(size=(n, len(nz)))
    A -= A.mean(0)
    U, _ = np.linalg.qr(A)
    return np.sqrt(n - 1) * (U * np.sqrt(lam[nz])) @ V[:, nz].T + mu


@pytest.mark.parametrize("D,n1,n2,k1,k2,spread", [
    (512, 1200, 1500, 100, 300, 1.0),  # rank-deficient, partly overlapping supports
    (512, 60, 300, 59, 299, 1.0),  # n < D on both sides
    (256, 400, 300, 256, 256, 1.0),  # full rank
    (256, 350, 350, 200, 200, 1e-12),  # eigenvalues spread over 12 decades (Gram route not accurate)
])
def test_w2_exact_commuting_covariances(D, n1, n2, k1, k2, spread):
    """Covariances sharing an eigenbasis have W2^2 = |dmu|^2 + sum (sqrt l1 - sqrt l2)^2 exactly."""
    rng = np.random.default_rng(k1 + k2)
    V, _ = np.linalg.qr(rng.normal(size=(D, D)))
    l1 = np.exp(rng.uniform(np.log(spread), 0, D)) if spread < 1 else rng.uniform(0.1, 2, D)
    l2 = np.exp(rng.uniform(np.log(spread), 0, D)) if spread < 1 else rng.uniform(0.1, 2, D)
    l1[rng.permutation(D)[:D - k1]] = 0
    l2[rng.permutation(D)[:D - k2]] = 0
    m1, m2 = rng.normal(size=D) * 0.1, rng.normal(size=D) * 0.1
    X1, X2 = _exact_set(rng, n1, l1, V, m1), _exact_set(rng, n2, l2, V, m2)
    exact = np.sum((m1 - m2) ** 2) + np.sum((np.sqrt(l1) - np.sqrt(l2)) ** 2)
    assert _rel(w2_samples(X1, X2), exact) <= 1e-11
    # from explicit covariances (eigh factorisation)
    assert _rel(gaussian_w2(m1, V @ np.diag(l1) @ V.T, m2, V @ np.diag(l2) @ V.T), exact) <= 1e-9


def test_w2_mean_term_norm_and_identities():
    rng = np.random.default_rng(5)
    X1, X2 = _data(rng, 50, 32, shift=1.0), _data(rng, 80, 32, shift=1.0)
    a, b = fit_gaussian(X1), fit_gaussian(X2)
    sq = w2_fitted(a, b)
    dm2 = float(np.sum((a.mean - b.mean) ** 2))
    assert w2_fitted(a, b, mean_term="norm") == pytest.approx(sq - dm2 + math.sqrt(dm2), rel=1e-12)
    assert w2_fitted(a, a) == pytest.approx(0.0, abs=1e-10 * a.trace)
    m1, P1 = _moments(X1)
    np.testing.assert_allclose(a.covariance, P1, atol=1e-12)
    assert a.trace == pytest.approx(np.trace(P1), rel=1e-13)
    f = fit_from_covariance(m1, P1)
    assert w2_fitted(f, b) == pytest.approx(sq, rel=1e-10)
    with pytest.raises(LSMError):
        w2_fitted(a, b, mean_term="cubed")
    with pytest.raises(LSMError):
        fit_gaussian(X1[:1])
    with pytest.raises(LSMError):
        w2_fitted(a, fit_gaussian(X1[:, :16]))


def test_fit_chunked_tsqr_equals_direct():
    rng = np.random.default_rng(6)
    X = (rng.normal(size=(20000, 8)) * [1, 2, 3, 4, 0.1, 0.2, 5, 1] + 3).astype(np.float32)
    f = fit_gaussian(X)  # n > CHUNK rows: chunked path
    m, P = _moments(X)
    np.testing.assert_allclose(f.mean, m, rtol=1e-12)
    np.testing.assert_allclose(f.covariance, P, rtol=1e-9, atol=1e-12)


def test_all_pairs_equals_single_pairs_and_threads():
    rng = np.random.default_rng(7)
    D = 24
    sizes = [5, 40, 3, 60, 12, 30, 2, 100]
    groups = np.array([2, 0, 0, 1, 1, 2, 0, 1])  # not sorted on purpose
    fits = [fit_gaussian(_data(rng, n, D, shift=0.5)) for n in sizes]
    I, J, W = all_pairs_w2(fits, groups)
    expect = [(i, j) for i in range(8) for j in range(i + 1, 8) if groups[i] != groups[j]]
    assert list(zip(I.tolist(), J.tolist())) == expect
    for i, j, w in zip(I, J, W):
        assert w == pytest.approx(w2_fitted(fits[i], fits[j]), rel=1e-12)
    I2, J2, W2 = all_pairs_w2(fits, groups, jobs=2, mean_term="norm")
    np.testing.assert_array_equal(I, I2)
    for i, j, w in zip(I2, J2, W2):
        assert w == pytest.approx(w2_fitted(fits[i], fits[j], mean_term="norm"), rel=1e-12)
    calls = []
    all_pairs_w2(fits, groups, progress=lambda f, msg: calls.append(f))
    assert calls and calls[-1] == pytest.approx(1.0)
    from backend.errors import Cancelled
    with pytest.raises(Cancelled):
        all_pairs_w2(fits, groups, progress=lambda f, msg: False)
    with pytest.raises(LSMError):
        all_pairs_w2(fits, groups[:3])


# ============================================================================================ summaries


def test_separation_hand_computed():
    s = separation([1.0, 2.0, 3.0, 10.0, 20.0], [True, True, True, False, False])
    assert s["median_matching"] == 2.0 and s["median_non_matching"] == 15.0 and s["ratio"] == 7.5
    assert s["n_matching"] == 3 and s["n_non_matching"] == 2
    assert math.isnan(separation([1.0], [False])["ratio"])


def test_label_kruskal_vs_scipy():
    rng = np.random.default_rng(8)
    n = 600
    la = rng.integers(1, 6, n)
    lb = rng.integers(1, 6, n)
    sep = {1: 3.0, 2: 1.0, 3: 0.0, 4: 2.0, 5: 0.5}
    w = rng.gamma(2.0, 1.0, n) + np.where(la == lb, 0.0, [sep[x] for x in la])
    rows = label_kruskal(la, lb, w)
    assert [r["rank"] for r in rows] == list(range(1, 6))
    Hs = [r["H"] for r in rows]
    assert Hs == sorted(Hs, reverse=True)
    for r in rows:
        lab = r["label"]
        match = w[(la == lab) & (lb == lab)]
        non = w[(la == lab) ^ (lb == lab)]
        ref = stats.kruskal(match, non)
        assert r["H"] == pytest.approx(ref.statistic, rel=1e-12)
        assert r["p"] == pytest.approx(ref.pvalue, rel=1e-9)
        assert r["n_matching"] == len(match) and r["n_non_matching"] == len(non)
        assert r["median_matching"] == pytest.approx(np.median(match))
    # a label without matching pairs gets NaN and goes last
    rows = label_kruskal(np.array([1, 1, 2]), np.array([1, 3, 3]), np.array([0.1, 0.5, 0.7]))
    assert rows[-1]["label"] in (2, 3) and math.isnan(rows[-1]["H"])
