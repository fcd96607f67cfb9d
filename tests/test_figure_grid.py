"""`lsm figure queries` (issue 10 §1): the query grid on small simulated sample maps, through the
real CLI, the real minilm encoder, the numpy rasteriser and kaleido + Chromium.

Checked: PNG pixels = inches x dpi and its dpi stamp, same input -> same PNG bytes, PDF page and
SVG size in inches, the labels as text in the PDF (fonts, text operators, ToUnicode maps covering
the label characters) and in the SVG, matches orange exactly where the mask says, shading that
varies, and each bad input as one error line with exit code 2.
"""

from __future__ import annotations

import io
import os
import re
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from app.cli import main
from app.render.panel import MapView, frame_for
from app.render.voxels import camera_of
from backend.encoders import get_encoder
from backend.io import load_map
from backend.query import QueryParams, run
from backend.samples import generate_samples

if not os.path.exists("/usr/bin/chromium"):  # pragma: no cover
    pytest.skip("needs Debian's chromium at /usr/bin/chromium (kaleido)", allow_module_level=True)


@pytest.fixture(scope="module")
def minilm():
    return get_encoder("minilm")


@pytest.fixture(scope="module")
def maps(tmp_path_factory, minilm) -> list[Path]:
    """One simulated house at 0.2 m, both simulated methods (a few thousand voxels each)."""
    out = tmp_path_factory.mktemp("samples")
    rows = generate_samples(out, houses=1, cell_size=0.2, seed=0, encoder=minilm)
    return [out / r["file"] for r in rows]


@pytest.fixture(scope="module")
def pngs(maps, tmp_path_factory):
    """The same column-wide grid drawn twice, as PNG."""
    d = tmp_path_factory.mktemp("png")
    out = []
    for name in ("a.png", "b.png"):
        assert main(["figure", "queries", *map(str, maps), "--queries", "sofa", "bed", "--dpi", "200",
                     "--out", str(d / name)]) == 0
        out.append(d / name)
    return out


