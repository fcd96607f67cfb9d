"""The dashboard's JSON API against a real uvicorn server over HTTP (httpx), with a real viser viewer.

Every route is exercised, results are compared with the backend computed directly, and bad
requests must come back as 4xx JSON bodies ``{"error": ..., "field": ...}`` naming the problem.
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

from _server import make_room_set, running_dashboard

os.environ.setdefault("HF_HUB_OFFLINE", "1")

pytestmark = pytest.mark.timeout(300)

# the paper's evaluation restricted to one mode and one coarser cell size, to keep the test fast
LIGHT_EVAL = {"modes": ("threshold",), "resolutions": (0.2,)}


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    return make_room_set(tmp_path_factory.mktemp("maps"))


@pytest.fixture(scope="module")
def dash(maps, tmp_path_factory):
    with running_dashboard([maps[0].parent], export_dir=tmp_path_factory.mktemp("exports"),
                           eval_options=LIGHT_EVAL) as d:
        yield d


@pytest.fixture(scope="module")
def client(dash):
    with httpx.Client(base_url=dash.url, timeout=120) as c:
        # wait for the encoder (loaded in the background at start-up)
        t0 = time.time()
        while not c.get("/api/status").json()["ready"]:
            assert time.time() - t0 < 120, "encoder never became ready"
            time.sleep(0.2)
        yield c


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


def direct(map_path, text, **kw):
    from backend.encoders import get_encoder
    from backend.io import read_map
    from backend.query import run_query

    m = read_map(map_path)
    return m, run_query(m, text, get_encoder("minilm"), **kw)


# ------------------------------------------------------------------------------------------ pages
def test_pages_and_assets(client):
    r = client.get("/")
    assert r.status_code == 200 and "LSM Inspector" in r.text and "/vendor/plotly.min.js" in r.text
    assert "cdn" not in r.text.lower()
    assert client.get("/static/app.js").status_code == 200
    assert client.get("/static/app.css").status_code == 200
    js = client.get("/vendor/plotly.min.js")
    assert js.status_code == 200 and len(js.content) > 1_000_000
    spec = client.get("/openapi.json").json()
    for path in ("/api/maps", "/api/query", "/api/query/threshold", "/api/panels", "/api/classes", "/api/pick",
                 "/api/selection", "/api/camera", "/api/colour", "/api/eval", "/api/export/view.png",
                 "/api/export/metrics.csv", "/api/export"):
        assert path in spec["paths"], path
    assert "QueryRequest" in spec["components"]["schemas"]
    docs = client.get("/docs")
    assert docs.status_code == 200 and "openapi.json" in docs.text and "cdn" not in docs.text.lower()
    err(client.get("/no/such/page"), 404, contains="/no/such/page")


def test_viewer_proxy_http_and_websocket(client, dash):
    r = client.get("/viewer/")
    assert r.status_code == 200 and "<html" in r.text.lower() and "root" in r.text
    assert client.get("/viewer", follow_redirects=False).status_code == 307
    # the viewer's websocket through the proxy: viser's versioned sub-protocol, binary messages
    import viser

    url = dash.url.replace("http://", "ws://") + "viewer"
    with websockets.sync.client.connect(url, subprotocols=[f"viser-v{viser.__version__}"], open_timeout=10,
                                        max_size=None) as ws:
        assert ws.subprotocol == f"viser-v{viser.__version__}"
        msg = ws.recv(timeout=10)
        assert isinstance(msg, bytes) and len(msg) > 0


# ------------------------------------------------------------------------------------------ maps
def test_status_maps_labels(client, maps):
    s = client.get("/api/status").json()
    assert s["ready"] and s["encoders"] == {"minilm": "ready"} and s["viewer_port"] > 0
    ms = client.get("/api/maps").json()
    ids = [m["id"] for m in ms["maps"]]
    assert ids == ["room01_sim-a", "room01_sim-b"]
    a = ms["maps"][0]
    assert a["method"] == "room-sim-a" and a["encoder"] == "minilm" and a["cell_size"] == pytest.approx(0.1)
    assert a["simulated"] is True and a["dim"] == 384 and a["n_voxels"] > 5000
    d = client.get("/api/maps/room01_sim-a").json()
    assert d["labels"]["sofa"] > 100 and len(d["bounds"]["min"]) == 3
    err(client.get("/api/maps/nope"), 404, "map_id", "nope")
    err(client.get("/api/maps/..%2F..%2Fetc%2Fpasswd"), 404)
    lab = client.get("/api/labels").json()
    assert lab["name"] == "mpcat40" and len(lab["labels"]) == 42
    assert set(lab["modes"]) == {"threshold", "vlmaps", "segmentation", "relevancy"}
    assert lab["labels"][0]["query"] is False and lab["labels"][3]["query"] is True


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
    # free text with automatic GT: no metrics, an explanation instead
    slot = client.post("/api/query", json={"text": "place to sit"}).json()["slots"][0]
    assert slot["metrics"] is None and "not a label name" in slot["gt_note"]
    slot = client.post("/api/query", json={"text": "sofa", "gt": {"mode": "none"}}).json()["slots"][0]
    assert slot["metrics"] is None and slot["gt_labels"] is None
    # relevancy options
    r = client.post("/api/query", json={"text": "bed", "mode": "relevancy", "relevancy_negatives": ["object", "floor"],
                                        "temperature": 0.05, "cutoff": 0.6})
    _, res = direct(maps[0], "bed", mode="relevancy", relevancy_negatives=["object", "floor"], temperature=0.05,
                    cutoff=0.6)
    assert r.json()["slots"][0]["n_matches"] == res.n_matches


def test_segmentation_cache_equals_backend(dash, maps):
    """Label queries in segmentation mode reuse the map's segmentation; same result as run_query."""
    from backend.encoders import get_encoder
    from backend.io import read_map
    from backend.query import run_query

    m = read_map(maps[0])
    enc = get_encoder("minilm")
    for text in ("sofa", "chest of drawers", "wall", "tv_monitor"):
        for tpl in ("none", "openscene"):
            a = run_query(m, text, enc, mode="segmentation", templates=tpl)
            b = dash.state._segmentation_query(m, text, enc, tpl)
            np.testing.assert_array_equal(a.mask, b.mask)
            np.testing.assert_array_equal(a.scores, b.scores)
            np.testing.assert_array_equal(a.predicted, b.predicted)
    assert dash.state._segmentation_query(m, "place to sit", enc, "none") is None  # free text: run_query


