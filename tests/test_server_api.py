"""The dashboard's JSON API against a real uvicorn server over HTTP (httpx), with a real viser viewer.

Every route is exercised, results are compared with the backend computed directly, and bad
requests must come back as 4xx JSON bodies ``{"error": ..., "field": ...}`` naming the problem.
Each test is its own browser tab (a fresh ``X-LSM-Session``), so tests do not depend on each
other's order; the isolation and follow tests use two or three tabs at once.
"""

from __future__ import annotations

import csv
import io
import json
import os
import threading
import time

import httpx
import numpy as np
import pytest
import websockets.sync.client

from _server import LIGHT_EVAL, ViewerClient, running_dashboard, session_headers, viser_frame
from _server import dash, maps  # noqa: F401 - pytest fixtures

os.environ.setdefault("HF_HUB_OFFLINE", "1")

pytestmark = pytest.mark.timeout(300)


def tab(dash) -> httpx.Client:
    """A new browser tab: a client whose every request carries a fresh session id."""
    return httpx.Client(base_url=dash.url, timeout=120, headers=session_headers())


@pytest.fixture
def client(dash):
    with tab(dash) as c:
        yield c


def sid_of(c: httpx.Client) -> str:
    return c.headers["X-LSM-Session"]


def session_of(dash, c):
    return dash.services.sessions.peek(sid_of(c))


def err(r, status, field=None, contains=None):
    assert r.status_code == status, (r.status_code, r.text)
    body = r.json()
    assert set(body) == {"error", "field"}, body
    assert isinstance(body["error"], str) and body["error"]
    if field is not None:
        assert body["field"] == field, body
    if contains is not None:
        assert contains in body["error"], body
    return body


def wait_until(pred, timeout=10.0, what="condition"):
    t0 = time.time()
    while not pred():
        assert time.time() - t0 < timeout, f"timed out waiting for {what}"
        time.sleep(0.05)


def direct(map_path, text, **kw):
    from backend.encoders import get_encoder
    from backend.io import read_map
    from backend.query import run_query

    m = read_map(map_path)
    return m, run_query(m, text, get_encoder("minilm"), **kw)


class Events:
    """The events of one tab's stream (GET /api/events?session=...), collected in a thread."""

    def __init__(self, dash, sid):
        self.got: list[dict] = []
        self.open = threading.Event()
        self._t = threading.Thread(target=self._run, args=(dash.url + f"api/events?session={sid}",), daemon=True)
        self._t.start()
        assert self.open.wait(10)
        time.sleep(0.3)

    def _run(self, url):
        with httpx.stream("GET", url, timeout=60) as s:
            self.open.set()
            for line in s.iter_lines():
                if line.startswith("data:"):
                    self.got.append(json.loads(line[5:]))

    def of(self, kind):
        return [e for e in list(self.got) if e["type"] == kind]


# ------------------------------------------------------------------------------------------ pages
def test_pages_and_assets(client):
    r = client.get("/")
    assert r.status_code == 200 and "LSM Inspector" in r.text and "/vendor/plotly.min.js" in r.text
    assert "cdn" not in r.text.lower()
    assert client.get("/static/app.css").status_code == 200
    js = client.get("/vendor/plotly.min.js")
    assert js.status_code == 200 and len(js.content) > 1_000_000
    spec = client.get("/openapi.json").json()
    for path in ("/api/maps", "/api/query", "/api/query/threshold", "/api/panels", "/api/classes", "/api/pick",
                 "/api/selection", "/api/camera", "/api/colour", "/api/eval", "/api/export/view.png",
                 "/api/export/metrics.csv", "/api/export", "/api/schema", "/api/session", "/api/sessions",
                 "/api/session/follow", "/api/events"):
        assert path in spec["paths"], path
    assert "QueryRequest" in spec["components"]["schemas"]
    docs = client.get("/docs")
    assert docs.status_code == 200 and "openapi.json" in docs.text and "cdn" not in docs.text.lower()
    err(client.get("/no/such/page"), 404, contains="/no/such/page")


