"""The embedding projector (issue 10 §4): backend PCA, the API over a real uvicorn + viser, the panel in Chromium.

- ``backend.projection.pca`` against scikit-learn's PCA (sign-agnostic, and our sign rule),
  the seeded subsample, the polygon test;
- the API: the projection of the tab's main map (cached, shared by tabs), the query's scores on
  the subsample only, a voxel's place, a region selecting every voxel of the map inside it (the
  session's selection and the 3D overlay in the selection colour), the 4xx bodies;
- the browser: a box dragged in the panel lights voxels in the 3D view and sets the session's
  selection; a voxel clicked in 3D is marked in the panel.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from _browser import browser, dash, maps, page, schema, tabs  # noqa: F401 - pytest fixtures
from _browser import call, camera_preset, near, session, shot, submit_query, view_pixels
from _server import session_headers

from app.viewer import colours as C
from backend.projection import METHODS, available_methods, inside_polygon, pca, project, subsample, unit_rows

pytestmark = pytest.mark.timeout(300)


# ------------------------------------------------------------------------------------------ backend
def _planted(n=4000, d=64, seed=3):
    """Rows with a clear spectrum: two strong directions, the rest small noise."""
    rng = np.random.default_rng(seed)
    scale = np.r_[5.0, 3.0, np.full(d - 2, 0.3)]
    basis, _ = np.linalg.qr(rng.standard_normal((d, d)))
    return ((rng.standard_normal((n, d)) * scale) @ basis.T + rng.standard_normal(d)).astype(np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pca_matches_sklearn(seed):
    from sklearn.decomposition import PCA as SK

    x = _planted(seed=seed)
    ours, ref = pca(x), SK(n_components=2, svd_solver="full").fit(x)
    # the same axes up to sign, the same variances and the same coordinates up to sign
    assert np.allclose(np.abs((ours.components * ref.components_).sum(axis=1)), 1.0, atol=1e-5)
    assert np.allclose(ours.explained_variance, ref.explained_variance_, rtol=1e-4)
    assert np.allclose(ours.explained_ratio, ref.explained_variance_ratio_, rtol=1e-4)
    assert np.allclose(np.abs(ours.transform(x)), np.abs(ref.transform(x)), atol=2e-3)
    # deterministic signs: the largest-magnitude loading of every component is positive
    big = ours.components[np.arange(2), np.abs(ours.components).argmax(axis=1)]
    assert (big > 0).all()
    flipped = pca(-x + 1.0)  # the same data mirrored: the same components, signs fixed by the rule
    assert np.allclose(flipped.components, ours.components, atol=1e-5)


def test_pca_on_isotropic_random_data_matches_numpy_svd():
    """No planted structure: the exact decomposition still finds numpy's leading singular vectors."""
    x = np.random.default_rng(7).standard_normal((3000, 40)).astype(np.float32)
    xc = x - x.mean(axis=0)
    _, s, vt = np.linalg.svd(xc.astype(np.float64), full_matrices=False)
    p = pca(x)
    assert np.allclose(np.abs((p.components * vt[:2]).sum(axis=1)), 1.0, atol=1e-3)
    assert np.allclose(p.explained_variance, s[:2] ** 2 / (len(x) - 1), rtol=1e-4)


def test_subsample_and_projection_of_every_voxel():
    a, b = subsample(100_000, size=5000, seed=4), subsample(100_000, size=5000, seed=4)
    assert np.array_equal(a, b) and len(np.unique(a)) == 5000 and (np.diff(a) > 0).all()
    assert not np.array_equal(a, subsample(100_000, size=5000, seed=5))
    assert np.array_equal(subsample(30, size=5000), np.arange(30))
    f = (_planted(n=6000) * np.random.default_rng(1).uniform(0.5, 2.0, (6000, 1))).astype(np.float16)
    rows = subsample(len(f), size=1500, seed=0)
    p = project(f, rows, seed=0)
    assert p.xy.shape == (1500, 2) and p.normalise
    # the sample's coordinates are those of its unit-length features; any voxel is placed by the same map
    assert np.allclose(p.xy, pca(unit_rows(f[rows])).transform(unit_rows(f[rows])), atol=1e-5)
    f32 = f.astype(np.float32)
    inv = 1.0 / np.linalg.norm(f32, axis=1)
    every = p.all_xy(lambda v: f32 @ v, inv.astype(np.float32))
    assert np.allclose(every[rows], p.xy, atol=1e-4)
    assert np.allclose(every[:10], p.transform(f[:10]), atol=1e-4)


