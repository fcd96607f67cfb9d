"""Simulated sample maps: determinism, ground truth, that the simulation is neither trivial nor broken,
and that `lsm eval` on them shows the paper's findings (issue 11 §3; sample_maps/README.md lists them).

Real parts throughout: houses from trimesh primitives, features from the bundled minilm encoder's
embeddings of the captions. Kept small: one one-room house (at 0.02 m and 0.2 m), a 2-house set at 0.2 m,
and the first 2 houses of the default set at its three cell sizes, generated and evaluated once
(``findings``: it shows the default set's findings, README; its house00 maps at 0.05 m also serve the
map-content and query tests).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from backend.evaluation import evaluate
from backend.io import read_map
from backend.labels import UNLABELED, VOID, mpcat40
from backend.metrics import aggregate, average_precision, confusion_counts
from backend.query import option, run_query, segment
from backend.samples import (METHODS, SimParams, generate_samples, house_seeds, make_house, params_table,
                             simulate)

ROOT = Path(__file__).resolve().parents[1]
SOFA = mpcat40().id_of("sofa")


def macro_f1(m, encoder) -> float:
    """40-label segmentation macro F1 over the labels present (void/unlabeled excluded)."""
    pred = segment(m, encoder)
    rows = [confusion_counts(pred == lab, m.labels == lab) for lab in np.unique(m.labels)
            if lab not in (VOID, UNLABELED)]
    return aggregate(rows)["f1"]


@pytest.fixture(scope="module")
def one_room():
    return make_house(0, kind="one-room")


@pytest.fixture(scope="module")
def room_maps(one_room, minilm):
    return {(meth, cs): simulate(one_room, meth, cs, 0, minilm) for cs in (0.02, 0.2) for meth in METHODS}


@pytest.fixture(scope="module")
def house_maps(findings):
    """house00 of the default set at the default 0.05 m, both methods (the maps ``findings`` wrote)."""
    out, rows, _, _, _ = findings
    h = make_house(house_seeds(0, 1)[0], name="house00")
    return h, {r["method"]: read_map(out / r["file"]) for r in rows if r["house"] == "house00" and r["cell_size"] == 0.05}


@pytest.fixture(scope="module")
def findings(tmp_path_factory, minilm):
    """The first 2 houses of the default set, at its default cell sizes, and `lsm eval`'s result on them
    (segmentation and VLMaps querying; the 0.1 and 0.2 m maps are built levels of the sweep)."""
    out = tmp_path_factory.mktemp("findings")
    rows = generate_samples(out, houses=2, seed=0, encoder=minilm)
    maps = [read_map(out / r["file"]) for r in rows]
    res = evaluate(maps, modes=("segmentation", "vlmaps"), jobs=2)
    table = {(r["method"], r["mode"]): r for r in res.queryability_summary}
    method_rows = {r["method"]: r for r in res.inter_summary if r["kind"] == "method"}
    return out, rows, res, table, method_rows


@pytest.fixture(scope="module")
def sample_set(tmp_path_factory, minilm):
    out = tmp_path_factory.mktemp("samples")
    rows = generate_samples(out, houses=2, cell_size=0.2, seed=0, encoder=minilm)
    return out, rows


# ------------------------------------------------------------------------------------------ houses
def test_default_houses_layout_and_categories():
    cats = set()
    for k, s in enumerate(house_seeds(0, 6)):
        h = make_house(s, name=f"house{k:02d}")
        assert h.floor_area >= 60.0
        assert {r.kind for r in h.rooms} == {"living", "kitchen", "bedroom", "bathroom", "office"}
        names = h.categories()
        assert {"wall", "floor", "ceiling", "door", "window"} <= names
        assert {"sofa", "cushion", "table", "chair", "bed", "toilet", "sink", "counter", "tv_monitor"} <= names
        assert names & {"bathtub", "shower"}
        assert names & {"curtain", "blinds"}
        # every object carries a caption and a real mpcat40 label, and stays inside its room
        ids = [o.instance for o in h.objects]
        assert ids == list(range(1, len(ids) + 1))
        for o in h.objects:
            assert o.caption and 1 <= o.label <= 40
            if o.label_name in ("wall", "door", "window", "floor", "ceiling"):
                continue
            r = h.rooms[o.rooms[0]]
            (x0, y0, z0), (x1, y1, z1) = o.bounds()
            assert r.x0 - 0.02 <= x0 and x1 <= r.x1 + 0.02 and r.y0 - 0.02 <= y0 and y1 <= r.y1 + 0.02, o.caption
            assert -0.01 <= z0 and z1 <= h.height + 0.01, o.caption
        # walls have door and window openings; at least one door per inner room
        assert sum(o[4] == "door" for w in h.walls for o in w.openings) >= 5
        assert sum(o[4] == "window" for w in h.walls for o in w.openings) >= 5
        cats |= names
    assert len(cats) >= 25, sorted(cats)


def test_houses_are_seeded():
    a, b, c = make_house(11), make_house(11), make_house(12)
    key = lambda h: ([(r.kind, r.x0, r.y0, r.x1, r.y1) for r in h.rooms],  # noqa: E731
                     [(o.caption, np.round(o.bounds(), 6).tolist()) for o in h.objects])
    assert key(a) == key(b)
    assert key(a) != key(c)
    assert house_seeds(0, 3) == house_seeds(0, 3) and house_seeds(0, 3) != house_seeds(1, 3)


# ------------------------------------------------------------------------------------------ ground truth
@pytest.mark.parametrize("which", ["room0.02", "house0.05"])
def test_ground_truth_labels_and_connected_instances(which, room_maps, house_maps, one_room):
    if which == "room0.02":
        house, m = one_room, room_maps[("vlmaps-sim", 0.02)]
    else:
        house, m = house_maps[0], house_maps[1]["vlmaps-sim"]
    placed = {o.instance: o.label for o in house.objects}
    assert set(np.unique(m.labels)) <= set(placed.values())
    # each voxel's label is the label of its instance's object
    lut = np.zeros(max(placed) + 1, np.int16)
    for i, lab in placed.items():
        lut[i] = lab
    assert np.all(m.instances >= 1)
    assert np.array_equal(m.labels, lut[m.instances])
    # every instance is one 26-connected component
    order = np.argsort(m.instances, kind="stable")
    ids, starts = np.unique(m.instances[order], return_index=True)
    for i, rows in zip(ids, np.split(order, starts[1:])):
        loc = m.indices[rows] - m.indices[rows].min(axis=0)
        vol = np.zeros(tuple(loc.max(axis=0) + 1), bool)
        vol[tuple(loc.T)] = True
        _, n = ndimage.label(vol, structure=np.ones((3, 3, 3), bool))
        assert n == 1, f"instance {i} ({house.objects[i - 1].caption}) has {n} components"
    # most objects survive voxelisation; big structure is present
    assert len(ids) >= 0.9 * len(house.objects)


def test_map_contents_and_metadata(house_maps):
    house, maps = house_maps
    for meth, m in maps.items():
        assert 100_000 <= m.n <= 400_000
        assert m.features.dtype == np.float16 and m.dim == 384
        assert m.meta.encoder == "minilm" and m.meta.simulated and m.meta.method == meth
        assert m.meta.scene == "house00" and m.meta.label_set == "mpcat40"
        assert m.labels.dtype == np.int16 and m.instances.dtype == np.int32
        assert m.rgb.dtype == np.uint8 and m.weights.dtype == np.float32 and np.all(m.weights > 0)
        assert "SIMULATED" in m.meta.extra["note"]
        assert m.cell_size == 0.05
    a, b = maps["vlmaps-sim"], maps["openscene-sim"]
    assert np.array_equal(a.indices, b.indices) and np.array_equal(a.labels, b.labels)
    # RGB comes from the object colours: the sofa voxels are near the sofa style's colour
    sofa = [o for o in house.objects if o.label_name == "sofa"][0]
    rows = a.instances == sofa.instance
    assert np.abs(a.rgb[rows].astype(float).mean(axis=0) - np.array(sofa.style.rgb)).max() < 40
    # norms: LSeg-like running means for vlmaps-sim (below 14.3, varying a lot), larger for openscene-sim
    na, nb = a.norms, b.norms
    assert np.percentile(na, 99) < 14.3 and np.percentile(na, 95) / np.percentile(na, 5) > 2
    assert np.median(nb) > 2 * np.median(na)


# ------------------------------------------------------------------------------------------ determinism
def test_same_seed_same_arrays_different_seed_different_maps(minilm):
    p = SimParams()
    a = simulate(make_house(5, kind="one-room"), "vlmaps-sim", 0.1, 0, minilm, params=p)
    b = simulate(make_house(5, kind="one-room"), "vlmaps-sim", 0.1, 0, minilm, params=p)
    for name in ("indices", "features", "labels", "instances", "rgb", "weights"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    c = simulate(make_house(5, kind="one-room"), "vlmaps-sim", 0.1, 1, minilm, params=p)  # other noise
    assert np.array_equal(a.indices, c.indices) and not np.array_equal(a.features, c.features)


def test_generate_samples_is_byte_identical(sample_set, tmp_path, minilm):
    out, rows = sample_set
    again = generate_samples(tmp_path / "again", houses=2, cell_size=0.2, seed=0, encoder=minilm)
    assert again == rows
    assert len(rows) == 4 and {r["method"] for r in rows} == set(METHODS)
    for r in rows:
        assert (out / r["file"]).read_bytes() == (tmp_path / "again" / r["file"]).read_bytes(), r["file"]
    other = generate_samples(tmp_path / "other", houses=1, cell_size=0.2, seed=1, encoder=minilm, methods=["vlmaps-sim"])
    assert other[0]["house_seed"] != rows[0]["house_seed"]
    assert (tmp_path / "other" / other[0]["file"]).read_bytes() != (out / rows[0]["file"]).read_bytes()


def test_manifest(sample_set):
    out, rows = sample_set
    man = json.loads((out / "manifest.json").read_text())
    assert man["simulated"] is True and man["maps"] == rows
    assert [r["file"] for r in rows] == ["house00_vlmaps-sim_0.2.lsm.h5", "house00_openscene-sim_0.2.lsm.h5",
                                         "house01_vlmaps-sim_0.2.lsm.h5", "house01_openscene-sim_0.2.lsm.h5"]
    for r in rows:
        assert {"house", "method", "encoder", "cell_size", "seed", "n_voxels", "file"} <= set(r)
        m = read_map(out / r["file"])
        assert (m.n, m.meta.method, m.meta.scene, m.cell_size, m.meta.encoder) == \
            (r["n_voxels"], r["method"], r["house"], r["cell_size"], r["encoder"])
        assert m.meta.simulated


# ------------------------------------------------------------------------------------------ not trivial, not broken
def test_segmentation_macro_f1_in_range(house_maps, sample_set, minilm):
    _, maps = house_maps
    for meth, m in maps.items():
        assert 0.3 <= macro_f1(m, minilm) <= 0.9, meth
    out, rows = sample_set
    for r in rows:
        assert 0.3 <= macro_f1(read_map(out / r["file"]), minilm) <= 0.9, r["file"]


def test_scale_sensitivity_crossover(room_maps, minilm):
    f = {k: macro_f1(m, minilm) for k, m in room_maps.items()}
    assert f[("vlmaps-sim", 0.02)] < f[("openscene-sim", 0.02)] - 0.05, f
    assert f[("vlmaps-sim", 0.2)] > f[("openscene-sim", 0.2)] + 0.05, f


def test_couch_retrieves_sofas(house_maps, minilm):
    _, maps = house_maps
    for meth, m in maps.items():
        truth = m.labels == SOFA
        scores = run_query(m, "couch", minilm, mode="threshold").scores
        assert average_precision(scores, truth) > 3 * truth.mean(), meth


def test_boundary_bleeding(room_maps, one_room):
    """vlmaps-sim's boundary mixing reaches further than openscene-sim's: near object boundaries a voxel takes a
    larger share of its object term from other objects, and far from them (> 10 cm) almost none."""
    from scipy.spatial import cKDTree

    from backend.samples.features import mixing_weights
    from backend.samples.voxelise import voxelise

    p = SimParams()
    m0 = room_maps[("vlmaps-sim", 0.02)]
    vox = voxelise(one_room, 0.02, params=p, seed=0)
    assert np.array_equal(vox.indices, m0.indices)
    near = np.zeros(m0.n, bool)  # voxels with a 6-neighbour of another object
    for off in np.vstack([np.eye(3, dtype=np.int32), -np.eye(3, dtype=np.int32)]):
        nb = m0.lookup(m0.indices + off)
        near |= (nb >= 0) & (m0.instances[np.maximum(nb, 0)] != m0.instances)
    dist, _ = cKDTree(m0.indices[near]).query(m0.indices, distance_upper_bound=5.0)
    far = ~np.isfinite(dist)
    assert near.sum() > 1000 and far.sum() > 1000
    foreign = {}
    for meth in METHODS:
        W = mixing_weights(vox, p.get("bleed_sigma_m", meth), p.get("bleed_mix", meth))
        own = np.asarray(W[np.arange(vox.n), vox.obj]).ravel()
        foreign[meth] = (float((1 - own[near]).mean()), float((1 - own[far]).mean()))
        assert foreign[meth][0] > 5 * foreign[meth][1], (meth, foreign[meth])
    assert foreign["vlmaps-sim"][0] > 1.5 * foreign["openscene-sim"][0], foreign


# ------------------------------------------------------------------------------------------ the paper's findings
VL, OS = "vlmaps-sim", "openscene-sim"


def test_default_set_has_every_cell_size_and_eval_uses_them(findings):
    _, rows, res, _, _ = findings
    assert sorted({r["cell_size"] for r in rows}) == [0.05, 0.1, 0.2] and len(rows) == 12
    # the 0.05 m maps are evaluated; the 0.1 and 0.2 m ones are the built levels of their sweeps
    assert sorted(m["map"] for m in res.maps) == sorted(f"house0{k}_{m}_0.05" for k in (0, 1) for m in (VL, OS))
    for m in res.maps:
        assert m["sweep_maps"] == [m["map"].replace("_0.05", "_0.1"), m["map"].replace("_0.05", "_0.2")]
    assert {r["source"] for r in res.resolution} == {"built"}
    assert {r["map"] for r in res.queryability} == {m["map"] for m in res.maps}


def test_finding_segmentation(findings):
    """Semantic segmentation: openscene-sim above vlmaps-sim by 0.05-0.15 macro F1 (paper: OpenScene higher)."""
    _, _, _, t, _ = findings
    gap = t[(OS, "segmentation")]["f1"] - t[(VL, "segmentation")]["f1"]
    assert 0.05 <= gap <= 0.15, gap


def test_finding_vlmaps_querying(findings):
    """VLMaps querying (against "other"): vlmaps-sim 0.3-0.5 F1, openscene-sim 0.1-0.25, both high recall and
    low precision (paper: VLMaps 0.425 / 0.367, OpenScene 0.174 / 0.111)."""
    _, _, _, t, _ = findings
    vl, os_ = t[(VL, "vlmaps")], t[(OS, "vlmaps")]
    assert 0.3 <= vl["f1"] <= 0.5 and 0.1 <= os_["f1"] <= 0.25, (vl["f1"], os_["f1"])
    for r in (vl, os_):
        assert r["recall"] >= 0.7 and r["precision"] <= 0.35, r


def test_finding_intra_map_ratios(findings):
    """Intra-map dispersion ratios: openscene-sim lower on average by >= 0.05; vlmaps-sim has (rare) ratios above 1,
    floor or table among them; openscene-sim at most 2 (paper: VLMaps has many classes above 1, floor and table
    among them)."""
    _, _, res, _, mr = findings
    assert mr[VL]["mean_intra_ratio"] - mr[OS]["mean_intra_ratio"] >= 0.05, (mr[VL], mr[OS])
    above = {meth: [r["label"] for r in res.intra if r["method"] == meth and r["ratio"] > 1] for meth in (VL, OS)}
    assert len(set(above[VL])) >= 3 and {"floor", "table"} & set(above[VL]), above  # distinct classes
    assert len(set(above[OS])) <= 2, above
    assert len(above[VL]) <= 0.2 * mr[VL]["n_labels"]  # rare
    assert mr[VL]["n_above_one"] == len(above[VL])


def test_finding_medians_ratio(findings):
    """W2 separation ratio (median non-matching / matching): openscene-sim at least twice vlmaps-sim's
    (paper: 6.31 / 3.78 vs 2.07 / 1.42)."""
    _, _, _, _, mr = findings
    assert mr[OS]["ratio"] >= 2 * mr[VL]["ratio"], (mr[OS]["ratio"], mr[VL]["ratio"])
    assert mr[VL]["ratio"] > 1.2


def test_finding_resolution(findings):
    """Maps built at each cell size: vlmaps-sim's segmentation F1 stays within a band of +-0.05 over the sweep,
    openscene-sim is best at its finest cell and loses >= 0.15 by 0.2 m (trained at one resolution)."""
    _, _, res, _, _ = findings
    f1 = {(r["method"], r["cell_size"]): r["f1"] for r in res.resolution if r["mode"] == "segmentation"}
    vl = [f1[(VL, c)] for c in (0.05, 0.1, 0.2)]
    os_ = [f1[(OS, c)] for c in (0.05, 0.1, 0.2)]
    assert all(abs(f - vl[0]) <= 0.05 for f in vl), vl  # within +-0.05 of its 0.05 m value (the words)
    assert os_[0] == max(os_) and os_[0] - os_[2] >= 0.15, os_


def _found(m, text: str, encoder, mode: str, truth: np.ndarray) -> tuple[float, float, float]:
    """(share of the truth voxels in the query's mask, share of the mask that is truth, share of the map in it)."""
    mask = run_query(m, text, encoder, mode=mode).mask
    hit = int((mask & truth).sum())
    return hit / max(1, int(truth.sum())), hit / max(1, int(mask.sum())), float(mask.mean())


def test_finding_queries_on_sofas(findings, minilm):
    """Free-text queries on house00 at 0.05 m (the paper's qualitative figure; what the dashboard shows).

    Threshold mode at the dashboard's default threshold: "sofa", "couch" and "white sofa" find the sofa nearly
    whole with openscene-sim, the mask mostly sofa (the rest its cushions and other seats); with vlmaps-sim a
    part of it, in a mask that is mostly something else. VLMaps querying (against "other"): both cover the sofa,
    openscene-sim's mask is far larger (its weak "other": the low precision of that finding). "striped" (a
    pattern: cushions, a towel, curtains) gives vlmaps-sim nearly nothing and openscene-sim a few % of the map,
    mostly false positives. "relax" (an affordance word no caption contains) against "other": vlmaps-sim nearly
    nothing; openscene-sim, whose features carry what things are for (``affordance_weight``), the sofa and more
    than as much again of other things (beds, armchairs, cushions); in threshold mode nothing with either (its
    cosines stay below 0.25)."""
    out, rows, _, _, _ = findings
    maps = {r["method"]: read_map(out / r["file"]) for r in rows if r["house"] == "house00" and r["cell_size"] == 0.05}
    tau = option("threshold").default
    assert tau == 0.25
    for q in ("sofa", "couch", "white sofa"):
        got = {meth: _found(m, q, minilm, "threshold", m.labels == SOFA) for meth, m in maps.items()}
        (r_vl, p_vl, _), (r_os, p_os, _) = got[VL], got[OS]
        assert r_os >= 0.75 and p_os >= 0.4, (q, got)  # whole sofas, the mask mostly sofa
        assert r_vl <= r_os - 0.2 and p_vl <= min(0.35, p_os - 0.15), (q, got)  # partial and noisier
        got = {meth: _found(m, q, minilm, "vlmaps", m.labels == SOFA) for meth, m in maps.items()}
        assert got[VL][0] >= 0.9 and got[OS][0] >= 0.9, (q, got)
        assert got[OS][2] > 2 * got[VL][2], (q, got)
    striped, relax = {}, {}
    for meth, m in maps.items():
        inst = [row[0] for row in m.meta.extra["objects"] if "striped" in row[2]]
        striped[meth] = _found(m, "striped", minilm, "vlmaps", np.isin(m.instances, inst))
        relax[meth] = _found(m, "relax", minilm, "vlmaps", m.labels == SOFA)
        assert _found(m, "relax", minilm, "threshold", m.labels == SOFA)[2] < 0.01, meth
    # vlmaps-sim: next to nothing; openscene-sim: the striped things and more than as much again of other things
    assert striped[VL][2] < 0.002 and striped[OS][2] > max(0.01, 5 * striped[VL][2]), striped
    assert striped[OS][1] < 0.5 and striped[OS][2] * (1 - striped[OS][1]) > 0.01, striped
    # "relax": vlmaps-sim next to nothing; openscene-sim most of the sofa, in a mask mostly of other things
    assert relax[VL][2] < 0.002 and relax[OS][2] > max(0.01, 5 * relax[VL][2]), relax
    assert relax[OS][0] >= 0.7 and relax[OS][1] < 0.5 and relax[OS][2] * (1 - relax[OS][1]) > 0.01, relax
    m = maps[OS]  # the other things are the places to rest: most of the bed's voxels are in the mask too
    assert _found(m, "relax", minilm, "vlmaps", m.labels == mpcat40().id_of("bed"))[0] >= 0.5, relax


def test_unknown_method_and_bad_cell_size(one_room, minilm, tmp_path):
    from backend.errors import LSMError

    with pytest.raises(LSMError, match="vlmaps-sim"):
        simulate(one_room, "lseg", 0.05, 0, minilm)
    with pytest.raises(LSMError, match="cell size"):
        simulate(one_room, "vlmaps-sim", 0.0, 0, minilm)
    with pytest.raises(LSMError, match="unknown method"):
        generate_samples(tmp_path, houses=1, methods=["nope"], encoder=minilm)


# ------------------------------------------------------------------------------------------ CLI and docs
def test_cli(tmp_path, capsys):
    from app.cli import main

    out = tmp_path / "s"
    assert main(["samples", "--out", str(out), "--houses", "1", "--cell-size", "0.2", "--methods",
                 "openscene-sim", "--seed", "3"]) == 0
    printed = capsys.readouterr().out
    assert "house00_openscene-sim_0.2.lsm.h5" in printed and "SIMULATED" in printed
    man = json.loads((out / "manifest.json").read_text())
    assert [r["file"] for r in man["maps"]] == ["house00_openscene-sim_0.2.lsm.h5"] and man["args"]["seed"] == 3
    assert sorted(p.name for p in out.iterdir()) == ["house00_openscene-sim_0.2.lsm.h5", "manifest.json"]
    assert man["args"]["cell_sizes"] == [0.2] and man["version"] == 2
    # several sizes, each simulated (the house is the same, its voxels are not re-voxelised)
    two = tmp_path / "two"
    assert main(["samples", "--out", str(two), "--houses", "1", "--cell-sizes", "0.2,0.1", "--methods",
                 "vlmaps-sim", "--quiet"]) == 0
    man = json.loads((two / "manifest.json").read_text())
    assert [r["file"] for r in man["maps"]] == ["house00_vlmaps-sim_0.1.lsm.h5", "house00_vlmaps-sim_0.2.lsm.h5"]
    assert man["args"]["cell_sizes"] == [0.1, 0.2]
    fine, coarse = (read_map(two / r["file"]) for r in man["maps"])
    assert fine.cell_size == 0.1 and coarse.cell_size == 0.2 and coarse.n < fine.n / 2
    assert fine.meta.scene == coarse.meta.scene == "house00"
    with pytest.raises(SystemExit) as e:
        main(["samples", "--out", str(two), "--cell-size", "0.1", "--cell-sizes", "0.1,0.2"])
    assert e.value.code == 2
    capsys.readouterr()
    assert main(["samples", "--out", str(out), "--methods", "clip-sim"]) == 2
    assert "unknown method" in capsys.readouterr().err
    assert main(["samples", "--out", str(out), "--cell-size", "-1"]) == 2
    with pytest.raises(SystemExit) as e:
        main(["samples", "--out", str(out), "--cell-size", "abc"])
    assert e.value.code == 2 and "not a number" in capsys.readouterr().err


def test_readme_lists_every_parameter():
    text = (ROOT / "sample_maps" / "README.md").read_text()
    assert "simulated" in text.lower()
    assert params_table() in text, "sample_maps/README.md is out of date: paste backend.samples.params_table()"
    for f in dataclasses.fields(SimParams):
        assert f"`{f.name}`" in text