def test_viewer_proxy_http_and_websocket(client, dash):
    import viser

    r = client.get("/viewer/")
    assert r.status_code == 200 and "<html" in r.text.lower() and "root" in r.text
    assert client.get("/viewer", follow_redirects=False).status_code == 307
    # a tab's viewer page lives under its session path (same viser page, its websocket path differs)
    sid = sid_of(client)
    r = client.get(f"/viewer/s/{sid}/?hideViserLogo")
    assert r.status_code == 200 and "<html" in r.text.lower()
    r = client.get(f"/viewer/s/{sid}", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == f"/viewer/s/{sid}/"
    err(client.get("/viewer/s/bad!/"), 400, "session")
    # the viewer's websockets through the proxy: viser's versioned sub-protocol, binary messages
    for path in ("viewer", f"viewer/s/{sid}"):
        url = dash.url.replace("http://", "ws://") + path
        with websockets.sync.client.connect(url, subprotocols=[f"viser-v{viser.__version__}"], open_timeout=10,
                                            max_size=None) as ws:
            assert ws.subprotocol == f"viser-v{viser.__version__}"
            msg = ws.recv(timeout=10)
            assert isinstance(msg, bytes) and len(msg) > 0 and viser_frame(msg)


def test_viewer_client_path_is_its_session(dash):
    """viser's internals behind the session of a client: the websocket path (fails loudly on an upgrade)."""
    from app.viewer import client_request_path, session_of_path

    assert session_of_path("/s/abcdefgh12") == "abcdefgh12" and session_of_path("/s/abcdefgh12/?x=1") == "abcdefgh12"
    assert session_of_path("/") is None and session_of_path("/s/short") is None and session_of_path("/s/a/b") is None
    v = ViewerClient(dash.url, "/viewer/s/pathcheck01")
    try:
        wait_until(lambda: dash.viewer.clients_of("pathcheck01"), what="the viewer client")
        (c,) = dash.viewer.clients_of("pathcheck01")
        assert client_request_path(dash.viewer._server, c.client_id) == "/s/pathcheck01"
        with pytest.raises(LookupError):
            client_request_path(dash.viewer._server, 10 ** 9)
    finally:
        v.close()


# ------------------------------------------------------------------------------------------ sessions
PER_SESSION = [("GET", "/api/query", None), ("POST", "/api/query", {"text": "sofa"}),
               ("POST", "/api/query/threshold", {"value": 0.3}), ("POST", "/api/colour", {"colour_by": "gt"}),
               ("GET", "/api/panels", None), ("GET", "/api/classes", None), ("POST", "/api/view", {"main_id": "x"}),
               ("GET", "/api/view/cut", None), ("POST", "/api/view/cut", {"mode": "none"}),
               ("GET", "/api/voxels/room01_sim-a/0", None), ("GET", "/api/pick", None),
               ("POST", "/api/pick", {"ray_origin": [0, 0, 5], "ray_direction": [0, 0, -1]}),
               ("GET", "/api/selection", None), ("DELETE", "/api/selection", None), ("GET", "/api/camera", None),
               ("POST", "/api/camera", {"preset": "top"}), ("GET", "/api/export/metrics.csv", None),
               ("POST", "/api/export", {"kind": "csv"}), ("GET", "/api/session", None), ("GET", "/api/sessions", None),
               ("POST", "/api/session/follow", {"presenter": None}), ("GET", "/api/eval", None),
               ("POST", "/api/eval", None)]


@pytest.mark.parametrize("method,path,body", PER_SESSION, ids=[f"{m} {p}" for m, p, _ in PER_SESSION])
def test_session_header_required(dash, method, path, body):
    with httpx.Client(base_url=dash.url, timeout=60) as c:
        err(c.request(method, path, json=body), 400, "X-LSM-Session", "X-LSM-Session")
        for bad in ("short", "x" * 65, "has space1", "semi;colon9"):
            err(c.request(method, path, json=body, headers={"X-LSM-Session": bad}), 400, "X-LSM-Session")


def test_shared_routes_need_no_session(dash):
    with httpx.Client(base_url=dash.url, timeout=60) as c:
        for path in ("/api/status", "/api/maps", "/api/maps/room01_sim-a", "/api/labels", "/api/schema"):
            assert c.get(path).status_code == 200, path


def test_unknown_session_starts_from_the_defaults(dash):
    """A new tab never inherits another tab's state: the first tab's query, colours and cut stay its own."""
    with tab(dash) as a, tab(dash) as b:
        a.post("/api/query", json={"text": "bed", "mode": "threshold", "threshold": 0.4})
        a.post("/api/colour", json={"colour_by": "gt"})
        a.post("/api/view/cut", json={"mode": "height", "z": 1.0})
        s = b.get("/api/session").json()
        assert s["id"] == sid_of(b) and s["query"] is None and s["colour_by"] == "match"
        assert s["cut"]["mode"] == "auto" and s["following"] is None and s["followers"] == 0
        assert s["main_id"] == "room01_sim-a" and s["gt"] == {"mode": "auto", "labels": [], "include_void": False}
        assert b.get("/api/query").json()["query"] is None
        sa = a.get("/api/session").json()
        assert sa["query"]["text"] == "bed" and sa["colour_by"] == "gt" and sa["cut"]["z"] == 1.0


def test_two_sessions_never_see_each_other(dash, maps):
    """Two tabs query at the same time; each one's summary, panels, scene colours and exports are its own."""
    from backend.io.export import read_points

    with tab(dash) as a, tab(dash) as b:
        bodies = {"a": {"text": "sofa", "mode": "threshold", "threshold": 0.3},
                  "b": {"text": "bed", "mode": "threshold", "threshold": 0.35}}
        out = {}
        threads = [threading.Thread(target=lambda k, c: out.__setitem__(k, c.post("/api/query", json=bodies[k])),
                                    args=(k, c)) for k, c in (("a", a), ("b", b))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        for k, c in (("a", a), ("b", b)):
            want = direct(maps[0], bodies[k]["text"], mode="threshold", threshold=bodies[k]["threshold"])[1]
            assert out[k].status_code == 200 and out[k].json()["slots"][0]["n_matches"] == want.n_matches
            q = c.get("/api/query").json()
            assert q["query"]["text"] == bodies[k]["text"] and q["slots"][0]["n_matches"] == want.n_matches
            assert c.get("/api/panels").json()["text"] == bodies[k]["text"]
            assert c.get("/api/session").json()["query"]["threshold"] == bodies[k]["threshold"]
            rows = list(csv.DictReader(io.StringIO(c.get("/api/export/metrics.csv").text)))
            assert rows[0]["query"] == bodies[k]["text"] and int(rows[0]["n_matches"]) == want.n_matches
            assert c.get("/api/export/metrics.json").json()["query"]["text"] == bodies[k]["text"]
            # the session's scene shows its own mask: orange exactly where its query matches
            cols = session_of(dash, c).scene.clouds[0].colors
            np.testing.assert_array_equal((cols == [255, 127, 14]).all(axis=1), want.mask)
            f = dash.services.export_dir / f"check_{k}.ply"
            f.parent.mkdir(parents=True, exist_ok=True)
            f.write_bytes(c.get("/api/export/voxels.ply").content)
            _, pc = read_points(f)
            assert int((pc == [255, 127, 14]).all(axis=1).sum()) == want.n_matches
        listing = {r["id"]: r for r in a.get("/api/sessions").json()["sessions"]}
        assert "'sofa'" in listing[sid_of(a)]["label"] and "'bed'" in listing[sid_of(b)]["label"]


def test_viewer_clients_tied_to_their_session(dash):
    """Two viewer websockets at /viewer/s/A and /viewer/s/B: each is A's or B's client and gets only
    its own session's colours; a follower's client is moved to the presenter's scene."""
    with tab(dash) as a, tab(dash) as b:
        a.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.3})
        b.post("/api/query", json={"text": "bed", "mode": "threshold", "threshold": 0.3})
        va, vb = ViewerClient(dash.url, f"/viewer/s/{sid_of(a)}"), ViewerClient(dash.url, f"/viewer/s/{sid_of(b)}")
        try:
            wait_until(lambda: dash.viewer.clients_of(sid_of(a)) and dash.viewer.clients_of(sid_of(b)),
                       what="both viewer clients")
            (ca,), (cb,) = dash.viewer.clients_of(sid_of(a)), dash.viewer.clients_of(sid_of(b))
            assert dash.viewer.client_session(ca.client_id) == sid_of(a) != dash.viewer.client_session(cb.client_id)
            assert a.get("/api/session").json()["viewer_clients"] == 1
            col_a = session_of(dash, a).scene.clouds[0].shown_shaded_colors().tobytes()
            col_b = session_of(dash, b).scene.clouds[0].shown_shaded_colors().tobytes()
            assert col_a != col_b
            wait_until(lambda: va.has_bytes(col_a) and vb.has_bytes(col_b), what="each client's colours")
            assert not va.has_bytes(col_b) and not vb.has_bytes(col_a)
            clouds = [m for m in va.messages() if m.get("type") == "PointCloudMessage"]
            assert [m["name"] for m in clouds] == ["/maps/m0"] and clouds[0]["owner"] == str(ca.client_id)
            # both clients' cloud handles hold the map's one array of voxel centres, not a copy each
            ha = session_of(dash, a).scene._handles[ca.client_id][1]["/maps/m0"]
            hb = session_of(dash, b).scene._handles[cb.client_id][1]["/maps/m0"]
            c0 = session_of(dash, a).scene.clouds[0]  # (sent packed: relative to the node, float16 where exact enough)
            assert ha._impl.props.points is hb._impl.props.points is c0._geom.packed(c0._points)[1]
            # a recolour reaches only its own session's client
            n_b = len(vb.raw())
            a.post("/api/colour", json={"colour_by": "gt"})
            gt_a = session_of(dash, a).scene.clouds[0].shown_shaded_colors().tobytes()
            wait_until(lambda: va.has_bytes(gt_a), what="the recolour")
            time.sleep(0.3)
            assert not any(gt_a in raw for raw in vb.raw()[n_b:])
            # B follows A: B's client now gets A's scene, and A's camera within a second
            assert b.post("/api/session/follow", json={"presenter": sid_of(a)}).json()["following"] == sid_of(a)
            wait_until(lambda: vb.has_bytes(gt_a), what="the presenter's scene at the follower")
            n_b = len(vb.raw())
            t0 = time.time()
            va.send_camera((7.0, -1.5, 4.25), (2.0, 1.0, 0.5))

            def mirrored():
                return any(m.get("type") == "SetCameraPositionMessage" and
                           np.allclose(m["position"], (7.0, -1.5, 4.25)) for raw in vb.raw()[n_b:]
                           for m in viser_frame(raw))
            wait_until(mirrored, timeout=1.0, what="the presenter's camera at the follower")
            assert time.time() - t0 < 1.0
            assert a.get("/api/camera").json()["position"] == [7.0, -1.5, 4.25]
            # stop following: B's client shows B's own scene again
            n_b = len(vb.raw())
            b.post("/api/session/follow", json={"presenter": None})
            col_b_now = session_of(dash, b).scene.clouds[0].shown_shaded_colors().tobytes()
            wait_until(lambda: any(col_b_now in raw for raw in vb.raw()[n_b:]), what="the follower's own scene")
            # a dropped session's nodes leave its clients
            n_a = len(va.raw())
            assert dash.services.sessions.drop(sid_of(a))

            def removed():
                return any(m.get("type") == "RemoveSceneNodeMessage" and m.get("name") == "/maps/m0"
                           for raw in va.raw()[n_a:] for m in viser_frame(raw))
            wait_until(removed, what="the dropped session's nodes to go")
        finally:
            va.close()
            vb.close()
        wait_until(lambda: not dash.viewer.clients_of(sid_of(a)), what="the disconnect")


