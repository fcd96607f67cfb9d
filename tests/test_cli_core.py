"""`lsm info` and `lsm query`: the stable JSON shapes, exports, errors (one line, exit code 2), --help."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from app.cli import build_parser, main
from backend.io import write_map
from backend.io.export import read_points
from conftest import labelled_map


@pytest.fixture
def map_file(tmp_path, minilm):
    m = labelled_map(minilm, labels=("sofa", "toilet", "wall", "void"), n=800)
    return str(write_map(m, tmp_path / "m.lsm.h5")), m


def _json(capsys):
    out = capsys.readouterr().out
    return json.loads(out)


def test_info_json(map_file, capsys):
    path, m = map_file
    assert main(["info", path, "--json"]) == 0
    info = _json(capsys)
    assert set(info) == {"path", "scene", "method", "encoder", "dim", "n_voxels", "cell_size", "origin", "labels"}
    assert info["n_voxels"] == m.n and info["dim"] == 384 and info["encoder"] == "minilm"
    assert info["labels"] == {k: v for k, v in m.label_counts().items()}
    assert sum(info["labels"].values()) == m.n
    assert main(["info", path]) == 0 and "voxels" in capsys.readouterr().out


def test_query_json_and_metrics(map_file, capsys, minilm):
    path, m = map_file
    assert main(["query", path, "sofa", "--mode", "segmentation", "--json"]) == 0
    doc = _json(capsys)
    assert set(doc) == {"map", "query", "mode", "n_voxels", "n_matches", "metrics"}
    from backend.query import run_query

    r = run_query(m, "sofa", minilm, mode="segmentation")
    assert doc["n_matches"] == r.n_matches
    truth = (m.labels == 10)
    ev = m.labels != 0
    tp = int((r.mask & truth & ev).sum())
    fp = int((r.mask & ~truth & ev).sum())
    fn = int((~r.mask & truth & ev).sum())
    mt = doc["metrics"]
    assert (mt["tp"], mt["fp"], mt["fn"]) == (tp, fp, fn)
    assert mt["f1"] == pytest.approx(2 * tp / (2 * tp + fp + fn))
    assert mt["iou"] == pytest.approx(tp / (tp + fp + fn))


def test_query_free_text_with_gt_and_without(map_file, capsys):
    path, m = map_file
    assert main(["query", path, "place to sit", "--mode", "threshold", "--threshold", "0.3", "--json"]) == 0
    assert _json(capsys)["metrics"] is None
    assert main(["query", path, "place to sit", "--gt", "sofa,chair", "--json", "--mode", "vlmaps",
                 "--templates", "vlmaps", "--no-blur"]) == 0
    mt = _json(capsys)["metrics"]
    assert mt is not None and {"tp", "fp", "fn", "precision", "recall", "f1", "iou"} <= set(mt)
    assert mt["tp"] + mt["fn"] == int((m.labels == 10).sum())  # the GT set {sofa, chair}: only sofa is present



def test_query_exports(map_file, tmp_path, capsys):
    path, m = map_file
    assert main(["query", path, "toilet", "--mode", "segmentation", "--out", str(tmp_path / "mask.npy"), "--json"]) == 0
    n = _json(capsys)["n_matches"]
    mask = np.load(tmp_path / "mask.npy")
    assert mask.dtype == bool and mask.shape == (m.n,) and mask.sum() == n
    assert main(["query", path, "toilet", "--mode", "segmentation", "--out", str(tmp_path / "v.ply")]) == 0
    pos, col = read_points(tmp_path / "v.ply")
    assert np.allclose(pos, m.positions)
    orange = np.all(col == [255, 127, 14], axis=1)
    blue = np.all(col == [31, 119, 180], axis=1)
    assert np.array_equal(orange, mask) and np.array_equal(blue, ~mask)


@pytest.mark.parametrize("argv,needle", [
    (["info", "missing.lsm.h5"], "missing.lsm.h5: no such file"),
    (["query", "{map}", ""], "query is empty"),
    (["query", "{map}", "sofa", "--gt", "spaceship"], "unknown label 'spaceship'"),
    (["query", "{map}", "sofa", "--encoder", "clip:ViT-B-32"], "needs CLIP weights"),
    (["query", "{map}", "sofa", "--out", "x.txt"], "expected a .npy or .ply"),
])
def test_errors_are_one_line_exit_2(map_file, capsys, argv, needle, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path, _ = map_file
    argv = [a.replace("{map}", path) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_corrupt_map_is_exit_2(tmp_path, capsys):
    (tmp_path / "bad.lsm.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)
    assert main(["info", str(tmp_path / "bad.lsm.h5")]) == 2
    assert "bad.lsm.h5" in capsys.readouterr().err


def test_every_command_has_help():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert {"info", "query"} <= set(sub.choices)
    for name, p in sub.choices.items():
        text = p.format_help()
        assert name in text and "usage" in text
        inner = [a for a in p._actions if a.dest == "kind" or getattr(a, "choices", None) and isinstance(a.choices, dict)]
        for a in inner:
            for sp in a.choices.values():
                assert "usage" in sp.format_help()


def test_console_script_runs(map_file):
    path, m = map_file
    exe = [sys.executable, "-m", "app.cli"]
    r = subprocess.run(exe + ["info", path, "--json"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and json.loads(r.stdout)["n_voxels"] == m.n
    r = subprocess.run(exe + ["info", path + ".nope"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr
