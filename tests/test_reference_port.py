"""The ``reference`` preset against a port of the authors' released code (issue 11 §1), and the
signed separability order of the ``paper`` preset (§2).

The port (aalto-intelligent-robotics/latent_semantics; docs/methods.md §8 names the files) is
written anew here from what each function computes, in the plainest form: loops and scipy calls,
none of the backend's code. Both run on maps the tests build (a simulated one-room house, with
some voxels relabelled void and unlabeled so that those conventions matter) and must agree voxel
for voxel per label and mode, on the macro averages, on the distinctness sets and on W2 (1e-5).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import ndimage, stats

from app.figures import label_boxplots
from backend.encoders import embed_texts
from backend.evaluation import evaluate, make_options
from backend.evaluation.run import map_names
from backend.labels import get_templates, mpcat40
from backend.metrics import label_kruskal
from backend.query import run

# VLMaps' category list (vlmaps/utils/matterport3d_categories.py, as the authors' benchmark imports
# it): void .. objects, 40 names. The benchmark's candidates are its [1:-1] plus "other".
VLMAPS_CATEGORIES = (
    "void wall floor chair door table picture cabinet cushion window sofa bed curtain chest_of_drawers plant "
    "sink stairs ceiling toilet stool towel mirror tv_monitor shower column bathtub counter fireplace lighting "
    "beam railing shelving blinds gym_equipment seating board_panel furniture appliances clothes objects").split()
# the names their category lookup maps to another category but, missing its return, answers None
UNMAPPED = {"unlabeled", "misc", "objects", "void"}
NAMES = mpcat40().names


# ---------------------------------------------------------------------------------- the port
def port_unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / n


_TEXT: dict = {}  # (name, templates) -> the port's text embedding (2457 prompts take a while)


def port_text(encoder, names, templates):
    """Their text side: each filled-in template embedded and normalised, averaged per name, the
    mean left as it is (clip_utils get_text_feats + np.mean over templates)."""
    tpl = get_templates(templates)
    for name in names:
        if (name, templates) not in _TEXT:
            e = port_unit(np.asarray(encoder.encode([t.format(name.replace("_", " ")) for t in tpl]), np.float32))
            _TEXT[(name, templates)] = e.mean(axis=0)
    return np.stack([_TEXT[(name, templates)] for name in names]).astype(np.float32)


def port_segmentation(features, text):
    """map_classification classifyMap: cosine of every voxel with every class name (a zero norm
    divides by 1e-6; clipped to [-1, 1]), argmax over all 42 class ids."""
    F = np.asarray(features, np.float32)
    div = np.linalg.norm(F, axis=1)[:, None] * np.linalg.norm(text, axis=1)[None, :]
    d = np.clip((F @ text.T) / np.where(div == 0, 1e-6, div), -1, 1)
    return np.argmax(d, axis=1)


def port_category_id(name, categories):
    """index_utils find_similar_category_id_static: the index, or None for the four names whose
    mapped lookup result is computed and dropped; anything else raises."""
    if name in categories:
        return categories.index(name)
    if name not in UNMAPPED:
        raise KeyError(name)
    return None


def port_vlmaps_masks(m, encoder):
    """measure_classification's VLMaps loop: scores against the 38 categories + "other" (raw dot
    products), argmax == the query's index, OR over height into the occupied box (no padding),
    binary closing x3, Gaussian blur sigma 0.8 truncate 3, > 0.5, one dilation, read back per voxel."""
    cats = VLMAPS_CATEGORIES[1:-1]
    assert len(cats) == 38
    text = port_text(encoder, cats + ["other"], "vlmaps")
    max_ids = np.argmax(np.asarray(m.features, np.float32) @ text.T, axis=1)
    pos = m.indices
    x0, y0 = pos[:, 0].min(), pos[:, 1].min()
    shape = (pos[:, 0].max() - x0 + 1, pos[:, 1].max() - y0 + 1)
    out = {}
    for name in NAMES:
        cid = port_category_id(name, cats)
        pc = max_ids == cid if cid is not None else np.zeros(m.n, bool)
        img = np.zeros(shape, bool)
        for i in np.flatnonzero(pc):
            img[pos[i, 0] - x0, pos[i, 1] - y0] = True
        fg = ndimage.binary_closing(img, iterations=3)
        fg = ndimage.gaussian_filter(fg.astype(float), sigma=0.8, truncate=3) > 0.5
        fg = ndimage.binary_dilation(fg)
        out[name] = fg[pos[:, 0] - x0, pos[:, 1] - y0]
    return out


def port_macro(preds, labels):
    """classification.py: per class TP/FP/TN/FN over every voxel, macro P, R, F1, IoU with +1e-6."""
    P = R = F1 = IoU = 0.0
    for lab, pred in preds.items():
        true = labels == lab
        tp = int(np.sum(true & pred))
        fp = int(np.sum(~true & pred))
        fn = int(np.sum(true & ~pred))
        p = tp / (tp + fp + 1e-6)
        r = tp / (tp + fn + 1e-6)
        P += p
        R += r
        F1 += 2 * p * r / (p + r + 1e-6)
        IoU += tp / (true.sum() + pred.sum() - tp + 1e-6)
    k = len(preds)
    return {"precision": P / k, "recall": R / k, "f1": F1 / k, "iou": IoU / k}


def port_w2(A, B):
    """Gaussian W2 with the reference code's plain-norm mean term, square roots by eigendecomposition."""
    mu = np.linalg.norm(A.mean(0) - B.mean(0))
    P1, P2 = np.cov(A, rowvar=False), np.cov(B, rowvar=False)
    w, V = np.linalg.eigh(P2)
    S = (V * np.sqrt(np.clip(w, 0, None))) @ V.T
    ev = np.linalg.eigvalsh(S @ P1 @ S)
    return mu + np.trace(P1) + np.trace(P2) - 2 * np.sum(np.sqrt(np.clip(ev, 0, None)))