def test_follow_mode(dash):
    with tab(dash) as a, tab(dash) as b, tab(dash) as c:
        a.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.3})
        b.post("/api/query", json={"text": "bed"})
        ev = Events(dash, sid_of(b))
        err(b.post("/api/session/follow", json={"presenter": sid_of(b)}), 400, "presenter", "itself")
        err(b.post("/api/session/follow", json={"presenter": "nosuchsession"}), 404, "presenter")
        err(b.post("/api/session/follow", json={"presenter": "bad id"}), 400, "presenter")
        s = b.post("/api/session/follow", json={"presenter": sid_of(a)}).json()
        assert s["id"] == sid_of(b) and s["following"] == sid_of(a) and s["query"]["text"] == "sofa"
        assert a.get("/api/session").json()["followers"] == 1
        # the follower reads the presenter's state
        assert b.get("/api/query").json() == a.get("/api/query").json()
        assert b.get("/api/panels").json()["text"] == "sofa"
        rows = list(csv.DictReader(io.StringIO(b.get("/api/export/metrics.csv").text)))
        assert rows[0]["query"] == "sofa"
        # and cannot change anything
        for method, path, body in [("POST", "/api/query", {"text": "chair"}), ("POST", "/api/query/threshold",
                                   {"value": 0.4}), ("POST", "/api/colour", {"colour_by": "gt"}),
                                   ("POST", "/api/view", {"main_id": "room01_sim-b"}),
                                   ("POST", "/api/view/cut", {"mode": "none"}),
                                   ("POST", "/api/pick", {"ray_origin": [1, 1, 5], "ray_direction": [0, 0, -1]}),
                                   ("DELETE", "/api/selection", None), ("POST", "/api/camera", {"preset": "top"}),
                                   ("POST", "/api/voxels/room01_sim-a/0", None)]:
            err(b.request(method, path, json=body), 409, "follow", "read-only")
        # the presenter's next query reaches the follower's event stream and its GET routes
        a.post("/api/query", json={"text": "chair", "mode": "threshold", "threshold": 0.3})
        wait_until(lambda: any(e["data"]["query"]["text"] == "chair" for e in ev.of("query")), timeout=1.0,
                   what="the presenter's query event")
        assert b.get("/api/query").json()["query"]["text"] == "chair"
        assert [e["data"].get("following") for e in ev.of("follow")][:1] == [sid_of(a)]
        # following a follower follows its presenter
        assert c.post("/api/session/follow", json={"presenter": sid_of(b)}).json()["following"] == sid_of(a)
        err(a.post("/api/session/follow", json={"presenter": sid_of(b)}), 400, "presenter")
        # stop: the follower's own state is back, and it can change it again
        s = b.post("/api/session/follow", json={"presenter": None}).json()
        assert s["following"] is None and s["query"]["text"] == "bed"
        assert b.post("/api/colour", json={"colour_by": "gt"}).status_code == 200


