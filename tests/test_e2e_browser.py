"""End to end in headless Chromium (Playwright): the page, the proxied viser view, the API, the CLI.

One real dashboard (uvicorn + viser) serves a small labelled room map (about 10k voxels). Every
test opens its own browser context and page, so each is a fresh tab with its own session and no
test depends on another's order. The page is driven like a user would: type a query, watch the
3D view being recoloured, change the mode and the threshold, click a per-class row, click a voxel,
shift-drag a box, export, compare two maps, open a shared link, follow another tab.
Screenshots of each state go to tests/artifacts/.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from _server import CHROMIUM_ARGS, make_room_set, running_dashboard
from app.viewer import colours as C

pytestmark = [pytest.mark.browser, pytest.mark.timeout(600)]

ARTIFACTS = Path(__file__).parent / "artifacts"
CHROMIUM = "/usr/bin/chromium"
ORANGE, BLUE = np.array(C.MATCH), np.array(C.NON_MATCH)
VIEWPORT = {"width": 1500, "height": 940}
# overlays on the 3D view (legend, match count, ...) hidden while its pixels are read
SHOT_CSS = "body.lsm-shot .legend, body.lsm-shot .match-box, body.lsm-shot .view-help, " \
           "body.lsm-shot .mask-warning, body.lsm-shot .busy { visibility: hidden !important; }"

if not os.path.exists(CHROMIUM):  # pragma: no cover
    pytest.skip("needs Debian's chromium at /usr/bin/chromium", allow_module_level=True)


# ------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    return make_room_set(tmp_path_factory.mktemp("maps"))


@pytest.fixture(scope="module")
def dash(maps, tmp_path_factory):
    with running_dashboard([maps[0].parent], export_dir=tmp_path_factory.mktemp("exports"),
                           eval_options={"modes": ("threshold",), "resolutions": (0.2,)}) as d:
        yield d


@pytest.fixture(scope="module")
def schema(dash):
    r = httpx.get(dash.url + "api/schema", timeout=30)
    assert r.status_code == 200, r.text
    return r.json()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def tabs(browser, dash):
    """Open tabs (each its own browser context, so its own session); closed after the test."""
    opened = []

    def open_tab(link: str = "", *, viewer: bool = True):
        ctx = browser.new_context(viewport=VIEWPORT, accept_downloads=True)
        pg = ctx.new_page()
        opened.append((ctx, pg))
        pg.errors = []  # type: ignore[attr-defined]
        pg.on("pageerror", lambda e: pg.errors.append(str(e)))
        pg.goto(dash.url + (("#" + link) if link else ""))
        ready(pg, dash, viewer=viewer)
        return pg

    yield open_tab
    errors = [e for _, pg in opened for e in pg.errors]
    for ctx, _ in opened:
        ctx.close()
    assert not errors, errors


@pytest.fixture
def page(tabs):
    return tabs()


def ready(pg, dash, *, viewer: bool = True) -> None:
    """Wait until the page started up (encoder loaded) and, with ``viewer``, its 3D view connected."""
    pg.wait_for_function("document.body.dataset.ready === '1' && "
                         "document.querySelector('#encoder-badge').classList.contains('ready')", timeout=120_000)
    pg.sid = pg.evaluate("window.LSM.sid")  # type: ignore[attr-defined]
    pg.add_style_tag(content=SHOT_CSS)
    if viewer:
        t0 = time.time()
        while session(dash, pg)["viewer_clients"] < 1:
            assert time.time() - t0 < 60, "the session's viser view never connected"
            time.sleep(0.3)
        _dismiss_viewer_notice(pg)


def _dismiss_viewer_notice(pg) -> None:
    """Headless Chromium renders WebGL in software and viser says so in a notice: hide it."""
    frame = pg.locator("#viewer").element_handle().content_frame()
    frame.wait_for_load_state()
    frame.add_style_tag(content='[class*="mantine-Notification"] { display: none !important; }')


# ------------------------------------------------------------------------------------------ helpers
def call(dash, pg_or_sid, method: str, path: str, body=None) -> httpx.Response:
    """An API request as the tab's session (its X-LSM-Session header)."""
    sid = pg_or_sid if isinstance(pg_or_sid, str) else pg_or_sid.sid
    return httpx.request(method, dash.url + path.lstrip("/"), json=body, headers={"X-LSM-Session": sid}, timeout=120)


def session(dash, pg) -> dict:
    r = call(dash, pg, "GET", "/api/session")
    assert r.status_code == 200, r.text
    return r.json()


def shot(pg, name: str) -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    pg.screenshot(path=str(path), full_page=True)
    return path


def view_pixels(pg) -> np.ndarray:
    """The 3D view as the user sees it, without the page's overlays on it."""
    from PIL import Image

    pg.evaluate("document.body.classList.add('lsm-shot')")
    try:
        png = pg.locator("#viewer").screenshot()
    finally:
        pg.evaluate("document.body.classList.remove('lsm-shot')")
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def near_mask(img: np.ndarray, colour, tol: int = 18) -> np.ndarray:
    return np.abs(img - np.asarray(colour)).max(axis=2) <= tol


def near(img: np.ndarray, colour, tol: int = 18) -> int:
    return int(near_mask(img, colour, tol).sum())


def comparable(img: np.ndarray) -> np.ndarray:
    """Pixels of a view image outside the regions an export draws on (title bar, legend box)."""
    h, w = img.shape[:2]
    keep = np.ones((h, w), bool)
    keep[: int(0.15 * h)] = False
    keep[int(0.7 * h):, : int(0.4 * w)] = False
    return keep


def orange_spot(img: np.ndarray) -> tuple[int, np.ndarray]:
    """(count, centre as fractions of width and height) of the orange (match) pixels."""
    m = near_mask(img, ORANGE) & comparable(img)
    ys, xs = np.nonzero(m)
    if not len(xs):
        return 0, np.array([np.nan, np.nan])
    return len(xs), np.array([xs.mean() / img.shape[1], ys.mean() / img.shape[0]])


def wait_pixels(pg, ok, *, timeout: float = 30.0, what: str = "view") -> np.ndarray:
    """Screenshots of the 3D view until ``ok(img)``; the image."""
    t0 = time.time()
    while True:
        img = view_pixels(pg)
        if ok(img):
            return img
        assert time.time() - t0 < timeout, f"{what}: orange {near(img, ORANGE)}, blue {near(img, BLUE)}"
        time.sleep(0.3)


def recoloured(min_orange: int = 200):
    return lambda img: near(img, ORANGE) >= min_orange and near(img, BLUE) >= min_orange


def last_query(pg) -> dict:
    return json.loads(pg.evaluate("JSON.stringify(window.LSM.UI.lastQuery)"))


def submit_query(pg, text: str) -> dict:
    pg.evaluate("document.body.dataset.queryState = 'submitted'")
    pg.fill("#query-text", text)
    pg.press("#query-text", "Enter")
    pg.wait_for_function("document.body.dataset.queryState === 'done'", timeout=60_000)
    return last_query(pg)


def rerun_with(pg, action) -> dict:
    """Do ``action()`` (a control change that re-runs the query) and wait for its result."""
    pg.evaluate("document.body.dataset.queryState = 'submitted'")
    action()
    pg.wait_for_function("document.body.dataset.queryState === 'done'", timeout=60_000)
    return last_query(pg)


def shown_matches(pg) -> int:
    return int(pg.get_attribute("#n-matches", "data-n"))


def set_slider(pg, name: str, v: float) -> None:
    pg.evaluate("([n, v]) => { const s = document.querySelector(`[data-option=\"${n}\"]`); s.value = v;"
                " s.dispatchEvent(new Event('input', {bubbles: true})); }", [name, v])


def camera_preset(pg, preset: str) -> None:
    pg.click(f"[data-cam={preset}]")
    time.sleep(2.0)


def lsm_query_json(map_path: Path, text: str, *args: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "app.cli", "query", str(map_path), text, "--json", *args],
                         capture_output=True, text=True, timeout=180, env={**os.environ, "HF_HUB_OFFLINE": "1"},
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def direct(map_path, text, **kw):
    """The query run by the library itself: (map, QueryResult, metrics against the default truth)."""
    from backend.encoders import get_encoder
    from backend.io import read_map
    from backend.metrics.queryability import confusion_metrics
    from backend.query import QueryParams, resolve_truth, run

    m = read_map(map_path)
    res = run(m, QueryParams(text=text, **kw), get_encoder("minilm"))
    t = resolve_truth(m, text)
    return m, res, (confusion_metrics(res.mask, t.truth, t.evaluated) if t is not None else None)


