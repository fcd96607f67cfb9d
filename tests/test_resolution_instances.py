"""Re-voxelisation (methods.md §6) and ground-truth instances (§7)."""

import numpy as np
import pytest
from scipy import ndimage

from backend.errors import LSMError
from backend.instances import connected_instances, label_instances
from backend.latent_map import LatentMap, MapMeta
from backend.resolution import cell_factor, map_bits, revoxelise


def _map(rng, n=3000, D=16, box=(30, 25, 12), weights=True, dtype=np.float32, rgb=True):
    cells = rng.choice(int(np.prod(box)), size=n, replace=False)
    idx = np.stack(np.unravel_index(cells, box), axis=1).astype(np.int32) - np.array([7, 3, 0], np.int32)
    feats = rng.normal(size=(n, D)).astype(dtype)
    labels = rng.integers(0, 8, n).astype(np.int16)
    inst = rng.integers(-1, 5, n).astype(np.int32)
    return LatentMap(idx, feats, 0.05, np.array([1.0, -2.0, 0.5]), labels, inst,
                     rng.integers(0, 256, (n, 3)).astype(np.uint8) if rgb else None,
                     rng.uniform(0.1, 3.0, n).astype(np.float32) if weights else None,
                     MapMeta(method="test", encoder="none", scene="s"))


@pytest.mark.parametrize("k,weights", [(2, True), (3, False), (4, True)])
def test_revoxelise_keeps_weighted_sums_and_occupancy(k, weights):
    rng = np.random.default_rng(k)
    m = _map(rng, weights=weights)
    c = revoxelise(m, 0.05 * k)
    assert c.cell_size == pytest.approx(0.05 * k)
    np.testing.assert_array_equal(c.origin, m.origin)
    # occupancy: the coarse cells are exactly the floor-divided fine cells
    expect = np.unique(np.floor_divide(m.indices, k), axis=0)
    got = c.indices[np.lexsort(c.indices.T[::-1])]
    np.testing.assert_array_equal(got, expect)
    # weighted feature sums are kept: sum_coarse W f = sum_fine w f
    w = m.weights.astype(np.float64) if weights else np.ones(m.n)
    np.testing.assert_allclose(c.weights.sum(), w.sum(), rtol=1e-6)
    fine = (m.features.astype(np.float64) * w[:, None]).sum(0)
    coarse = (c.features.astype(np.float64) * c.weights.astype(np.float64)[:, None]).sum(0)
    np.testing.assert_allclose(coarse, fine, rtol=1e-5, atol=1e-4)
    # per cell: weighted mean, majority label (ties: lowest id), mean RGB, summed weight
    row = c.lookup(np.floor_divide(m.indices, k))
    assert np.all(row >= 0)
    for cell in rng.choice(c.n, 25, replace=False):
        mem = np.flatnonzero(row == cell)
        np.testing.assert_allclose(c.features[cell], (m.features[mem] * w[mem, None]).sum(0) / w[mem].sum(),
                                   rtol=1e-5, atol=1e-6)
        counts = np.bincount(m.labels[mem])
        assert c.labels[cell] == np.argmax(counts)  # argmax takes the first (lowest) of ties
        np.testing.assert_array_equal(c.rgb[cell], np.rint(m.rgb[mem].mean(0)).astype(np.uint8))
        assert c.weights[cell] == pytest.approx(w[mem].sum(), rel=1e-6)
    # twice = once
    if k == 4:
        np.testing.assert_allclose(revoxelise(revoxelise(m, 0.1), 0.2).features, c.features, rtol=1e-5, atol=1e-6)
    assert map_bits(c) == c.n * c.dim * 32


def test_revoxelise_float16_and_errors():
    rng = np.random.default_rng(9)
    m = _map(rng, dtype=np.float16, rgb=False)
    c = revoxelise(m, 0.1)
    assert c.features.dtype == np.float16 and c.rgb is None
    assert map_bits(m) == m.n * m.dim * 16
    assert revoxelise(m, 0.05) is m
    assert cell_factor(m, 0.2) == 4
    for bad in (0.07, 0.025, -0.1, "x"):
        with pytest.raises(LSMError, match="cell"):
            revoxelise(m, bad)


def _scene(rng, shape=(24, 20, 10)):
    """Random same-label blobs: a dense label volume with some empty cells."""
    vol = rng.integers(1, 5, shape)
    vol = ndimage.median_filter(vol, size=3)  # contiguous patches
    occ = rng.random(shape) < 0.7
    idx = np.argwhere(occ).astype(np.int32)
    return idx, vol[occ].astype(np.int16), vol, occ


@pytest.mark.parametrize("seed", range(3))
def test_instances_equal_ndimage_label_components(seed):
    rng = np.random.default_rng(seed)
    idx, labels, vol, occ = _scene(rng)
    labels[:5] = 0  # some void voxels: no instance
    inst = connected_instances(idx + 100, labels, min_size=1)  # any offset of the indices
    assert np.all(inst[:5] == -1)
    lab_vol = np.full(occ.shape, -1)
    lab_vol[tuple(idx.T)] = labels
    ref_total = 0
    for lab in range(1, 5):
        comp, n = ndimage.label(lab_vol == lab, structure=np.ones((3, 3, 3)))
        ref_total += n
        ref = comp[tuple(idx.T)][labels == lab]
        mine = inst[labels == lab]
        # same partition: a bijection between reference components and instance ids
        pairs = np.unique(np.stack([ref, mine], 1), axis=0)
        assert len(pairs) == len(np.unique(ref)) == len(np.unique(mine))
    assert len(np.unique(inst[inst >= 0])) == ref_total
    # minimum size: components smaller than 10 voxels get -1
    inst10 = connected_instances(idx, labels)
    sizes = np.bincount(inst[inst >= 0])
    small = np.isin(inst, np.flatnonzero(sizes < 10))
    assert np.all(inst10[small] == -1) and np.all(inst10[~small & (inst >= 0)] >= 0)
    assert set(np.unique(inst10[inst10 >= 0])) == set(range(int(inst10.max()) + 1))