def test_query_errors(client):
    err(client.post("/api/query", json={"text": ""}), 400, "query", "empty")
    err(client.post("/api/query", json={"text": "   "}), 400, "query")
    err(client.post("/api/query", json={"text": "x" * 1001}), 422, "text", "1000")
    err(client.post("/api/query", json={"text": "sofa", "mode": "magic"}), 422, "mode")
    err(client.post("/api/query", json={"text": "sofa", "templates": "nope"}), 422, "templates")
    err(client.post("/api/query", json={"text": "sofa", "gt": {"mode": "labels", "labels": ["unicorn"]}}), 400,
        "label", "unicorn")
    err(client.post("/api/query", json={"text": "sofa", "gt": {"mode": "labels", "labels": []}}), 400, "gt_labels")
    err(client.post("/api/query", json={"text": "sofa", "map_id": "../../etc/passwd"}), 404, "map_id")
    err(client.post("/api/query", json={"text": "sofa", "temperature": 0}), 422, "temperature")
    err(client.post("/api/query", json={"text": "sofa", "bogus": 1}), 422, "bogus")
    err(client.post("/api/query", content=b"{not json", headers={"content-type": "application/json"}), 422)
    err(client.post("/api/query", json={"text": 5}), 422, "text")
    # the server is still fine
    assert client.post("/api/query", json={"text": "sofa"}).status_code == 200


