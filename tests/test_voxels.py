"""backend.voxels: point -> voxel binning, majority vote, float32 group means and mean colours,
against straightforward numpy/scipy references on random inputs and hand-computed cases."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from scipy import stats

from backend import voxels as V
from backend.errors import LSMError


# ---------------------------------------------------------------------------------------- binning
def test_cell_of_hand_cases():
    p = np.array([[0.0, 0.0, 0.0], [0.049, 0.05, 0.1], [-0.001, -0.05, -0.051], [1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(V.cell_of(p, 0.05), [[0, 0, 0], [0, 1, 2], [-1, -1, -2], [20, 40, 60]])
    # with an origin: floor((p - origin) / cell)
    np.testing.assert_array_equal(V.cell_of(p, 0.5, origin=(-1.0, 0.0, 0.25)),
                                  [[2, 0, -1], [2, 0, -1], [1, -1, -1], [4, 4, 5]])
    assert V.cell_of(p, 0.05).dtype == np.int64


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bin_cells_matches_numpy_unique(seed):
    rng = np.random.default_rng(seed)
    cells = rng.integers(-40, 40, (5000, 3)) * np.array([1, 3, 1000])  # uneven spans per axis
    b = V.bin_cells(cells)
    ref, ref_inv = np.unique(cells, axis=0, return_inverse=True)  # lexicographic rows
    np.testing.assert_array_equal(b.cells, ref)
    np.testing.assert_array_equal(b.inverse, ref_inv.reshape(-1))
    np.testing.assert_array_equal(b.cells[b.inverse], cells)
    assert b.n == len(ref) and b.cells.dtype == np.int64
    np.testing.assert_array_equal(b.counts(), np.bincount(ref_inv.reshape(-1)))


def test_bin_points_and_hand_case():
    pts = np.array([[0.01, 0.01, 0.01], [0.31, 0.0, 0.0], [0.04, 0.02, 0.03], [-0.01, 0.0, 0.0]])
    b = V.bin_points(pts, 0.05)
    np.testing.assert_array_equal(b.cells, [[-1, 0, 0], [0, 0, 0], [6, 0, 0]])
    np.testing.assert_array_equal(b.inverse, [1, 2, 1, 0])
    rng = np.random.default_rng(3)
    pts = rng.uniform(-2, 3, (20000, 3))
    b = V.bin_points(pts, 0.1, origin=(0.05, -0.02, 0.0))
    np.testing.assert_array_equal(b.cells[b.inverse], np.floor((pts - [0.05, -0.02, 0.0]) / 0.1).astype(np.int64))
    assert np.all(np.diff(b.cells[:, 0]) >= 0)


def test_bin_cells_refuses_absurd_spans_and_takes_empty_input():
    with pytest.raises(LSMError, match=r"span .* cells of 0.001 m"):
        V.bin_points(np.array([[0.0, 0, 0], [1e9, 1e9, 1e9]]), 0.001)
    b = V.bin_cells(np.zeros((0, 3), np.int64))
    assert b.n == 0 and b.inverse.size == 0


# ---------------------------------------------------------------------------------------- majority
def _mode_reference(inverse, values, n):
    out = np.zeros(n, np.int64)
    for g in range(n):
        v = values[inverse == g]
        if v.size:
            out[g] = stats.mode(v, keepdims=False).mode  # scipy: the smallest of tied modes
    return out


def test_majority_hand_cases():
    inv = np.array([0, 0, 1, 1, 1, 2, 3, 3])
    val = np.array([5, 3, 7, 1, 7, 4, -1, 2])
    # bin 0: 3 and 5 tie -> 3; bin 1: 7 twice; bin 2: 4; bin 3: -1 and 2 tie -> -1; bin 4: empty -> 0
    np.testing.assert_array_equal(V.majority(inv, val, 5), [3, 7, 4, -1, 0])
    assert V.majority(np.zeros(0, np.int64), np.zeros(0, np.int16), 2).tolist() == [0, 0]


@pytest.mark.parametrize("seed,span", [(0, 4), (1, 42), (2, 1000)])
def test_majority_matches_scipy_mode(seed, span):
    rng = np.random.default_rng(seed)
    n = 300
    inv = rng.integers(0, n, 6000)
    val = rng.integers(-1, span - 1, 6000).astype(np.int16 if span < 30000 else np.int32)
    np.testing.assert_array_equal(V.majority(inv, val, n), _mode_reference(inv, val.astype(np.int64), n))


def test_majority_with_huge_values_takes_the_two_key_sort():
    rng = np.random.default_rng(5)
    inv = rng.integers(0, 50, 2000)
    val = rng.choice(np.array([-2 ** 61, -1, 7, 2 ** 61], np.int64), 2000)
    np.testing.assert_array_equal(V.majority(inv, val, 50), _mode_reference(inv, val, 50))


# ---------------------------------------------------------------------------------------- means
def _sums_reference(inverse, rows, n, weights=None):
    acc = np.zeros((n, rows.shape[1]), np.float64)
    w = np.ones(len(rows)) if weights is None else weights.astype(np.float64)
    np.add.at(acc, inverse, rows.astype(np.float64) * w[:, None])
    return acc


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
@pytest.mark.parametrize("weighted", [False, True])
def test_group_means_match_float64_reference_over_many_blocks(monkeypatch, dtype, weighted):
    monkeypatch.setattr(V, "BLOCK_ROWS", 97)  # many blocks and a ragged last one
    rng = np.random.default_rng(7)
    n, rows, d = 120, 2000, 24
    inv = rng.integers(0, n, rows)
    inv[:n] = np.arange(n)  # every bin has a member
    f = (rng.standard_normal((rows, d)) * 5).astype(dtype)
    w = rng.uniform(0.1, 3.0, rows).astype(np.float32) if weighted else None
    got = V.group_means(inv, f, n, weights=w)
    den = np.bincount(inv, weights=None if w is None else w.astype(np.float64), minlength=n)
    ref = _sums_reference(inv, f, n, w) / den[:, None]
    assert got.dtype == np.float32 and got.shape == (n, d)
    np.testing.assert_allclose(got, ref, rtol=2e-5, atol=2e-5)


def test_group_sums_keep_denominators_and_float16_output(monkeypatch):
    monkeypatch.setattr(V, "BLOCK_ROWS", 64)
    rng = np.random.default_rng(8)
    n, rows, d = 300, 3000, 16
    inv = rng.integers(0, n, rows)
    f = rng.standard_normal((rows, d)).astype(np.float16)
    den = rng.uniform(1.0, 4.0, n)
    keep = np.sort(rng.choice(n, 111, replace=False))
    ref = (_sums_reference(inv, f, n) / den[:, None])[keep]
    for dtype in (np.float32, np.float16):
        acc = V.GroupSums(n, d)
        for s in range(0, rows, 500):  # blocks given as arrays and as tensors
            block = f[s:s + 500]
            acc.add(inv[s:s + 500], block if s % 1000 else torch.from_numpy(block))
        got = acc.means(den, keep, dtype=dtype)
        assert got.dtype == dtype and got.shape == (keep.size, d)
        np.testing.assert_allclose(got.astype(np.float64), ref, rtol=1e-3 if dtype == np.float16 else 1e-5,
                                   atol=1e-3 if dtype == np.float16 else 1e-6)


def test_group_means_reads_a_read_only_memory_map_without_warnings(tmp_path):
    rng = np.random.default_rng(9)
    f = rng.standard_normal((500, 8)).astype(np.float16)
    path = tmp_path / "f.npy"
    np.save(path, f)
    mm = np.load(path, mmap_mode="r")
    inv = np.arange(500) % 7
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = V.group_means(inv, mm, 7)
    np.testing.assert_allclose(got, _sums_reference(inv, f, 7) / np.bincount(inv)[:, None], rtol=1e-5, atol=1e-6)


def test_mean_rgb_hand_case_and_reference():
    inv = np.array([0, 0, 1, 1, 1])
    rgb = np.array([[0, 10, 255], [1, 11, 255], [10, 20, 30], [20, 30, 40], [30, 40, 51]], np.uint8)
    np.testing.assert_array_equal(V.mean_rgb(inv, rgb, 2), [[0, 10, 255], [20, 30, 40]])  # 0.5 rounds to even
    rng = np.random.default_rng(10)
    inv = rng.integers(0, 40, 4000)
    rgb = rng.uniform(0, 255, (4000, 3)).astype(np.float32)
    ref = np.stack([rgb[inv == g].astype(np.float64).mean(axis=0) for g in range(40)])
    np.testing.assert_array_equal(V.mean_rgb(inv, rgb, 40), np.clip(np.rint(ref), 0, 255).astype(np.uint8))
