"""The 3D view's look and its PNG in headless Chromium (issue 10 §2): shading, point size, background,
the legend and viser's panel off the view, the server-drawn PNG at 1x/2x, transparent, compare mode.

A real dashboard (uvicorn + viser) on the small labelled room maps of tests/_server.py (about 10k
voxels: software WebGL). Pixels are read from screenshots of the view without the page's overlays.
"""

from __future__ import annotations

import io
import time

import numpy as np
import pytest

from _browser import browser, dash, maps, page, schema, tabs  # noqa: F401 - pytest fixtures
from _browser import ARTIFACTS, BLUE, call, camera_preset, recoloured, submit_query, view_pixels, wait_pixels

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]


def _house(img: np.ndarray, bg=(255, 255, 255)) -> np.ndarray:
    """Pixels that show voxels: far from the background colour."""
    return np.abs(img - np.asarray(bg)).max(axis=2) > 40


def _blue_spread(img: np.ndarray) -> float:
    """Share of the non-match (blue-dominant) voxel pixels that are not the flat non-match blue."""
    px = img[_house(img)]
    blue = px[px[:, 2] > px[:, 0] + 20]
    assert len(blue) > 500, len(blue)
    return float((np.abs(blue - BLUE).max(axis=1) > 18).mean())


def _style(dash, pg) -> dict:
    r = call(dash, pg, "GET", "/api/view/style")
    assert r.status_code == 200, r.text
    return r.json()


def _wait(pred, what: str, timeout: float = 30.0):
    t0 = time.time()
    while True:
        out = pred()
        if out is not None and out is not False:
            return out
        assert time.time() - t0 < timeout, what
        time.sleep(0.3)


def _png(dash, pg, query: str) -> np.ndarray:
    from PIL import Image

    r = call(dash, pg, "GET", "/api/export/view.png?" + query)
    assert r.status_code == 200, r.text
    return np.asarray(Image.open(io.BytesIO(r.content)).convert("RGBA")).astype(int)


def test_shaded_view_controls_and_png(page, dash, maps):
    submit_query(page, "sofa")
    camera_preset(page, "top")  # the room has walls and no ceiling: from above the sofa shows
    shaded = wait_pixels(page, recoloured(50), what="shaded match colours")
    # viser's floating panel is hidden, the legend is under the view, not over it
    frame = page.locator("#viewer").element_handle().content_frame()
    assert frame.locator("[data-floating-window]").count() == 0 or not frame.locator("[data-floating-window]").first.is_visible()
    v, leg = page.locator("#viewer").bounding_box(), page.locator("#legend").bounding_box()
    assert leg["y"] >= v["y"] + v["height"] - 1, (v, leg)

    # shading: the non-matches' brightness varies (walls, rims, floors); flat it is one colour
    page.uncheck("#shaded")
    _wait(lambda: not _style(dash, page)["shaded"], "shading off")
    flat = wait_pixels(page, lambda img: _blue_spread(img) < 0.3 * _blue_spread(shaded), what="flat colours")
    s_shaded, s_flat = _blue_spread(shaded), _blue_spread(flat)
    assert s_shaded > 0.3 and s_shaded > 4 * s_flat, (s_shaded, s_flat)
    page.check("#shaded")
    _wait(lambda: _style(dash, page)["shaded"], "shading on")
    wait_pixels(page, lambda img: _blue_spread(img) > 0.8 * s_shaded, what="shaded again")

    # point size: larger points cover more of the view
    n0 = int(_house(view_pixels(page)).sum())
    page.evaluate("() => { const s = document.querySelector('#point-size'); s.value = 2.5;"
                  " s.dispatchEvent(new Event('input', {bubbles: true})); }")
    _wait(lambda: _style(dash, page)["point_scale"] == 2.5, "point size 2.5")
    big = wait_pixels(page, lambda img: _house(img).sum() > 1.05 * n0, what="larger points")
    assert _house(big).sum() > 1.05 * n0

    # background colour
    page.evaluate("() => { const b = document.querySelector('#background'); b.value = '#202020';"
                  " b.dispatchEvent(new Event('change', {bubbles: true})); }")
    _wait(lambda: _style(dash, page)["background"] == "#202020", "background")
    white = (np.abs(big - 255).max(axis=2) <= 6).mean()
    dark = wait_pixels(page, lambda img: (np.abs(img - 32).max(axis=2) <= 8).mean() > 0.5 * white,
                       what="dark background")
    assert (np.abs(dark - 255).max(axis=2) <= 6).mean() < 0.1 * white
    ARTIFACTS.mkdir(exist_ok=True)
    from PIL import Image

    for name, img in (("view_shaded", shaded), ("view_flat", flat), ("view_big_dark", dark)):
        Image.fromarray(img.astype(np.uint8)).save(ARTIFACTS / f"20_{name}.png")

    # the PNG is drawn on the server: 2x is twice the pixels of 1x, the background is the view's
    one = _png(dash, page, "width=320&height=200&scale=1")
    two = _png(dash, page, "width=320&height=200&scale=2")
    assert one.shape[:2] == (200, 320) and two.shape[:2] == (400, 640), (one.shape, two.shape)
    assert (one[..., 3] == 255).all() and (np.abs(one[-3:, -3:, :3] - 32).max() <= 2)
    assert _house(one[..., :3], (32, 32, 32)).sum() > 2000  # it shows the map
    see = two[..., :3][_house(two[..., :3], (32, 32, 32))]
    assert (see[:, 2] > see[:, 0] + 20).sum() > 1000  # blue non-matches, shaded: many brightnesses
    assert len(np.unique((see @ [1, 256, 65536]))) > 30
    clear = _png(dash, page, "width=320&height=200&scale=1&transparent=true")
    assert clear[-3:, -3:, 3].max() < 255 and clear[..., 3].min() == 0 and clear[..., 3].max() == 255
    Image.fromarray(two.astype(np.uint8)).save(ARTIFACTS / "20_view_2x.png")

    # compare mode: both maps in one picture, side by side
    ids = [o for o in page.eval_on_selector_all("#map-select option", "els => els.map(e => e.value)")]
    r = call(dash, page, "POST", "/api/view", {"main_id": ids[0], "compare_id": ids[1]})
    assert r.status_code == 200, r.text
    camera_preset(page, "top")
    both = _png(dash, page, "width=400&height=200&scale=1")
    cols = _house(both[..., :3], (32, 32, 32))[40:].any(axis=0)
    assert cols[:200].sum() > 40 and cols[200:].sum() > 40, (cols[:200].sum(), cols[200:].sum())
    Image.fromarray(both.astype(np.uint8)).save(ARTIFACTS / "20_view_compare.png")