def download(pg, selector: str) -> Path:
    with pg.expect_download(timeout=60_000) as dl:
        pg.click(selector)
    return Path(dl.value.path())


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


def test_reload_restores_and_a_new_tab_starts_from_defaults(tabs, dash, schema):
    a = tabs()
    submit_query(a, "bed")
    rerun_with(a, lambda: a.select_option("#mode", "threshold"))
    set_slider(a, "threshold", 0.5)
    a.wait_for_function("window.LSM.UI.lastQuery.query.threshold === 0.5")
    n = shown_matches(a)
    a.select_option("#cut-mode", "none")
    a.wait_for_function("window.LSM.UI.cut && window.LSM.UI.cut.mode === 'none'")
    old_sid = a.sid
    a.reload()
    ready(a, dash)
    a.wait_for_function("document.body.dataset.queryState === 'done'", timeout=60_000)
    assert a.sid != old_sid  # a fresh session, restored from the link
    assert a.input_value("#query-text") == "bed" and a.input_value("#mode") == "threshold"
    assert shown_matches(a) == n and a.inner_text('[data-output="threshold"]') == "0.500"
    s = session(dash, a)
    assert s["query"]["threshold"] == 0.5 and s["cut"]["mode"] == "none"
    # a new tab in the same browser: the defaults, never the other tab's state
    fresh = a.context.new_page()
    fresh.goto(dash.url)
    ready(fresh, dash, viewer=False)
    assert fresh.sid not in (a.sid, old_sid)
    assert fresh.input_value("#query-text") == "" and fresh.input_value("#mode") == schema["query"]["default_mode"]
    s = session(dash, fresh)
    assert s["query"] is None and s["cut"]["mode"] != "none"
    fresh.close()


# ------------------------------------------------------------------------------------------ sessions
def test_two_tabs_at_once_each_see_and_export_their_own_query(tabs, dash, maps, schema):
    """Two browser contexts query different things at the same time: each one's 3D view, metrics
    and exported PNG are its own; swapping the queries swaps the pictures."""
    mode = schema["query"]["default_mode"]
    a, b = tabs(), tabs()
    for pg in (a, b):
        camera_preset(pg, "top")

    def both(text_a: str, text_b: str):
        for pg, text in ((a, text_a), (b, text_b)):
            pg.evaluate("document.body.dataset.queryState = 'submitted'")
            pg.fill("#query-text", text)
        a.press("#query-text", "Enter")
        b.press("#query-text", "Enter")  # the two queries run at the same time
        for pg in (a, b):
            pg.wait_for_function("document.body.dataset.queryState === 'done'", timeout=60_000)
        out = {}
        for pg, text in ((a, text_a), (b, text_b)):
            _, res, met = direct(maps[0], text, mode=mode)
            assert shown_matches(pg) == res.n_matches, text
            assert pg.inner_text("[data-metric=f1]") == f"{met['f1']:.3f}", text
            assert pg.input_value("#query-text") == text and session(dash, pg)["query"]["text"] == text
            img = wait_pixels(pg, recoloured(50), what=text)
            time.sleep(1.0)
            img = view_pixels(pg)
            frame = pg.locator("#viewer").bounding_box()
            r = call(dash, pg, "GET", f"/api/export/view.png?width={int(frame['width'])}&height={int(frame['height'])}")
            assert r.status_code == 200, r.text
            from PIL import Image

            png = np.asarray(Image.open(io.BytesIO(r.content)).convert("RGB")).astype(int)
            mj = call(dash, pg, "GET", "/api/export/metrics.json").json()
            assert text in json.dumps(mj) and str(res.n_matches) in json.dumps(mj)
            out[text] = (orange_spot(img), orange_spot(png))
            Image.fromarray(img.astype(np.uint8)).save(ARTIFACTS / f"13_two_tabs_{text}_{pg.sid[:6]}.png")
        return out

    ARTIFACTS.mkdir(exist_ok=True)
    first = both("sofa", "bed")
    for text, ((n_img, c_img), (n_png, c_png)) in first.items():
        assert n_img > 50 and n_png > 50, text
        assert np.abs(c_img - c_png).max() < 0.08, (text, c_img, c_png)  # the export is this tab's view
    (_, c_sofa), _ = first["sofa"]
    (_, c_bed), _ = first["bed"]
    assert np.abs(c_sofa - c_bed).max() > 0.15, (c_sofa, c_bed)  # the two views differ where the objects differ
    second = both("bed", "sofa")  # swap: each tab now shows what the other showed
    for text in ("sofa", "bed"):
        (n1, c1), _ = first[text]
        (n2, c2), _ = second[text]
        assert np.abs(c1 - c2).max() < 0.05 and 0.7 < n2 / n1 < 1.4, (text, c1, c2, n1, n2)