def test_sessions_bounded_and_dropped_when_idle(maps, tmp_path):
    """--max-sessions drops the least recently used tab; --session-timeout drops idle ones."""
    with running_dashboard([maps[0].parent], export_dir=tmp_path, session_timeout=1.5, max_sessions=2) as d:
        with httpx.Client(base_url=d.url, timeout=60) as c:
            h = [session_headers() for _ in range(3)]
            for k, hh in enumerate(h):
                assert c.post("/api/colour", json={"colour_by": "gt"}, headers=hh).status_code == 200
                time.sleep(0.05 * k)
            ids = d.services.sessions.ids()
            assert len(ids) == 2 and h[0]["X-LSM-Session"] not in ids
            assert c.get("/api/session", headers=h[0]).json()["colour_by"] == "match"  # a new session, defaults
            wait_until(lambda: len(d.services.sessions) == 0, timeout=10, what="the idle sessions to go")
            assert c.get("/api/status").json()["sessions"] == 0


# ------------------------------------------------------------------------------------------ maps
def test_status_maps_labels_schema(client, maps):
    from backend.query import mode_names, query_schema

    client.get("/api/session")  # this tab's session exists from its first per-tab request
    s = client.get("/api/status").json()
    assert s["ready"] and s["encoders"] == {"minilm": "ready"} and s["viewer_port"] > 0 and s["sessions"] >= 1
    ms = client.get("/api/maps").json()
    ids = [m["id"] for m in ms["maps"]]
    assert ids == ["room01_sim-a", "room01_sim-b"] and ms["main_id"] == "room01_sim-a"
    a = ms["maps"][0]
    assert a["method"] == "room-sim-a" and a["encoder"] == "minilm" and a["cell_size"] == pytest.approx(0.1)
    assert a["simulated"] is True and a["dim"] == 384 and a["n_voxels"] > 5000
    assert a["name"] == "room01/room-sim-a/0.1m" and a["has_labels"] is True
    d = client.get("/api/maps/room01_sim-a").json()
    assert d["labels"]["sofa"] > 100 and len(d["bounds"]["min"]) == 3
    err(client.get("/api/maps/nope"), 404, "map_id", "nope")
    err(client.get("/api/maps/..%2F..%2Fetc%2Fpasswd"), 404)
    lab = client.get("/api/labels").json()
    assert lab["name"] == "mpcat40" and len(lab["labels"]) == 42
    assert lab["modes"] == list(mode_names())
    assert lab["labels"][0]["query"] is False and lab["labels"][3]["query"] is True
    sch = client.get("/api/schema").json()
    assert sch["query"] == json.loads(json.dumps(query_schema()))
    assert sch["query"]["default_mode"] == "segmentation"
    assert sch["colour_modes"] == ["match", "score", "gt", "rgb", "confusion"]
    assert sch["cut_modes"] == ["auto", "none", "height"]
    assert sch["palette"]["match"] == "#ff7f0e" and sch["palette"]["non_match"] == "#1f77b4"
    assert sch["palette"]["tp"] == "#2ca02c" and set(sch["palette"]) >= {"fp", "fn", "tn"}
    # the request model is generated from the schema: one field per option, dotted ones nested
    spec = client.get("/openapi.json").json()["components"]["schemas"]
    props = spec["QueryRequest"]["properties"]
    tops = {o["name"].split(".")[0] for o in sch["query"]["options"]}
    assert tops | {"text", "map_id", "mode", "gt"} == set(props)
    assert set(spec["PostprocessOptions"]["properties"]) == {o["name"].split(".")[1] for o in sch["query"]["options"]
                                                             if o["name"].startswith("postprocess.")}


# ------------------------------------------------------------------------------------------ query
@pytest.mark.parametrize("mode", ["vlmaps", "threshold", "segmentation", "relevancy"])
def test_query_modes_match_backend(client, maps, mode):
    r = client.post("/api/query", json={"text": "sofa", "mode": mode, "threshold": 0.3})
    assert r.status_code == 200, r.text
    body = r.json()
    slot = body["slots"][0]
    m, res = direct(maps[0], "sofa", mode=mode, threshold=0.3)
    assert slot["n_matches"] == res.n_matches
    assert slot["gt_labels"] == ["sofa"]
    from backend.metrics import confusion_metrics
    from backend.query import truth_mask

    t, e = truth_mask(m, ["sofa"])
    want = confusion_metrics(res.mask, t, e)
    for k in ("tp", "fp", "fn", "tn"):
        assert slot["metrics"][k] == want[k]
    assert slot["metrics"]["f1"] == pytest.approx(want["f1"], nan_ok=True)
    assert body["legend"]["colour_by"] == "match"
    items = {i["label"]: i["count"] for i in body["legend"]["items"]}
    assert items["match"] == res.n_matches and items["match"] + items["no match"] == m.n
    assert body["timing_ms"]["total"] > 0
    cur = client.get("/api/query").json()
    assert cur["query"]["mode"] == mode and cur["slots"][0]["n_matches"] == res.n_matches


def test_default_query_is_segmentation(client, maps):
    from backend.encoders import get_encoder
    from backend.io import read_map
    from backend.query import QueryParams, run

    body = client.post("/api/query", json={"text": "sofa"}).json()
    assert body["query"]["mode"] == "segmentation"
    m = read_map(maps[0])
    want = run(m, QueryParams("sofa"), get_encoder("minilm"))
    assert body["slots"][0]["n_matches"] == want.n_matches and body["slots"][0]["warning"] is None
    # label queries in segmentation mode come from the shared segmentation cache: same result as run()
    for text in ("chest of drawers", "wall", "tv_monitor", "place to sit"):
        for tpl in ("none", "openscene"):
            got = client.post("/api/query", json={"text": text, "templates": tpl}).json()["slots"][0]
            assert got["n_matches"] == run(m, QueryParams(text, templates=tpl), get_encoder("minilm")).n_matches


def test_wide_mask_warning(client, maps):
    """A mask over more than half of the map gets a visible warning (issue 8 §3)."""
    body = client.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": -1.0}).json()
    slot = body["slots"][0]
    assert slot["n_matches"] > slot["n_voxels"] / 2
    assert "the mask covers 100% of the map" in slot["warning"] and "segmentation" in slot["warning"]
    body = client.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.3}).json()
    assert body["slots"][0]["warning"] is None
    body = client.post("/api/query/threshold", json={"value": -1.0}).json()
    assert body["slots"][0]["warning"].startswith("the mask covers")


