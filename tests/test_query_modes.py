"""The mode registry: run() dispatches through it, movable thresholds, the segmentation cache, and
a new mode registered in one place reaching the schema, `lsm query` and `lsm eval`."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

import backend.query as bq
from app.cli import build_parser, main
from backend.encoders import embed_texts
from backend.errors import LSMError
from backend.evaluation import evaluate
from backend.io import write_map
from backend.query import (PostProcess, QueryMode, QueryParams, Scored, SegmentationCache, get_mode, query_schema,
                           register_mode, run, run_query, unregister_mode)
from conftest import labelled_map


def _same(a, b):
    assert a.text == b.text and a.mode == b.mode and a.score_name == b.score_name
    assert np.array_equal(a.scores, b.scores) and np.array_equal(a.mask, b.mask)
    for k in ("raw_mask", "predicted"):
        x, y = getattr(a, k), getattr(b, k)
        assert (x is None and y is None) or np.array_equal(x, y), k


def test_run_and_the_keyword_form_agree(minilm, small_map):
    pp = PostProcess(where="topdown", blur=False)
    for p in [QueryParams("sofa"), QueryParams("toilet", mode="threshold", threshold=0.4),
              QueryParams("wall", mode="vlmaps", negatives="labels", postprocess=pp),
              QueryParams("a comfy couch", mode="relevancy", relevancy_negatives=("object", "floor"), cutoff=0.6)]:
        a = run(small_map, p, minilm)
        b = run_query(small_map, p.text, minilm, mode=p.mode, templates=p.templates, threshold=p.threshold,
                      negatives=p.negatives, postprocess_opts=p.postprocess,
                      relevancy_negatives=p.relevancy_negatives, temperature=p.temperature, cutoff=p.cutoff)
        _same(a, b)
        assert a.options == p.options_of(get_mode(p.mode).options)
        assert json.loads(json.dumps(a.options)) == a.options
    assert run_query(small_map, "sofa", minilm).mode == "segmentation"  # the default mode


def test_remask_equals_running_at_the_new_value(minilm, small_map):
    m = small_map
    for mode, name, value in [("threshold", "threshold", 0.55), ("relevancy", "cutoff", 0.8)]:
        res = run(m, QueryParams("toilet", mode=mode), minilm)
        again = run(m, QueryParams("toilet", mode=mode, **{name: value}), minilm)
        new = get_mode(mode).remask(res, value, m)
        assert np.array_equal(new, again.mask) and not np.array_equal(new, res.mask), mode
        with pytest.raises(LSMError) as e:
            get_mode(mode).remask(res, 5.0, m)
        assert e.value.field == name
    res = run(m, QueryParams("toilet"), minilm)
    with pytest.raises(LSMError, match="no threshold to move") as e:
        get_mode("segmentation").remask(res, 0.5, m)
    assert e.value.field == "mode"


def test_segmentation_cache_equals_the_mode(minilm, small_map):
    m = small_map
    cache = SegmentationCache(max_entries=1)
    for tpl in ("none", "openscene"):
        for text in ("sofa", "toilet", "wall", "chair"):  # chair: a label absent from the map
            direct = run_query(m, text, minilm, mode="segmentation", templates=tpl)
            hit = cache.query(m, text, minilm, tpl)
            _same(direct, hit)
            _same(direct, run_query(m, text, minilm, mode="segmentation", templates=tpl, cache=cache))
            assert np.array_equal(cache.predicted(m, minilm, tpl), direct.predicted)
        assert len(cache) == 1  # bounded: the other template set was dropped
    assert cache.query(m, "a comfy couch", minilm, "none") is None  # free text: the mode runs itself
    _same(run_query(m, "a comfy couch", minilm, mode="segmentation"),
          run_query(m, "a comfy couch", minilm, mode="segmentation", cache=cache))


def test_segmentation_cache_is_thread_safe_and_tells_maps_apart(minilm):
    maps = [labelled_map(minilm, seed=s) for s in range(3)]
    cache = SegmentationCache(max_entries=2)
    expect = {(k, t): run_query(m, t, minilm, mode="segmentation").mask for k, m in enumerate(maps)
              for t in ("sofa", "wall")}
    errors = []

    def work(k):
        try:
            for _ in range(3):
                for t in ("sofa", "wall"):
                    assert np.array_equal(cache.query(maps[k], t, minilm, "none").mask, expect[(k, t)])
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(k % 3,)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(cache) <= 2


# ------------------------------------------------------------------------------ a new mode, one entry
def _below(scores, tau, m):
    return scores >= tau


def _anti(m, text, encoder, p, cache):
    """A test mode: score = -cos(f, q), so the voxels least like the query match."""
    s = -m.cosine(embed_texts(encoder, [text], p.templates)[0])
    return Scored(s, _below(s, p.threshold, m))


@pytest.fixture
def anti_mode():
    mode = register_mode(QueryMode("anti", "Anti", "test mode: the voxels least like the query",
                                   options=("templates", "threshold"), score_name="-cosine", compute=_anti,
                                   movable="threshold", mask_at=_below))
    try:
        yield mode
    finally:
        unregister_mode("anti")
        assert "anti" not in bq.MODES


def test_a_registered_mode_reaches_every_front_end(anti_mode, minilm, tmp_path, capsys):
    assert "anti" in bq.MODES and bq.MODES[-1] == "anti"
    assert [m for m in query_schema()["modes"] if m["name"] == "anti"][0]["movable"] == "threshold"
    assert QueryParams.from_dict({"mode": "anti", "threshold": 0.1}).mode == "anti"
    # lsm query: in the choices and the help, and it runs
    parser = build_parser()
    qp = parser._subparsers._group_actions[0].choices["query"]
    mode_action = next(a for a in qp._actions if "--mode" in a.option_strings)
    assert "anti" in mode_action.choices
    assert "anti: test mode: the voxels least like the query" in " ".join(qp.format_help().split())
    m = labelled_map(minilm, labels=("sofa", "toilet", "wall"), n=300)
    path = str(write_map(m, tmp_path / "m.lsm.h5"))
    assert main(["query", path, "sofa", "--mode", "anti", "--threshold", "-0.2", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    t = embed_texts(minilm, ["sofa"])[0]
    f = m.features.astype(np.float64)
    expect = -(f @ t) / np.linalg.norm(f, axis=1) >= -0.2
    assert doc["mode"] == "anti" and doc["n_matches"] == int(expect.sum()) and 0 < expect.sum() < m.n
    assert doc["metrics"]["tp"] == int((expect & (m.labels == 10)).sum())
    # lsm eval accepts it, and the evaluation runs it
    assert parser.parse_args(["eval", path, "--out", str(tmp_path / "r"), "--modes", "segmentation,anti"]).modes == \
        ("segmentation", "anti")
    res = evaluate([m, labelled_map(minilm, labels=("sofa", "toilet", "wall"), n=300, seed=1)], modes=("anti",),
                   resolutions=[0.05], subsample=None)
    rows = [r for r in res.queryability if r["query"] == "sofa"]
    assert {r["mode"] for r in res.queryability} == {"anti"} and len(rows) == 2
    assert rows[0]["tp"] == int((expect & (m.labels == 10)).sum())
    assert [r["mode"] for r in res.queryability_summary] == ["anti"]


def test_registry_refuses_bad_entries():
    with pytest.raises(ValueError, match="already registered"):
        register_mode(get_mode("threshold"))
    with pytest.raises(ValueError, match="unknown options"):
        register_mode(QueryMode("x", "X", "x", options=("sharpness",), score_name="s", compute=_anti))
    with pytest.raises(ValueError, match="movable"):
        QueryMode("x", "X", "x", options=("templates",), score_name="s", compute=_anti, movable="threshold",
                  mask_at=_below)
    assert "x" not in bq.MODES