def test_follower_mirrors_the_presenter_within_a_second(tabs, dash):
    p, f = tabs(), tabs()
    submit_query(p, "sofa")
    camera_preset(p, "top")
    f.click("#follow-btn")
    f.wait_for_selector(f'#follow-menu button[data-sid="{p.sid}"]', timeout=10_000)
    assert "sofa" in f.inner_text(f'#follow-menu button[data-sid="{p.sid}"]')
    f.click(f'#follow-menu button[data-sid="{p.sid}"]')
    f.wait_for_selector("#follow-banner:not(.hidden)")
    assert "following" in f.inner_text("#follow-banner") and "stop" in f.inner_text("#follow-banner")
    f.wait_for_function("document.querySelector('#query-text').value === 'sofa'", timeout=5_000)
    assert shown_matches(f) == shown_matches(p)
    assert f.inner_text("[data-metric=f1]") == p.inner_text("[data-metric=f1]")
    # read-only: the controls are disabled and the server refuses changes
    for sel in ("#run-btn", "#mode", "#query-text", "#colour-by button[data-v=score]", "[data-cam=top]", "#map-select"):
        assert f.is_disabled(sel), sel
    assert f.is_enabled("#follow-stop") and f.is_enabled("[data-export=png]")
    r = call(dash, f, "POST", "/api/query", {"text": "bed"})
    assert r.status_code == 409 and r.json()["field"] == "follow"
    p_img = wait_pixels(p, recoloured(50))
    spot = orange_spot(p_img)[1]
    f_img = wait_pixels(f, lambda img: np.abs(orange_spot(img)[1] - spot).max() < 0.05, what="follower")
    # the presenter queries something else: the follower shows it within a second
    p.evaluate("document.body.dataset.queryState = 'submitted'")
    p.fill("#query-text", "bed")
    p.press("#query-text", "Enter")
    p.wait_for_function("document.body.dataset.queryState === 'done'", timeout=60_000, polling=20)
    t0 = time.time()
    n = shown_matches(p)
    f.wait_for_function(f"document.querySelector('#query-text').value === 'bed' && "
                        f"document.querySelector('#n-matches').dataset.n === '{n}'", timeout=5_000, polling=20)
    dt_text = time.time() - t0
    assert f.inner_text("[data-metric=f1]") == p.inner_text("[data-metric=f1]")
    old_spot = spot
    p_img = wait_pixels(p, lambda img: np.abs(orange_spot(img)[1] - old_spot).max() > 0.15, what="presenter")
    spot = orange_spot(p_img)[1]
    f_img = wait_pixels(f, lambda img: np.abs(orange_spot(img)[1] - spot).max() < 0.05, timeout=5, what="follower")
    dt_pixels = time.time() - t0
    ARTIFACTS.mkdir(exist_ok=True)
    shot(f, "14_follower")
    assert dt_text <= 1.0, dt_text
    assert dt_pixels <= 1.0 + 0.5, dt_pixels  # + one screenshot of the software-rendered view
    # stop: the tab is its own again
    f.click("#follow-stop")
    f.wait_for_selector("#follow-banner.hidden", state="attached")
    assert f.is_enabled("#run-btn") and f.is_enabled("#mode")
    assert session(dash, f)["following"] in (None, "")
