"""Where and when the page loads its 3D view (static/js/main.js, api.js viewerOrigin, view.js loadViewer).

- The viewer iframe starts loading at the start of the page's start-up, not after it (it used to wait
  for the schema, maps, status and the POST /api/view).
- ``?viewer=isolated`` on a loopback name loads the 3D view from the other loopback name (a cross-site
  iframe: its own renderer process under site isolation) and it works there: connected to the tab's
  session, recoloured by a query, a click in it picks a voxel for the page.
- Anywhere else (a real host name, a twin origin that does not answer, no ``viewer=isolated``) the view
  comes from the page's own origin.
"""

from __future__ import annotations

import socket
import time
from urllib.parse import urlsplit

import pytest

from _browser import browser, dash, maps, page, schema, tabs  # noqa: F401 - pytest fixtures
from _browser import VIEWPORT, camera_preset, ready, recoloured, session, submit_query, wait_pixels

pytestmark = [pytest.mark.browser, pytest.mark.timeout(240)]


def test_viewer_loads_at_the_start_of_the_page_start_up(page, dash):
    t = page.evaluate("""(() => {
      const f = document.getElementById('viewer');
      const view = performance.getEntriesByType('resource').find((e) => e.name.endsWith('/api/view'));
      return { viewer: f.contentWindow.performance.timeOrigin - performance.timeOrigin,
               view_sent: view.startTime, view_answered: view.responseEnd, origin: f.dataset.origin, src: f.src }; })()""")
    # the iframe was navigated before the page had the answer of POST /api/view (its last start-up step)
    assert t["viewer"] < t["view_answered"], t
    assert t["origin"] == dash.url.rstrip("/") and urlsplit(t["src"]).netloc == urlsplit(dash.url).netloc, t
    assert session(dash, page)["viewer_clients"] >= 1


def test_isolated_viewer_is_cross_site_and_works(browser, dash):
    ctx = browser.new_context(viewport=VIEWPORT)
    try:
        pg = ctx.new_page()
        errors: list[str] = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        assert urlsplit(dash.url).hostname == "127.0.0.1"
        pg.goto(dash.url + "?viewer=isolated")
        ready(pg, dash)  # the tab's session counts the view as its client
        port = urlsplit(dash.url).port
        assert pg.get_attribute("#viewer", "data-origin") == f"http://localhost:{port}"
        assert urlsplit(pg.evaluate("document.getElementById('viewer').src")).netloc == f"localhost:{port}"
        assert pg.evaluate("document.getElementById('viewer').contentDocument") is None  # cross-origin for the page
        submit_query(pg, "sofa")
        camera_preset(pg, "top")
        wait_pixels(pg, recoloured(50), what="isolated view recoloured")
        vb = pg.locator("#viewer").bounding_box()
        pg.mouse.click(vb["x"] + vb["width"] * 0.5, vb["y"] + vb["height"] * 0.55)
        pg.wait_for_function("document.querySelector('#voxel-info').dataset.row", timeout=30_000)
        assert session(dash, pg)["viewer_clients"] == 1
        assert not errors, errors
    finally:
        ctx.close()


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_viewer_origin_falls_back_to_the_page_origin(page, dash):
    port = urlsplit(dash.url).port
    closed = _closed_port()
    got = page.evaluate("""async ([port, closed]) => {
      const m = await import('/static/js/api.js');
      const at = (hostname, p) => ({ hostname, protocol: 'http:', port: String(p) });
      return [
        await m.viewerOrigin('?viewer=isolated', location),             // 127.0.0.1 -> localhost, which answers
        await m.viewerOrigin('', location),                             // not asked for
        await m.viewerOrigin('?viewer=isolated', at('lab-pc.example', port)),  // a real host name: no twin
        await m.viewerOrigin('?viewer=isolated', at('localhost', closed)),     // the twin does not answer
      ]; }""", [port, closed])
    assert got == [f"http://localhost:{port}", "", "", ""], got
