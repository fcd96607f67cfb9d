"""The HTML report (app/templates/report.html.j2): rendered from a small summary dict, its tables
hold the run's numbers and every user-supplied string is escaped."""

from __future__ import annotations

import json
import re
from html.parser import HTMLParser

import plotly.graph_objects as go
import pytest

from app import figures as F
from app.report import MAP_COLUMNS, report_html

EVIL = "<script>alert('x')</script>"


def _summary() -> dict:
    maps = [
        {"map": "house00_vlmaps-sim_0.05", "scene": "house00", "method": "vlmaps-sim", "encoder": "minilm",
         "dim": 384, "cell_size": 0.05, "n_voxels": 212345, "dtype": "float16", "simulated": True,
         "query_encoder": "minilm"},
        {"map": "kitchen", "scene": EVIL, "method": "openscene", "encoder": "clip:ViT-L-14-336", "dim": 768,
         "cell_size": 0.123456, "n_voxels": 9, "dtype": "float32", "simulated": False, "query_encoder": None},
    ]
    summary = [
        {"method": "vlmaps-sim", "encoder": "minilm", "mode": "segmentation", "f1": 0.61234, "precision": 0.5,
         "recall": 0.74449, "iou": 0.44, "micro_f1": 0.7, "micro_iou": 0.538, "mean_ap": None, "n_rows": 34,
         "n_maps": 1, "n_nan_precision": 0, "n_nan_recall": 2},
        {"method": "openscene", "encoder": "clip:ViT-L-14-336", "mode": "vlmaps", "f1": 0.05, "precision": 0.031,
         "recall": 0.9864, "iou": 0.0316, "micro_f1": 0.0636, "micro_iou": 0.0328, "mean_ap": 0.2356,
         "n_rows": 68, "n_maps": 2, "n_nan_precision": 1, "n_nan_recall": 0},
    ]
    return {"maps": maps, "queryability_summary": summary, "versions": {"lsm_inspector": "0.1.0"},
            "options": {"preset": "paper", "modes": ["segmentation", "vlmaps"], "threshold": 0.25},
            "skipped": [f"label {EVIL}: no voxels in kitchen"]}


