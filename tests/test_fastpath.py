"""The exact low-rank fast path (backend/query/fastpath.py, docs/methods.md §2.5): its masks and
predicted labels equal the full product's bit for bit, and its cache follows the map's file."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from backend import LatentMap, MapMeta
from backend.encoders import TableEncoder
from backend.io import read_map, write_map
from backend.labels import mpcat40
from backend.query import PostProcess, QueryParams, fastpath, run

N, D = 4096, 256  # 1M values: the native kernels apply (their size limit), the test stays small
NAMES = list(mpcat40().names) + ["other"]


@pytest.fixture(autouse=True)
def _always(monkeypatch, tmp_path):
    monkeypatch.setenv("LSM_FASTPATH", "always")  # the size condition off: small maps take the fast path
    monkeypatch.setenv("LSM_CACHE_DIR", str(tmp_path / "cache"))


def _grid(n: int) -> np.ndarray:
    side = int(np.ceil(n ** (1 / 3)))
    return np.stack(np.unravel_index(np.arange(n), (side,) * 3), 1).astype(np.int32)


def _table(tmp_path, vectors: np.ndarray) -> TableEncoder:
    path = tmp_path / "t.npz"
    np.savez(path, texts=np.array(NAMES), vectors=vectors.astype(np.float32))
    return TableEncoder(str(path))


def _low_rank(dtype, *, seed=0, n=N, d=D, rank=20, noise=0.02):
    """Clustered features in a rank-``rank`` subspace plus small full-rank noise, label vectors near
    the cluster centres: most voxels are decided by the low-rank product alone."""
    rng = np.random.default_rng(seed)
    U = np.linalg.qr(rng.standard_normal((d, rank)))[0]
    centres = rng.standard_normal((len(NAMES), rank))
    lab = rng.integers(1, 41, n)
    f = (centres[lab] + 0.7 * rng.standard_normal((n, rank))) @ U.T + noise * rng.standard_normal((n, d))
    f *= rng.uniform(0.5, 2, (n, 1))
    vec = centres @ U.T + 0.1 * rng.standard_normal((len(NAMES), d))
    return f.astype(dtype), vec / np.linalg.norm(vec, axis=1, keepdims=True), lab


def _map(f, lab=None, enc_id="table:t.npz") -> LatentMap:
    return LatentMap(_grid(len(f)), f, 0.05, labels=None if lab is None else lab.astype(np.int16),
                     meta=MapMeta(encoder=enc_id))


def _both(m, params, enc, monkeypatch):
    """The result of ``params`` with the fast path and with the full product."""
    fast = run(m, params, enc)
    stats = fastpath.last_stats()
    monkeypatch.setenv("LSM_FASTPATH", "0")
    full = run(m, params, enc)
    monkeypatch.setenv("LSM_FASTPATH", "always")
    return fast, full, stats


QUERIES = [QueryParams("sofa", mode="threshold", threshold=0.3), QueryParams("wall", mode="threshold", threshold=0.05),
           QueryParams("sofa", mode="vlmaps", postprocess=PostProcess(where="none")),
           QueryParams("chair", mode="vlmaps", negatives="labels", postprocess=PostProcess(where="none")),
           QueryParams("chair", mode="vlmaps", negatives="labels", similarity="raw-dot",
                       postprocess=PostProcess(where="none")),
           QueryParams("bed", mode="vlmaps"), QueryParams("table", mode="segmentation")]


def _check_all(m, enc, monkeypatch) -> list:
    fastpath.basis(m)  # made now (a query would start it in the background and use the full product)
    out = []
    for q in QUERIES:
        fast, full, st = _both(m, q, enc, monkeypatch)
        assert st.rows == m.n, q  # the fast path ran
        assert np.array_equal(fast.mask, full.mask), q
        if full.raw_mask is not None:
            assert np.array_equal(fast.raw_mask, full.raw_mask), q
        if full.predicted is not None:
            assert np.array_equal(fast.predicted, full.predicted), q
        assert np.array_equal(fast.scores, full.scores), q  # computed by the full product when read
        out.append(st)
    return out


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_low_rank_masks_equal_the_full_product_and_few_rows_are_rechecked(tmp_path, monkeypatch, dtype):
    f, vec, lab = _low_rank(dtype)
    f[::97] = 0  # zero rows
    enc = _table(tmp_path, vec)
    m = _map(f, lab)
    stats = _check_all(m, enc, monkeypatch)
    assert fastpath.basis(m).rank < 64
    assert stats[-1].fraction < 0.05  # segmentation of clustered features: the low-rank product decides
    assert stats[0].fraction < 0.2


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_full_rank_random_features(tmp_path, monkeypatch, dtype):
    rng = np.random.default_rng(1)
    f = rng.standard_normal((N, D)).astype(dtype)
    vec = rng.standard_normal((len(NAMES), D))
    enc = _table(tmp_path, vec / np.linalg.norm(vec, axis=1, keepdims=True))
    stats = _check_all(_map(f), enc, monkeypatch)
    assert max(s.fraction for s in stats) > 0.5  # nothing to gain here: most rows are recomputed, still exact


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_the_full_product_in_blocks_gives_the_same_masks(tmp_path, monkeypatch, dtype):
    """Where the full product decides (pilot fallback, more than 12 % unsure rows, no basis yet) it
    comes in blocks of FULL_ROWS rows (never an (N, K) matrix): blocks that do not divide N, and
    the rows of each block picked from a sorted list, give the full product's masks bit for bit."""
    monkeypatch.setattr(fastpath, "FULL_ROWS", 777)
    rng = np.random.default_rng(5)
    f = rng.standard_normal((N, D)).astype(dtype)  # full rank: the pilot sends every query to the full product
    vec = rng.standard_normal((len(NAMES), D))
    enc = _table(tmp_path, vec / np.linalg.norm(vec, axis=1, keepdims=True))
    stats = _check_all(_map(f), enc, monkeypatch)
    assert any("full product" in s.basis for s in stats)
    low, vec2, lab = _low_rank(dtype, seed=6, noise=0.3)  # a mix: some masks rechecked through the blocks
    m = _map(low, lab)
    monkeypatch.setattr(fastpath, "RECHECK_FULL", 0.01)
    _check_all(m, _table(tmp_path, vec2), monkeypatch)
    b = fastpath.basis(m)
    m._fastpath = None  # as while the basis is being made: the full product in blocks
    monkeypatch.setattr(fastpath, "basis", lambda *a, **k: None)
    t = vec2[NAMES.index("sofa")].astype(np.float32)
    assert np.array_equal(fastpath.threshold_mask(m, t, lambda s: s >= 0.2), m.cosine(t) >= 0.2)
    assert fastpath.last_stats().basis == "building, full product" and b is not None