def test_query_options_and_ground_truth(client, maps):
    body = {"text": "place to sit", "mode": "vlmaps", "templates": "openscene", "negatives": "labels",
            "postprocess": {"where": "topdown", "closing": True, "blur": False, "threshold": True, "dilation": False},
            "gt": {"mode": "labels", "labels": ["chair", "sofa"], "include_void": True}}
    r = client.post("/api/query", json=body)
    assert r.status_code == 200, r.text
    slot = r.json()["slots"][0]
    from backend.query import PostProcess

    m, res = direct(maps[0], "place to sit", mode="vlmaps", templates="openscene", negatives="labels",
                    postprocess_opts=PostProcess(where="topdown", blur=False, dilation=False))
    assert slot["n_matches"] == res.n_matches
    assert slot["gt_labels"] == ["chair", "sofa"]
    m_tn = slot["metrics"]["tp"] + slot["metrics"]["fp"] + slot["metrics"]["fn"] + slot["metrics"]["tn"]
    assert m_tn == m.n  # include_void: every voxel is evaluated
    q = client.get("/api/query").json()["query"]
    assert {k: q["postprocess"][k] for k in body["postprocess"]} == body["postprocess"]  # (others: defaults)
    assert q["gt"] == body["gt"] and q["negatives"] == "labels"
    # free text with automatic GT: no metrics, an explanation instead
    slot = client.post("/api/query", json={"text": "place to sit"}).json()["slots"][0]
    assert slot["metrics"] is None and "not a label name" in slot["gt_note"]
    slot = client.post("/api/query", json={"text": "sofa", "gt": {"mode": "none"}}).json()["slots"][0]
    assert slot["metrics"] is None and slot["gt_labels"] is None and "switched off" in slot["gt_note"]
    # relevancy options
    r = client.post("/api/query", json={"text": "bed", "mode": "relevancy", "relevancy_negatives": ["object", "floor"],
                                        "temperature": 0.05, "cutoff": 0.6})
    _, res = direct(maps[0], "bed", mode="relevancy", relevancy_negatives=["object", "floor"], temperature=0.05,
                    cutoff=0.6)
    assert r.json()["slots"][0]["n_matches"] == res.n_matches


def test_query_errors(client):
    err(client.post("/api/query", json={"text": ""}), 400, "query", "empty")
    err(client.post("/api/query", json={"text": "   "}), 400, "query")
    err(client.post("/api/query", json={"text": "x" * 1001}), 422, "text", "1000")
    err(client.post("/api/query", json={"text": "sofa", "mode": "magic"}), 422, "mode")
    err(client.post("/api/query", json={"text": "sofa", "templates": "nope"}), 422, "templates")
    err(client.post("/api/query", json={"text": "sofa", "gt": {"mode": "labels", "labels": ["unicorn"]}}), 400,
        "label", "unicorn")
    err(client.post("/api/query", json={"text": "sofa", "gt": {"mode": "labels", "labels": []}}), 400, "gt.labels")
    err(client.post("/api/query", json={"text": "sofa", "gt": {"mode": "maybe"}}), 422, "gt.mode")
    err(client.post("/api/query", json={"text": "sofa", "map_id": "../../etc/passwd"}), 404, "map_id")
    err(client.post("/api/query", json={"text": "sofa", "temperature": 0}), 422, "temperature")
    err(client.post("/api/query", json={"text": "sofa", "threshold": 1.5}), 422, "threshold")
    err(client.post("/api/query", json={"text": "sofa", "postprocess": {"where": "sky"}}), 422, "postprocess.where")
    err(client.post("/api/query", json={"text": "sofa", "relevancy_negatives": []}), 400, "relevancy_negatives")
    err(client.post("/api/query", json={"text": "sofa", "bogus": 1}), 422, "bogus")
    err(client.post("/api/query", content=b"{not json", headers={"content-type": "application/json"}), 422)
    err(client.post("/api/query", json={"text": 5}), 422, "text")
    # the session is still fine
    assert client.post("/api/query", json={"text": "sofa"}).status_code == 200


def test_threshold_slider(client, maps):
    err(client.post("/api/query/threshold", json={"value": 0.3}), 409, "value", "no query")
    client.post("/api/query", json={"text": "table", "mode": "vlmaps"})
    err(client.post("/api/query/threshold", json={"value": 0.3}), 409, "mode", "vlmaps")
    client.post("/api/query", json={"text": "table", "mode": "threshold", "threshold": 0.2})
    m, res = direct(maps[0], "table", mode="threshold", threshold=0.2)
    for v in (0.35, 0.5, 0.1):
        r = client.post("/api/query/threshold", json={"value": v})
        assert r.status_code == 200, r.text
        assert r.json()["slots"][0]["n_matches"] == int((res.scores >= v).sum())
        assert r.json()["query"]["threshold"] == pytest.approx(v)
    err(client.post("/api/query/threshold", json={"value": "high"}), 422, "value")
    err(client.post("/api/query/threshold", json={"value": 3.0}), 400, "value")
    # relevancy mode moves the cut-off
    client.post("/api/query", json={"text": "table", "mode": "relevancy"})
    r = client.post("/api/query/threshold", json={"value": 0.7})
    _, rr = direct(maps[0], "table", mode="relevancy", cutoff=0.7)
    assert r.json()["slots"][0]["n_matches"] == rr.n_matches and r.json()["query"]["cutoff"] == pytest.approx(0.7)


def test_colour_modes(client, dash):
    client.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.3})
    seqs = []
    for mode in ("score", "gt", "rgb", "confusion", "match"):
        r = client.post("/api/colour", json={"colour_by": mode})
        assert r.status_code == 200, r.text
        leg = r.json()
        assert leg["colour_by"] == mode
        seqs.append(leg["seq"])
        cols = session_of(dash, client).scene.clouds[0].colors
        if mode == "match":
            assert {tuple(c) for c in np.unique(cols, axis=0)} == {(255, 127, 14), (31, 119, 180)}
        if mode == "confusion":
            labels = {i["label"]: i["count"] for i in leg["items"]}
            q = client.get("/api/query").json()["slots"][0]["metrics"]
            assert labels["TP"] == q["tp"] and labels["FP"] == q["fp"] and labels["FN"] == q["fn"]
            assert (cols == [44, 160, 44]).all(axis=1).sum() == q["tp"]
        if mode == "score":
            cb = leg["colorbar"]
            assert cb["range"] == "query" and cb["min"] < cb["max"] and len(cb["stops"]) >= 8
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    leg = client.post("/api/colour", json={"colour_by": "score", "score_range": "fixed", "fixed_range": [0.1, 0.4]}).json()
    assert leg["colorbar"]["min"] == 0.1 and leg["colorbar"]["max"] == 0.4 and leg["colorbar"]["range"] == "fixed"
    err(client.post("/api/colour", json={"colour_by": "rainbow"}), 422, "colour_by")
    err(client.post("/api/colour", json={"colour_by": "score", "score_range": "fixed", "fixed_range": [1, 0]}), 400,
        "fixed_range")
    # confusion colours without a ground truth fall back to match, and say so
    client.post("/api/query", json={"text": "something to sit on"})
    leg = client.post("/api/colour", json={"colour_by": "confusion"}).json()
    assert leg["colour_by"] == "match" and leg["requested"] == "confusion" and "ground truth" in leg["note"]
    # the query response carries the legend the colour request left
    assert client.post("/api/query", json={"text": "sofa"}).json()["legend"]["requested"] == "confusion"


