"""QueryParams / TruthParams against the schema they are generated from: round trips of every
option of every mode, errors that name the field, and the CLI flags derived from the schema."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import build_parser
from app.commands.params import params_from_args, truth_from_args
from backend.errors import LSMError
from backend.query import (MODES, PostProcess, QueryParams, TruthParams, get_mode, query_schema, resolve_truth,
                           truth_mask)
from conftest import labelled_map


def _other_value(o: dict):
    """A valid value of option ``o`` that is not its default."""
    if o["type"] == "choice":
        return next(c for c in o["choices"] if c != o["default"])
    if o["type"] == "bool":
        return not o["default"]
    if o["type"] == "texts":
        return ["a lamp", "the floor"]
    lo = o.get("min", o.get("min_exclusive", 0.0))
    hi = o.get("max", 1.0)
    v = lo + 0.37 * (hi - lo)
    return v if v != o["default"] else lo + 0.5 * (hi - lo)


def _nested(name: str, value) -> dict:
    head, _, rest = name.partition(".")
    return {head: _nested(rest, value)} if rest else {head: value}


def test_schema_is_json_and_lists_every_mode_and_option():
    s = query_schema()
    assert json.loads(json.dumps(s)) == s
    assert s["default_mode"] == "segmentation" == QueryParams().mode
    assert [m["name"] for m in s["modes"]] == list(MODES)
    names = [o["name"] for o in s["options"]]
    for m in s["modes"]:
        assert set(m["options"]) <= set(names), m["name"]
        assert m["movable"] is None or m["movable"] in m["options"]
        assert m["help"] and m["title"] and m["score_name"]
    # the defaults of the dataclass are the schema's
    p = QueryParams()
    for o in s["options"]:
        v = p.value(o["name"])
        assert (list(v) if isinstance(v, tuple) else v) == o["default"], o["name"]
    tp = TruthParams()
    assert [o["name"] for o in s["truth"]] == ["gt.mode", "gt.labels", "gt.include_void"]
    for o in s["truth"]:
        v = getattr(tp, o["name"][3:])
        assert (list(v) if isinstance(v, tuple) else v) == o["default"]


def test_every_option_of_every_mode_round_trips():
    s = query_schema()
    opts = {o["name"]: o for o in s["options"]}
    for mode in s["modes"]:
        for name in mode["options"]:
            v = _other_value(opts[name])
            p = QueryParams.from_dict({"text": "sofa", "mode": mode["name"], **_nested(name, v)})
            got = p.value(name)
            assert (list(got) if isinstance(got, tuple) else got) == v, (mode["name"], name)
            d = p.to_dict()
            assert QueryParams.from_dict(json.loads(json.dumps(d))) == p
            assert QueryParams.from_dict({"text": "sofa", "mode": mode["name"], name: v}) == p  # dotted names too
            assert p.options_of(mode["options"]).keys() <= d.keys()
    assert QueryParams.from_dict({}) == QueryParams()
    assert QueryParams.from_dict({"threshold": None, "postprocess": None}) == QueryParams()  # None -> default


@pytest.mark.parametrize("body,field", [
    ({"bogus": 1}, "bogus"),
    ({"postprocess": {"closing": False, "sharpen": True}}, "postprocess.sharpen"),
    ({"mode": "magic"}, "mode"),
    ({"templates": "fancy"}, "templates"),
    ({"threshold": "high"}, "threshold"),
    ({"threshold": 1.5}, "threshold"),
    ({"threshold": float("nan")}, "threshold"),
    ({"threshold": True}, "threshold"),
    ({"negatives": "everything"}, "negatives"),
    ({"postprocess": {"where": "2d"}}, "postprocess.where"),
    ({"postprocess": {"blur": "yes"}}, "postprocess.blur"),
    ({"relevancy_negatives": []}, "relevancy_negatives"),
    ({"relevancy_negatives": ["x"] * 33}, "relevancy_negatives"),
    ({"relevancy_negatives": ["ok", ""]}, "relevancy_negatives"),
    ({"temperature": 0}, "temperature"),
    ({"temperature": 101}, "temperature"),
    ({"cutoff": -0.1}, "cutoff"),
    ({"text": 5}, "text"),
])
def test_from_dict_errors_name_the_field(body, field):
    with pytest.raises(LSMError) as e:
        QueryParams.from_dict(body)
    assert e.value.field == field, str(e.value)
    assert str(e.value).startswith(field + ":")


def test_params_are_hashable_keys_without_the_text():
    a, b = QueryParams("sofa", mode="threshold"), QueryParams("bed", mode="threshold")
    assert a.options_key() == b.options_key() and hash(a.options_key()) == hash(b.options_key())
    assert a.replace(threshold=0.3).options_key() != a.options_key()
    assert {a: 1}[QueryParams("sofa", mode="threshold", relevancy_negatives=["object", "things", "stuff", "texture"])]
    p = a.replace(**{"postprocess.blur": False}, negatives="labels")
    assert p.postprocess == PostProcess(blur=False) and p.negatives == "labels" and a.postprocess.blur
    with pytest.raises(LSMError, match="threshold"):
        a.replace(threshold=7.0)


def test_truth_params_round_trip_and_errors(minilm):
    tp = TruthParams.from_dict({"mode": "labels", "labels": ["sofa", "chair"], "include_void": True})
    assert tp.labels == ("sofa", "chair") and TruthParams.from_dict(tp.to_dict()) == tp
    assert TruthParams.from_dict(None) == TruthParams() == TruthParams.from_dict({"labels": None})
    for body, field in [({"mode": "labels"}, "gt.labels"), ({"colour": 1}, "gt.colour"), ({"mode": "x"}, "gt.mode"),
                        ({"include_void": "no"}, "gt.include_void")]:
        with pytest.raises(LSMError) as e:
            TruthParams.from_dict(body)
        assert e.value.field == field


def test_resolve_truth(minilm):
    m = labelled_map(minilm, labels=("sofa", "void", "chair"), n=200)
    t = resolve_truth(m, "sofa")
    expect, ev = truth_mask(m, ["sofa"])
    assert t.label_ids == (10,) and np.array_equal(t.truth, expect) and np.array_equal(t.evaluated, ev)
    assert resolve_truth(m, "place to sit") is None
    assert resolve_truth(m, "sofa", TruthParams(mode="none")) is None
    t = resolve_truth(m, "place to sit", TruthParams(mode="labels", labels=("sofa", "chair"), include_void=True))
    assert t.label_ids == (10, 3) and t.evaluated.all() and np.array_equal(t.truth, np.isin(m.labels, [10, 3]))
    with pytest.raises(LSMError, match="unknown label 'spaceship'"):
        resolve_truth(m, "sofa", TruthParams(mode="labels", labels=("spaceship",)))
    m.labels = None
    assert resolve_truth(m, "sofa") is None


def _query_args(*flags):
    return build_parser().parse_args(["query", "m.lsm.h5", "a lamp", *flags])


def test_cli_flags_are_the_schema():
    args = _query_args()
    assert params_from_args(args) == QueryParams("a lamp")
    assert truth_from_args(args) == TruthParams()
    args = _query_args("--mode", "vlmaps", "--templates", "openscene", "--threshold", "0.3", "--negatives", "labels",
                       "--postprocess", "topdown", "--no-closing", "--no-blur", "--no-thr", "--no-dilation",
                       "--relevancy-negatives", "object, wall ,", "--temperature", "0.5", "--cutoff", "0.2",
                       "--gt", "sofa,chair", "--include-void")
    assert params_from_args(args) == QueryParams(
        "a lamp", mode="vlmaps", templates="openscene", threshold=0.3, negatives="labels",
        postprocess=PostProcess(where="topdown", closing=False, blur=False, threshold=False, dilation=False),
        relevancy_negatives=("object", "wall"), temperature=0.5, cutoff=0.2)
    assert truth_from_args(args) == TruthParams(mode="labels", labels=("sofa", "chair"), include_void=True)
    # every option of the schema has a flag in the help, marked with the modes that read it
    text = build_parser()._subparsers._group_actions[0].choices["query"].format_help()
    for o in query_schema()["options"]:
        flag = f"--{o.get('cli') or o['name'].replace('_', '-')}"
        flag = f"--no-{flag[2:]}" if o["type"] == "bool" and o["default"] else flag
        assert flag in text, flag
    assert "vlmaps mode: turn off: binary closing" in " ".join(text.split())


def test_cli_errors_name_the_flag():
    with pytest.raises(LSMError) as e:
        params_from_args(_query_args("--threshold", "2"))
    assert e.value.field == "--threshold"
    with pytest.raises(LSMError) as e:
        params_from_args(_query_args("--relevancy-negatives", ","))
    assert e.value.field == "--relevancy-negatives"
    with pytest.raises(SystemExit):
        _query_args("--mode", "magic")


def test_movable_options_are_in_range_checked():
    assert get_mode("threshold").movable == "threshold" and get_mode("relevancy").movable == "cutoff"
    assert get_mode("segmentation").movable is None and get_mode("vlmaps").movable is None
