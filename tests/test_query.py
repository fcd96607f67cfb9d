"""Query modes on hand-built maps where the answer is known; post-processing against scipy.ndimage."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from backend import LatentMap, LSMError, MapMeta
from backend.encoders import embed_texts
from backend.query import PostProcess, default_truth, postprocess, run_query, segment, truth_mask
from conftest import labelled_map

CROSS_3D = ndimage.generate_binary_structure(3, 1)  # 6-connected cross, the structuring element of the steps
CROSS_2D = ndimage.generate_binary_structure(2, 1)  # 4-connected cross (top-down)


def test_every_mode_finds_the_label(minilm, small_map):
    m = small_map
    truth, ev = truth_mask(m, ["sofa"])
    for mode in ("threshold", "vlmaps", "segmentation", "relevancy"):
        kw = {"postprocess_opts": PostProcess(where="none")} if mode == "vlmaps" else {}
        r = run_query(m, "sofa", minilm, mode=mode, threshold=0.6, **kw)
        assert r.scores.shape == (m.n,) and r.scores.dtype == np.float32
        assert r.mask.dtype == bool
        tp = (r.mask & truth).sum()
        assert tp == truth.sum(), mode  # every sofa voxel found
        if mode in ("segmentation",):
            assert (r.mask & ~truth).sum() == 0


def test_threshold_mode_is_cosine_ge_tau(minilm, small_map):
    m = small_map
    t = embed_texts(minilm, ["toilet"])[0]
    f = m.features.astype(np.float64)
    cos = f @ t / np.linalg.norm(f, axis=1)
    for tau in (0.2, 0.5, 0.9):
        r = run_query(m, "toilet", minilm, mode="threshold", threshold=tau)
        assert np.allclose(r.scores, cos, atol=1e-5)
        assert np.array_equal(r.mask, r.scores >= tau)


def test_vlmaps_mode_is_cos_q_greater_cos_other(minilm, small_map):
    m = small_map
    tq, to = embed_texts(minilm, ["wall", "other"])
    f = m.features.astype(np.float64)
    nrm = np.linalg.norm(f, axis=1)
    expect = (f @ tq) / nrm > (f @ to) / nrm
    r = run_query(m, "wall", minilm, mode="vlmaps", postprocess_opts=PostProcess(where="none"))
    assert np.array_equal(r.mask, expect) and np.array_equal(r.raw_mask, expect)


def test_vlmaps_label_negatives_is_argmax(minilm, small_map):
    m = small_map
    from backend.labels import mpcat40

    names = [mpcat40().names[i] for i in mpcat40().query_ids]
    texts = ["sofa"] + [n for n in names if n != "sofa"] + ["other"]
    t = embed_texts(minilm, texts)
    c = m.features.astype(np.float64) @ t.T
    expect = np.argmax(c, axis=1) == 0
    r = run_query(m, "sofa", minilm, mode="vlmaps", negatives="labels", postprocess_opts=PostProcess(where="none"))
    assert np.array_equal(r.mask, expect)


def test_segmentation_is_argmax_over_labels_and_free_text(minilm, small_map):
    m = small_map
    pred = segment(m, minilm)
    truth_ids = m.labels
    assert np.mean(pred == truth_ids) > 0.99
    # free text is added as an extra candidate (id -2) and competes with every label
    r = run_query(m, "a comfy couch", minilm, mode="segmentation")
    assert r.predicted is not None and set(np.unique(r.predicted)) <= set(range(1, 41)) | {-2}
    assert np.array_equal(r.mask, r.predicted == -2)


def test_segmentation_zero_vectors_are_never_predicted(minilm):
    m = labelled_map(minilm, n=50, dtype=np.float32)
    m.features[3] = 0
    m2 = LatentMap(m.indices, m.features, 0.05, labels=m.labels, meta=m.meta)
    pred = segment(m2, minilm)
    assert pred[3] == -1
    r = run_query(m2, "sofa", minilm, mode="threshold", threshold=-1.0)
    assert r.scores[3] == 0.0


def test_relevancy_formula(minilm, small_map):
    m = small_map
    negs = ["object", "things", "stuff", "texture"]
    t = embed_texts(minilm, ["toilet"] + negs)
    f = m.features.astype(np.float64)
    c = (f @ t.T) / np.linalg.norm(f, axis=1, keepdims=True)
    T = 0.1
    r_expect = np.min(np.exp(c[:, :1] / T) / (np.exp(c[:, :1] / T) + np.exp(c[:, 1:] / T)), axis=1)
    r = run_query(m, "toilet", minilm, mode="relevancy", temperature=T, cutoff=0.7)
    assert np.allclose(r.scores, r_expect, atol=1e-5)
    assert np.array_equal(r.mask, r.scores >= 0.7)


def _block_map(minilm, mask_cells, shape):
    """A dense box of voxels; features of cells in mask_cells are "sofa", the others "other"."""
    idx = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1).reshape(-1, 3)
    t = embed_texts(minilm, ["sofa", "other"])
    sel = mask_cells[idx[:, 0], idx[:, 1], idx[:, 2]]
    f = np.where(sel[:, None], t[0], t[1]).astype(np.float32)
    return LatentMap(idx + 5, f, 0.05, meta=MapMeta(encoder="minilm"))


def test_3d_dense_postprocess_equals_scipy_on_dense_grid(minilm):
    """``3d-dense``, the 3D steps before issue 14 (the default ``3d`` is tested against its own
    dense reference in tests/test_postprocess.py)."""
    rng = np.random.default_rng(1)
    shape = (14, 12, 9)
    cells = rng.random(shape) < 0.3
    m = _block_map(minilm, cells, shape)
    raw = run_query(m, "sofa", minilm, mode="vlmaps", postprocess_opts=PostProcess(where="none")).mask
    assert np.array_equal(raw, cells.reshape(-1))
    got = run_query(m, "sofa", minilm, mode="vlmaps", postprocess_opts=PostProcess(where="3d-dense")).mask
    # independent evaluation: pad (closing must not erode the border), scipy ops, crop
    p = 3 + 1 + 3 + 1
    g = np.pad(cells, p)
    g = ndimage.binary_closing(g, structure=CROSS_3D, iterations=3)
    g = ndimage.gaussian_filter(g.astype(np.float64), sigma=0.8, truncate=3.0) > 0.5
    g = ndimage.binary_dilation(g, structure=CROSS_3D, iterations=1)[p:-p, p:-p, p:-p]
    assert np.array_equal(got, g.reshape(-1))
    assert got.sum() > raw.sum()  # closing + dilation grow the mask


@pytest.mark.parametrize("where", ["3d", "3d-dense"])
def test_postprocess_steps_switch_individually(minilm, where):
    shape = (9, 9, 9)
    cells = np.zeros(shape, bool)
    cells[4, 4, 4] = True
    m = _block_map(minilm, cells, shape)  # every cell occupied, 0.05 m
    raw = cells.reshape(-1)
    only_dil = postprocess(m, raw, PostProcess(where=where, closing=False, blur=False))
    assert only_dil.sum() == 7  # centre + 6 cross neighbours
    only_blur = postprocess(m, raw, PostProcess(where=where, closing=False, dilation=False))
    assert only_blur.sum() == 0  # an isolated voxel blurs below 0.5
    nothing = postprocess(m, raw, PostProcess(where=where, closing=False, blur=False, dilation=False))
    assert np.array_equal(nothing, raw)


def test_topdown_pools_columns_and_writes_back(minilm):
    # two columns; in column A a single voxel at the top matches -> after topdown every voxel of
    # column A matches (OR over height, then written back to the whole column)
    shape = (7, 7, 6)
    cells = np.zeros(shape, bool)
    cells[3, 3, 5] = True
    m = _block_map(minilm, cells, shape)
    pp = PostProcess(where="topdown", closing=False, blur=False, dilation=False)
    got = postprocess(m, cells.reshape(-1), pp).reshape(shape)
    assert got[3, 3, :].all() and got.sum() == 6
    # with the 2D ops: equals scipy on the pooled image, broadcast over height
    pp = PostProcess(where="topdown")
    got = postprocess(m, cells.reshape(-1), pp).reshape(shape)
    img = np.pad(cells.any(axis=2), 8)
    img = ndimage.binary_closing(img, structure=CROSS_2D, iterations=3)
    img = ndimage.gaussian_filter(img.astype(float), sigma=0.8, truncate=3.0) > 0.5
    img = ndimage.binary_dilation(img, structure=CROSS_2D)[8:-8, 8:-8]
    assert np.array_equal(got, np.repeat(img[:, :, None], shape[2], axis=2))


def test_truth_mask_excludes_void(minilm):
    m = labelled_map(minilm, labels=("sofa", "void", "unlabeled", "chair"), n=200)
    truth, ev = truth_mask(m, ["sofa", "chair"])
    assert not ev[np.isin(m.labels, [0, 41])].any() and ev[np.isin(m.labels, [10, 3])].all()
    assert np.array_equal(truth, np.isin(m.labels, [10, 3]))
    truth2, ev2 = truth_mask(m, ["sofa"], include_void=True)
    assert ev2.all() and np.array_equal(truth2, m.labels == 10)
    assert default_truth(m, "chest of drawers") == [13] and default_truth(m, "place to sit") is None
    with pytest.raises(LSMError, match="unknown label 'spaceship'"):
        truth_mask(m, ["spaceship"])


@pytest.mark.parametrize("text,msg", [("", "empty"), ("   ", "empty"), ("x" * 5000, "at most")])
def test_bad_queries(minilm, small_map, text, msg):
    with pytest.raises(LSMError, match=msg):
        run_query(small_map, text, minilm)


def test_bad_mode_and_options(minilm, small_map):
    with pytest.raises(LSMError, match="unknown mode"):
        run_query(small_map, "sofa", minilm, mode="magic")
    with pytest.raises(LSMError, match="negatives"):
        run_query(small_map, "sofa", minilm, mode="vlmaps", negatives="everything")
    with pytest.raises(LSMError, match="temperature"):
        run_query(small_map, "sofa", minilm, mode="relevancy", temperature=0)
    with pytest.raises(LSMError, match="template"):
        run_query(small_map, "sofa", minilm, templates="fancy")


@pytest.mark.parametrize("closing,blur,thr,dilation", [(1, 1, 1, 1), (1, 0, 1, 1), (0, 1, 0, 1), (1, 1, 1, 0)])
def test_3d_dense_on_sparse_maps_equals_scipy_on_the_whole_box(closing, blur, thr, dilation):
    """``3d-dense`` on sparse occupancy, a mask in one corner: the cropped grid gives the
    whole-box answer."""
    rng = np.random.default_rng(closing * 8 + blur * 4 + thr * 2 + dilation)
    shape = (30, 24, 10)
    occ = np.flatnonzero(rng.random(np.prod(shape)) < 0.4)
    idx = np.stack(np.unravel_index(occ, shape), 1)
    m = LatentMap(idx, rng.standard_normal((len(idx), 8)).astype(np.float32), 0.05)
    mask = (idx[:, 0] < 12) & (idx[:, 1] < 10) & (rng.random(len(idx)) < 0.6)
    pp = PostProcess(where="3d-dense", closing=bool(closing), blur=bool(blur), threshold=bool(thr),
                     dilation=bool(dilation))
    got = postprocess(m, mask, pp)
    p = 10
    g = np.pad(m.to_dense(mask, fill=False), p)
    if closing:
        g = ndimage.binary_closing(g, structure=CROSS_3D, iterations=3)
    if blur:
        b = ndimage.gaussian_filter(g.astype(np.float64), sigma=0.8, truncate=3.0)
        g = b > 0.5 if thr else b > 0
    if dilation:
        g = ndimage.binary_dilation(g, structure=CROSS_3D)
    expect = m.from_dense(g[p:-p, p:-p, p:-p])
    assert np.array_equal(got, expect)
    assert not postprocess(m, np.zeros(m.n, bool), pp).any()