def test_threshold_slider(client, maps):
    r = client.post("/api/query", json={"text": "table", "mode": "vlmaps"})
    err(client.post("/api/query/threshold", json={"value": 0.3}), 409, "mode", "vlmaps")
    client.post("/api/query", json={"text": "table", "mode": "threshold", "threshold": 0.2})
    m, res = direct(maps[0], "table", mode="threshold", threshold=0.2)
    for v in (0.35, 0.5, 0.1):
        r = client.post("/api/query/threshold", json={"value": v})
        assert r.status_code == 200, r.text
        assert r.json()["slots"][0]["n_matches"] == int((res.scores >= v).sum())
        assert r.json()["query"]["threshold"] == pytest.approx(v)
    err(client.post("/api/query/threshold", json={"value": "high"}), 422, "value")
    # relevancy mode moves the cut-off
    client.post("/api/query", json={"text": "table", "mode": "relevancy"})
    r = client.post("/api/query/threshold", json={"value": 0.7})
    _, rr = direct(maps[0], "table", mode="relevancy", cutoff=0.7)
    assert r.json()["slots"][0]["n_matches"] == rr.n_matches and r.json()["query"]["cutoff"] == pytest.approx(0.7)


def test_colour_modes(client, dash):
    client.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.3})
    for mode in ("score", "gt", "rgb", "confusion", "match"):
        r = client.post("/api/colour", json={"colour_by": mode})
        assert r.status_code == 200, r.text
        leg = r.json()
        assert leg["colour_by"] == mode
        cols = dash.viewer.clouds[0].colors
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
    leg = client.post("/api/colour", json={"colour_by": "score", "score_range": "fixed", "fixed_range": [0.1, 0.4]}).json()
    assert leg["colorbar"]["min"] == 0.1 and leg["colorbar"]["max"] == 0.4 and leg["colorbar"]["range"] == "fixed"
    err(client.post("/api/colour", json={"colour_by": "rainbow"}), 422, "colour_by")
    err(client.post("/api/colour", json={"colour_by": "score", "score_range": "fixed", "fixed_range": [1, 0]}), 400,
        "fixed_range")
    # confusion colours without a ground truth fall back to match, and say so
    client.post("/api/query", json={"text": "something to sit on"})
    leg = client.post("/api/colour", json={"colour_by": "confusion"}).json()
    assert leg["colour_by"] == "match" and leg["requested"] == "confusion" and "ground truth" in leg["note"]
    client.post("/api/colour", json={"colour_by": "match"})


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

    # SSE stream: a pick (what a click in the viewer does) is pushed to the page
    got: list[dict] = []
    done = threading.Event()

    def listen():
        with httpx.stream("GET", dash.url + "api/events", timeout=30) as s:
            kind = None
            for line in s.iter_lines():
                if line.startswith("event:"):
                    kind = line.split(":", 1)[1].strip()
                elif line.startswith("data:") and kind == "pick":
                    got.append(json.loads(line[5:]))
                    done.set()
                    return

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    time.sleep(0.5)
    top = m.positions[row]
    r = client.post("/api/pick", json={"ray_origin": [top[0], top[1], top[2] + 3.0], "ray_direction": [0, 0, -1]})
    p = r.json()
    assert p["hit"] and p["voxel"]["row"] == row and p["voxel"]["label"] == "sofa"
    assert p["voxel"]["instance_size"] == int((m.instances == m.instances[row]).sum())
    assert done.wait(10) and got[0]["data"]["row"] == row
    assert client.get("/api/pick").json()["voxel"]["row"] == row
    miss = client.post("/api/pick", json={"ray_origin": [100, 100, 100], "ray_direction": [0, 0, 1]}).json()
    assert miss == {"hit": False, "voxel": None}
    err(client.post("/api/pick", json={"ray_origin": [0, 0], "ray_direction": [0, 0, 1]}), 422, "ray_origin")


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
    # without a browser there is no camera to select in
    err(client.post("/api/selection", json={"screen_min": [0.3, 0.3], "screen_max": [0.6, 0.7]}), 409)


