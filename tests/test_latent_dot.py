"""LatentMap.dot / norms: float32 accumulation on float16 or float32 features, on every code path.

Each test runs on the native kernels (AVX-512 and AVX2 where the CPU has them) and on the torch
fallback, and compares with a float64 reference.
"""

from __future__ import annotations

import threading
import tracemalloc
import warnings
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import torch

from backend import LatentMap, LSMError
from backend import products as lm


def _reset_native(monkeypatch):
    monkeypatch.setattr(lm, "_NATIVE", None)


@pytest.fixture(params=["native", "native-avx2", "torch"])
def path(request, monkeypatch):
    """Which implementation computes the products; blocks are made small so that every test has
    many blocks and a ragged last one."""
    monkeypatch.setattr(lm, "DOT_BLOCK_BYTES", 16 * 1024)
    monkeypatch.setattr(lm, "DOT_BLOCK_BYTES_F32", 16 * 1024)
    monkeypatch.setattr(lm, "NATIVE_BLOCK_BYTES", 8 * 1024)
    monkeypatch.setattr(lm, "NATIVE_GEMM_BUF_BYTES", 4 * 1024)
    if request.param == "torch":
        monkeypatch.setattr(lm, "_NATIVE", False)
        return request.param
    monkeypatch.setattr(lm, "NATIVE_MIN_VALUES", 0)
    if request.param == "native-avx2":
        monkeypatch.setenv("LSM_NATIVE_ISA", "256")
        _reset_native(monkeypatch)
    if lm._native() is None:
        pytest.skip("no native kernels here (no C compiler or not x86-64)")
    return request.param


def _features(dtype, n, d, seed=0):
    rng = np.random.default_rng(seed)
    f = (rng.standard_normal((n, d)) * 14.3).astype(dtype)
    f[::7] = 0  # zero rows
    return f