def test_overlapping_colour_requests_latest_wins(client, dash):
    """score -> fixed range -> match fired at once: the session ends in the colouring of the highest
    sequence number, and that is what its legend and GET /api/session say (issue 8 §3)."""
    client.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.3})
    for _ in range(3):
        bodies = [{"colour_by": "score"}, {"colour_by": "score", "score_range": "fixed", "fixed_range": [0.1, 0.5]},
                  {"colour_by": "match"}, {"colour_by": "gt"}]
        out: list = [None] * len(bodies)
        ths = [threading.Thread(target=lambda k: out.__setitem__(k, client.post("/api/colour", json=bodies[k]).json()),
                                args=(k,)) for k in range(len(bodies))]
        for t in ths:
            t.start()
        for t in ths:
            t.join(60)
        last = max(out, key=lambda leg: leg["seq"])
        s = client.get("/api/session").json()
        assert s["colour_by"] == last["colour_by"] and s["colour_seq"] == last["seq"]
        assert client.get("/api/query").json()["legend"]["seq"] == last["seq"]


def test_panels_pr_and_histogram(client, maps):
    client.post("/api/query", json={"text": "bed", "mode": "threshold", "threshold": 0.3})
    p = client.get("/api/panels").json()
    from backend.metrics import average_precision, best_f1_threshold, otsu_threshold
    from backend.query import truth_mask

    m, res = direct(maps[0], "bed", mode="threshold", threshold=0.3)
    t, e = truth_mask(m, ["bed"])
    assert p["pr"]["ap"] == pytest.approx(average_precision(res.scores, t, e))
    bt, bf = best_f1_threshold(res.scores, t, e)
    assert p["pr"]["best_threshold"] == pytest.approx(bt) and p["pr"]["best_f1"] == pytest.approx(bf)
    assert p["otsu"] == pytest.approx(otsu_threshold(res.scores[e]))
    assert sum(p["hist"]["pos"]) == int(t.sum()) and sum(p["hist"]["neg"]) == int((e & ~t).sum())
    assert sum(p["hist"]["all"]) == m.n
    assert len(p["pr"]["precision"]) == len(p["pr"]["recall"]) == len(p["pr"]["thresholds"]) <= 401
    assert p["current"]["threshold"] == pytest.approx(0.3)
    err(client.get("/api/panels?slot=1"), 400, "slot")
    err(client.get("/api/panels?slot=7"), 422, "slot")


def test_panels_need_a_query(client):
    err(client.get("/api/panels"), 409, contains="no query")


def test_per_class_table(client, maps):
    client.post("/api/query", json={"text": "sofa", "mode": "segmentation"})
    t0 = time.time()
    while True:
        r = client.get("/api/classes").json()
        if r["status"] != "running":
            break
        assert 0 <= r["progress"] <= 1
        assert time.time() - t0 < 120
        time.sleep(0.3)
    assert r["status"] == "done", r
    assert r["mode"] == "segmentation" and r["map_id"] == "room01_sim-a"
    rows = {x["label"]: x for x in r["rows"]}
    assert {"sofa", "bed", "wall", "floor", "chair"} <= set(rows)
    assert "unlabeled" not in rows and "void" not in rows
    m, res = direct(maps[0], "chair", mode="segmentation")
    assert rows["chair"]["n_pred"] == res.n_matches
    assert rows["wall"]["n_true"] == int((m.labels == m.label_set.id_of("wall")).sum())
    assert all(0 <= x["f1"] <= 1 for x in r["rows"] if x["f1"] is not None)


# ------------------------------------------------------------------------------------------ voxels
def test_voxel_pick_and_events(client, dash, maps):
    client.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.3})
    from backend.io import read_map

    m = read_map(maps[0])
    sofa = np.flatnonzero(m.labels == m.label_set.id_of("sofa"))
    row = int(sofa[np.argmax(m.indices[sofa, 2])])  # a top voxel of the sofa
    v = client.get(f"/api/voxels/room01_sim-a/{row}").json()
    assert v["label"] == "sofa" and v["instance"] == int(m.instances[row])
    assert len(v["nearest_labels"]) == 5 and v["rgb"].startswith("#")
    f = m.features[row].astype(np.float32)
    from backend.encoders import embed_texts, get_encoder

    tq = embed_texts(get_encoder("minilm"), ["sofa"], "none")[0]
    assert v["similarity"] == pytest.approx(float(f @ tq / np.linalg.norm(f)), abs=1e-4)
    err(client.get(f"/api/voxels/room01_sim-a/{m.n}"), 404, "row")
    err(client.get("/api/voxels/room01_sim-a/-1"), 422)
    err(client.get("/api/voxels/nope/0"), 404, "map_id")
    # a GET only reads; POST is the same answer and highlights the voxel's instance in the tab's view
    scene = session_of(dash, client).scene
    client.delete("/api/selection")
    assert "pick" not in scene._overlays
    assert client.get(f"/api/voxels/room01_sim-a/{row}").json() == v and "pick" not in scene._overlays
    h = client.post(f"/api/voxels/room01_sim-a/{row}").json()
    assert h == {**v, "instance_size": h["instance_size"]} and h["instance_size"] > 10 and "pick" in scene._overlays

    # SSE stream of this tab: a pick (what a click in the viewer does) is pushed to it, not to another tab
    ev, other = Events(dash, sid_of(client)), Events(dash, "someothertab1")
    top = m.positions[row]
    r = client.post("/api/pick", json={"ray_origin": [top[0], top[1], top[2] + 3.0], "ray_direction": [0, 0, -1]})
    p = r.json()
    assert p["hit"] and p["voxel"]["row"] == row and p["voxel"]["label"] == "sofa"
    assert p["voxel"]["instance_size"] == int((m.instances == m.instances[row]).sum())
    wait_until(lambda: ev.of("pick"), what="the pick event")
    assert ev.of("pick")[0]["data"]["row"] == row and ev.of("pick")[0]["session"] == sid_of(client)
    assert not other.of("pick")
    assert {e["type"] for e in ev.got} >= {"status"}  # the global events too
    assert client.get("/api/pick").json()["voxel"]["row"] == row
    miss = client.post("/api/pick", json={"ray_origin": [100, 100, 100], "ray_direction": [0, 0, 1]}).json()
    assert miss == {"hit": False, "voxel": None}
    err(client.post("/api/pick", json={"ray_origin": [0, 0], "ray_direction": [0, 0, 1]}), 422, "ray_origin")
    err(client.get("/api/events?session=bad"), 400, "session")