def test_link_radius_joins_voxels_within_chebyshev_distance():
    idx = np.array([[0, 0, 0], [1, 1, 1], [3, 1, 1], [6, 1, 1], [10, 4, 4], [3, 2, 1]], np.int32)
    labels = np.array([1, 1, 1, 1, 1, 2], np.int16)
    i1 = connected_instances(idx, labels, min_size=1)
    assert i1[0] == i1[1] != i1[2] and i1[5] not in (i1[0], i1[2])  # 26-neighbours only; labels never mix
    i2 = connected_instances(idx, labels, min_size=1, link_radius=2)
    assert i2[0] == i2[1] == i2[2] != i2[3]
    i3 = connected_instances(idx, labels, min_size=1, link_radius=3)
    assert i3[0] == i3[3] and i3[4] != i3[0] and i3[5] != i3[0]
    # equals components of the graph "same label and Chebyshev distance <= k", by brute force
    rng = np.random.default_rng(4)
    idx = rng.integers(0, 12, (150, 3)).astype(np.int32)
    idx = np.unique(idx, axis=0)
    labels = rng.integers(1, 3, len(idx)).astype(np.int16)
    from scipy.sparse.csgraph import connected_components
    for k in (1, 2, 3):
        d = np.abs(idx[:, None, :] - idx[None, :, :]).max(-1)
        adj = (d <= k) & (labels[:, None] == labels[None, :])
        _, ref = connected_components(adj, directed=False)
        mine = connected_instances(idx, labels, min_size=1, link_radius=k)
        assert len(np.unique(np.stack([ref, mine], 1), axis=0)) == len(np.unique(ref)) == len(np.unique(mine))
    with pytest.raises(LSMError):
        connected_instances(idx, labels, link_radius=0)


def test_label_instances_on_a_map():
    rng = np.random.default_rng(5)
    idx, labels, _, _ = _scene(rng)
    m = LatentMap(idx, rng.normal(size=(len(idx), 4)).astype(np.float32), 0.05, labels=labels)
    np.testing.assert_array_equal(label_instances(m, min_size=3), connected_instances(idx, labels, min_size=3))
    m2 = LatentMap(idx, rng.normal(size=(len(idx), 4)).astype(np.float32), 0.05)
    with pytest.raises(LSMError, match="labels"):
        label_instances(m2)


def test_eval_sweep_uses_maps_built_at_each_size(minilm):
    """Maps of one scene, method and encoder at several cell sizes: the finest is evaluated, the others are its
    sweep's built levels (source built); a size without a built map is re-voxelised (source revoxelised)."""
    from conftest import labelled_map

    from backend.evaluation import evaluate

    fine = labelled_map(minilm, n=900, shape=(16, 16, 8), seed=1)
    coarse = labelled_map(minilm, n=200, shape=(8, 8, 4), seed=2, noise=0.6)  # "built" at 0.1 m: other features
    coarse = LatentMap(coarse.indices, coarse.features, 0.1, labels=coarse.labels, meta=coarse.meta)
    other = labelled_map(minilm, n=900, shape=(16, 16, 8), seed=3)
    other.meta = MapMeta(method="test", encoder=minilm.id, scene="elsewhere")
    res = evaluate([coarse, fine, other], modes=("segmentation",), resolutions=(0.05, 0.1, 0.2), subsample=None)
    names = [m["map"] for m in res.maps]
    assert len(names) == 2 and all(m["cell_size"] == 0.05 for m in res.maps)  # coarse is a level, not a map
    assert sorted(len(m["sweep_maps"]) for m in res.maps) == [0, 1]
    assert {r["cell_size"] for r in res.queryability} == {0.05}
    src = {r["cell_size"]: r["source"] for r in res.resolution}
    assert src == {0.05: "built", 0.1: "mixed", 0.2: "revoxelised"}  # scene "unit" built at 0.1, "elsewhere" not
    # the built level is the coarse map itself: its voxel count, not a re-voxelised fine map's
    row = [r for r in res.resolution if r["cell_size"] == 0.1][0]
    assert row["n_maps"] == 2 and row["n_voxels"] == (coarse.n + revoxelise(other, 0.1).n) / 2
    # two maps of one scene at the same size: both evaluated on their own, and said so
    twin = labelled_map(minilm, n=900, shape=(16, 16, 8), seed=4)
    res2 = evaluate([fine, twin, coarse], modes=("segmentation",), resolutions=(0.05, 0.1), subsample=None)
    assert len(res2.maps) == 3 and any("same cell size" in s for s in res2.skipped)
    assert {r["source"] for r in res2.resolution if r["cell_size"] == 0.1} == {"mixed"}