def _ink(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB")).astype(int)


def test_png_size_is_inches_times_dpi_and_bytes_repeat(pngs):
    a, b = pngs
    img = Image.open(a)
    assert img.size[0] == round(3.5 * 200)  # --width column at --dpi 200
    assert img.info["dpi"][0] == pytest.approx(200, abs=0.01)
    assert 0.4 < img.size[1] / img.size[0] < 2.0
    assert a.read_bytes() == b.read_bytes()  # deterministic: no timestamps, same pixels


def test_png_has_orange_matches_and_blue_non_matches(pngs):
    px = _ink(pngs[0])
    orange = (px[..., 0] > px[..., 2] + 60) & (px[..., 1] > 40)
    blue = px[..., 2] > px[..., 0] + 60
    assert orange.sum() > 50  # the sofas
    assert blue.sum() > 20 * orange.sum()  # the rest of the house


def test_page_width_png(maps, tmp_path):
    out = tmp_path / "page.png"
    assert main(["figure", "queries", str(maps[0]), "--queries", "sofa", "--width", "page", "--dpi", "100",
                 "--out", str(out)]) == 0
    assert Image.open(out).size[0] == round(7.16 * 100)


def _pdf_streams(data: bytes) -> list[bytes]:
    out = []
    for m in re.finditer(rb"stream\r?\n", data):
        end = data.find(b"endstream", m.end())
        raw = data[m.end():end]
        try:
            out.append(zlib.decompress(raw))
        except zlib.error:
            out.append(raw)
    return out


def _cmap_chars(streams: list[bytes]) -> set[str]:
    """The characters the ToUnicode maps of a PDF's fonts give (bfchar and bfrange entries)."""
    chars: set[str] = set()
    for s in streams:
        if b"begincmap" not in s:
            continue
        for block in re.findall(rb"beginbfchar(.*?)endbfchar", s, re.S):
            for _, uni in re.findall(rb"<([0-9A-Fa-f]+)>\s*<([0-9A-Fa-f]+)>", block):
                chars.add(bytes.fromhex(uni.decode()).decode("utf-16-be", "ignore"))
        for block in re.findall(rb"beginbfrange(.*?)endbfrange", s, re.S):
            for a, b, uni in re.findall(rb"<([0-9A-Fa-f]+)>\s*<([0-9A-Fa-f]+)>\s*<([0-9A-Fa-f]+)>", block):
                first = int(uni, 16)
                chars.update(chr(first + k) for k in range(int(b, 16) - int(a, 16) + 1))
    return chars


def test_pdf_is_column_wide_with_vector_text(maps, tmp_path):
    out = tmp_path / "fig.pdf"
    assert main(["figure", "queries", *map(str, maps), "--queries", "sofa", "white sofa", "--out", str(out)]) == 0
    data = out.read_bytes()
    assert data.startswith(b"%PDF")
    box = [float(v) for v in re.search(rb"/MediaBox \[([^\]]*)\]", data).group(1).split()]
    assert box[2] - box[0] == pytest.approx(3.5 * 72, abs=1.0)  # points
    assert b"/Font" in data and b"/Image" in data  # text as fonts, the 3D panels as images
    streams = _pdf_streams(data)
    assert any(re.search(rb"\bBT\b.*?\bT[Jj]\b", s, re.S) for s in streams)  # text-showing operators
    chars = _cmap_chars(streams)
    assert set("vlmaps-sim/minilopencsfwht") <= chars, sorted(chars)


def test_svg_has_text_labels_and_raster_panels(maps, tmp_path):
    out = tmp_path / "fig.svg"
    assert main(["figure", "queries", *map(str, maps), "--queries", "sofa", "--view", "oblique", "--rgb-tint",
                 "--width", "5", "--out", str(out)]) == 0
    svg = out.read_text()
    assert re.search(r'<svg[^>]* width="480"', svg)  # 5 in x 96 px/in
    texts = re.findall(r"<text[^>]*>(.*?)</text>", svg)
    assert any("sofa" in t for t in texts)
    assert any("vlmaps-sim / minilm (simulated)" in t for t in texts)
    assert any("openscene-sim / minilm (simulated)" in t for t in texts)
    assert any(t == "match" for t in texts) and any(t == "non-match" for t in texts)
    assert svg.count("data:image/png;base64,") == 2  # raster only inside the 3D panels


def test_panel_orange_exactly_where_the_mask_says_and_shading_varies(maps, minilm):
    m = load_map(maps[0])
    mask = run(m, QueryParams("sofa"), minilm).mask
    assert 0 < mask.sum() < m.n
    view = MapView.of(m, camera_of("top"), height_cut="auto")
    frame = frame_for([view], width=400, height=300)
    px = view.render(mask, frame).astype(int)
    # the top voxel of every (x, y) column below the cut is seen from above: its pixel's colour
    rows = view.rows
    idx = m.indices[rows]
    order = np.lexsort((-idx[:, 2], idx[:, 1], idx[:, 0]))
    first = np.ones(len(order), bool)
    first[1:] = np.any(idx[order][1:, :2] != idx[order][:-1, :2], axis=1)
    top = rows[order[first]]
    centre = m.positions[top] + [0, 0, m.cell_size / 2]
    x, y, _ = frame.project(centre)
    c = px[np.floor(y).astype(int), np.floor(x).astype(int)]
    is_orange = c[:, 0] > c[:, 2]
    agree = np.mean(is_orange == mask[top])
    assert agree > 0.99, agree
    assert mask[top].sum() > 5
    blue = px[(px[..., 2] > px[..., 0] + 30)]
    levels = np.unique(blue[:, 2])
    assert len(levels) > 12 and blue[:, 2].std() > 8  # not one flat blue: heights and edges shade it
    # RGB tint varies the non-matches more
    tinted = view.render(mask, frame, rgb_tint=True).astype(int)
    tb = tinted[(tinted[..., 2] > tinted[..., 0] + 10)]
    assert len(np.unique(tb, axis=0)) > len(np.unique(blue, axis=0))


def test_oblique_view_shows_walls_in_other_shades(maps):
    m = load_map(maps[0])
    mask = np.zeros(m.n, bool)
    top = MapView.of(m, camera_of("top"))
    obl = MapView.of(m, camera_of("oblique"))
    assert set(np.unique(obl.faces.shade).round(3)) - set(np.unique(top.faces.shade).round(3))
    px = obl.render(mask, frame_for([obl], width=300, height=220))
    assert (px != 255).any(axis=2).mean() > 0.2


def _error(capsys, argv) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and err.startswith("lsm figure: error:"), err
    return err


def test_errors_are_one_line(maps, tmp_path, capsys):
    good = [str(maps[0])]
    out = str(tmp_path / "x.png")
    assert "no-such.lsm.h5" in _error(capsys, ["figure", "queries", str(tmp_path / "no-such.lsm.h5"),
                                                "--queries", "sofa", "--out", out])
    assert "--mode" in _error(capsys, ["figure", "queries", *good, "--queries", "sofa", "--mode", "bogus",
                                       "--out", out])
    assert "empty" in _error(capsys, ["figure", "queries", *good, "--queries", "  ", "--out", out])
    assert "query" in _error(capsys, ["figure", "queries", *good, "--queries", "x" * 5000, "--out", out])
    np.savez(tmp_path / "tiny.npz", texts=np.array(["sofa"]), vectors=np.ones((1, 8), np.float32))
    assert "8-d" in _error(capsys, ["figure", "queries", *good, "--queries", "sofa", "--encoder",
                                    f"table:{tmp_path / 'tiny.npz'}", "--out", out])
    (tmp_path / "afile").write_text("x")
    assert "--out" in _error(capsys, ["figure", "queries", *good, "--queries", "sofa",
                                      "--out", str(tmp_path / "afile" / "fig.png")])
    assert "--out" in _error(capsys, ["figure", "queries", *good, "--queries", "sofa",
                                      "--out", str(tmp_path / "fig.jpg")])
    assert "--width" in _error(capsys, ["figure", "queries", *good, "--queries", "sofa", "--width", "huge",
                                        "--out", out])
    assert "unknown figure" in _error(capsys, ["figure", "nothing", *good])
    assert not (tmp_path / "x.png").exists()


def test_long_queries_wrap_to_two_lines():
    from app.render.grid import GridLayout, wrap

    lay = GridLayout(3.5, 1, 5, 0.75)
    assert wrap("\u201csofa\u201d", lay.panel_w, lay.font_px) == ["\u201csofa\u201d"]
    lines = wrap("\u201ca place to relax after work\u201d", lay.panel_w, lay.font_px)
    assert len(lines) == 2 and " ".join(lines) == "\u201ca place to relax after work\u201d"
    assert GridLayout(3.5, 1, 5, 0.75, 2).height > lay.height