def port_dispersion(E):
    mean = E.mean(0)
    c = (E @ mean) / (np.linalg.norm(E, axis=1) * np.linalg.norm(mean))
    return float(np.mean(np.abs(1 - c)))


def port_boxplot_order(names, matching, non_matching):
    """consistency_analysis plotMainBoxplot with BoxplotSorting.pval and smaller=True: void rows
    dropped, items = the sorted names with matching values, one-sided Mann-Whitney U p-values of
    the items with more than one value on both sides, items taken at np.argsort(p)."""
    items = np.unique([n for n in names if n != "void" and len(matching[n])])
    sorting = []
    for item in items:
        d1, d2 = np.asarray(matching[item]), np.asarray(non_matching[item])
        if d1.size <= 1 or d2.size <= 1:
            continue
        sorting.append(stats.mannwhitneyu(d1, d2, alternative="less").pvalue)
    return list(items[np.argsort(np.array(sorting))])


# ---------------------------------------------------------------------------------- maps
def _with_void(m, seed, encoder):
    """``m`` with 4 % of its voxels labelled void and 2 % unlabeled (seeded), and half of those
    voxels' features pulled towards the text of their label, so that the 42-id argmax gives them
    void or unlabeled as a real map's unlabelled pixels can."""
    rng = np.random.default_rng(seed)
    lab = m.labels.copy()
    u = rng.random(m.n)
    lab[u < 0.04] = 0
    lab[(u >= 0.04) & (u < 0.06)] = 41
    F = np.asarray(m.features, np.float32).copy()
    t = embed_texts(encoder, ["void", "unlabeled"], "none")
    pull = (u < 0.02) | ((u >= 0.04) & (u < 0.05))
    F[pull] = F[pull] / np.linalg.norm(F[pull], axis=1, keepdims=True) + 1.5 * t[(lab[pull] == 41).astype(int)]
    return dataclasses.replace(m, labels=lab, features=F.astype(np.float16))


@pytest.fixture(scope="module")
def maps(minilm):
    from backend.samples import make_house, simulate

    out = []
    for k in range(2):
        m = simulate(make_house(k, kind="one-room"), "vlmaps-sim", 0.1, 0, minilm)
        out.append(_with_void(m, k, minilm))
    assert all((m.norms > 0).all() for m in out)  # zero feature vectors are a case of their own (§8)
    return out


@pytest.fixture(scope="module")
def port_vl(maps, minilm):
    """The port's VLMaps masks of the first map, per label name."""
    return port_vlmaps_masks(maps[0], minilm)


@pytest.fixture(scope="module")
def reference(maps):
    return evaluate(maps, preset="reference", modes=["segmentation", "vlmaps"], resolutions=[0.1])


# ---------------------------------------------------------------------------------- §1 tests
def test_reference_segmentation_counts_per_label(maps, minilm):
    m = maps[0]
    opts = make_options("reference")
    pred = port_segmentation(m.features, embed_texts(minilm, list(NAMES), "none"))
    assert {0, 41} & set(np.unique(pred).tolist())  # void or unlabeled win voxels there
    for lab, name in enumerate(NAMES):
        got = run(m, opts.query_params(name, "segmentation"), minilm).mask
        assert np.array_equal(got, pred == lab), name
    # the paper preset's 40-label argmax differs on exactly the voxels the port gives to void/unlabeled
    paper = make_options("paper")
    moved = np.isin(pred, [0, 41])
    for lab in (1, 2, 17):
        got = run(m, paper.query_params(NAMES[lab], "segmentation"), minilm).mask
        assert np.array_equal(got[~moved], (pred == lab)[~moved])


def test_reference_vlmaps_masks_per_label(maps, minilm, port_vl):
    m = maps[0]
    opts = make_options("reference")
    port = port_vl
    for name in NAMES:
        got = run(m, opts.query_params(name, "vlmaps"), minilm).mask
        assert np.array_equal(got, port[name]), name
    for name in UNMAPPED:
        assert not port[name].any()  # always empty there
    # the unpadded crop erases within 3 cells of the border; padding keeps some of it
    pad = dataclasses.replace(opts, topdown_pad=True)
    assert run(m, pad.query_params("wall", "vlmaps"), minilm).mask.sum() > port["wall"].sum()


def test_reference_macro_metrics(maps, minilm, reference, port_vl):
    m = maps[0]
    seg = port_segmentation(m.features, embed_texts(minilm, list(NAMES), "none"))
    want = {"segmentation": port_macro({lab: seg == lab for lab in range(42)}, m.labels),
            "vlmaps": port_macro({NAMES.index(name): mask for name, mask in port_vl.items()}, m.labels)}
    mp = {r["mode"]: r for r in reference.per_map if r["map"] == map_names(maps)[0]}
    for mode, w in want.items():
        for k, v in w.items():
            assert mp[mode][k] == pytest.approx(v, abs=1e-12), (mode, k)
        assert mp[mode]["n_rows"] == 42
    # a present label that is never predicted counts 0 there; the paper's macro skips it (NaN)
    assert any(r["n_true"] > 0 and r["n_pred"] == 0 for r in reference.queryability if r["mode"] == "vlmaps")


def test_reference_distinctness_sets_and_w2(maps, reference):
    intra = [r for r in reference.intra if r["map"] == map_names(maps)[0]]
    assert {"void", "unlabeled"} <= {r["label"] for r in intra}
    m = maps[0]
    F = np.asarray(m.features, np.float64)
    d_map = port_dispersion(F)  # every voxel: no subsampling, void and unlabeled included
    for r in intra:
        E = F[m.labels == NAMES.index(r["label"])]
        assert r["n_sampled"] == r["n"] == len(E)
        assert r["d_label"] == pytest.approx(port_dispersion(E), abs=1e-9)
        assert r["d_map"] == pytest.approx(d_map, abs=1e-9)
    p = reference.inter_pairs
    by_name = dict(zip(map_names(maps), maps))
    picked = [i for i in range(len(p["w2"])) if {"void", "unlabeled"} & {p["label_a"][i], p["label_b"][i]}][:12]
    picked += [i for i in range(len(p["w2"])) if p["matching"][i]][:8]
    assert picked
    for i in picked:
        ma, mb = by_name[p["map_a"][i]], by_name[p["map_b"][i]]
        A = np.asarray(ma.features, np.float64)[ma.labels == NAMES.index(p["label_a"][i])]
        B = np.asarray(mb.features, np.float64)[mb.labels == NAMES.index(p["label_b"][i])]
        assert p["w2"][i] == pytest.approx(port_w2(A, B), abs=1e-5)


def test_reference_boxplot_order(reference):
    p = reference.inter_pairs
    names = sorted(set(p["label_a"].tolist()) | set(p["label_b"].tolist()))
    la, lb, w = p["label_a"], p["label_b"], p["w2"]
    matching = {n: w[(la == n) & (lb == n)] for n in names}
    non = {n: w[(la == n) ^ (lb == n)] for n in names}
    want = port_boxplot_order(names, matching, non)
    rows = [r for r in reference.inter_summary if r["kind"] == "label"]
    ranked = [r["label"] for r in sorted((r for r in rows if r["rank"] is not None), key=lambda r: r["rank"])]
    assert ranked == want
    assert next(r for r in rows if r["label"] == "void")["rank"] is None  # their box plots drop void