def test_box_selection(client, maps):
    from app.viewer import camera_looking_at, rect_select
    from backend.io import read_map

    m = read_map(maps[0])
    cam = {"position": [3.0, 2.0, 8.0], "look_at": [3.0, 2.0001, 0.0], "up": [0, 0, 1], "fov": 1.0, "aspect": 1.5}
    r = client.post("/api/selection", json={"screen_min": [0.3, 0.3], "screen_max": [0.6, 0.7], "camera": cam})
    assert r.status_code == 200, r.text
    s = r.json()
    want = rect_select(m.positions, camera_looking_at(cam["position"], cam["look_at"], cam["up"], fov=1.0, aspect=1.5),
                       (0.3, 0.3), (0.6, 0.7))
    assert s["n_selected"] == int(want.sum()) > 0
    hist = {x["label"]: x["count"] for x in s["maps"][0]["labels"]}
    assert sum(hist.values()) <= s["n_selected"] and "floor" in hist
    assert client.get("/api/selection").json()["n_selected"] == s["n_selected"]
    assert client.delete("/api/selection").json() == {"cleared": True}
    assert client.get("/api/selection").json() is None
    err(client.post("/api/selection", json={"screen_min": [0.3, 0.3], "screen_max": [1.5, 0.7], "camera": cam}), 400,
        "screen_min")
    # without a browser showing this tab there is no camera to select in
    err(client.post("/api/selection", json={"screen_min": [0.3, 0.3], "screen_max": [0.6, 0.7]}), 409, "camera")


def test_camera(client, dash):
    r = client.post("/api/camera", json={"preset": "top"})
    assert r.status_code == 200
    top = r.json()
    assert top["position"][2] > top["look_at"][2] and abs(top["position"][0] - top["look_at"][0]) < 1e-6
    pose = {"position": [1.0, -2.0, 3.0], "look_at": [3.0, 2.0, 0.5], "up": [0, 0, 1]}
    assert client.post("/api/camera", json=pose).json()["position"] == [1.0, -2.0, 3.0]
    assert session_of(dash, client).scene._camera == {"pose": {"position": (1.0, -2.0, 3.0),
                                                               "look_at": (3.0, 2.0, 0.5), "up": (0.0, 0.0, 1.0)}}
    assert client.get("/api/camera").json()["position"] == [1.0, -2.0, 3.0]
    err(client.post("/api/camera", json={"position": [1, 2, 3]}), 400, "look_at")
    err(client.post("/api/camera", json={"preset": "sideways"}), 422, "preset")
    err(client.post("/api/camera", json={"position": [1, 1, 1], "look_at": [1, 1, 1]}), 400, "look_at")


# ------------------------------------------------------------------------------------------ view
def test_height_cut(client, dash, maps):
    from backend.io import read_map

    m = read_map(maps[0])
    c = client.get("/api/view/cut").json()
    assert c["mode"] == "auto" and c["auto_z"] is None and c["z"] is None  # the room has no ceiling labels
    assert c["z_min"] < c["z_max"]
    c = client.post("/api/view/cut", json={"mode": "height", "z": 1.0}).json()
    assert c["mode"] == "height" and c["z"] == 1.0
    cloud = session_of(dash, client).scene.clouds[0]
    assert len(cloud.rows) == int((m.positions[:, 2] <= 1.0).sum()) < m.n
    # a click ray from above now hits the first voxel below the cut, not the top of the wall
    wall = np.flatnonzero(m.labels == m.label_set.id_of("wall"))
    top = m.positions[wall[np.argmax(m.positions[wall, 2])]]
    p = client.post("/api/pick", json={"ray_origin": [top[0], top[1], 10.0], "ray_direction": [0, 0, -1]}).json()
    assert p["hit"] and p["voxel"]["position"][2] <= 1.0
    assert client.post("/api/view/cut", json={"mode": "none"}).json()["z"] is None
    assert len(session_of(dash, client).scene.clouds[0].rows) == m.n
    err(client.post("/api/view/cut", json={"mode": "height"}), 400, "z")
    err(client.post("/api/view/cut", json={"mode": "sideways"}), 422, "mode")


def test_view_compare(client, dash, maps):
    client.post("/api/query", json={"text": "bed", "mode": "threshold", "threshold": 0.3})
    r = client.post("/api/view", json={"main_id": "room01_sim-a", "compare_id": "room01_sim-b"})
    assert r.status_code == 200, r.text
    q = r.json()["query"]
    assert [s["map_id"] for s in q["slots"]] == ["room01_sim-a", "room01_sim-b"]
    _, res_b = direct(maps[1], "bed", mode="threshold", threshold=0.3)
    assert q["slots"][1]["n_matches"] == res_b.n_matches
    clouds = session_of(dash, client).scene.clouds
    assert len(clouds) == 2
    assert clouds[1].positions[:, 0].min() > clouds[0].positions[:, 0].max()  # side by side, no overlap
    assert client.get("/api/maps").json()["compare_id"] == "room01_sim-b"
    # the same query runs on both
    r = client.post("/api/query", json={"text": "chair", "mode": "threshold", "threshold": 0.3}).json()
    assert len(r["slots"]) == 2 and r["slots"][1]["n_matches"] == direct(maps[1], "chair", mode="threshold",
                                                                          threshold=0.3)[1].n_matches
    err(client.post("/api/view", json={"main_id": "room01_sim-a", "compare_id": "room01_sim-a"}), 400, "compare_id")
    err(client.post("/api/view", json={"main_id": "../../etc/passwd"}), 404, "map_id")
    err(client.post("/api/view", json={}), 422, "main_id")
    r = client.post("/api/view", json={"main_id": "room01_sim-b", "compare_id": None}).json()
    assert r["main_id"] == "room01_sim-b" and len(session_of(dash, client).scene.clouds) == 1
    # a query naming another map switches the main map first
    r = client.post("/api/query", json={"text": "bed", "map_id": "room01_sim-a"}).json()
    assert r["main_id"] == "room01_sim-a" and [s["map_id"] for s in r["slots"]] == ["room01_sim-a"]