def test_point_budget_overview_and_a_height_cut_refines_it(page, dash, maps):
    """Issue 9: a tab's point budget below the room's voxels draws an overview (the legend says so),
    and a height cut that leaves fewer voxels than the budget draws every one of them again."""
    camera_preset(page, "top")
    r = call(dash, page, "POST", "/api/view/cut", {"mode": "none"})
    assert r.status_code == 200, r.text
    page.evaluate("() => { const s = document.querySelector('#cut-mode'); s.value = 'none'; }")
    full = wait_pixels(page, lambda img: _house(img).sum() > 2000, what="the room")
    # the view option: a budget of 3,000 points (the room has about 10k voxels)
    page.evaluate("() => { const s = document.querySelector('#point-budget'); s.add(new Option('3k', '3000'));"
                  " s.value = '3000'; s.dispatchEvent(new Event('change', {bubbles: true})); }")
    _wait(lambda: _style(dash, page)["points"]["budget"] == 3000, "budget 3000")
    pts = _style(dash, page)["points"]
    assert pts["overview"] and pts["shown"] <= 3000 < pts["total"], pts
    page.wait_for_function("document.querySelector('#points-status') && "
                           "document.querySelector('#points-status').dataset.overview === '1'", timeout=30_000)
    text = page.inner_text("#points-status")
    assert text == f"showing {pts['shown']:,} of {pts['total']:,} voxels (overview)", text
    over = wait_pixels(page, lambda img: 300 < _house(img).sum() and _fill(img) < 0.9, what="the overview")
    # a height cut at the floor leaves fewer voxels than the budget: all drawn, the status line goes
    page.select_option("#cut-mode", "height")
    _wait(lambda: call(dash, page, "GET", "/api/view/cut").json()["mode"] == "height", "height cut mode")
    time.sleep(0.5)  # the page shows the answer (it sets the slider) before the slider is moved
    page.evaluate("() => { const z = document.querySelector('#cut-z'); z.value = 0.12;"
                  " z.dispatchEvent(new Event('input', {bubbles: true})); }")
    _wait(lambda: not _style(dash, page)["points"]["overview"], "the cut drawn whole")
    pts = _style(dash, page)["points"]
    assert pts["shown"] == len(_session_cloud_rows(dash, page)) <= 3000, pts
    page.wait_for_function("document.querySelector('#points-status').dataset.overview === '0'", timeout=30_000)
    from PIL import Image

    ARTIFACTS.mkdir(exist_ok=True)
    Image.fromarray(over.astype(np.uint8)).save(ARTIFACTS / "21_budget_overview.png")
    try:
        floor = wait_pixels(page, lambda img: _fill(img) > 0.97, what="the refined floor")
    finally:
        Image.fromarray(view_pixels(page).astype(np.uint8)).save(ARTIFACTS / "21_budget_cut.png")
    assert _fill(over) < 0.9 < _fill(floor)  # the overview has holes, the floor drawn whole has none
    Image.fromarray(full.astype(np.uint8)).save(ARTIFACTS / "21_budget_full.png")
    call(dash, page, "POST", "/api/view/style", {"points": 500_000})
    call(dash, page, "POST", "/api/view/cut", {"mode": "auto"})


def _fill(img: np.ndarray) -> float:
    """Share of voxel pixels inside the bounding box of the voxel pixels (1: no holes)."""
    h = _house(img)
    ys, xs = np.nonzero(h)
    if len(xs) < 500:
        return 0.0
    return float(h[ys.min() + 3:ys.max() - 2, xs.min() + 3:xs.max() - 2].mean())


def _session_cloud_rows(dash, pg) -> np.ndarray:
    s = dash.services.sessions.peek(pg.sid)
    return s.scene.clouds[0].rows
