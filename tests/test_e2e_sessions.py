"""One session per browser tab, end to end in headless Chromium (Playwright).

Two browser contexts query different things at the same time and each one's 3D view pixels,
metrics and exported PNG are its own; a follower mirrors its presenter within a second,
read-only; a reload restores a tab from its link, and a new tab starts from the defaults.
"""

from __future__ import annotations

import io
import json
import time

import numpy as np
import pytest

from _browser import browser, dash, maps, schema, tabs  # noqa: F401 - pytest fixtures
from _browser import (
    ARTIFACTS, call, camera_preset, direct, orange_spot, ready, recoloured, rerun_with, session, set_slider,
    shot, shown_matches, submit_query, view_pixels, wait_pixels,
)

pytestmark = [pytest.mark.browser, pytest.mark.timeout(600)]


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


def first_view_showing(pg, ok, *, timeout: float) -> tuple[np.ndarray, float]:
    """Screenshots of the 3D view back to back (overlays hidden throughout) until ``ok(img)``:
    the image and the time its screenshot was finished."""
    from PIL import Image

    pg.evaluate("document.body.classList.add('lsm-shot')")
    t0 = time.time()
    try:
        while True:
            png = pg.locator("#viewer").screenshot()
            t = time.time()
            img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
            if ok(img):
                return img, t
            assert t - t0 < timeout, f"the view never showed it: orange {orange_spot(img)}"
    finally:
        pg.evaluate("document.body.classList.remove('lsm-shot')")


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
    # its view: the orange moved from the sofa. Both views are watched with back-to-back screenshots:
    # first the presenter's until it shows the bed, then the follower's; the follower's lag behind the
    # presenter's screen is at most the time between the two finished screenshots (an upper bound: a
    # follower already showing it costs one screenshot).
    moved = lambda img: orange_spot(img)[0] > 50 and np.abs(orange_spot(img)[1] - spot).max() > 0.15  # noqa: E731
    p_img, t_p = first_view_showing(p, moved, timeout=10)
    f_img, t_f = first_view_showing(f, moved, timeout=5)
    dt_pixels = t_f - t_p
    assert np.abs(orange_spot(f_img)[1] - orange_spot(p_img)[1]).max() < 0.05, (orange_spot(f_img), orange_spot(p_img))
    ARTIFACTS.mkdir(exist_ok=True)
    shot(f, "14_follower")
    print(f"follower: query text and metrics {1000 * dt_text:.0f} ms after the presenter's answer; its view "
          f"{1000 * dt_pixels:.0f} ms after the presenter's view (both views updated {1000 * (t_f - t0):.0f} ms "
          f"after the answer, screenshots included)")
    assert dt_text <= 1.0, dt_text
    assert dt_pixels <= 1.0, dt_pixels
    # stop: the tab is its own again
    f.click("#follow-stop")
    f.wait_for_selector("#follow-banner.hidden", state="attached")
    assert f.is_enabled("#run-btn") and f.is_enabled("#mode")
    assert session(dash, f)["following"] in (None, "")


def test_a_new_tab_starts_framed_not_on_the_default_camera(tabs, dash):
    """A new tab's view is moved to the oblique preset once its browser reports a camera (before that
    viser cannot move it), so nobody starts on viser's default camera looking at the origin."""
    a = tabs()
    s = session(dash, a)
    b = call(dash, a, "GET", f"/api/maps/{s['main_id']}").json()["bounds"]
    centre = (np.asarray(b["min"]) + np.asarray(b["max"])) / 2
    t0, cam = time.time(), None
    while time.time() - t0 < 15:
        cam = call(dash, a, "GET", "/api/camera").json()
        if cam and np.linalg.norm(np.asarray(cam["look_at"]) - centre) < 0.3:
            break
        time.sleep(0.2)
    assert cam is not None and np.linalg.norm(np.asarray(cam["look_at"]) - centre) < 0.3, (cam, centre)
    assert np.linalg.norm(np.asarray(cam["position"]) - centre) > 1.0  # looking at the map from outside it
