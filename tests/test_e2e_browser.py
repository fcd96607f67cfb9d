"""The page end to end in headless Chromium (Playwright): widgets, the proxied viser view, the API, the CLI.

A real dashboard (uvicorn + viser) serves a small labelled room map (about 10k voxels). Every
test opens its own browser context and page (tests/_browser.py), so each is a fresh tab with its
own session and no test depends on another's order. The page is driven like a user would: type
a query, watch the 3D view being recoloured, change the mode and the threshold, click a
per-class row, click a voxel, shift-drag a box, export, compare two maps, open a shared link.
Screenshots of each state go to tests/artifacts/.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from _browser import browser, dash, maps, page, schema, tabs  # noqa: F401 - pytest fixtures
from _browser import (
    ARTIFACTS, BLUE, C, ORANGE, call, camera_preset, direct, download, last_query, lsm_query_json, near,
    orange_spot, recoloured, rerun_with, session, set_slider, shot, shown_matches, submit_query, view_pixels,
    wait_pixels,
)

pytestmark = [pytest.mark.browser, pytest.mark.timeout(600)]


# ------------------------------------------------------------------------------------------ the page
def test_page_loads_with_widgets_from_the_schema(page, dash, schema):
    shot(page, "01_loaded")
    assert page.title() == "LSM Inspector"
    opts = page.eval_on_selector_all("#map-select option", "els => els.map(e => e.value)")
    assert opts == ["room01_sim-a", "room01_sim-b"]
    assert "room-sim-a" in page.inner_text("#map-select")
    assert page.is_visible("#sim-badge")  # simulated maps say so
    assert "voxel" in page.inner_text("#legend").lower()  # before a query: voxel colours
    # the tab is its own session, and its viewer is that session's
    assert page.get_attribute("#viewer", "src") == f"/viewer/s/{page.sid}/?hideViserLogo"
    s = session(dash, page)
    assert s["id"] == page.sid and s["query"] is None and s["viewer_clients"] >= 1
    # the mode picker and every option widget come from the schema
    q = schema["query"]
    assert page.eval_on_selector_all("#mode option", "els => els.map(e => e.value)") == [m["name"] for m in q["modes"]]
    assert page.input_value("#mode") == q["default_mode"]
    kinds = {"choice": "SELECT/", "bool": "INPUT/checkbox", "texts": "INPUT/text"}
    for o in q["options"]:
        got = page.eval_on_selector(f'[data-option="{o["name"]}"]', "e => e.tagName + '/' + (e.type || '')")
        movable = any(m["movable"] == o["name"] for m in q["modes"])
        want = kinds.get(o["type"], "INPUT/range" if movable else "INPUT/number")
        assert got.startswith(want), (o["name"], got, want)
    for m in q["modes"]:
        page.select_option("#mode", m["name"])
        for o in q["options"]:
            shown = page.is_visible(f'[data-option="{o["name"]}"]')
            assert shown == (o["name"] in m["options"]), (m["name"], o["name"], shown)
        assert page.inner_text("#mode-hint") == m["help"]
    assert page.eval_on_selector_all("#colour-by button", "els => els.map(e => e.dataset.v)") == schema["colour_modes"]
    # the page's colours are the one palette of app/viewer/colours.py
    names = {"match": C.MATCH, "non-match": C.NON_MATCH, "tp": C.TP, "fp": C.FP, "fn": C.FN, "tn": C.TN}
    css = page.evaluate("names => Object.fromEntries(names.map(k => [k, getComputedStyle(document.documentElement)"
                        ".getPropertyValue('--' + k).trim()]))", list(names))
    assert css == {k: C.hex_of(v) for k, v in names.items()}
    assert page.eval_on_selector_all("#cut-mode option", "els => els.map(e => e.value)") == schema["cut_modes"]


def test_page_shows_a_new_mode_without_editing_it(tabs, schema):
    """A mode registered in backend.query appears in the page with its options (index.html lists none)."""
    from backend.query import QueryMode, Scored, register_mode, unregister_mode

    from backend.encoders import embed_texts

    def compute(m, text, encoder, p, cache):
        s = m.cosine(embed_texts(encoder, [text], "none")[0])
        return Scored(s, s >= p.cutoff)

    register_mode(QueryMode("e2e-demo", "E2E demo", "a temporary mode of the browser test", options=("cutoff",),
                            score_name="cosine similarity", compute=compute))
    try:
        pg = tabs(viewer=False)
        assert "e2e-demo" in pg.eval_on_selector_all("#mode option", "els => els.map(e => e.value)")
        pg.select_option("#mode", "e2e-demo")
        assert pg.is_visible('[data-option="cutoff"]') and not pg.is_visible('[data-option="threshold"]')
        assert pg.inner_text("#mode-hint") == "a temporary mode of the browser test"
    finally:
        unregister_mode("e2e-demo")


def test_query_recolours_view_and_matches_cli(page, dash, maps, schema):
    r = submit_query(page, "sofa")
    camera_preset(page, "top")
    img = wait_pixels(page, recoloured())
    shot(page, "02_query_sofa")
    mode = schema["query"]["default_mode"]
    cli = lsm_query_json(maps[0], "sofa", "--mode", mode)
    assert r["query"]["mode"] == mode
    assert shown_matches(page) == cli["n_matches"] == r["slots"][0]["n_matches"]
    assert page.inner_text("#n-matches").replace(",", "") == str(cli["n_matches"])
    assert page.inner_text("[data-metric=f1]") == f"{cli['metrics']['f1']:.3f}"  # the metrics card = the CLI
    # the 3D view really is orange + blue, the orange a minority as in the mask (7% of the voxels;
    # projected area, so loose)
    frac = near(img, ORANGE) / max(1, near(img, ORANGE) + near(img, BLUE))
    assert near(img, ORANGE) >= 200 and frac < 0.5, frac
    page.wait_for_function("document.querySelector('#pr-plot').data && document.querySelector('#hist-plot').data")
    # the request went to this tab's session
    assert session(dash, page)["query"]["text"] == "sofa"


def test_threshold_slider_moves_the_mask(page, maps):
    submit_query(page, "sofa")
    rerun_with(page, lambda: page.select_option("#mode", "threshold"))
    _, res, _ = direct(maps[0], "sofa", mode="threshold", threshold=0.25)
    assert shown_matches(page) == res.n_matches
    camera_preset(page, "top")
    n_orange = near(wait_pixels(page, recoloured()), ORANGE)
    for v in (0.3, 0.35):
        set_slider(page, "threshold", v)
        want = int((res.scores >= v).sum())
        assert 0 < want < res.n_matches
        page.wait_for_function(f"document.querySelector('#n-matches').dataset.n === '{want}'", timeout=30_000)
    assert page.inner_text('[data-output="threshold"]') == "0.350"
    assert "threshold=0.35" in page.evaluate("window.LSM.linkString()")
    wait_pixels(page, lambda img: 20 <= near(img, ORANGE) < 0.8 * n_orange, what="fewer matches")  # the view follows
    shot(page, "03_threshold_0.35")


def test_mask_warning_when_most_of_the_map_matches(page):
    submit_query(page, "sofa")
    rerun_with(page, lambda: page.select_option("#mode", "threshold"))
    assert page.is_hidden("#mask-warning")
    set_slider(page, "threshold", -1)
    page.wait_for_selector("#mask-warning:not(.hidden)", timeout=30_000)
    text = page.inner_text("#mask-warning")
    assert "covers" in text and "%" in text, text
    assert last_query(page)["slots"][0]["warning"]
    shot(page, "04_mask_warning")
    set_slider(page, "threshold", 0.6)
    page.wait_for_selector("#mask-warning.hidden", state="attached", timeout=30_000)


def test_per_class_row_queries_label(page, maps, schema):
    submit_query(page, "sofa")
    page.wait_for_selector("#classes-table tbody tr[data-label=bed]", timeout=120_000)
    shot(page, "05_per_class_table")
    headers = page.eval_on_selector_all("#classes-table thead th", "els => els.map(e => e.textContent)")
    assert headers[:3] == ["label", "GT voxels", "matched"]
    page.click("#classes-table thead th[data-k=n_true]")  # sorting by a column reorders the rows
    assert page.get_attribute("#classes-table tbody tr:first-child", "data-label") == "wall"
    r = rerun_with(page, lambda: page.click("#classes-table tbody tr[data-label=bed]"))
    assert page.input_value("#query-text") == "bed"
    _, res, _ = direct(maps[0], "bed", mode=schema["query"]["default_mode"])
    assert r["slots"][0]["gt_labels"] == ["bed"] and shown_matches(page) == res.n_matches
    page.wait_for_selector("#classes-table tbody tr.current[data-label=bed]")


def test_pick_voxel(page, dash):
    submit_query(page, "sofa")
    camera_preset(page, "top")
    before = near(view_pixels(page), C.HIGHLIGHT, tol=30)
    box = page.locator("#viewer").bounding_box()
    page.mouse.click(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.55)
    page.wait_for_function("document.querySelector('#voxel-info').dataset.row", timeout=30_000)
    row = int(page.get_attribute("#voxel-info", "data-row"))
    got = call(dash, page, "GET", "/api/pick").json()  # this session's last pick
    assert got["hit"]
    last = got["voxel"]
    assert last["row"] == row
    info = page.inner_text("#voxel-info")
    assert last["label"].replace("_", " ") in info and "nearest labels" in info and "sim" in info
    assert len(last["nearest_labels"]) == 5
    # the instance is highlighted in the scene
    wait_pixels(page, lambda img: near(img, C.HIGHLIGHT, tol=30) > before + 20, what="highlight")
    shot(page, "06_pick_voxel")


def test_box_select(page, dash):
    submit_query(page, "sofa")
    box = page.locator("#viewer").bounding_box()
    x0, y0 = box["x"] + box["width"] * 0.35, box["y"] + box["height"] * 0.35
    page.keyboard.down("Shift")
    page.mouse.move(x0, y0)
    page.mouse.down()
    for k in range(1, 9):
        page.mouse.move(x0 + k * box["width"] * 0.03, y0 + k * box["height"] * 0.03)
        time.sleep(0.1)
    page.mouse.up()
    page.keyboard.up("Shift")
    page.wait_for_selector("#selection-info:not(.hidden)", timeout=30_000)
    sel = call(dash, page, "GET", "/api/selection").json()
    assert sel["n_selected"] > 0
    assert f"{sel['n_selected']:,}" in page.inner_text("#selection-info")
    time.sleep(1.0)
    shot(page, "07_box_selection")
    page.click("#clear-sel")
    page.wait_for_selector("#selection-info.hidden", state="attached")
    sel = call(dash, page, "GET", "/api/selection").json()
    assert not sel or not sel.get("n_selected")


def test_exports(page, dash):
    from PIL import Image

    r = submit_query(page, "sofa")
    camera_preset(page, "oblique")
    seen = wait_pixels(page, recoloured())
    path = download(page, "[data-export=png]")
    img = Image.open(path)
    img.load()
    frame = page.locator("#viewer").bounding_box()
    assert img.format == "PNG"
    assert abs(img.width - frame["width"]) <= 1 and abs(img.height - frame["height"]) <= 1, (img.size, frame)
    a = np.asarray(img.convert("RGB")).astype(int)
    assert len(np.unique(a.reshape(-1, 3), axis=0)) > 20  # not blank
    assert near(a, ORANGE) > 100 and near(a, BLUE) > 100  # it shows the view, matches and non-matches
    (n_png, c_png), (n_seen, c_seen) = orange_spot(a), orange_spot(seen)
    assert np.abs(c_png - c_seen).max() < 0.08 and 0.5 < n_png / max(n_seen, 1) < 2, (c_png, c_seen, n_png, n_seen)
    ARTIFACTS.mkdir(exist_ok=True)
    img.save(ARTIFACTS / "08_export_view.png")
    ply = download(page, "[data-export=ply]").read_bytes()
    head = ply[: ply.index(b"end_header")].decode()
    assert f"element vertex {r['slots'][0]['n_voxels']}" in head
    csv_text = download(page, "[data-export=csv]").read_text()
    assert "sofa" in csv_text and str(r["slots"][0]["n_matches"]) in csv_text
    js = json.loads(download(page, "[data-export=json]").read_text())
    assert "sofa" in json.dumps(js) and str(r["slots"][0]["n_matches"]) in json.dumps(js)


def test_colour_modes(page):
    submit_query(page, "sofa")
    camera_preset(page, "top")
    page.click("#colour-by button[data-v=score]")
    page.wait_for_function("document.querySelector('#legend').dataset.colourBy === 'score'")
    assert page.is_visible("#legend .cbar") and page.is_visible("#score-range")
    time.sleep(1.5)
    shot(page, "09_colour_score")
    page.click("#colour-by button[data-v=confusion]")
    page.wait_for_function("document.querySelector('#legend').dataset.colourBy === 'confusion'")
    wait_pixels(page, lambda img: near(img, C.TP) > 50, what="TP green")
    shot(page, "10_colour_confusion")
    page.click("#colour-by button[data-v=match]")
    page.wait_for_function("document.querySelector('#legend').dataset.colourBy === 'match'")
    wait_pixels(page, recoloured())
    assert "col=match" in page.evaluate("window.LSM.linkString()")


@pytest.mark.parametrize("final", ["match", "score"])
def test_colour_race_latest_request_wins(page, dash, final):
    """Quick clicks (score, fixed range, match): toolbar, legend and the server end on the last one."""
    submit_query(page, "sofa")
    clicks = ["document.querySelector('#colour-by button[data-v=score]').click()",
              "(() => { const s = document.querySelector('#score-range'); s.value = 'fixed';"
              " s.dispatchEvent(new Event('change', {bubbles: true})); })()",
              "document.querySelector('#colour-by button[data-v=match]').click()"]
    if final == "score":
        clicks = clicks[2:] + clicks[:2]
    page.evaluate("() => { " + "; ".join(clicks) + "; }")  # in one go: the requests overlap
    page.wait_for_function("document.body.dataset.colourState === 'idle'", timeout=30_000)
    toolbar = page.get_attribute("#colour-by button.on", "data-v")
    legend = page.get_attribute("#legend", "data-colour-by")
    server = session(dash, page)["colour_by"]
    assert toolbar == legend == server == final, (toolbar, legend, server)
    if final == "score":
        assert page.is_visible("#legend .cbar") and session(dash, page)["score_range"] == "fixed"


def test_compare_two_maps(page, maps, schema):
    submit_query(page, "bed")
    page.select_option("#compare-select", "room01_sim-b")
    page.wait_for_function("window.LSM.UI.lastQuery && window.LSM.UI.lastQuery.slots.length === 2", timeout=60_000)
    r = last_query(page)
    _, res, _ = direct(maps[1], "bed", mode=schema["query"]["default_mode"])
    assert r["slots"][1]["n_matches"] == res.n_matches
    wait_pixels(page, recoloured())
    assert page.locator("#metrics-body .slotname").count() == 2
    assert "cmp=room01_sim-b" in page.evaluate("window.LSM.linkString()")
    shot(page, "11_compare")
    page.select_option("#compare-select", "")
    page.wait_for_function("window.LSM.UI.lastQuery.slots.length === 1", timeout=60_000)


def test_distinctness_panels(page):
    """The eval runs in the background once for every tab; its panels appear when it is done."""
    page.wait_for_function("document.querySelector('#intra-plot').data && document.querySelector('#res-plot').data",
                           timeout=240_000)
    assert "lsm eval result" in page.inner_text("#eval-sub")
    assert "two or more maps" in page.inner_text("#w2-plot")  # one map per method: no W2 pairs, says why
    shot(page, "12_distinctness_panels")


# ------------------------------------------------------------------------------------------ links
def other_value(o: dict):
    """A valid value of option ``o`` that is not its default."""
    if o["type"] == "choice":
        return next(c for c in o["choices"] if c != o["default"])
    if o["type"] == "bool":
        return not o["default"]
    if o["type"] == "texts":
        return ["chair", "lamp"]
    lo = o.get("min", o.get("min_exclusive", -1e9))
    hi = o.get("max", o.get("max_exclusive", 1e9))
    step = o.get("step", 0.01)
    v = round(o["default"] + 20 * step, 6)
    return v if lo < v < hi else round(o["default"] - 20 * step, 6)


def set_widget(pg, o: dict, v) -> None:
    sel = f'[data-option="{o["name"]}"]'
    if o["type"] == "choice":
        pg.select_option(sel, v)
    elif o["type"] == "bool":
        pg.set_checked(sel, bool(v))
    elif o["type"] == "texts":
        pg.fill(sel, ", ".join(v))
        pg.dispatch_event(sel, "change")
    elif pg.get_attribute(sel, "type") == "range":
        set_slider(pg, o["name"], v)
    else:
        pg.fill(sel, str(v))
        pg.dispatch_event(sel, "change")


def test_link_round_trips_every_option_of_every_mode(tabs, dash, schema):
    """For each mode: every option it lists set away from its default in the page, the link
    opened in a new tab: the widgets, the new session's query and the link are the same."""
    q = schema["query"]
    options = {o["name"]: o for o in q["options"]}
    for k, mode in enumerate(q["modes"]):
        a = tabs(viewer=False)
        a.select_option("#mode", mode["name"])
        want = {name: other_value(options[name]) for name in mode["options"]}
        for name, v in want.items():
            set_widget(a, options[name], v)
        if k == 0:  # ground truth, colouring and a height cut ride along once
            a.click("#gt-mode button[data-v=labels]")
            a.check('#gt-labels input[value="sofa"]')
            a.check('#gt-labels input[value="chair"]')
            a.check('[data-option="gt.include_void"]')
            a.select_option("#cut-mode", "height")
            a.wait_for_function("window.LSM.UI.cut && window.LSM.UI.cut.mode === 'height'")
        submit_query(a, "sofa")
        if k == 0:
            a.click("#colour-by button[data-v=score]")
            a.wait_for_function("document.querySelector('#legend').dataset.colourBy === 'score'")
        link = a.evaluate("window.LSM.linkString()")
        values_a = json.loads(a.evaluate("JSON.stringify(window.LSM.UI.values)"))
        for name, v in want.items():
            assert values_a[name] == v, (mode["name"], name, values_a[name], v)
            assert name + "=" in link, (name, link)
        b = tabs(link, viewer=False)
        b.wait_for_function("document.body.dataset.queryState === 'done'", timeout=60_000)
        assert b.sid != a.sid
        values_b = json.loads(b.evaluate("JSON.stringify(window.LSM.UI.values)"))
        assert values_b == values_a, mode["name"]
        assert b.input_value("#mode") == mode["name"] and b.input_value("#query-text") == "sofa"
        for name, v in want.items():  # the widgets show them
            o, sel = options[name], f'[data-option="{name}"]'
            if o["type"] == "bool":
                assert b.is_checked(sel) == v
            elif o["type"] == "texts":
                assert [s.strip() for s in b.input_value(sel).split(",")] == v
            elif o["type"] == "float":
                assert float(b.input_value(sel)) == pytest.approx(v)
            else:
                assert b.input_value(sel) == v
        sa, sb = session(dash, a), session(dash, b)
        assert sb["query"] == sa["query"] and sb["query"]["mode"] == mode["name"], (sa["query"], sb["query"])
        assert sb["gt"] == sa["gt"]
        assert sb["cut"]["mode"] == sa["cut"]["mode"] and sb["colour_by"] == sa["colour_by"]
        if k == 0:
            assert sb["gt"]["mode"] == "labels" and sorted(sb["gt"]["labels"]) == ["chair", "sofa"]
            assert sb["gt"]["include_void"] is True and sb["colour_by"] == "score"
            assert sb["cut"]["mode"] == "height" and sb["cut"]["z"] == pytest.approx(sa["cut"]["z"], abs=0.01)
        else:  # the relevancy cut-off and the height cut are separate keys: no cut rides along
            assert sb["cut"]["mode"] == "auto", sb["cut"]
        no_cam = lambda s: "&".join(kv for kv in s.split("&") if not kv.startswith("cam="))  # noqa: E731
        assert no_cam(b.evaluate("window.LSM.linkString()")) == no_cam(link)  # (the camera as the viewer reports it)