class _Page(HTMLParser):
    """The text of every table cell (by table), of every h2, li, title and pre, and the inline scripts."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.tables: list[list[list[str]]] = []
        self.texts: dict[str, list[str]] = {"h2": [], "li": [], "title": [], "pre": []}
        self.scripts: list[str] = []
        self._cell: list[str] | None = None
        self._open: list[str] = []

    def handle_starttag(self, tag, attrs):
        self._open.append(tag)
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = []
        elif tag in self.texts:
            self.texts[tag].append("")
        elif tag == "script":
            self.scripts.append("")

    def handle_endtag(self, tag):
        if self._open and self._open[-1] == tag:
            self._open.pop()
        if tag in ("td", "th"):
            self.tables[-1][-1].append("".join(self._cell))
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)
        for tag in self._open:
            if tag in self.texts:
                self.texts[tag][-1] += data
        if self._open and self._open[-1] == "script":
            self.scripts[-1] += data


def _plot_data(page: str, div_id: str) -> list:
    """The traces plotly wrote for figure ``div_id`` (its Plotly.newPlot call)."""
    m = re.search(r'Plotly\.newPlot\(\s*"' + div_id + r'",\s*', page)
    assert m, f"no plot {div_id}"
    data, _ = json.JSONDecoder().raw_decode(page, m.end())
    return data


@pytest.fixture(scope="module")
def page() -> str:
    s = _summary()
    evil_fig = go.Figure(go.Box(y=[1.0, 2.0, 4.0], name=EVIL))
    evil_fig.update_layout(meta={"title": f"W2 of {EVIL}"})
    figs = {"table1": F.table_one(s["queryability_summary"], simulated=True), "w2_labels_1": evil_fig}
    return report_html(s, figs, simulated=True)


def test_maps_table_holds_every_number(page):
    p = _Page()
    p.feed(page)
    maps = p.tables[0]
    assert maps[0] == list(MAP_COLUMNS)
    assert maps[1] == ["house00_vlmaps-sim_0.05", "house00", "vlmaps-sim", "minilm", "384", "0.05", "212345",
                       "float16", "True", "minilm"]
    # floats to 4 significant digits, None empty, and the scene name as text (escaped in the source)
    assert maps[2] == ["kitchen", EVIL, "openscene", "clip:ViT-L-14-336", "768", "0.1235", "9", "float32", "False",
                       ""]
    assert len(maps) == 3 and len(p.tables) == 1


def test_table_one_numbers(page):
    (table,) = _plot_data(page, "fig_table1")
    cols = dict(zip(table["header"]["values"], table["cells"]["values"]))
    assert cols["method"] == ["vlmaps-sim", "openscene"]
    assert cols["F1"] == ["0.612", "0.050"] and cols["recall"] == ["0.744", "0.986"]
    assert cols["mean AP"] == ["n/a", "0.236"] and cols["rows (maps)"] == ["34 (1)", "68 (2)"]
    assert cols["NaN P / R"] == ["0 / 2", "1 / 0"]


def test_header_sections_and_simulated_notes(page):
    p = _Page()
    p.feed(page)
    assert p.texts["title"] == ["LSM Inspector report (SIMULATED maps)"]
    assert "<p>2 maps, preset <b>paper</b>, modes segmentation, vlmaps; lsm-inspector 0.1.0</p>" in page
    h2 = p.texts["h2"]
    assert h2[0] == "Maps[simulated maps]" and h2[1].startswith("Table I: queryability")
    assert h2[1].endswith("[simulated maps]") and h2[2:] == [f"W2 of {EVIL}[simulated maps]",
                                                            "Options and versions[simulated maps]"]
    assert page.count("<div class='sim'>") == 2 and F.SIM_NOTE in page
    assert re.search(r"<nav><a href='#maps'>Maps</a><a href='#table1'>Table I</a><a href='#w2_labels_1'>w2 labels 1"
                     r"</a><a href='#options'>Options</a></nav>", page)
    assert [json.loads(t) for t in p.texts["pre"]] == [_summary()["options"], _summary()["versions"]]
    assert "<code>figures/w2_labels_1.svg</code>" in page


def test_user_strings_are_escaped(page):
    # no raw EVIL anywhere: the scene (table cell), the figure title (h2), the skipped entry (li) are
    # escaped by the template; the trace name inside plotly's JSON by plotly
    assert "<script>alert" not in page
    p = _Page()
    p.feed(page)
    assert p.texts["li"] == [f"label {EVIL}: no voxels in kitchen"]
    assert f"W2 of {EVIL}[simulated maps]" in p.texts["h2"]
    (box,) = _plot_data(page, "fig_w2_labels_1")
    assert box["name"] == EVIL
    # the page's scripts are plotly.js and the two figures, nothing injected
    assert len(p.scripts) == 3


def test_not_simulated_has_no_notes():
    s = _summary()
    page = report_html(s, {"table1": F.table_one(s["queryability_summary"])}, simulated=False)
    assert "class='sim'" not in page and "[simulated maps]" not in page
    assert "<title>LSM Inspector report</title>" in page


def test_resolution_figures_units_methods_and_coinciding_lines():
    """Map size in Gbit; methods neither orange nor blue (match / non-match), each its own marker
    and line style; two methods with the same sizes stay visible and the legend says they coincide;
    the F1 axis starts at 0; the Table I image has room for every row."""
    rows = [{"method": m, "encoder": "minilm", "cell_size": c, "mode": "segmentation", "n_maps": 2, "n_voxels": 1000,
             "map_gb": 0.2 / c, "f1": 0.3 + 0.1 * k + c, "source": "built"}
            for k, m in enumerate(("openscene-sim", "vlmaps-sim")) for c in (0.1, 0.2)]
    size = F.map_size_vs_cell_size(rows)
    assert size.layout.yaxis.title.text == "mean map size (Gbit)" and size.layout.yaxis.type == "log"
    a, b = size.data
    assert a.name == "openscene-sim (minilm)" and b.name == "vlmaps-sim (minilm), coincides with openscene-sim"
    assert a.line.color != b.line.color and a.line.dash != b.line.dash and a.marker.symbol != b.marker.symbol
    assert a.line.width > b.line.width  # the first drawn wider underneath
    assert not {a.line.color, b.line.color} & {F.MATCH, F.NON_MATCH}
    f1 = F.f1_vs_cell_size(rows)
    assert tuple(f1.layout.yaxis.range) == (0, 1.02) and "coincides" not in f1.data[1].name
    summary = [{"method": f"m{i}", "encoder": "e", "mode": "segmentation", "n_rows": 1, "n_maps": 1}
               for i in range(12)]
    t = F.table_one(summary, simulated=True)
    m = t.layout.margin
    assert t.layout.height - m.t - m.b >= 60 + 26 * len(summary)  # header + every row
