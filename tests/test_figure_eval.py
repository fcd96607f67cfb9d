"""`lsm figure EVAL_DIR`: the paper's figures and Table I from an `lsm eval` folder made here.

Four small simulated room maps (two methods x two scenes, so W2 has matching pairs: one per label,
fewer than 5, so the box plots show points), `lsm eval` on them, then `lsm figure` in real
processes with the system Chromium: files per format, sizes in inches at the dpi, 8 pt text in
the SVG, vector text in the PDF, captions saying "simulated", Table I's bold cells against its CSV.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import pytest

from _browser import ARTIFACTS, C, browser, dash, maps, page, rerun_with, submit_query, tabs  # noqa: F401 - fixtures
from _server import make_room_map
from app import figure_eval as FE
from app import figures as F
from app.report import find_browser

pytestmark = pytest.mark.skipif(find_browser() is None, reason="needs Chromium for kaleido")

REPO = Path(__file__).resolve().parents[1]
DPI = 150
NAMES = ["intra_ratios", "w2_histograms", "w2_labels_1", "w2_labels_2", "f1_vs_cell_size", "map_size_vs_cell_size"]


def lsm(*args, check=True) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    p = subprocess.run([sys.executable, "-m", "app.cli", *map(str, args)], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=600)
    if check:
        assert p.returncode == 0, p.stderr
    return p


@pytest.fixture(scope="module")
def eval_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("maps")
    for method, noise in (("room-sim-a", 3.0), ("room-sim-b", 4.5)):
        for k, scene in enumerate(("room01", "room02")):
            make_room_map(d / f"{scene}_{method}.lsm.h5", method=method, noise=noise, seed=k + (method[-1] == "b") * 7,
                          scene=scene)
    out = tmp_path_factory.mktemp("eval") / "e"
    lsm("eval", *sorted(d.glob("*.lsm.h5")), "--out", out, "--modes", "threshold,segmentation",
        "--resolutions", "0.2", "--no-figures", "--quiet")
    return out


@pytest.fixture(scope="module")
def paper(eval_dir) -> Path:
    out = eval_dir.parent / "paper"
    p = lsm("figure", eval_dir, "--dpi", DPI, "--out", out)
    assert str(out) in p.stdout
    return out


def png_size(path: Path) -> tuple[int, int]:
    b = path.read_bytes()[:24]
    assert b[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", b[16:24])


def svg_size(text: str) -> tuple[float, float]:
    m = re.search(r'<svg[^>]* width="([\d.]+)" height="([\d.]+)"', text)
    return float(m.group(1)), float(m.group(2))


def test_files_per_format_and_sizes_in_inches(paper):
    for name in NAMES:
        for ext in ("pdf", "svg", "png", "txt", "tex"):
            assert (paper / f"{name}.{ext}").stat().st_size > 100, f"{name}.{ext}"
        w_px, h_px = svg_size((paper / f"{name}.svg").read_text())
        width_in = 7.16 if name.startswith("w2_labels") else 3.5  # default: box plots page wide, others column
        assert w_px == pytest.approx(width_in * 96, abs=0.6)
        # PNG pixels = inches x dpi (the height's inches are not a whole number of pixels: within one)
        pw, ph = png_size(paper / f"{name}.png")
        assert pw == round(width_in * DPI) and abs(ph - h_px / 96 * DPI) <= 1
        # the PDF page is the same inches (72 pt each; Chromium rounds the page to whole px)
        box = re.search(rb"/MediaBox\s*\[\s*0 0 ([\d.]+) ([\d.]+)\s*\]", (paper / f"{name}.pdf").read_bytes())
        assert float(box.group(1)) == pytest.approx(width_in * 72, abs=1)
        assert float(box.group(2)) == pytest.approx(h_px / 96 * 72, abs=1)


def test_paper_style_is_8pt_without_titles(paper):
    for name in NAMES:
        svg = (paper / f"{name}.svg").read_text()
        sizes = {float(s) for s in re.findall(r"font-size: ?([\d.]+)px", svg)}
        assert sizes and all(abs(s - 8 * 96 / 72) < 0.01 for s in sizes), (name, sizes)  # 8 pt = 10.67 px
        assert 'class="gtitle"' not in svg and "SIMULATED" not in svg


def _pdf_streams(data: bytes):
    for m in re.finditer(rb"stream\r?\n(.*?)\r?\nendstream", data, re.S):
        try:
            yield zlib.decompress(m.group(1))
        except zlib.error:
            yield m.group(1)


def test_pdf_has_vector_text_and_no_raster(paper):
    for name in NAMES:
        data = (paper / f"{name}.pdf").read_bytes()
        assert b"/Font" in data
        ops = b"".join(_pdf_streams(data))
        assert b"BT" in ops and re.search(rb"\bT[jJ]\b", ops), name  # text drawn as text
        assert re.search(rb" (re|l|c)\n", ops)  # and paths
        assert not re.search(rb"/Subtype\s*/Image", data), f"{name}.pdf has a raster image"


def test_captions_say_what_is_drawn_and_simulated(paper, eval_dir):
    summary = json.loads((eval_dir / "summary.json").read_text())
    assert summary["simulated"] is True
    for name in NAMES:
        txt = (paper / f"{name}.txt").read_text()
        tex = (paper / f"{name}.tex").read_text()
        assert "simulated maps" in txt.lower() and "simulated maps" in tex.lower()
        assert tex.startswith("\\caption{") and f"\\label{{fig:lsm-{name.replace('_', '-')}}}" in tex
        text = re.sub(r"\$[^$]*\$", "", tex.split("\\label")[0])  # outside maths, _ is escaped
        assert not re.search(r"(?<!\\)_", text), text
    intra = (paper / "intra_ratios.txt").read_text()
    for method in ("room-sim-a", "room-sim-b"):
        n = sum(1 for r in summary["intra"] if r["method"] == method)
        above = sum(1 for r in summary["intra"] if r["method"] == method and r["ratio"] is not None and r["ratio"] > 1)
        assert f"{method} (minilm): {n} labels, {above} with ratio > 1" in intra
    assert "fewer than 5 pairs in a group show each pair as a point" in (paper / "w2_labels_1.txt").read_text()


def test_table_one_tex_bolds_the_best_of_each_column(paper):
    tex = (paper / "table1.tex").read_text()
    for rule in ("\\toprule", "\\midrule", "\\bottomrule", "\\cmidrule(lr){3-6}", "\\begin{tabular}{llcccccccc}"):
        assert rule in tex
    rows = list(csv.DictReader((paper / "table1.csv").open()))
    assert [r["method"] for r in rows] == ["room-sim-a", "room-sim-b"]
    body = tex.split("\\midrule")[1].split("\\bottomrule")[0].strip().splitlines()
    cells = [line.rstrip(" \\").split(" & ")[2:] for line in body]
    cols = [c for c in rows[0] if c not in ("method", "encoder")]
    assert len(cols) == 8 and all(len(c) == 8 for c in cells)
    for j, col in enumerate(cols):
        vals = [round(float(r[col]), 3) for r in rows]
        best = max(v for v in vals if math.isfinite(v))
        for i, v in enumerate(vals):
            assert cells[i][j] == (f"\\textbf{{{v:.3f}}}" if v == best else f"{v:.3f}"), (col, i)
    md = (paper / "table1.md").read_text()
    assert md.count("**") == 2 * sum(1 for line in body for c in line.split(" & ") if "textbf" in c)
    assert "Simulated maps" in md and "Simulated maps" in tex


def test_box_plot_with_few_values_shows_the_points(eval_dir):
    t = FE.read_eval(eval_dir)
    fig = F.label_boxplots(t["inter_pairs"], t["inter_summary"], method="room-sim-a", encoder="minilm")
    pts = [tr for tr in fig.data if tr.type == "box" and tr.boxpoints == "all"]
    boxes = [tr for tr in fig.data if tr.type == "box" and tr.boxpoints is False]
    # one matching pair per label (two maps): points, named so; non-matching pairs: boxes
    assert len(pts) == 1 and pts[0].name.startswith("matching pairs") and "point" in pts[0].name
    assert len(pts[0].y) == len(set(pts[0].x)) and all(v > 0 for v in pts[0].y)
    assert boxes and boxes[0].name == "non-matching pairs"
    assert fig.data[0].marker.color == F.MATCH and boxes[0].marker.color == F.NON_MATCH


def test_slides_style_only_and_errors(eval_dir, tmp_path):
    out = tmp_path / "slides"
    lsm("figure", eval_dir, "--style", "slides", "--only", "mapsize,table1", "--format", "svg", "--width", "8",
        "--out", out)
    assert sorted(p.name for p in out.iterdir()) == ["map_size_vs_cell_size.svg", "map_size_vs_cell_size.tex",
                                                     "map_size_vs_cell_size.txt", "table1.csv", "table1.md",
                                                     "table1.tex"]
    svg = (out / "map_size_vs_cell_size.svg").read_text()
    assert svg_size(svg)[0] == pytest.approx(8 * 96, abs=0.6)
    assert "Map size against cell size" in svg and "Gbit" in svg and "Gb)" not in svg
    sizes = {float(s) for s in re.findall(r"font-size: ?([\d.]+)px", svg)}
    assert any(abs(s - 14 * 96 / 72) < 0.01 for s in sizes) and min(sizes) > 18  # 14 pt text, a larger title
    assert svg_size(svg)[1] == pytest.approx(8 * 96 * 9 / 16, abs=0.6)  # 16:9
    # a folder that is not an eval run, an unknown figure: one line, exit 2
    p = lsm("figure", tmp_path, check=False)
    assert p.returncode == 2 and "summary.json" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    p = lsm("figure", eval_dir, "--only", "violin", "--out", tmp_path / "x", check=False)
    assert p.returncode == 2 and "--only" in p.stderr and "violin" in p.stderr


# ------------------------------------------------------------------------------ the page's charts


@pytest.mark.browser
@pytest.mark.timeout(600)
def test_page_charts_keep_marks_apart_and_name_their_files(page):
    """The query panels in headless Chromium: the PR legend is below the plot (not over the curve),
    the tau / F1* / Otsu labels sit in rows of their own above the histogram, no mark uses the
    match / non-match or TP / FP / FN colours, and the PNG / SVG buttons name the file after the
    chart and the query."""
    submit_query(page, "sofa")
    rerun_with(page, lambda: page.select_option("#mode", "threshold"))
    page.wait_for_function("document.querySelector('#pr-plot').data && document.querySelector('#hist-plot').data"
                           " && document.querySelector('#hist-plot').layout.annotations.length >= 2", timeout=60_000)
    pr = page.evaluate("(() => { const e = document.querySelector('#pr-plot');"
                       " return {legend: e.layout.legend, data: e.data.map(t => [t.name, t.line && t.line.color,"
                       " t.marker && t.marker.color])}; })()")
    assert pr["legend"]["y"] < 0 and pr["legend"]["yanchor"] == "top"  # under the plot area and its axis title
    reserved = {F.MATCH, F.NON_MATCH} | {C.hex_of(c) for c in (C.TP, C.FP, C.FN)}
    colours = {c for _, line, marker in pr["data"] for c in (line, marker) if isinstance(c, str)}
    assert colours and not colours & reserved, colours
    assert pr["data"][0][0].startswith("PR curve of the cosine score")
    ann = page.evaluate("document.querySelector('#hist-plot').layout.annotations")
    assert all(a["y"] == 1 and a["yanchor"] == "bottom" for a in ann)  # above the plot area, off the bars
    assert len({a["yshift"] for a in ann}) == len(ann)  # one row each
    assert any(a["text"].startswith("F1*") for a in ann) and any(a["text"].startswith("Otsu") for a in ann)
    for plot in ("pr-plot", "hist-plot"):
        page.locator(f"#{plot}").screenshot(path=str(ARTIFACTS / f"figure_eval_{plot}.png"))
    for plot, name in (("pr-plot", "pr_curve_sofa"), ("hist-plot", "score_histogram_sofa")):
        with page.expect_download(timeout=60_000) as dl:
            page.click(f'.plot-tools[data-plot="{plot}"] button:has-text("SVG")')
        assert dl.value.suggested_filename == f"{name}.svg"


def test_a_run_without_w2_pairs_skips_those_figures_and_says_so(eval_dir, tmp_path):
    """One map per method (as the dashboard's two-room set): no W2 pairs, so no histogram or box
    plot (they would be empty), and a note says why."""
    s = json.loads((eval_dir / "summary.json").read_text())
    s["inter_pairs"] = {k: [] for k in s["inter_pairs"]}
    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").write_text(json.dumps(s))
    p = lsm("figure", run, "--only", "inter,boxplots,intra", "--format", "svg", "--out", tmp_path / "f")
    assert sorted(x.name for x in (tmp_path / "f").iterdir()) == ["intra_ratios.svg", "intra_ratios.tex",
                                                                  "intra_ratios.txt"]
    assert "no inter-map W2 pairs" in p.stdout