# ------------------------------------------------------------------------------------------ eval
def test_eval_computed_in_background_and_cached(client, dash, maps):
    r = client.get("/api/eval").json()
    if r["status"] == "idle":  # a GET only reads: it never starts the evaluation
        assert "not computed" in r["message"]
        assert client.get("/api/eval").json()["status"] == "idle"
    r = client.post("/api/eval").json()
    assert r["status"] in ("running", "done")
    t0 = time.time()
    while r["status"] == "running":
        assert 0.0 <= r["progress"] <= 1.0
        assert time.time() - t0 < 240, r
        time.sleep(1.0)
        r = client.get("/api/eval").json()
    assert r["status"] == "done", r
    assert r["source"] in ("computed in the background", "cache")
    assert "/" not in r["out_dir"]  # its name only: no absolute paths in responses
    out = os.path.join(dash.services.eval.cache_dir().parent, r["out_dir"])  # the per-user cache (issue 12 §5)
    for f in ("summary.json", "intra.csv", "inter_pairs.csv.gz", "resolution.csv", "queryability.csv", "report.html"):
        assert os.path.isfile(os.path.join(out, f)), f
    figs = r["figures"]
    assert figs["intra"]["data"] and figs["resolution"]["data"]
    # one map per method here: no inter-map pairs, and the panel says why
    assert "two or more maps" in figs["w2"]["empty"] and "empty" in figs["box"]
    summary = json.load(open(os.path.join(out, "summary.json")))
    assert summary["simulated"] is True and {row["map"] for row in summary["intra"]} == {"room01_sim-a", "room01_sim-b"}


def test_eval_dir_option(client, maps, tmp_path):
    """`--eval DIR` reads an existing `lsm eval` output instead of computing."""
    from app.services.eval_panels import EvalPanels
    from app.services.jobs import EventBus
    from app.services.maps import MapCatalogue
    from backend.errors import LSMError

    t0 = time.time()
    while client.get("/api/eval").json()["status"] == "running":  # the shared run (started by another test or here)
        assert time.time() - t0 < 240
        time.sleep(1.0)
    cat = MapCatalogue([maps[0].parent])
    info = cat.infos["room01_sim-a"]
    with pytest.raises(LSMError, match="summary.json"):
        EvalPanels(cat, EventBus(), eval_dir=tmp_path).status(info)
    cache = EvalPanels(cat, EventBus(), options=LIGHT_EVAL).cache_dir()
    r = EvalPanels(cat, EventBus(), eval_dir=cache).status(info)
    assert r["status"] == "done" and r["source"].startswith("--eval") and r["figures"]["intra"]["data"]


# ------------------------------------------------------------------------------------------ export
def test_exports(client, dash, maps):
    client.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.3})
    _, res = direct(maps[0], "sofa", mode="threshold", threshold=0.3)
    r = client.get("/api/export/metrics.csv")
    assert r.status_code == 200 and "attachment" in r.headers["content-disposition"]
    assert 'filename="room01_sim-a_sofa_threshold.csv"' in r.headers["content-disposition"]
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert len(rows) == 1 and rows[0]["query"] == "sofa" and int(rows[0]["n_matches"]) == res.n_matches
    j = client.get("/api/export/metrics.json?name=my_sofa").json()
    assert j["query"]["text"] == "sofa" and j["rows"][0]["tp"] == int(rows[0]["tp"])
    assert 'filename="my_sofa.json"' in client.get("/api/export/metrics.json?name=my_sofa").headers[
        "content-disposition"]
    ply = client.get("/api/export/voxels.ply")
    assert ply.status_code == 200 and ply.content.startswith(b"ply")
    from backend.io.export import read_points

    f = dash.services.export_dir / "check.ply"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_bytes(ply.content)
    pos, col = read_points(f)
    assert len(pos) == res.mask.size and int((col == [255, 127, 14]).all(axis=1).sum()) == res.n_matches
    # save into the export folder, atomically, under a checked name
    r = client.post("/api/export", json={"kind": "csv", "name": "sofa_run"}).json()
    assert r["path"] == "sofa_run.csv" and os.path.getsize(dash.services.export_dir / r["path"]) == r["bytes"]
    # an existing file is never replaced silently
    before = (dash.services.export_dir / "sofa_run.csv").read_bytes()
    client.post("/api/query", json={"text": "bed"})
    err(client.post("/api/export", json={"kind": "csv", "name": "sofa_run"}), 409, "name", "already exists")
    assert (dash.services.export_dir / "sofa_run.csv").read_bytes() == before
    r2 = client.post("/api/export", json={"kind": "csv", "name": "sofa_run", "overwrite": True}).json()
    assert r2["path"] == "sofa_run.csv" and (dash.services.export_dir / "sofa_run.csv").read_bytes() != before
    assert not [p for p in os.listdir(dash.services.export_dir) if p.endswith(".tmp")]
    for bad in ("../../etc/passwd", "a/b", "..", ".hidden", "x" * 200, "semi;colon"):
        err(client.post("/api/export", json={"kind": "csv", "name": bad}), 400, "name")
        err(client.get("/api/export/metrics.csv", params={"name": bad}), 400, "name")
    err(client.post("/api/export", json={"kind": "exe"}), 422, "kind")
    # the 3D view's PNG is drawn on the server: no browser needs to show this tab (issue 10 §2)
    r = client.get("/api/export/view.png", params={"width": 320, "height": 200})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png" and r.content[:8] == b"\x89PNG\r\n\x1a\n"
    err(client.get("/api/export/view.png?width=10"), 422, "width")