def test_duplicated_rows_and_exact_ties(tmp_path, monkeypatch):
    """'chair' and 'sofa' differ only in dimension 0 (+0.5 / -0.5, the same norm): on the 5 % of rows
    whose feature 0 is 0 their products are bit-identical, so argmax goes to the first (chair) and
    neither is strictly best; those rows are recomputed row by row (not by the full-product fallback)."""
    f, vec, lab = _low_rank(np.float32, seed=2)
    rng = np.random.default_rng(3)
    f[:, 0] = np.where(rng.random(N) < 0.05, 0, 3 * np.sign(rng.standard_normal(N)))
    f[N // 2:] = f[: N // 2]  # every row twice
    chair, sofa = NAMES.index("chair"), NAMES.index("sofa")
    vec[sofa] = vec[chair]
    vec[chair, 0], vec[sofa, 0] = 0.5, -0.5
    vec /= np.linalg.norm(vec, axis=1, keepdims=True)
    m = _map(f, lab)
    enc = _table(tmp_path, vec)
    tie = f[:, 0] == 0
    d = m.dot(vec[[chair, sofa]].astype(np.float32).T)
    assert np.array_equal(d[tie, 0], d[tie, 1]) and not np.any(d[~tie, 0] == d[~tie, 1])  # the ties are exact
    _check_all(m, enc, monkeypatch)
    pair = vec[[chair, sofa]].astype(np.float32).T
    best = fastpath.argmax_columns(m, pair)
    st = fastpath.last_stats()
    assert 0 < st.rechecked < fastpath.RECHECK_FULL * N  # the ties went through products.dot_rows
    assert np.array_equal(best, np.argmax(d, axis=1)) and not best[tie].any()
    assert not fastpath.best_mask(m, pair, 0)[tie].any() and not fastpath.best_mask(m, pair, 1)[tie].any()


def test_dot_rows_is_the_full_product_bit_for_bit():
    from backend import products

    rng = np.random.default_rng(8)
    for dtype in (np.float16, np.float32):
        f = (rng.standard_normal((N, D)) * 3).astype(dtype)
        rows = np.sort(rng.choice(N, 300, replace=False))
        for k in (1, 3, 40):
            v = rng.standard_normal((D, k) if k > 1 else D).astype(np.float32)
            assert np.array_equal(products.dot_rows(f, v, rows), products.dot(f, v)[rows])


def test_threshold_at_the_cut_and_zero_rows(tmp_path, monkeypatch):
    """A threshold set to a voxel's own cosine (the tie of s >= tau) and all-zero rows."""
    f, vec, _ = _low_rank(np.float16, seed=3)
    f[10:50] = 0
    m = _map(f)
    fastpath.basis(m)
    t = vec[NAMES.index("sofa")].astype(np.float32)
    s = m.cosine(t)
    for tau in (float(s[7]), float(np.float32(s[7]) + np.float32(1e-7)), 0.0):
        fast = fastpath.threshold_mask(m, t, lambda x: x >= tau)
        assert np.array_equal(fast, s >= tau)
    assert not fastpath.positive_mask(m, t)[10:50].any()
    assert np.array_equal(fastpath.positive_mask(m, t), (m.dot(t) > 0) & (m.norms > 0))


def test_cache_follows_the_file(tmp_path, monkeypatch):
    f, vec, lab = _low_rank(np.float32, seed=4)
    enc = _table(tmp_path, vec)
    path = tmp_path / "m.lsm.h5"
    write_map(_map(f, lab), path)
    q = QueryParams("sofa", mode="threshold", threshold=0.3)

    def fresh():
        m = read_map(path)
        fast, full, st = _both(m, q, enc, monkeypatch)
        assert np.array_equal(fast.mask, full.mask)
        source = fastpath.basis(m).source  # waits for a build started in the background
        assert (st.basis == "building, full product") == (source == "built")  # a first query never waits
        return source

    assert fresh() == "built"
    assert fresh() == "cache"  # a new process (a new map object) reuses it
    files = sorted((tmp_path / "cache" / "fastpath").iterdir())
    assert [p.suffix for p in files] == [".json", ".npy"]
    # the file changes (new content, new mtime): the old cache no longer matches
    g = f.copy()
    g[:100] *= -1
    write_map(_map(g, lab), path)
    assert fresh() == "built"
    assert fresh() == "cache"
    assert len(list((tmp_path / "cache" / "fastpath").iterdir())) == 2  # the old file's basis is gone
    # a corrupt cache (bytes changed in the middle of the coordinates) is rebuilt, never trusted
    npy = max((tmp_path / "cache" / "fastpath").glob("*.npy"), key=os.path.getmtime)
    raw = bytearray(npy.read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 8] = bytes(8)
    npy.write_bytes(bytes(raw))
    assert fresh() == "built"
    # a truncated one too
    npy.write_bytes(npy.read_bytes()[:1000])
    assert fresh() == "built"


def test_a_cache_of_other_rows_fails_the_spot_check(tmp_path, monkeypatch):
    """A cache whose key matches but whose rows are another map's is caught by the spot check."""
    f, vec, lab = _low_rank(np.float32, seed=5)
    m = _map(f, lab)
    b = fastpath.basis(m, use_cache=False)
    other = _map(np.random.default_rng(6).standard_normal((N, D)).astype(np.float32))
    assert fastpath._spot_check(m, b)
    assert not fastpath._spot_check(other, b)


def test_segmentation_cache_uses_the_fast_path(tmp_path, monkeypatch):
    """The cache of ``lsm eval`` and the dashboard: the same predictions and scores as the full product."""
    from backend.query import SegmentationCache

    f, vec, lab = _low_rank(np.float16, seed=7)
    m = _map(f, lab)
    fastpath.basis(m)
    enc = _table(tmp_path, vec)
    cache = SegmentationCache()
    fast = run(m, QueryParams("sofa", mode="segmentation"), enc, cache=cache)
    assert fastpath.last_stats().rows == m.n and fastpath.last_stats().columns == 40
    monkeypatch.setenv("LSM_FASTPATH", "0")
    full = run(m, QueryParams("sofa", mode="segmentation"), enc)
    assert np.array_equal(cache.predicted(m, enc), full.predicted)
    assert np.array_equal(fast.mask, full.mask)
    assert np.array_equal(fast.scores, full.scores)


@pytest.mark.parametrize("blocks", ["one", "several"])
def test_a_built_basis_is_used_from_its_cache_file_with_the_same_values(tmp_path, monkeypatch, blocks):
    """A basis is built straight into its cache file, block by block of features, and used from the
    file's read-only mapping (pages that every pass drops as it goes, not memory of the process):
    the same values bit for bit as a basis built in memory; the masks stay those of the full product,
    also when the pass goes in several blocks (here 8, the last a part one)."""
    from backend.pages import releaser

    if blocks == "several":
        monkeypatch.setattr(fastpath, "CHUNK_ROWS", 500)
        monkeypatch.setattr(fastpath, "BUILD_BLOCK_BYTES", 1)
    f, vec, lab = _low_rank(np.float16, seed=8)
    enc = _table(tmp_path, vec)
    path = write_map(_map(f, lab), tmp_path / "m.lsm.h5")
    m = read_map(path, mmap=True)
    b = fastpath.basis(m)
    assert b.source == "built"
    assert isinstance(b.coords, np.memmap) and releaser(b.coords) is not None and releaser(b.bounds) is not None
    ref = fastpath.basis(read_map(path), use_cache=False)
    assert ref.source == "memory" and releaser(ref.coords) is None
    assert np.array_equal(b.B, ref.B) and np.array_equal(b.coords, ref.coords) and np.array_equal(b.bounds, ref.bounds)
    for q in QUERIES[:4]:
        fast, full, st = _both(m, q, enc, monkeypatch)
        assert st.rows == m.n and st.basis == "built", q
        assert np.array_equal(fast.mask, full.mask), q


def test_the_checksum_read_in_pieces_is_the_one_of_the_whole_array():
    """_checksum reads the cache in 64 MiB pieces (dropping each one's pages): the same block sums,
    CRC and total as in one go, for an array of 2 pieces and an odd tail."""
    import zlib

    a = np.random.default_rng(9).integers(0, 2 ** 32, (64 << 20) // 4 + 12345, dtype=np.uint32).view(np.float32)
    flat = a.view(np.uint32)
    even = flat[:len(flat) // 2 * 2].view(np.uint64)
    sums = np.add.reduceat(even, np.arange(0, len(even), 1 << 17))
    tail = int(flat[-1])
    one_go = f"{zlib.crc32(sums.tobytes()):08x}-{int(sums.sum(dtype=np.uint64)):016x}-{tail:08x}-{len(flat)}"
    assert fastpath._checksum(a) == one_go
    b = a.copy()
    b[len(b) // 3] = np.float32(1.5) if b[len(b) // 3] != np.float32(1.5) else np.float32(2.5)
    assert fastpath._checksum(b) != one_go


def test_suspended_runs_the_full_product_and_makes_no_basis(tmp_path, monkeypatch):
    """fastpath.suspended() (the queryability stage of `lsm eval`, whose summaries need every query's
    full scores anyway): no fast path in that thread, no basis made, the same rows as with it."""
    import threading

    from backend.evaluation.options import Query, make_options
    from backend.evaluation.queryability import query_rows

    f, vec, lab = _low_rank(np.float32, seed=10)
    enc = _table(tmp_path, vec)
    m = _map(f, lab)
    with fastpath.suspended():
        assert not fastpath.applies(m)
        seen = []
        t = threading.Thread(target=lambda: seen.append(fastpath.applies(m)))
        t.start()
        t.join()
        assert seen == [True]  # another thread is not affected
    assert fastpath.applies(m)
    ls = m.label_set
    qs = (Query("sofa", (ls.find("sofa"),)), Query("chair", (ls.find("chair"),)))
    opts = make_options(modes=("threshold", "vlmaps", "segmentation"))
    rows = query_rows(m, "m", qs, enc, opts, False)
    assert m._fastpath is None and not any(t.name == "lsm-fastpath-basis" for t in threading.enumerate())
    fastpath.basis(m)  # with a basis, the fast path gives the same rows
    from backend.evaluation import queryability

    fast_rows = queryability._query_rows(m, "m", qs, enc, opts, False, None)
    assert fastpath.last_stats().rows == m.n and fastpath.last_stats().rank > 0
    assert fast_rows == rows


def test_without_build_uses_a_cached_basis_and_starts_none(tmp_path, monkeypatch):
    """fastpath.without_build() (a one-shot `lsm query`): no basis is started (the full product gives
    the mask), a cached one is used; and `lsm query` in a child process exits at once."""
    import subprocess
    import sys
    import threading

    f, vec, lab = _low_rank(np.float32, seed=11)
    enc = _table(tmp_path, vec)
    path = write_map(_map(f, lab), tmp_path / "m.lsm.h5")
    q = QueryParams("sofa", mode="threshold", threshold=0.3)
    m = read_map(path)
    with fastpath.without_build():
        fast, full, st = _both(m, q, enc, monkeypatch)
    assert st.basis == "building, full product" and np.array_equal(fast.mask, full.mask)
    assert m._fastpath is None and not any(t.name == "lsm-fastpath-basis" for t in threading.enumerate())
    fastpath.basis(m)  # made (and cached) by someone else
    m2 = read_map(path)
    with fastpath.without_build():
        fast, full, st = _both(m2, q, enc, monkeypatch)
    assert st.basis == "cache" and np.array_equal(fast.mask, full.mask)
    env = {**os.environ, "LSM_FASTPATH": "always", "LSM_CACHE_DIR": str(tmp_path / "other-cache"), "HF_HUB_OFFLINE": "1"}
    r = subprocess.run([sys.executable, "-m", "app.cli", "query", str(path), "sofa", "--mode", "threshold", "--json"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    monkeypatch.setenv("LSM_FASTPATH", "0")
    assert json.loads(r.stdout)["n_matches"] == run(m2, QueryParams("sofa", mode="threshold"), enc).n_matches
    assert not (tmp_path / "other-cache" / "fastpath").exists() or not list((tmp_path / "other-cache" / "fastpath").glob("*.npy"))