def _check(got, f, v, rtol=1e-5):
    ref = np.asarray(f, dtype=np.float64) @ np.asarray(v, dtype=np.float64)
    assert got.dtype == np.float32 and got.shape == ref.shape
    scale = np.abs(np.asarray(f, np.float64)) @ np.abs(np.asarray(v, np.float64))  # error bound scale
    assert np.all(np.abs(got - ref) <= rtol * scale + 1e-30), float(np.max(np.abs(got - ref) / (scale + 1e-30)))


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
@pytest.mark.parametrize("k", [None, 1, 2, 3, 8, 9, 40, 64, 100])
@pytest.mark.parametrize("n,d", [(1, 45), (7, 512), (1001, 45), (2049, 96)])
def test_dot_matches_float64(path, dtype, k, n, d):
    f = _features(dtype, n, d)
    rng = np.random.default_rng(1)
    v = rng.standard_normal(d if k is None else (d, k)).astype(np.float32) * 0.05
    got = lm.dot(f, v)
    _check(got, f, v)
    zero = np.all(f == 0, axis=1)
    assert np.all(got[zero] == 0)


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_latent_map_dot_and_cosine(path, dtype):
    n, d = 3001, 64
    f = _features(dtype, n, d, seed=3)
    idx = np.stack(np.unravel_index(np.arange(n), (20, 20, 20)), 1)
    m = LatentMap(idx, f, 0.05)
    q = np.random.default_rng(2).standard_normal(d)  # float64 in: used as float32
    _check(m.dot(q), f, q.astype(np.float32))
    t = np.random.default_rng(4).standard_normal((d, 5)).astype(np.float32)
    t /= np.linalg.norm(t, axis=0)
    c = m.cosine(t)
    ref = (f.astype(np.float64) @ t) / np.maximum(np.linalg.norm(f.astype(np.float64), axis=1), 1e-30)[:, None]
    assert np.allclose(c, ref, rtol=1e-5, atol=1e-6)
    assert np.all(c[m.norms == 0] == 0)
    with pytest.raises(LSMError):
        m.dot(np.ones(d + 1, np.float32))


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_norms_match_float64(path, dtype):
    f = _features(dtype, 2345, 77)
    got = lm.row_norms(f)
    ref = np.linalg.norm(f.astype(np.float64), axis=1)
    assert got.dtype == np.float32 and np.allclose(got, ref, rtol=1e-5, atol=0)
    assert np.all(got[::7] == 0)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_norms_name_the_first_bad_row(path, bad):
    f = _features(np.float16, 3000, 33)
    f[2222, 5] = bad
    f[2900, 1] = bad
    idx = np.stack(np.unravel_index(np.arange(3000), (20, 20, 20)), 1)
    with pytest.raises(LSMError, match="row 2222 contains NaN or Inf"):
        LatentMap(idx, f, 0.05)


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_read_only_memmap(path, tmp_path, dtype):
    f = _features(dtype, 1500, 40)
    np.save(tmp_path / "f.npy", f)
    mm = np.load(tmp_path / "f.npy", mmap_mode="r")
    assert not mm.flags.writeable
    v = np.random.default_rng(5).standard_normal((40, 4)).astype(np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = lm.dot(mm, v)
        got1 = lm.dot(mm, v[:, 0])
        nrm = lm.row_norms(mm)
    _check(got, f, v)
    _check(got1, f, v[:, 0])
    assert np.allclose(nrm, np.linalg.norm(f.astype(np.float64), axis=1), rtol=1e-5)


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_strided_features(path, dtype):
    f = _features(dtype, 1200, 80)
    v = np.random.default_rng(6).standard_normal(48).astype(np.float32)
    for view in (f[:, :48], f[::3, 16:64], f[::-1, :48], np.asfortranarray(f[:, :48])):
        _check(lm.dot(view, v), view, v)
        for k in (3, 20):
            vk = v[:, None] * np.linspace(-1, 1, k, dtype=np.float32)
            _check(lm.dot(view, vk), view, vk)


def test_float32_features_are_not_copied(path):
    f = _features(np.float32, 4000, 256)  # 4 MB
    v = np.ones((256, 2), np.float32)
    lm.dot(f, v)  # warm: workers, buffers
    tracemalloc.start()
    try:
        out = lm.dot(f, v)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < out.nbytes + f.nbytes // 8, peak


def test_concurrent_calls(path):
    f = _features(np.float16, 5000, 64)
    rng = np.random.default_rng(7)
    vs = [rng.standard_normal((64,) if i % 2 else (64, 3)).astype(np.float32) for i in range(8)]
    want = [lm.dot(f, v) for v in vs]
    got = [None] * len(vs)

    def run(i):
        got[i] = lm.dot(f, vs[i])

    ths = [threading.Thread(target=run, args=(i,)) for i in range(len(vs))]
    for t in ths:
        t.start()
    for t in ths:
        t.join()
    for a, b in zip(got, want):
        assert np.array_equal(a, b)


def test_workers_run_torch_single_threaded():
    main = torch.get_num_threads()
    pool, nw = lm._pool()
    assert torch.get_num_threads() == main
    if pool is not None:
        assert {f.result() for f in [pool.submit(torch.get_num_threads) for _ in range(2 * nw)]} == {1}


def test_native_build_is_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("LSM_CACHE_DIR", str(tmp_path))
    p = lm._native_build()
    if p is None:
        pytest.skip("no C compiler or not x86-64")
    assert p.parent == tmp_path and p.is_file()
    before = p.stat().st_mtime_ns
    assert lm._native_build() == p and p.stat().st_mtime_ns == before
    assert [x.name for x in tmp_path.iterdir()] == [p.name]  # no build leftovers


def test_kernel_source_ships_as_package_data():
    """The C source is read from backend/kernels/*.c (listed in pyproject's package-data) and composed
    into one file: the common part, the row kernels for both instruction sets, the GEMM."""
    src = lm._native_source()
    files = [resources.files("backend").joinpath(f"kernels/{n}").read_text() for n in lm._KERNEL_FILES]
    assert src.startswith(files[0]) and src.endswith(files[2]) and "$" in files[1] and "$" not in src
    for isa in ("512", "256"):
        assert f"void lsm_mv16_{isa}(" in src and f"void lsm_mk32_{isa}(" in src
    assert "void lsm_mm16_512(" in src
    pyproject = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    assert '"kernels/*.c"' in pyproject


def test_native_can_be_switched_off(monkeypatch):
    monkeypatch.setenv("LSM_NATIVE_DOT", "0")
    _reset_native(monkeypatch)
    assert lm._native() is None
    f = _features(np.float16, 100, 16)
    monkeypatch.setattr(lm, "NATIVE_MIN_VALUES", 0)
    _check(lm.dot(f, np.ones(16, np.float32)), f, np.ones(16, np.float32))