def test_inside_polygon():
    xy = np.array([[0.5, 0.5], [1.5, 0.5], [0.1, 0.9], [0.9, 0.1], [2, 2], [-1, 0.5]])
    square = [[0, 0], [1, 0], [1, 1], [0, 1]]
    assert inside_polygon(xy, square).tolist() == [True, False, True, True, False, False]
    tri = [[0, 0], [1, 0], [0, 1]]  # below the diagonal x + y = 1 only
    assert inside_polygon(np.array([[0.2, 0.2], [0.8, 0.8]]), tri).tolist() == [True, False]


# ------------------------------------------------------------------------------------------ API
def _client(dash):
    return httpx.Client(base_url=dash.url, timeout=120, headers=session_headers())


def test_projection_api(dash, maps):
    from backend.io import read_map

    m = read_map(maps[0])
    with _client(dash) as c, _client(dash) as other:
        r = c.get("/api/projection")
        assert r.status_code == 200, r.text
        p = r.json()
        assert p["map_id"] == "room01_sim-a" and p["method"] == "pca" and p["n_voxels"] == m.n
        assert p["n_sample"] == min(m.n, 20_000) == len(p["x"]) == len(p["y"]) == len(p["rows"])
        assert "PCA" in p["description"] and f"{m.n:,}" in p["description"]
        assert p["methods"] == list(METHODS) and "pca" in p["available_methods"]
        assert p["labels"] == m.labels[p["rows"]].tolist()
        assert {x["label"] for x in p["legend"]} >= {"sofa", "wall", "floor"}
        assert all(x["color"] == m.label_set.colors[x["id"]] for x in p["legend"])  # the one palette
        # the same numbers as the backend on the same subsample
        want = project(m.features, subsample(m.n, size=20_000, seed=0))
        assert np.allclose(p["x"], want.xy[:, 0], atol=1e-3) and np.allclose(p["y"], want.xy[:, 1], atol=1e-3)
        # computed once, shared by every tab
        q = other.get("/api/projection").json()
        assert q["cached"] and q["x"] == p["x"] and q["timing_ms"]["compute"] == 0.0
        small = c.get("/api/projection", params={"size": 500, "seed": 3}).json()
        assert small["n_sample"] == 500 and small["rows"] == subsample(m.n, size=500, seed=3).tolist()
        assert f"500 of the {m.n:,}" in small["description"]

        # scores need a query; then only the subsample's scores and mask come back
        r = c.get("/api/projection/scores")
        assert r.status_code == 409 and set(r.json()) == {"error", "field"}
        c.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.3})
        s = c.get("/api/projection/scores").json()
        assert s["query"] == "sofa" and len(s["scores"]) == p["n_sample"] and "x" not in s
        sofa = m.labels[p["rows"]] == m.label_set.id_of("sofa")
        assert np.mean(np.array(s["scores"])[sofa]) > np.mean(np.array(s["scores"])[~sofa]) + 0.1
        assert sum(s["match"]) == s["n_matches"] > 0
        # the subsample's own product gives the session's cosine on those rows
        slot = dash.services.sessions.peek(c.headers["X-LSM-Session"]).slots[0]
        assert np.allclose(s["scores"], slot.cosine(m)[p["rows"]], atol=2e-4)
        assert s["match"] == slot.result.mask[p["rows"]].astype(int).tolist()

        # asked for as a query is sent (after = the token shown): the answer is the new query's scores, and a
        # request for the current token waits for the next result
        assert s["token"] > 0 and s["n_matches_map"] == int(slot.result.mask.sum())
        with ThreadPoolExecutor(2) as ex, httpx.Client(base_url=dash.url, timeout=120, headers=c.headers) as c2:
            first = ex.submit(lambda: c2.get("/api/projection/scores", params={"after": s["token"]}))
            time.sleep(0.5)
            assert not first.done()  # no new result yet: it waits
            ahead = ex.submit(lambda: c2.get("/api/projection/scores", params={"after": s["token"]}).json())
            r = first.result(timeout=30)  # a tab waits with one request at a time: the newer one stands
            assert r.status_code == 409 and r.json()["field"] == "after"
            time.sleep(0.3)
            assert not ahead.done()
            c.post("/api/query", json={"text": "floor", "mode": "threshold", "threshold": 0.3})
            got = ahead.result(timeout=60)
        assert got["query"] == "floor" and got["token"] not in (0, s["token"])
        assert got == {**c.get("/api/projection/scores").json(), "timing_ms": got["timing_ms"]}
        slot = dash.services.sessions.peek(c.headers["X-LSM-Session"]).slots[0]

        # every voxel's place, as float32 bytes in row order (the page marks a pick from them)
        assert p["coordinates"] is True
        r = c.get("/api/projection/coordinates")
        assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
        xy = np.frombuffer(r.content, "<f4").reshape(-1, 2)
        assert xy.shape == (m.n, 2) and r.headers["x-lsm-voxels"] == str(m.n) and r.headers["x-lsm-map"] == p["map_id"]
        assert np.allclose(xy[p["rows"]], np.c_[p["x"], p["y"]], atol=2e-4)

        # a voxel's place: the same as its point in the subsample
        row = p["rows"][123]
        pt = c.get("/api/projection/point", params={"map_id": "room01_sim-a", "row": row}).json()
        assert pt["in_sample"] and pt["x"] == pytest.approx(p["x"][123], abs=1e-3)
        r = c.get("/api/projection/point", params={"map_id": "room01_sim-b", "row": 0})
        assert r.status_code == 409 and r.json()["field"] == "map_id"
        r = c.get("/api/projection/point", params={"map_id": "room01_sim-a", "row": m.n})
        assert r.status_code == 404 and r.json()["field"] == "row"

        # a region selects every voxel of the map whose projection is inside it
        xs, ys = np.array(p["x"]), np.array(p["y"])
        x0, x1, y0, y1 = xs.min() - 1, float(np.median(xs)), ys.min() - 1, float(np.median(ys))
        poly = [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
        r = c.post("/api/projection/selection", json={"polygon": poly})
        assert r.status_code == 200, r.text
        sel = r.json()
        every = want.all_xy(m.dot, m.inv_norms)
        inside = (every[:, 0] <= x1) & (every[:, 1] <= y1)
        assert abs(sel["n_selected"] - int(inside.sum())) <= 2 and sel["n_selected"] > 0 and sel["scope"] == "map"
        assert sel["maps"][0]["labels"] and sel["maps"][0]["n_matches"] is not None
        assert c.get("/api/selection").json()["n_selected"] == sel["n_selected"]
        scene = dash.services.sessions.peek(c.headers["X-LSM-Session"]).scene
        ov = scene._overlays["selection"]
        assert ov.kind == "points" and tuple(ov.args["colors"]) == C.SELECTION
        assert other.get("/api/selection").json() is None  # the other tab has no selection
        by_rows = c.post("/api/projection/selection", json={"rows": [1, 2, 3, 3]}).json()
        assert by_rows["n_selected"] == 3 and by_rows["scope"] == "rows"
        assert c.delete("/api/selection").json() == {"cleared": True} and "selection" not in scene._overlays

        # 4xx bodies
        for body, field in (({"rows": [m.n]}, "rows"), ({"polygon": [[0, 0], [1, 1]]}, "polygon"),
                            ({}, "polygon"), ({"polygon": poly, "rows": [1]}, "polygon")):
            r = c.post("/api/projection/selection", json=body)
            assert r.status_code == 400 and r.json()["field"] == field, (body, r.text)
        r = c.get("/api/projection", params={"method": "tsne"})
        assert r.status_code == 422 and set(r.json()) == {"error", "field"}
        r = c.get("/api/projection", params={"size": 1})
        assert r.status_code == 422
        try:
            import umap  # noqa: F401
        except ImportError:
            r = c.get("/api/projection", params={"method": "umap"})
            assert r.status_code == 400 and "umap-learn" in r.json()["error"] and r.json()["field"] == "method"
        r = httpx.get(dash.url + "api/projection", timeout=30)
        assert r.status_code == 400 and r.json()["field"] == "X-LSM-Session"


# ------------------------------------------------------------------------------------------ browser
@pytest.mark.browser
@pytest.mark.timeout(120)
def test_projector_panel_linked_to_the_3d_view(page, dash):
    t_start = time.time()
    submit_query(page, "sofa")
    # off screen the panel asks for nothing; scrolled into view it loads and draws
    time.sleep(1.0)
    assert not page.get_attribute("#projection-card", "data-seq")
    assert "in view" in page.inner_text("#proj-desc")
    page.locator("#proj-plot").evaluate("e => e.scrollIntoView()")
    page.wait_for_function("document.querySelector('#projection-card').dataset.seq", timeout=30_000)
    assert "PCA of all" in page.inner_text("#proj-desc")
    opts = page.eval_on_selector_all("#proj-method option", "els => els.map(e => [e.value, e.disabled])")
    assert opts == [[k, k not in available_methods()] for k in METHODS]  # from the server's list
    camera_preset(page, "top")
    before = near(view_pixels(page), C.SELECTION, tol=25)

    card = lambda k: page.get_attribute("#projection-card", k)  # noqa: E731
    assert card("data-path") == "react" and card("data-requests") == "1"  # the first draw: one request
    # then every voxel's place arrives once (for the pick mark below)
    page.wait_for_function("document.querySelector('#projection-card').dataset.coordinates", timeout=30_000)
    n_voxels = call(dash, page, "GET", "/api/projection").json()["n_voxels"]
    assert card("data-coordinates") == f"room01_sim-a|pca|{n_voxels}"

    # colour by the query's score: only the scores are fetched, the panel redraws with the score trace
    seq = card("data-seq")
    page.select_option("#proj-colour", "score")
    page.wait_for_function(f"document.querySelector('#projection-card').dataset.seq !== '{seq}'", timeout=30_000)
    assert card("data-updated") == "recoloured" and card("data-path") == "react" and card("data-requests") == "1"
    # a new query recolours the drawn points in place (Plotly.restyle of the colours, one request: the scores)
    seq = card("data-seq")
    submit_query(page, "floor")
    page.wait_for_function(f"document.querySelector('#projection-card').dataset.seq !== '{seq}'", timeout=30_000)
    assert card("data-updated") == "recoloured" and card("data-path") == "restyle" and card("data-requests") == "1"
    assert card("data-scores") == "ahead"  # asked for as the query was sent, not after its answer
    trace = page.evaluate("(() => { const t = document.getElementById('proj-plot').data[0];"
                          " return [t.name, t.marker.color.length, t.x.length]; })()")
    assert "floor" in trace[0] and trace[1] == trace[2] > 0
    recolour_ms = int(card("data-update-ms"))

    # a box dragged over the left half of the plot: those voxels light up in 3D, the session counts them
    page.evaluate("Plotly.relayout('proj-plot', {dragmode: 'select'})")
    box = page.locator("#proj-plot .nsewdrag").first.bounding_box()
    page.mouse.move(box["x"] + 2, box["y"] + 2)
    page.mouse.down()
    for k in range(1, 11):
        page.mouse.move(box["x"] + 2 + k * box["width"] * 0.05, box["y"] + 2 + k * box["height"] * 0.095)
        time.sleep(0.05)
    page.mouse.up()
    page.wait_for_function("document.querySelector('#projection-card').dataset.selected", timeout=30_000)
    n = int(page.get_attribute("#projection-card", "data-selected"))
    sel = call(dash, page, "GET", "/api/selection").json()
    assert n > 0 and sel["n_selected"] == n
    # one request; the panel ends with the session's selection event or the request's answer, whichever is first
    assert card("data-path") == "select" and card("data-requests") == "1" and card("data-updated") == "selected"
    page.wait_for_selector("#selection-info:not(.hidden)", timeout=30_000)
    t0 = time.time()
    while near(view_pixels(page), C.SELECTION, tol=25) < before + 50:
        assert time.time() - t0 < 20, "the selected voxels never lit up in the 3D view"
        time.sleep(0.3)
    shot(page, "proj_01_selection")
    sel_js = "(document.getElementById('proj-plot').layout.selections || []).length"
    assert page.evaluate(sel_js) > 0

    # a voxel clicked in 3D is marked in the projection
    call(dash, page, "DELETE", "/api/selection")
    vb = page.locator("#viewer").bounding_box()
    page.mouse.click(vb["x"] + vb["width"] * 0.5, vb["y"] + vb["height"] * 0.55)
    page.wait_for_function("document.querySelector('#voxel-info').dataset.row", timeout=30_000)
    row = page.get_attribute("#voxel-info", "data-row")
    page.wait_for_function(f"document.querySelector('#projection-card').dataset.pickRow === '{row}'", timeout=30_000)
    n_traces = page.evaluate("document.getElementById('proj-plot').data.length")
    # marked from the pick event and the coordinates already in the page: no request, no plotly call (the mark is
    # an element over the plot, placed by the axes' own data -> pixel conversion)
    assert card("data-path") == "mark" and card("data-requests") == "0"
    asked = page.evaluate("performance.getEntriesByType('resource').filter(e => e.name.includes('/api/projection/point')).length")
    assert asked == 0
    pt = call(dash, page, "GET", f"/api/projection/point?map_id=room01_sim-a&row={row}").json()
    mark = _mark(page)
    assert mark["visible"] and mark["row"] == row
    assert mark["x"] == pytest.approx(pt["x"], abs=1e-4) and mark["y"] == pytest.approx(pt["y"], abs=1e-4)
    assert mark["centre"] == pytest.approx(mark["expected"], abs=1.0)  # drawn where plotly draws that point
    # zoomed so that the voxel lies outside the axes: the mark hides; autorange again: it is back in place
    page.evaluate(f"Plotly.relayout('proj-plot', {{'xaxis.range': [{pt['x'] + 10}, {pt['x'] + 11}]}})")
    page.wait_for_function("document.getElementById('proj-mark').classList.contains('hidden')", timeout=10_000)
    page.evaluate("Plotly.relayout('proj-plot', {'xaxis.autorange': true, 'yaxis.autorange': true})")
    page.wait_for_function("!document.getElementById('proj-mark').classList.contains('hidden')", timeout=10_000)
    mark = _mark(page)
    assert mark["centre"] == pytest.approx(mark["expected"], abs=1.0)
    assert page.evaluate("document.getElementById('proj-plot').data.length") == n_traces  # no trace for the mark
    mark_ms = card("data-update-ms")
    shot(page, "proj_02_pick")
    assert session(dash, page)["viewer_clients"] >= 1
    # a new query clears the tab's selection: the plot's box goes too
    page.evaluate("Plotly.relayout('proj-plot', {dragmode: 'select'})")
    page.mouse.move(box["x"] + 2, box["y"] + 2)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.9, steps=8)
    page.mouse.up()
    page.wait_for_function(f"{sel_js} > 0", timeout=30_000)
    submit_query(page, "bed")
    page.wait_for_function(f"{sel_js} === 0", timeout=30_000)
    assert call(dash, page, "GET", "/api/selection").json() is None
    print(f"projector: recolour {recolour_ms} ms, pick mark {mark_ms} ms in the page; test {time.time() - t_start:.1f} s")
    assert time.time() - t_start < 60


