"""The VLMaps post-processing (methods.md §2.2, issue 14): the ``3d`` steps on occupied voxels
against a dense scipy.ndimage evaluation of the same definitions, one-voxel-thick structures that
survive when matched, false positives that still vanish, step sizes in metres, the old dense
behaviour (``3d-dense``) kept as it was, and the floor / wall recall of a 0.02 m sample house."""

from __future__ import annotations

import shutil
import sys
import time

import numpy as np
import pytest
from scipy import ndimage

from backend import LatentMap
from backend.errors import LSMError
from backend.evaluation import make_options
from backend.query.postprocess import _graph
from backend.query import PostProcess, QueryParams, postprocess, query_schema, run_query

CROSS = ndimage.generate_binary_structure(3, 1)
CELLS = (0.02, 0.05, 0.1)


def _map(idx: np.ndarray, cell: float) -> LatentMap:
    return LatentMap(np.asarray(idx), np.ones((len(idx), 4), np.float32), cell)


def dense_reference(occ: np.ndarray, mask: np.ndarray, pp: PostProcess, cell: float) -> np.ndarray:
    """The ``3d`` steps written out on a dense grid with scipy.ndimage (padded so that nothing
    depends on the box's border), read on the occupied cells of ``occ``:

    closing = k dilations with the cross restricted to occupied cells, then k erosions in which
    only an occupied cell outside the set erodes; blur = normalised convolution
    G*closed / G*occupied (scipy's gaussian_filter, mode constant) at occupied cells, > 0.5
    (or > 0); dilation = cross dilations restricted to occupied cells."""
    kc = int(np.floor(pp.closing_m / cell * (1 + 1e-9) + 0.5)) if pp.closing else 0
    kd = int(np.floor(pp.dilation_m / cell * (1 + 1e-9) + 0.5)) if pp.dilation else 0
    sigma = pp.sigma_m / cell if pp.blur else 0.0
    pad = kc + kd + int(pp.truncate * sigma + 0.5) * 2 + 2
    o, y = np.pad(occ, pad), np.pad(mask & occ, pad)
    for _ in range(kc):
        y = ndimage.binary_dilation(y, CROSS) & o
    for _ in range(kc):
        y = y & ~ndimage.binary_dilation(o & ~y, CROSS)
    if sigma:
        num = ndimage.gaussian_filter(y.astype(np.float64), sigma, truncate=pp.truncate, mode="constant")
        den = ndimage.gaussian_filter(o.astype(np.float64), sigma, truncate=pp.truncate, mode="constant")
        ratio = np.divide(num, den, out=np.zeros_like(num), where=o)
        y = o & (ratio > 0.5 if pp.threshold else ratio > 0)
    for _ in range(kd):
        y = ndimage.binary_dilation(y, CROSS) & o
    return y[(slice(pad, -pad),) * 3]


def _on(occ: np.ndarray, mask: np.ndarray, pp: PostProcess, cell: float, shift=(-7, 3, 11)) -> np.ndarray:
    """``postprocess`` of a dense (occupancy, mask) pair, as a dense boolean grid."""
    idx = np.argwhere(occ)
    m = _map(idx + np.array(shift), cell)
    got = postprocess(m, mask[tuple(idx.T)], pp)
    out = np.zeros(occ.shape, bool)
    out[tuple(idx[got].T)] = True
    return out


