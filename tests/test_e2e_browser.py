"""End to end in headless Chromium (Playwright): the page, the proxied viser view, the API, the CLI.

One real dashboard (uvicorn + viser) serves a small labelled room map (about 10k voxels); the
page is driven like a user would: type a query, watch the 3D view being recoloured, change the
mode and the threshold, click a per-class row, click a voxel, shift-drag a box, export a PNG,
compare two maps, open a shared link. Screenshots of each state go to tests/artifacts/.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from _server import CHROMIUM_ARGS, make_room_set, running_dashboard

pytestmark = [pytest.mark.browser, pytest.mark.timeout(600)]

ARTIFACTS = Path(__file__).parent / "artifacts"
CHROMIUM = "/usr/bin/chromium"
ORANGE = np.array([255, 127, 14])
BLUE = np.array([31, 119, 180])

if not os.path.exists(CHROMIUM):  # pragma: no cover
    pytest.skip("needs Debian's chromium at /usr/bin/chromium", allow_module_level=True)


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    return make_room_set(tmp_path_factory.mktemp("maps"))


@pytest.fixture(scope="module")
def dash(maps, tmp_path_factory):
    with running_dashboard([maps[0].parent], export_dir=tmp_path_factory.mktemp("exports"),
                           eval_options={"modes": ("threshold",), "resolutions": (0.2,)}) as d:
        yield d


@pytest.fixture(scope="module")
def browser_ctx():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p, tempfile.TemporaryDirectory(prefix="lsm-chromium-") as user_dir:
        ctx = p.chromium.launch_persistent_context(user_dir, executable_path=CHROMIUM, args=CHROMIUM_ARGS,
                                                   viewport={"width": 1500, "height": 940}, accept_downloads=True)
        try:
            yield ctx
        finally:
            ctx.close()


@pytest.fixture(scope="module")
def page(browser_ctx, dash):
    pg = browser_ctx.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(dash.url)
    pg.wait_for_function("document.querySelector('#encoder-badge').classList.contains('ready')", timeout=120_000)
    assert dash.viewer.wait_for_client(60), "the proxied viser view never connected"
    _dismiss_viewer_notice(pg)
    pg.errors = errors  # type: ignore[attr-defined]
    yield pg
    assert not errors, errors


def _dismiss_viewer_notice(pg) -> None:
    """Headless Chromium renders WebGL in software and viser says so in a notice; close it."""
    frame = pg.frame_locator("#viewer")
    try:
        frame.locator(".mantine-Notification-root button").first.click(timeout=15_000)
    except Exception:  # noqa: BLE001 - no notice shown
        pass


def shot(pg, name: str) -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    pg.screenshot(path=str(path), full_page=True)
    return path


def view_pixels(pg) -> np.ndarray:
    from PIL import Image

    png = pg.locator("#viewer").screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def near(img: np.ndarray, colour: np.ndarray, tol: int = 18) -> int:
    return int((np.abs(img - colour).max(axis=2) <= tol).sum())


def wait_recoloured(pg, *, min_orange: int = 200, timeout: float = 30.0) -> np.ndarray:
    """Wait until the 3D view shows matches in orange and non-matches in blue."""
    t0 = time.time()
    while True:
        img = view_pixels(pg)
        if near(img, ORANGE) >= min_orange and near(img, BLUE) >= min_orange:
            return img
        assert time.time() - t0 < timeout, (near(img, ORANGE), near(img, BLUE))
        time.sleep(0.5)


def run_and_wait(pg, *, before: int | None = None) -> dict:
    pg.wait_for_function("document.body.dataset.queryState === 'done'", timeout=60_000)
    return json.loads(pg.evaluate("JSON.stringify(window.LSM.UI.lastQuery)"))


def submit_query(pg, text: str) -> dict:
    pg.evaluate("document.body.dataset.queryState = 'submitted'")
    pg.fill("#query-text", text)
    pg.press("#query-text", "Enter")
    return run_and_wait(pg)


def shown_matches(pg) -> int:
    return int(pg.get_attribute("#n-matches", "data-n"))


def lsm_query_json(map_path: Path, text: str, *args: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "app.cli", "query", str(map_path), text, "--json", *args],
                         capture_output=True, text=True, timeout=180, env={**os.environ, "HF_HUB_OFFLINE": "1"},
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def direct(map_path, text, **kw):
    from backend.encoders import get_encoder
    from backend.io import read_map
    from backend.query import run_query

    m = read_map(map_path)
    return m, run_query(m, text, get_encoder("minilm"), **kw)


# ------------------------------------------------------------------------------------------ the flow
def test_01_page_loads(page, dash):
    shot(page, "01_loaded")
    assert page.title() == "LSM Inspector"
    opts = page.eval_on_selector_all("#map-select option", "els => els.map(e => e.value)")
    assert opts == ["room01_sim-a", "room01_sim-b"]
    assert "room-sim-a" in page.inner_text("#map-select")
    assert page.is_visible("#sim-badge")  # simulated maps say so
    assert "voxel" in page.inner_text("#legend").lower()  # before a query: voxel colours


def test_02_query_recolours_view_and_matches_cli(page, dash, maps):
    r = submit_query(page, "sofa")
    img = wait_recoloured(page)
    shot(page, "02_query_sofa_vlmaps")
    cli = lsm_query_json(maps[0], "sofa", "--mode", "vlmaps")
    assert shown_matches(page) == cli["n_matches"] == r["slots"][0]["n_matches"]
    assert page.inner_text("#n-matches").replace(",", "") == str(cli["n_matches"])
    # the metrics card shows the same F1 as the CLI
    f1 = page.inner_text("[data-metric=f1]")
    assert f1 == f"{cli['metrics']['f1']:.3f}"
    # the 3D view really is orange + blue, roughly in the proportion of the mask (projected area, so loose)
    frac = near(img, ORANGE) / max(1, near(img, ORANGE) + near(img, BLUE))
    assert 0.02 < frac < 0.98
    # PR curve and histogram panels drawn
    page.wait_for_function("document.querySelector('#pr-plot').data && document.querySelector('#hist-plot').data")


def test_03_mode_and_threshold(page, maps):
    page.evaluate("document.body.dataset.queryState = 'submitted'")
    page.select_option("#mode", "threshold")
    run_and_wait(page)
    _, res = direct(maps[0], "sofa", mode="threshold", threshold=0.25)
    assert shown_matches(page) == res.n_matches
    for v in (0.45, 0.6):
        page.evaluate(f"(() => {{ const s = document.querySelector('#threshold'); s.value = {v};"
                      f" s.dispatchEvent(new Event('input', {{bubbles: true}})); }})()")
        want = int((res.scores >= v).sum())
        page.wait_for_function(f"document.querySelector('#n-matches').dataset.n === '{want}'", timeout=30_000)
    assert page.inner_text("#thr-value") == "0.600"
    assert "tau=0.600" in page.evaluate("window.LSM.hashString()")
    wait_recoloured(page, min_orange=50)
    shot(page, "03_threshold_0.60")


def test_04_per_class_row_queries_label(page, maps):
    page.wait_for_selector("#classes-table tbody tr[data-label=bed]", timeout=120_000)
    shot(page, "04_per_class_table")
    headers = page.eval_on_selector_all("#classes-table thead th", "els => els.map(e => e.textContent)")
    assert headers[:3] == ["label", "GT voxels", "matched"]
    # sorting by a column reorders the rows
    page.click("#classes-table thead th[data-k=n_true]")
    first = page.get_attribute("#classes-table tbody tr:first-child", "data-label")
    assert first == "wall"
    page.evaluate("document.body.dataset.queryState = 'submitted'")
    page.click("#classes-table tbody tr[data-label=bed]")
    r = run_and_wait(page)
    assert page.input_value("#query-text") == "bed"
    _, res = direct(maps[0], "bed", mode="threshold", threshold=0.6)
    assert r["slots"][0]["gt_labels"] == ["bed"] and shown_matches(page) == res.n_matches


def test_05_pick_voxel(page, dash):
    page.evaluate("document.body.dataset.queryState = 'submitted'")
    page.select_option("#mode", "vlmaps")
    run_and_wait(page)
    page.click("[data-cam=top]")
    time.sleep(2.5)
    box = page.locator("#viewer").bounding_box()
    page.mouse.click(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.55)
    page.wait_for_function("document.querySelector('#voxel-info').dataset.row", timeout=30_000)
    row = int(page.get_attribute("#voxel-info", "data-row"))
    last = dash.state.last_pick
    assert last["row"] == row and last["hit"]
    info = page.inner_text("#voxel-info")
    assert last["label"].replace("_", " ") in info and "nearest labels" in info and "sim" in info
    assert len(last["nearest_labels"]) == 5
    assert "pick" in dash.viewer._overlays  # the instance is highlighted in the scene
    time.sleep(1.0)
    shot(page, "05_pick_voxel")


def test_06_box_select(page, dash):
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
    try:
        page.wait_for_selector("#selection-info:not(.hidden)", timeout=30_000)
    except Exception:
        shot(page, "debug_selection")
        print("DEBUG", dash.state.last_selection, {k: v for k, v in dash.state.events.last.items() if k != "camera"})
        raise
    sel = dash.state.last_selection
    assert sel["n_selected"] > 0
    assert f"{sel['n_selected']:,}" in page.inner_text("#selection-info")
    time.sleep(1.0)
    shot(page, "06_box_selection")
    page.click("#clear-sel")
    page.wait_for_selector("#selection-info.hidden", state="attached")


def test_07_export_png(page, dash):
    from PIL import Image

    page.click("[data-cam=oblique]")
    time.sleep(2.0)
    with page.expect_download(timeout=60_000) as dl:
        page.click("[data-export=png]")
    path = Path(dl.value.path())
    img = Image.open(path)
    img.load()
    frame = page.locator("#viewer").bounding_box()
    assert img.format == "PNG"
    assert abs(img.width - frame["width"]) <= 1 and abs(img.height - frame["height"]) <= 1, (img.size, frame)
    a = np.asarray(img.convert("RGB")).astype(int)
    assert len(np.unique(a.reshape(-1, 3), axis=0)) > 20  # not blank
    assert near(a, ORANGE) > 100 and near(a, BLUE) > 100  # it shows the view, matches and non-matches
    ARTIFACTS.mkdir(exist_ok=True)
    img.save(ARTIFACTS / "07_export_view.png")


def test_08_colour_modes(page):
    page.click("#colour-by button[data-v=score]")
    page.wait_for_function("document.querySelector('#legend').dataset.colourBy === 'score'")
    time.sleep(1.5)
    assert page.is_visible("#legend .cbar")
    shot(page, "08_colour_score")
    page.click("#colour-by button[data-v=confusion]")
    page.wait_for_function("document.querySelector('#legend').dataset.colourBy === 'confusion'")
    time.sleep(1.5)
    img = view_pixels(page)
    assert near(img, np.array([44, 160, 44])) > 50  # TP green visible
    shot(page, "09_colour_confusion")
    page.click("#colour-by button[data-v=match]")
    page.wait_for_function("document.querySelector('#legend').dataset.colourBy === 'match'")


def test_09_compare_two_maps(page, dash, maps):
    page.select_option("#compare-select", "room01_sim-b")
    page.wait_for_function("window.LSM.UI.lastQuery && window.LSM.UI.lastQuery.slots.length === 2", timeout=60_000)
    r = json.loads(page.evaluate("JSON.stringify(window.LSM.UI.lastQuery)"))
    _, res = direct(maps[1], "bed", mode="vlmaps")
    assert r["slots"][1]["n_matches"] == res.n_matches
    assert len(dash.viewer.clouds) == 2
    time.sleep(2.5)
    wait_recoloured(page)
    assert page.locator("#metrics-body .slotname").count() == 2
    shot(page, "10_compare")
    page.select_option("#compare-select", "")
    page.wait_for_function("window.LSM.UI.lastQuery.slots.length === 1", timeout=60_000)


def test_10_share_link_restores_state(browser_ctx, page, dash, maps):
    page.evaluate("document.body.dataset.queryState = 'submitted'")
    page.select_option("#mode", "threshold")
    run_and_wait(page)
    page.click("[data-cam=top]")
    time.sleep(2.0)
    link = dash.url + "#" + page.evaluate("window.LSM.hashString()")
    assert "q=bed" in link and "mode=threshold" in link and "cam=" in link
    other = browser_ctx.new_page()
    try:
        other.goto(link)
        other.wait_for_function("window.LSM && window.LSM.UI.lastQuery && document.body.dataset.queryState === 'done'",
                                timeout=120_000)
        assert other.input_value("#query-text") == "bed"
        assert other.input_value("#mode") == "threshold"
        assert other.get_attribute("#n-matches", "data-n") == page.get_attribute("#n-matches", "data-n")
    finally:
        other.close()


def test_11_distinctness_panels(page):
    """The eval started in the background when the page opened; its panels appear when it is done."""
    page.wait_for_function("document.querySelector('#intra-plot').data && document.querySelector('#res-plot').data",
                           timeout=240_000)
    assert "lsm eval result" in page.inner_text("#eval-sub")
    assert "two or more maps" in page.inner_text("#w2-plot")  # one map per method: no W2 pairs, says why
    shot(page, "11_distinctness_panels")
