"""`lsm eval` end to end on two small sample houses: every output file parses with the documented
columns, numbers agree with the per-row table, and an interruption leaves no partial output."""

from __future__ import annotations

import csv
import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from backend.evaluation import COLUMNS, EvalOptions, evaluate, make_options
from backend.evaluation.options import CONVENTIONS
from backend.io import find_maps, read_map, write_map
from backend.latent_map import LatentMap, MapMeta

QUERIES = """# a few labels and one free-text query with its ground truth
wall
floor
chair
sofa
table
bed
place to sit: chair, sofa, stool, seating
"""
N_QUERIES = 7
MODES = EvalOptions().modes  # the default modes of a run


@pytest.fixture(scope="module")
def run(samples, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eval") / "results"
    q = out.parent / "queries.txt"
    q.write_text(QUERIES)
    rc = main(["eval", str(samples), "--out", str(out), "--queries", str(q), "--resolutions", "0.2,0.4,0.3",
               "--jobs", "2", "--quiet"])
    assert rc == 0
    return out


def _read(path: Path) -> tuple[list[str], list[dict]]:
    opener = gzip.open if path.name.endswith(".gz") else open
    with opener(path, "rt", newline="") as fh:
        r = csv.DictReader(fh)
        rows = list(r)
        return list(r.fieldnames), rows


def _num(x: str) -> float:
    return float(x)  # 'nan' parses too; an empty cell would fail


def test_every_file_parses_with_the_documented_columns(run: Path):
    names = ["queryability.csv", "queryability_summary.csv", "intra.csv", "inter_pairs.csv.gz", "inter_summary.csv",
             "resolution.csv"]
    for fname, key in zip(names, ["queryability", "queryability_summary", "intra", "inter_pairs", "inter_summary",
                                  "resolution"]):
        cols, rows = _read(run / fname)
        assert cols == COLUMNS[key], fname
        assert rows, fname
    maps = 4
    _, q = _read(run / "queryability.csv")
    assert len(q) == maps * len(MODES) * N_QUERIES
    for r in q:
        for c in ("n_true", "n_pred", "tp", "fp", "fn", "tn"):
            assert int(r[c]) >= 0
        for c in ("precision", "recall", "f1", "iou", "ap", "best_threshold", "best_f1", "otsu_threshold"):
            v = _num(r[c])
            assert math.isnan(v) or (c in ("best_threshold", "otsu_threshold") or 0 <= v <= 1)
        assert r["mode"] in MODES and float(r["cell_size"]) == pytest.approx(0.2)
    assert {r["query"] for r in q} == {"wall", "floor", "chair", "sofa", "table", "bed", "place to sit"}
    _, s = _read(run / "queryability_summary.csv")
    assert {(r["method"], r["mode"]) for r in s} == {(m, mode) for m in ("vlmaps-sim", "openscene-sim") for mode in MODES}
    _, intra = _read(run / "intra.csv")
    for r in intra:
        assert _num(r["ratio"]) == pytest.approx(_num(r["d_label"]) / _num(r["d_map"]), rel=1e-9)
        assert 1 <= int(r["n_sampled"]) <= int(r["n"])
    _, pairs = _read(run / "inter_pairs.csv.gz")
    for r in pairs:
        assert r["map_a"] != r["map_b"]
        assert (r["matching"] == "true") == (r["label_a"] == r["label_b"])
        assert _num(r["w2"]) >= 0 and int(r["n_a"]) >= 2 and int(r["n_b"]) >= 2
    _, inter = _read(run / "inter_summary.csv")
    kinds = {r["kind"] for r in inter}
    assert kinds == {"method", "label"}
    _, res = _read(run / "resolution.csv")
    assert {float(r["cell_size"]) for r in res} == {0.2, 0.4}  # 0.3 is not a multiple of 0.2: skipped
    for r in res:
        assert _num(r["map_bits"]) > 0 and _num(r["map_gb"]) == pytest.approx(_num(r["map_bits"]) / 1e9)


def test_table_one_recomputed_from_the_rows(run: Path):
    _, q = _read(run / "queryability.csv")
    _, s = _read(run / "queryability_summary.csv")
    for row in s:
        rows = [r for r in q if r["method"] == row["method"] and r["mode"] == row["mode"] and int(r["n_true"]) > 0]
        assert int(row["n_rows"]) == len(rows)
        for metric in ("f1", "precision", "recall", "iou"):
            vals = [_num(r[metric]) for r in rows if not math.isnan(_num(r[metric]))]
            assert _num(row[metric]) == pytest.approx(float(np.mean(vals)), rel=1e-9)
            assert int(row[f"n_nan_{metric}"]) == len(rows) - len(vals)
        tp, fp, fn = (sum(int(r[c]) for r in rows) for c in ("tp", "fp", "fn"))
        assert _num(row["micro_f1"]) == pytest.approx(2 * tp / (2 * tp + fp + fn), rel=1e-9)
        assert int(row["n_maps"]) == 2


def test_inter_summary_matches_the_pairs(run: Path):
    _, pairs = _read(run / "inter_pairs.csv.gz")
    _, inter = _read(run / "inter_summary.csv")
    for row in [r for r in inter if r["kind"] == "method"]:
        w = np.array([_num(r["w2"]) for r in pairs if r["method"] == row["method"]])
        m = np.array([r["matching"] == "true" for r in pairs if r["method"] == row["method"]])
        assert int(row["n_pairs"]) == len(w)
        assert _num(row["median_matching"]) == pytest.approx(np.median(w[m]))
        assert _num(row["median_non_matching"]) == pytest.approx(np.median(w[~m]))
        assert _num(row["ratio"]) == pytest.approx(np.median(w[~m]) / np.median(w[m]))
    ranks = [int(r["rank"]) for r in inter if r["kind"] == "label" and r["method"] == "vlmaps-sim"]
    assert ranks == list(range(1, len(ranks) + 1))


def test_summary_report_and_figures(run: Path):
    doc = json.loads((run / "summary.json").read_text())
    assert doc["simulated"] is True and "SIMULATED" in doc["note"]
    for k in ("lsm_inspector", "numpy", "scipy", "torch", "python"):
        assert doc["versions"][k]
    assert doc["options"]["preset"] == "paper" and doc["options"]["w2_mean_term"] == "squared"
    for k in ("queryability", "queryability_summary", "intra", "inter_pairs", "inter_summary", "resolution", "maps"):
        assert doc[k]
    assert len(doc["inter_pairs"]["w2"]) == len(_read(run / "inter_pairs.csv.gz")[1])
    assert any("0.3" in s for s in doc["skipped"])
    page = (run / "report.html").read_text()
    from plotly.offline import get_plotlyjs

    js = get_plotlyjs()
    assert js in page  # plotly.js of the installed package, inlined
    rest = page.replace(js, "")
    assert rest.count("SIMULATED") >= 8  # banner, every section and figure
    assert "<script src" not in rest and "http://" not in rest.replace("http://www.w3.org", "")
    assert "https://" not in rest  # nothing is fetched: works offline
    figs = sorted(p.name for p in (run / "figures").iterdir())
    stems = {p.rsplit(".", 1)[0] for p in figs}
    assert {"table1", "intra_ratios", "w2_histograms", "w2_labels_1", "w2_labels_2", "f1_vs_cell_size",
            "map_size_vs_cell_size"} <= stems
    for stem in stems:
        assert (run / "figures" / f"{stem}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert b"<svg" in (run / "figures" / f"{stem}.svg").read_bytes()[:200]
    assert not list(run.parent.glob(".results.*"))  # the staging folder is gone


def _random_map(tmp: Path, name: str, seed: int, labels=True) -> Path:
    rng = np.random.default_rng(seed)
    n, D = 900, 384
    idx = np.stack(np.unravel_index(rng.choice(20 * 20 * 6, n, replace=False), (20, 20, 6)), 1)
    lab = rng.choice([0, 1, 2, 3, 5, 41], n).astype(np.int16)
    f = (rng.normal(size=(n, D)) + 3 * rng.normal(size=(42, D))[lab]).astype(np.float16)
    m = LatentMap(idx, f, 0.05, labels=lab if labels else None,
                  meta=MapMeta(method="rand", encoder="minilm", scene=name))
    return write_map(m, tmp / f"{name}.lsm.h5")


def test_interrupt_leaves_no_partial_output(tmp_path, monkeypatch):
    for k in range(2):
        _random_map(tmp_path, f"r{k}", k)
    import app.report

    def boom(*a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(app.report, "write_report", boom)
    out = tmp_path / "res"
    rc = main(["eval", str(tmp_path), "--out", str(out), "--modes", "segmentation", "--resolutions", "0.05",
               "--quiet"])
    assert rc == 130
    assert not out.exists()  # the tables were written to a staging folder, which is gone
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_reference_preset_and_errors(tmp_path, capsys):
    paths = [_random_map(tmp_path, f"r{k}", k) for k in range(2)]
    maps = [read_map(p) for p in paths]
    res = evaluate(maps, preset="reference", modes=["segmentation"], resolutions=[0.05, 0.1])
    o = res.options
    assert (o.w2_mean_term, o.negatives, o.postprocess, o.absent, o.include_void, o.subsample) == \
        ("norm", "labels", "topdown", "eps", True, None)
    assert all(getattr(o, c.name) == c.reference for c in CONVENTIONS)
    assert all(getattr(EvalOptions(), c.name) == c.paper != c.reference for c in CONVENTIONS)
    assert len(res.queryability) == 2 * 42  # every label including void and unlabeled
    assert {r["n_sampled"] == r["n"] for r in res.intra} == {True}  # no subsampling
    paper = evaluate(maps, modes=["segmentation"], resolutions=[0.05], seed=3)
    assert len(paper.queryability) == 2 * 40 and paper.options.seed == 3
    assert make_options("paper", subsample=0.5).subsample == 0.5
    # errors: one line, exit 2
    nolab = _random_map(tmp_path, "nolabels", 9, labels=False)
    assert main(["eval", str(nolab), "--out", str(tmp_path / "x"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "nolabels.lsm.h5" in err and "ground-truth labels" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(SystemExit) as e:
        main(["eval", str(paths[0]), "--out", str(tmp_path / "y"), "--modes", "telepathy"])
    assert e.value.code == 2
    assert main(["eval", str(tmp_path / "missing"), "--out", str(tmp_path / "z"), "--quiet"]) == 2
    assert find_maps([tmp_path])  # the inputs are untouched



def test_each_convention_has_a_flag(tmp_path, capsys):
    """Every option on which the presets differ (CONVENTIONS) can be set alone from `lsm eval`; a
    bad value is one line (exit 2), not a traceback."""
    import json

    from app.cli import build_parser

    helptext = build_parser().parse_args(["eval", "x", "--out", "y"])  # parses: every flag is registered
    assert helptext.unlisted is None and helptext.topdown_pad is None
    for k in range(2):
        _random_map(tmp_path, f"r{k}", k)
    out = tmp_path / "res"
    rc = main(["eval", str(tmp_path), "--out", str(out), "--modes", "segmentation", "--resolutions", "0.05",
               "--segmentation-candidates", "mpcat40+void", "--no-topdown-pad", "--absent", "eps",
               "--no-figures", "--quiet"])
    assert rc == 0
    opts = json.loads((out / "summary.json").read_text())["options"]
    assert (opts["preset"], opts["segmentation_candidates"], opts["topdown_pad"], opts["absent"]) == \
        ("paper", "mpcat40+void", False, "eps")
    assert opts["unlisted"] == "compete"  # the others keep the preset's value
    capsys.readouterr()
    assert main(["eval", str(tmp_path), "--out", str(tmp_path / "bad"), "--absent", "sometimes", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "absent" in err and len(err.strip().splitlines()) == 1