def test_mannwhitney_order_keeps_the_reference_shift():
    """A label with one matching value has no p-value; their positions then shift past it."""
    rng = np.random.default_rng(3)
    la, lb, w = [], [], []
    for lab, n_match, shift in ((1, 30, 3.0), (2, 1, 0.0), (3, 30, 0.5), (4, 30, 2.0)):
        for _ in range(n_match):
            la.append(lab)
            lb.append(lab)
            w.append(rng.gamma(2.0))
        for _ in range(30):
            la.append(lab)
            lb.append(9)
            w.append(rng.gamma(2.0) + shift)
    la, lb, w = np.array(la), np.array(lb), np.array(w)
    names = {1: "a", 2: "b", 3: "c", 4: "d", 9: "z"}
    rows = label_kruskal(la, lb, w, labels=[1, 2, 3, 4], order="mannwhitney", names=names)
    ranked = [r["label"] for r in rows if r["rank"] is not None]
    groups = {names[k]: (w[(la == k) & (lb == k)], w[(la == k) ^ (lb == k)]) for k in (1, 2, 3, 4)}
    want = port_boxplot_order(list(groups), {k: v[0] for k, v in groups.items()}, {k: v[1] for k, v in groups.items()})
    assert [names[k] for k in ranked] == want
    assert len(ranked) == 3 and "b" in want  # "b" takes a place it has no p-value for; "d" drops out


# ---------------------------------------------------------------------------------- §2: signed order
def test_signed_order_puts_worse_than_chance_last_and_the_figure_marks_it():
    rng = np.random.default_rng(5)
    la, lb, w = [], [], []
    # label 1: matching clearly smaller; 2: matching far LARGER (worse than chance, the largest H);
    # 3: matching smaller, less clearly than 1
    for lab, shift in ((1, -1.5), (2, +4.0), (3, -0.8)):
        for _ in range(40):
            la.append(lab)
            lb.append(lab)
            w.append(rng.gamma(2.0) + 3 + shift)
        for _ in range(60):
            la.append(lab)
            lb.append(7)
            w.append(rng.gamma(2.0) + 3)
    la, lb, w = np.array(la), np.array(lb), np.array(w)
    rows = label_kruskal(la, lb, w, labels=[1, 2, 3])
    H = {r["label"]: r["H"] for r in rows}
    assert H[2] == max(H.values())  # H alone would rank the worse-than-chance label first
    assert [r["label"] for r in rows] == [1, 3, 2] and [r["rank"] for r in rows] == [1, 2, 3]
    assert [r["worse_than_chance"] for r in rows] == [False, False, True]
    # the figure keeps the backend's order and marks label 2
    names = {1: "sofa", 2: "picture", 3: "table", 7: "wall"}
    pairs = {"method": np.array(["m"] * len(w)), "encoder": np.array(["e"] * len(w)),
             "label_a": np.array([names[x] for x in la]), "label_b": np.array([names[x] for x in lb]),
             "w2": w, "matching": la == lb}
    summary = [{"kind": "label", "method": "m", "encoder": "e", "label": names[r["label"]], "rank": r["rank"],
                "n_voxels": 100, "worse_than_chance": r["worse_than_chance"]} for r in rows]
    fig = label_boxplots(pairs, summary)
    assert list(fig.layout.xaxis.categoryarray) == ["sofa", "table", "picture"]
    marked = [t for t in fig.data if t.name and t.name.startswith("worse than chance")]
    assert len(marked) == 1 and list(marked[0].x) == ["picture"]


def test_paper_run_ranks_with_direction(maps):
    res = evaluate(maps, modes=["segmentation"], resolutions=[0.1])
    rows = [r for r in res.inter_summary if r["kind"] == "label"]
    assert rows and all(isinstance(r["worse_than_chance"], bool) or r["worse_than_chance"] is None for r in rows)
    order = sorted(rows, key=lambda r: r["rank"])
    seen_worse = False
    for r in order:
        if r["worse_than_chance"] and not math.isnan(r["H"]):
            seen_worse = True
        elif not math.isnan(r["H"]):
            assert not seen_worse  # no label with a direction after a worse-than-chance one


def test_reference_zero_features_go_to_the_first_category(maps, minilm):
    """A zero feature vector scores 0 against every candidate; their argmax gives it the first
    category (wall), and so does raw-dot."""
    m = maps[0]
    F = np.asarray(m.features, np.float32).copy()
    F[:: 50] = 0
    z = dataclasses.replace(m, features=F.astype(np.float16))
    opts = make_options("reference")
    port = port_vlmaps_masks(z, minilm)
    for name in ("wall", "floor", "sofa"):
        assert np.array_equal(run(z, opts.query_params(name, "vlmaps"), minilm).mask, port[name]), name


def test_every_convention_is_in_the_presets_table():
    from pathlib import Path

    from backend.evaluation.options import CONVENTIONS

    text = Path(__file__).resolve().parents[1].joinpath("docs", "methods.md").read_text(encoding="utf-8")
    table = text[text.index("## 8. Presets"):text.index("## 9.")]
    for c in CONVENTIONS:
        assert f"| `{c.name}` |" in table, c.name