def _mark(page) -> dict:
    """The pick mark over the projector's plot: its voxel, whether it shows, its centre and where plotly puts that
    point (axes' offset + data -> pixel), in pixels of the plot element."""
    return page.evaluate("""(() => {
      const mk = document.getElementById('proj-mark'), el = document.getElementById('proj-plot');
      const fl = el._fullLayout, r = mk.getBoundingClientRect(), p = el.getBoundingClientRect();
      const x = Number(mk.dataset.x), y = Number(mk.dataset.y);
      return { visible: !mk.classList.contains('hidden') && r.width > 0, row: mk.dataset.row, x, y,
               centre: [r.left + r.width / 2 - p.left, r.top + r.height / 2 - p.top],
               expected: [fl.xaxis._offset + fl.xaxis.l2p(x), fl.yaxis._offset + fl.yaxis.l2p(y)] }; })()""")


def test_projector_selection_reaches_the_viewer_once(dash, maps):
    """The selected voxels reach the tab's viewer client as one point-cloud overlay in the selection
    colour; a pick afterwards sends its highlight only, not the (possibly 100k-voxel) selection again."""
    from _server import ViewerClient

    from backend.io import read_map

    m = read_map(maps[0])
    with _client(dash) as c:
        sid = c.headers["X-LSM-Session"]
        c.get("/api/session")
        v = ViewerClient(dash.url, f"/viewer/s/{sid}")
        try:
            t0 = time.time()
            while not dash.viewer.clients_of(sid):
                assert time.time() - t0 < 20, "the viewer client never connected"
                time.sleep(0.05)
            rows = np.flatnonzero(m.labels == m.label_set.id_of("floor"))[:500].tolist()
            assert c.post("/api/projection/selection", json={"rows": rows}).json()["n_selected"] == 500

            def overlays(name):
                return [x for x in v.messages() if x.get("type") == "PointCloudMessage" and x.get("name") == name]
            t0 = time.time()
            while not overlays("/overlay/selection"):
                assert time.time() - t0 < 20, "the selection overlay never reached the viewer"
                time.sleep(0.05)
            (sel,) = overlays("/overlay/selection")
            sofa = np.flatnonzero(m.labels == m.label_set.id_of("sofa"))
            top = m.positions[int(sofa[np.argmax(m.indices[sofa, 2])])]
            assert c.post("/api/pick", json={"ray_origin": [top[0], top[1], top[2] + 3.0],
                                             "ray_direction": [0, 0, -1]}).json()["hit"]
            t0 = time.time()
            while not overlays("/overlay/pick"):
                assert time.time() - t0 < 20, "the pick highlight never reached the viewer"
                time.sleep(0.05)
            time.sleep(0.3)
            assert len(overlays("/overlay/selection")) == 1
        finally:
            v.close()