def test_camera(client, dash):
    r = client.post("/api/camera", json={"preset": "top"})
    assert r.status_code == 200
    top = r.json()
    assert top["position"][2] > top["look_at"][2] and abs(top["position"][0] - top["look_at"][0]) < 1e-6
    pose = {"position": [1.0, -2.0, 3.0], "look_at": [3.0, 2.0, 0.5], "up": [0, 0, 1]}
    assert client.post("/api/camera", json=pose).json()["position"] == [1.0, -2.0, 3.0]
    ic = dash.viewer._server.initial_camera
    assert np.allclose(ic.position, [1, -2, 3])
    err(client.post("/api/camera", json={"position": [1, 2, 3]}), 400, "look_at")
    err(client.post("/api/camera", json={"preset": "sideways"}), 422, "preset")
    err(client.post("/api/camera", json={"position": [1, 1, 1], "look_at": [1, 1, 1]}), 400, "look_at")
    assert client.get("/api/camera").status_code == 200


# ------------------------------------------------------------------------------------------ view
def test_height_cut(client, dash, maps):
    from backend.io import read_map

    m = read_map(maps[0])
    c = client.get("/api/view/cut").json()
    assert c["mode"] == "auto" and c["auto_z"] is None and c["z"] is None  # the room has no ceiling labels
    assert c["z_min"] < c["z_max"]
    c = client.post("/api/view/cut", json={"mode": "height", "z": 1.0}).json()
    assert c["mode"] == "height" and c["z"] == 1.0
    cloud = dash.viewer.clouds[0]
    assert len(cloud.rows) == int((m.positions[:, 2] <= 1.0).sum()) < m.n
    # a click ray from above now hits the first voxel below the cut, not the top of the wall
    wall = np.flatnonzero(m.labels == m.label_set.id_of("wall"))
    top = m.positions[wall[np.argmax(m.positions[wall, 2])]]
    p = client.post("/api/pick", json={"ray_origin": [top[0], top[1], 10.0], "ray_direction": [0, 0, -1]}).json()
    assert p["hit"] and p["voxel"]["position"][2] <= 1.0
    assert client.post("/api/view/cut", json={"mode": "none"}).json()["z"] is None
    assert len(dash.viewer.clouds[0].rows) == m.n
    err(client.post("/api/view/cut", json={"mode": "height"}), 400, "z")
    err(client.post("/api/view/cut", json={"mode": "sideways"}), 422, "mode")
    client.post("/api/view/cut", json={"mode": "auto"})


def test_view_compare(client, dash, maps):
    client.post("/api/query", json={"text": "bed", "mode": "threshold", "threshold": 0.3})
    r = client.post("/api/view", json={"main_id": "room01_sim-a", "compare_id": "room01_sim-b"})
    assert r.status_code == 200, r.text
    q = r.json()["query"]
    assert [s["map_id"] for s in q["slots"]] == ["room01_sim-a", "room01_sim-b"]
    _, res_b = direct(maps[1], "bed", mode="threshold", threshold=0.3)
    assert q["slots"][1]["n_matches"] == res_b.n_matches
    clouds = dash.viewer.clouds
    assert len(clouds) == 2
    assert clouds[1].positions[:, 0].min() > clouds[0].positions[:, 0].max()  # side by side, no overlap
    # the same query runs on both
    r = client.post("/api/query", json={"text": "chair", "mode": "threshold", "threshold": 0.3}).json()
    assert len(r["slots"]) == 2 and r["slots"][1]["n_matches"] == direct(maps[1], "chair", mode="threshold",
                                                                          threshold=0.3)[1].n_matches
    err(client.post("/api/view", json={"main_id": "room01_sim-a", "compare_id": "room01_sim-a"}), 400, "compare_id")
    err(client.post("/api/view", json={"main_id": "../../etc/passwd"}), 404, "map_id")
    err(client.post("/api/view", json={}), 422, "main_id")
    r = client.post("/api/view", json={"main_id": "room01_sim-b", "compare_id": None}).json()
    assert r["main_id"] == "room01_sim-b" and len(dash.viewer.clouds) == 1
    client.post("/api/view", json={"main_id": "room01_sim-a"})