def room(n=(34, 28, 22)):
    """A closed box room whose floor, ceiling and four walls are one voxel thick, with a pole (a
    one-voxel rod) standing in it: (occupancy, {part: mask})."""
    occ = np.zeros(n, bool)
    parts = {k: np.zeros(n, bool) for k in ("floor", "ceiling", "wall_x", "wall_y", "walls", "rod")}
    parts["floor"][:, :, 0] = parts["ceiling"][:, :, -1] = True
    parts["wall_x"][0, :, 1:-1] = parts["wall_x"][-1, :, 1:-1] = True
    parts["wall_y"][1:-1, 0, 1:-1] = parts["wall_y"][1:-1, -1, 1:-1] = True
    parts["walls"] = parts["wall_x"] | parts["wall_y"]
    parts["rod"][n[0] // 2, n[1] // 3, 1:-1] = True
    for p in parts.values():
        occ |= p
    corner = np.zeros(n, bool)  # the three planes that meet at the origin's corner
    corner[0, :, :] = corner[:, 0, :] = corner[:, :, 0] = True
    parts["corner"] = corner & occ
    return occ, parts


def _within(a: np.ndarray, b: np.ndarray, k: int) -> bool:
    """Every cell of ``a`` is within Chebyshev distance ``k`` of ``b``."""
    return not (a & ~ndimage.binary_dilation(b, np.ones((3, 3, 3), bool), iterations=k) if k else a & ~b).any()


@pytest.fixture(params=["native", "numpy"])
def loops(request, monkeypatch):
    """Both ways of running the 3d steps: the native loops (backend/kernels/postprocess.c, where a C
    compiler exists: then they must load) and numpy (LSM_NATIVE_POSTPROCESS=0)."""
    module = sys.modules["backend.query.postprocess"]
    if request.param == "numpy":
        monkeypatch.setenv("LSM_NATIVE_POSTPROCESS", "0")
        assert module._native() is None
    else:
        monkeypatch.setenv("LSM_NATIVE_POSTPROCESS", "1")
        if module._native() is None:
            assert not shutil.which("cc") and not shutil.which("gcc"), "a C compiler exists but the loops did not load"
            pytest.skip("no C compiler: the native loops are not built here")
    return request.param


# ---------------------------------------------------------------------------------- step sizes
@pytest.mark.parametrize("cell,closing,sigma,radius,dilation", [
    (0.05, 3, 0.8, 2, 1), (0.02, 8, 2.0, 6, 3), (0.1, 2, 0.4, 1, 1), (0.2, 1, 0.2, 1, 0), (0.03, 5, 4 / 3, 4, 2)])
def test_sizes_in_metres_become_cells(cell, closing, sigma, radius, dilation):
    st = PostProcess().in_cells(cell)
    assert (st.closing, st.radius, st.dilation) == (closing, radius, dilation)
    assert st.sigma == pytest.approx(sigma) and st.threshold
    # the reference code's sizes in cells whatever the cell size: 3d-dense and topdown
    for where in ("3d-dense", "topdown"):
        legacy = PostProcess(where=where).in_cells(cell)
        assert (legacy.closing, legacy.sigma, legacy.radius, legacy.dilation) == (3, 0.8, 2, 1)
    off = PostProcess(closing=False, blur=False, dilation=False).in_cells(cell)
    assert (off.closing, off.sigma, off.radius, off.dilation) == (0, 0.0, 0, 0)
    assert PostProcess(closing_m=0.25, dilation_m=0.0).in_cells(0.1).closing == 3  # 2.5 cells: halves up


def test_size_options_are_in_metres_everywhere():
    opts = {o["name"]: o for o in query_schema()["options"]}
    vl = next(m for m in query_schema()["modes"] if m["name"] == "vlmaps")
    for name, default in (("postprocess.closing_m", 0.15), ("postprocess.sigma_m", 0.04),
                          ("postprocess.dilation_m", 0.05)):
        o = opts[name]
        assert o["type"] == "float" and o["default"] == default and o["title"].endswith("(m)"), o
        assert name in vl["options"]
    assert opts["postprocess.where"]["choices"] == ["3d", "3d-dense", "topdown", "none"]
    assert opts["postprocess.where"]["default"] == "3d"
    p = QueryParams.from_dict({"text": "floor", "mode": "vlmaps", "postprocess": {"sigma_m": 0.08, "closing_m": 0}})
    assert p.postprocess.in_cells(0.05).sigma == pytest.approx(1.6) and p.postprocess.in_cells(0.05).closing == 0
    for body in ({"postprocess": {"sigma_m": 0}}, {"postprocess": {"dilation_m": -0.05}},
                 {"postprocess": {"closing_m": "big"}}):
        with pytest.raises(LSMError) as e:
            QueryParams.from_dict(body)
        assert e.value.field == "postprocess." + next(iter(body["postprocess"]))


def test_presets():
    paper = make_options("paper").query_params("floor", "vlmaps").postprocess
    assert paper == PostProcess() and paper.where == "3d"
    assert make_options("reference").query_params("floor", "vlmaps").postprocess.where == "topdown"


# ---------------------------------------------------------------------------------- the issue
def test_one_cell_plane_before_and_after():
    """Issue 14: on the dense grid the blur leaves the centre of a one-cell plane at 0.4991, so
    0 of its 900 voxels survive; on the occupied voxels every one does."""
    occ = np.zeros((30, 30, 1), bool)
    occ[:] = True
    g = np.pad(occ, 8)
    blurred = ndimage.gaussian_filter(g.astype(np.float32), sigma=0.8, truncate=3.0)
    assert blurred[23, 23, 8] == pytest.approx(0.4991, abs=1e-4)
    assert _on(occ, occ, PostProcess(where="3d-dense", dilation=False), 0.05).sum() == 0
    assert _on(occ, occ, PostProcess(where="3d-dense"), 0.05).sum() == 0
    assert _on(occ, occ, PostProcess(), 0.05).sum() == 900


@pytest.mark.parametrize("cell", CELLS)
@pytest.mark.parametrize("part", ["floor", "ceiling", "wall_x", "wall_y", "rod", "corner"])
def test_matched_thin_structures_survive(cell, part, loops):
    occ, parts = room()
    st = PostProcess().in_cells(cell)
    got = _on(occ, parts[part], PostProcess(), cell)
    assert got[parts[part]].all(), f"{int((parts[part] & ~got).sum())} voxels of the {part} lost"
    # what is added lies within the blur's and the dilation's reach; an unmatched surface that
    # touches the part gets the dilation's rows only (closing cannot leak into it: its occupied
    # voxels erode the grown set back; the blur divides by its occupancy). A thinner structure,
    # the rod on the floor, may take the part's value a kernel radius up (its few voxels weigh less).
    assert _within(got, parts[part], st.radius + st.dilation)
    if part == "floor":
        assert not (got & parts["walls"])[:, :, st.dilation + 1:].any()
    assert np.array_equal(got, dense_reference(occ, parts[part], PostProcess(), cell))


@pytest.mark.parametrize("part", ["floor", "wall_x", "rod"])
def test_dense_grid_erases_thin_structures(part):
    """The old behaviour, kept as ``3d-dense``: empty cells dilute the blur below 0.5."""
    occ, parts = room()
    got = _on(occ, parts[part], PostProcess(where="3d-dense"), 0.05)
    assert got[parts[part]].mean() < 0.05


def test_holes_in_a_matched_surface_are_closed():
    occ, parts = room()
    mask = parts["floor"].copy()
    mask[10:12, 10:13, 0] = False  # 6 unmatched floor voxels inside the matched floor
    mask[20, 5, 0] = False
    got = _on(occ, mask, PostProcess(dilation=False), 0.05)
    assert got[parts["floor"]].all() and not got[parts["walls"] | parts["ceiling"]].any()


@pytest.mark.parametrize("cell,sigma_m", [(0.02, 0.04), (0.05, 0.04), (0.1, 0.08)])
def test_isolated_false_positives_vanish(cell, sigma_m, loops):
    """Lone matched voxels and a two-voxel speck on unmatched surfaces disappear (at 0.1 m the
    0.04 m blur is smaller than a voxel: there it takes sigma 0.08 m, the reference code's 0.8
    cells), while a matched floor in the same room survives. (A false positive within twice the
    closing size of a matched surface is bridged to it, as closing does; these are further.)"""
    occ, parts = room((34, 28, 40))
    fp = np.zeros_like(occ)
    fp[0, 14, 25] = fp[17, 0, 28] = True  # on the walls
    fp[20, 20, -1] = fp[21, 20, -1] = True  # a speck on the ceiling
    fp[17, 9, 24] = True  # on the rod
    pp = PostProcess(sigma_m=sigma_m)
    got = _on(occ, parts["floor"] | fp, pp, cell)
    assert not got[fp].any()
    assert got[parts["floor"]].all()
    assert not got[parts["ceiling"]].any()
    assert np.array_equal(got, dense_reference(occ, parts["floor"] | fp, pp, cell))
    old = _on(occ, fp, PostProcess(where="3d-dense"), cell)
    assert not old[fp].any()  # as before


def test_a_voxel_with_no_occupied_neighbour_keeps_its_value():
    """Normalisation: nothing around a lone floating voxel dilutes it (empty space is not evidence)."""
    occ = np.zeros((9, 9, 9), bool)
    occ[4, 4, 4] = True
    assert _on(occ, occ, PostProcess(), 0.05).sum() == 1
    assert _on(occ, occ, PostProcess(where="3d-dense", closing=False, dilation=False), 0.05).sum() == 0


# ---------------------------------------------------------------------------------- against the dense reference
def _switches(rng):
    return dict(closing=bool(rng.random() < 0.8), blur=bool(rng.random() < 0.85), threshold=bool(rng.random() < 0.8),
                dilation=bool(rng.random() < 0.7))


@pytest.mark.parametrize("seed", range(12))
def test_random_grids_equal_the_dense_reference(seed, loops):
    rng = np.random.default_rng(seed)
    cell = float(rng.choice(CELLS))
    shape = tuple(int(s) for s in rng.integers(4, 30, 3))
    occ = rng.random(shape) < rng.uniform(0.05, 0.7)
    mask = occ & (rng.random(shape) < rng.uniform(0.1, 0.9))
    pp = PostProcess(closing_m=float(rng.choice([0.0, 0.05, 0.1, 0.15])), sigma_m=float(rng.choice([0.02, 0.04, 0.07])),
                     dilation_m=float(rng.choice([0.0, 0.05, 0.1])), **_switches(rng))
    assert np.array_equal(_on(occ, mask, pp, cell), dense_reference(occ, mask, pp, cell)), (cell, shape, pp)


@pytest.mark.parametrize("seed,cell", [(0, 0.05), (1, 0.02), (2, 0.05), (3, 0.1)])
def test_thin_random_scenes_over_many_tiles_equal_the_dense_reference(seed, cell, loops):
    """Planes of all three orientations, rods and noise in a box of several blur tiles per axis
    (each tile picks its own pass order), a noisy mask."""
    rng = np.random.default_rng(seed)
    shape = (96, 80, 60)
    occ = np.zeros(shape, bool)
    for _ in range(14):
        a = int(rng.integers(3))
        sl = [slice(int(rng.integers(0, s // 2)), int(rng.integers(s // 2, s))) for s in shape]
        sl[a] = int(rng.integers(0, shape[a]))
        occ[tuple(sl)] = True
    for _ in range(6):  # rods
        a = int(rng.integers(3))
        at = [int(rng.integers(0, s)) for s in shape]
        at[a] = slice(None)
        occ[tuple(at)] = True
    occ |= rng.random(shape) < 0.002
    label = rng.random(shape) < 0.5
    mask = occ & np.where(ndimage.uniform_filter(label.astype(float), 9) > 0.5, rng.random(shape) < 0.9,
                          rng.random(shape) < 0.05)
    for pp in (PostProcess(), PostProcess(threshold=False, dilation=False), PostProcess(closing=False)):
        assert np.array_equal(_on(occ, mask, pp, cell), dense_reference(occ, mask, pp, cell)), pp


def test_blur_batches_in_parallel_equal_the_dense_reference(monkeypatch, loops):
    """Tiles cut into many small batches, run by the product workers at once (each writes its own
    voxels): the same masks as the dense reference."""
    module = sys.modules["backend.query.postprocess"]  # (backend.query.postprocess is also the function's name)
    monkeypatch.setattr(module, "_CHUNK", 300)
    calls = []
    real = module.parallel_blocks
    monkeypatch.setattr(module, "parallel_blocks", lambda n, rows, job: (calls.append(n), real(n, rows, job)))
    rng = np.random.default_rng(7)
    shape = (70, 60, 40)
    occ = np.zeros(shape, bool)
    for a in range(3):
        for _ in range(3):
            sl = [slice(2, s - 2) for s in shape]
            sl[a] = int(rng.integers(2, shape[a] - 2))
            occ[tuple(sl)] = True
    occ |= rng.random(shape) < 0.003
    mask = occ & (rng.random(shape) < 0.4)
    for cell in (0.05, 0.02):
        assert np.array_equal(_on(occ, mask, PostProcess(), cell), dense_reference(occ, mask, PostProcess(), cell))
    assert len([c for c in calls if c > 4]) >= 2  # many batches at each cell size


def test_cost_follows_the_voxels_near_the_mask():
    """Two rooms 4 km apart at 0.02 m (a dense grid of the box would have ~7e11 cells): the
    per-map structures follow the voxels (one neighbour row per voxel, tiles that hold voxels), a
    query blurs the tiles near its mask only (the far room's occupancy term is never made), and the
    result is what that room alone gives."""
    occ, parts = room()
    idx = np.argwhere(occ)
    far = idx + np.array([200_000, -150_000, 3])
    both = np.concatenate([idx, far]).astype(np.int32)
    m = LatentMap(both, np.ones((len(both), 4), np.float32), 0.02, validate=False)  # no dense uniqueness check
    mask = np.concatenate([parts["floor"][tuple(idx.T)], np.zeros(len(far), bool)])
    t = time.perf_counter()
    got = postprocess(m, mask, PostProcess())
    assert time.perf_counter() - t < 10
    g = _graph(m)
    st = PostProcess().in_cells(0.02)
    tiles = g.tiles(st.radius)
    assert g.nbr.shape == (m.n, 6) and tiles.k <= 2 * 8  # each room spans at most 2 x 2 x 2 tiles of side 36
    (den, done), = g._occ.values()
    blurred = np.zeros(m.n, bool)
    blurred[g.order] = done[tiles.own]
    assert blurred[:len(idx)].any() and not blurred[len(idx):].any()
    alone = postprocess(_map(idx, 0.02), mask[:len(idx)], PostProcess())
    assert np.array_equal(got[:len(idx)], alone) and not got[len(idx):].any()
    assert not postprocess(m, np.zeros(m.n, bool), PostProcess()).any()


# ---------------------------------------------------------------------------------- the old option
@pytest.mark.parametrize("cell", [0.05, 0.02])
def test_3d_dense_is_the_old_steps_on_the_padded_box(cell):
    """``3d-dense`` is scipy's closing (3, cross), blur (0.8 cells) > 0.5 and dilation (1) on the
    padded box, in cells whatever the cell size (the behaviour before issue 14)."""
    rng = np.random.default_rng(5)
    shape = (30, 24, 10)
    occ = rng.random(shape) < 0.4
    mask = occ & (np.arange(30)[:, None, None] < 12) & (rng.random(shape) < 0.6)
    got = _on(occ, mask, PostProcess(where="3d-dense"), cell)
    p = 10
    g = ndimage.binary_closing(np.pad(mask, p), structure=CROSS, iterations=3)
    g = ndimage.gaussian_filter(g.astype(np.float64), sigma=0.8, truncate=3.0) > 0.5
    g = ndimage.binary_dilation(g, structure=CROSS)[p:-p, p:-p, p:-p]
    assert np.array_equal(got, g & occ)


# ---------------------------------------------------------------------------------- a 0.02 m sample house
@pytest.fixture(scope="module")
def house_002(minilm):
    """House 0 of ``lsm samples --cell-size 0.02 --houses 1``, mapped by vlmaps-sim (in memory)."""
    from backend.samples import house_seeds, make_house, simulate

    house = make_house(house_seeds(0, 1)[0], name="house00")
    return simulate(house, "vlmaps-sim", 0.02, 0, minilm)


@pytest.mark.slow  # about 35 s with the house's simulation
@pytest.mark.parametrize("text", ["floor", "wall"])
def test_floor_and_wall_keep_their_recall_at_002(house_002, minilm, text):
    """vlmaps mode on the one-voxel-thick floor and walls of a 0.02 m house: recall >= 0.7 with the
    default post-processing (``3d``: the paper preset's) against "other" and against every label
    name, where it restores the raw mask's lost recall at a cost of at most 0.05 F1; the old dense
    steps erase them (< 0.5)."""
    from backend.metrics.queryability import confusion_metrics
    from backend.query import truth_mask

    m = house_002
    truth, ev = truth_mask(m, [text])
    for negatives in ("other", "labels"):
        raw = run_query(m, text, minilm, mode="vlmaps", negatives=negatives,
                        postprocess_opts=PostProcess(where="none")).mask
        got = {w: confusion_metrics(postprocess(m, raw, PostProcess(where=w)), truth, ev)
               for w in ("3d", "3d-dense")}
        got["none"] = confusion_metrics(raw, truth, ev)
        summary = {w: (round(r["recall"], 3), round(r["f1"], 3)) for w, r in got.items()}
        assert got["3d"]["recall"] >= 0.7, (negatives, summary)
        assert got["3d-dense"]["recall"] < 0.5, (negatives, summary)
        if negatives == "labels":
            # against every label name the raw mask is sparse but precise: post-processing buys back the
            # recall (0.55 -> 1.0 for walls on the issue-11 simulation) for at most a few points of F1
            assert got["3d"]["recall"] >= got["none"]["recall"] + 0.3, summary
            assert got["3d"]["f1"] >= got["none"]["f1"] - 0.05, summary


def test_topdown_without_padding_is_scipy_on_the_cropped_box():
    """topdown_pad off: the reference code's image, the occupied box with no padding, closed,
    blurred (float64, reflected border), thresholded and dilated by scipy; a matched block at
    the border of the box is erased, padding keeps it."""
    rng = np.random.default_rng(4)
    cols = np.stack(np.unravel_index(rng.choice(30 * 24, 500, replace=False), (30, 24)), 1)
    idx = np.concatenate([np.c_[cols, np.zeros(len(cols), int)], np.c_[cols[:200], np.ones(200, int)]])
    idx = np.concatenate([idx, [[0, 0, 0], [29, 23, 0]]])  # the corners of the box
    idx = np.unique(idx, axis=0)
    m = _map(idx, 0.05)
    mask = (idx[:, 0] < 5) | (rng.random(len(idx)) < 0.2)  # a band along the border + noise
    img = np.zeros((30, 24), bool)
    img[idx[mask, 0], idx[mask, 1]] = True
    fg = ndimage.binary_closing(img, iterations=3)
    fg = ndimage.binary_dilation(ndimage.gaussian_filter(fg.astype(float), sigma=0.8, truncate=3) > 0.5)
    got = postprocess(m, mask, PostProcess(where="topdown", topdown_pad=False))
    assert np.array_equal(got, fg[idx[:, 0], idx[:, 1]])
    padded = postprocess(m, mask, PostProcess(where="topdown"))
    border = idx[:, 0] == 0
    assert padded[border & mask].sum() > got[border & mask].sum()


def test_kept_structures_give_the_same_masks_whatever_came_before(loops):
    """The voxel graph, tile cuts and occupancy blur kept on a map (made by the first query, or by
    prepare_postprocess as the dashboard does at load) give every later query, with other masks
    and other sizes, from several threads at once, what a fresh map gives."""
    from concurrent.futures import ThreadPoolExecutor

    from backend.query import prepare_postprocess

    rng = np.random.default_rng(11)
    occ = rng.random((40, 36, 14)) < 0.3
    occ[:, :, 0] = True
    idx = np.argwhere(occ)
    cell = 0.02
    masks = [rng.random(len(idx)) < f for f in (0.05, 0.3, 0.7)] + [occ[tuple(idx.T)] & (idx[:, 2] == 0)]
    pps = [PostProcess(), PostProcess(sigma_m=0.06), PostProcess(threshold=False, closing_m=0.04)]
    jobs = [(mk, pp) for mk in masks for pp in pps]
    fresh = [postprocess(_map(idx, cell), mk, pp) for mk, pp in jobs]
    m = _map(idx, cell)
    prepare_postprocess(m, PostProcess())
    g = _graph(m)
    (den, done), = g._occ.values()
    assert done.all() and (den[done[g.tiles(PostProcess().in_cells(cell).radius).own]] > 0).all()
    with ThreadPoolExecutor(4) as ex:
        for _ in range(2):
            got = list(ex.map(lambda j: postprocess(m, *j), jobs))
            assert all(np.array_equal(a, b) for a, b in zip(got, fresh))
    # and the fresh results are the dense reference's
    assert np.array_equal(_dense(occ, idx, fresh[4]), dense_reference(occ, _dense(occ, idx, masks[1]), pps[1], cell))


def _dense(occ: np.ndarray, idx: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = np.zeros(occ.shape, bool)
    out[tuple(idx[mask].T)] = True
    return out


def test_native_structures_equal_numpys(monkeypatch):
    """The native neighbour table and tile cut (backend/kernels/postprocess.c) are the numpy ones,
    array for array and in the same order (so the sums are added in the same order too)."""
    module = sys.modules["backend.query.postprocess"]
    monkeypatch.setenv("LSM_NATIVE_POSTPROCESS", "1")
    if module._native() is None:
        pytest.skip("no C compiler: the native loops are not built here")
    rng = np.random.default_rng(3)
    occ = rng.random((90, 70, 30)) < 0.05
    occ[:, :, 0] = occ[:, 0, :] = True
    idx = np.argwhere(occ) + np.array([-40, 7, 1000])
    built = {}
    for way in ("1", "0"):
        monkeypatch.setenv("LSM_NATIVE_POSTPROCESS", way)
        g = module._Graph(_map(idx, 0.02))
        built[way] = (g, {r: module._Tiles(g.loc, r) for r in (1, 2, 6)})
    (gn, tn), (gp, tp) = built["1"], built["0"]
    assert np.array_equal(gn.nbr, gp.nbr) and (gn.nbr >= 0).sum() > len(idx)
    for r in tn:
        for name in ("own", "tpos", "slot", "pack", "row", "starts", "count", "targets", "tstarts", "perm"):
            assert np.array_equal(getattr(tn[r], name), getattr(tp[r], name)), (r, name)
        assert len(set(tn[r].perm.tolist())) > 1  # tiles of more than one pass order
