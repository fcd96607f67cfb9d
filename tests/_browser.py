"""Helpers of the browser tests (tests/test_e2e_browser.py, tests/test_e2e_sessions.py).

Fixtures: a real dashboard (uvicorn + viser) on two small labelled room maps, the query schema,
one headless Chromium per test module, and ``tabs()``: a new tab, each in its own browser
context, so each is its own session (closed after the test). Helpers read the 3D view's pixels
(screenshots without the page's overlays), call the API as a tab's session, drive the page.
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

from _server import CHROMIUM_ARGS, dash, maps  # noqa: F401 - pytest fixtures, re-exported to the tests
from app.viewer import colours as C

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