# ------------------------------------------------------------------------------------------ eval
def test_eval_computed_in_background_and_cached(client, dash, maps):
    r = client.get("/api/eval?start=false").json()
    assert r["status"] == "idle" and "not computed" in r["message"]
    r = client.get("/api/eval").json()
    assert r["status"] in ("running", "done")
    t0 = time.time()
    while r["status"] == "running":
        assert 0.0 <= r["progress"] <= 1.0
        assert time.time() - t0 < 240, r
        time.sleep(1.0)
        r = client.get("/api/eval").json()
    assert r["status"] == "done", r
    assert r["source"] == "computed in the background"
    out = r["out_dir"]
    for f in ("summary.json", "intra.csv", "inter_pairs.csv.gz", "resolution.csv", "queryability.csv", "report.html"):
        assert os.path.isfile(os.path.join(out, f)), f
    assert out.startswith(str(maps[0].parent / "_eval"))
    figs = r["figures"]
    assert figs["intra"]["data"] and figs["resolution"]["data"]
    # one map per method here: no inter-map pairs, and the panel says why
    assert "two or more maps" in figs["w2"]["empty"] and "empty" in figs["box"]
    summary = json.load(open(os.path.join(out, "summary.json")))
    assert summary["simulated"] is True and {row["map"] for row in summary["intra"]} == {"room01_sim-a", "room01_sim-b"}


def test_eval_dir_option(client, maps, tmp_path):
    """`--eval DIR` reads an existing `lsm eval` output instead of computing."""
    from app.state import AppState

    from backend.errors import LSMError

    t0 = time.time()
    while client.get("/api/eval").json()["status"] == "running":  # the cached run of the previous test
        assert time.time() - t0 < 240
        time.sleep(1.0)

    st = AppState([maps[0].parent], eval_dir=tmp_path)
    with pytest.raises(LSMError, match="summary.json"):
        st.eval_status()
    cache = next((maps[0].parent / "_eval").iterdir())
    st2 = AppState([maps[0].parent], eval_dir=cache)
    r = st2.eval_status()
    assert r["status"] == "done" and r["source"].startswith("--eval") and r["figures"]["intra"]["data"]


# ------------------------------------------------------------------------------------------ export
def test_exports(client, dash, maps):
    client.post("/api/colour", json={"colour_by": "match"})
    client.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.3})
    _, res = direct(maps[0], "sofa", mode="threshold", threshold=0.3)
    r = client.get("/api/export/metrics.csv")
    assert r.status_code == 200 and "attachment" in r.headers["content-disposition"]
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert len(rows) == 1 and rows[0]["query"] == "sofa" and int(rows[0]["n_matches"]) == res.n_matches
    j = client.get("/api/export/metrics.json?name=my_sofa").json()
    assert j["query"]["text"] == "sofa" and j["rows"][0]["tp"] == int(rows[0]["tp"])
    assert 'filename="my_sofa.json"' in client.get("/api/export/metrics.json?name=my_sofa").headers[
        "content-disposition"]
    ply = client.get("/api/export/voxels.ply")
    assert ply.status_code == 200 and ply.content.startswith(b"ply")
    from backend.io.export import read_points

    f = dash.state.export_dir / "check.ply"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_bytes(ply.content)
    pos, col = read_points(f)
    assert len(pos) == res.mask.size and int((col == [255, 127, 14]).all(axis=1).sum()) == res.n_matches
    # save into the export folder, atomically, under a checked name
    r = client.post("/api/export", json={"kind": "csv", "name": "sofa_run"}).json()
    assert r["path"].endswith("sofa_run.csv") and os.path.getsize(r["path"]) == r["bytes"]
    assert not [p for p in os.listdir(dash.state.export_dir) if p.endswith(".tmp")]
    for bad in ("../../etc/passwd", "a/b", "..", ".hidden", "x" * 200, "semi;colon"):
        err(client.post("/api/export", json={"kind": "csv", "name": bad}), 400, "name")
        err(client.get("/api/export/metrics.csv", params={"name": bad}), 400, "name")
    err(client.post("/api/export", json={"kind": "exe"}), 422, "kind")
    # no browser is connected in this test module: the 3D render cannot be made, and says why
    err(client.get("/api/export/view.png"), 409, contains="browser")
    err(client.get("/api/export/view.png?width=10"), 422, "width")
