"""The 3D view's point budget (issue 9): an overview subsample that keeps every label and every match.

Unit tests of :func:`app.viewer.geometry.budget_rows` on random maps with rare labels (hypothesis),
of a headless :class:`app.viewer.Scene` under a budget (what it would draw; picking and selections on
the full map), and a server test: a real dashboard (uvicorn + viser) on a ~280k-voxel room with a
budget of 100k points and a websocket client standing in for the tab's 3D view.
"""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.viewer import Scene, check_budget
from app.viewer.geometry import GeometryCache, budget_rows, grid_rows
from backend.errors import LSMError
from backend.latent_map import LatentMap, MapMeta


def _shell(rng, n: int) -> np.ndarray:
    """``n`` distinct voxels on the floor and walls of a random box-shaped room (integer cells)."""
    w, d, h = (int(v) for v in rng.integers(20, 400, 3))
    h = max(5, h // 8)
    cells = set()
    while len(cells) < n:
        k = rng.integers(0, 3)
        x, y, z = rng.integers(0, w), rng.integers(0, d), rng.integers(0, h)
        cells.add((x, y, 0) if k == 0 else (0 if k == 1 else w, y, z) if rng.random() < 0.5 else (x, 0, z))
        if len(cells) >= n or len(cells) >= (w * d + 2 * h * (w + d)) - 1:
            break
    return np.array(sorted(cells), np.int32)


def _random_map(seed: int, n: int, n_rare: int, match_share: float):
    rng = np.random.default_rng(seed)
    idx = _shell(rng, n)
    n = len(idx)
    labels = rng.choice([1, 2, 3, 4], n).astype(np.int16)  # common labels
    rare = rng.choice(np.arange(5, 40), n_rare, replace=False)
    for lab in rare:  # rare labels: 1-3 voxels each, anywhere
        labels[rng.integers(0, n, rng.integers(1, 4))] = lab
    keep = rng.random(n) < match_share
    return idx, labels, keep


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31), n=st.integers(50, 6000), budget=st.integers(20, 3000),
       n_rare=st.integers(0, 12), share=st.sampled_from([0.0, 0.01, 0.2, 0.9]))
def test_budget_keeps_every_label_and_match(seed, n, budget, n_rare, share):
    idx, labels, keep = _random_map(seed, n, n_rare, share)
    n = len(idx)
    rows = budget_rows(idx, labels, budget, keep=keep, seed=3)
    assert np.array_equal(rows, np.unique(rows)) and (len(rows) == 0 or (rows[0] >= 0 and rows[-1] < n))
    assert np.array_equal(rows, budget_rows(idx, labels, budget, keep=keep, seed=3))  # deterministic
    if n <= budget:
        assert len(rows) == n
        return
    present = np.unique(labels)
    assert set(np.unique(labels[rows])) == set(present)  # every label keeps a voxel
    n_keep = int(keep.sum())
    if n_keep <= budget:
        assert keep[rows].sum() == n_keep  # every match drawn
        assert len(rows) <= budget + len(present)  # at most one voxel per label beyond a budget the matches fill
        if n_keep + len(present) <= budget:
            assert len(rows) == budget  # the budget is used, never exceeded
    else:  # matches beyond the budget: a downsample of them of the budget's size (their extent: below)
        assert budget <= keep[rows].sum() <= len(rows) <= budget + len(present)


def test_small_labels_whole_and_rows_subset():
    idx, labels, _ = _random_map(7, 20000, 10, 0.0)
    labels[:300] = 38  # a small label of 300 voxels: kept whole under a 5000-point budget
    rows_in = np.flatnonzero(idx[:, 2] <= 3)  # e.g. the rows below a height cut
    rows = budget_rows(idx, labels, 5000, rows=rows_in)
    assert len(rows) == 5000 and np.isin(rows, rows_in).all()
    inside = np.isin(np.arange(len(idx)), rows_in)
    assert (labels[rows] == 38).sum() == ((labels == 38) & inside).sum()


def test_grid_rows_covers_the_extent():
    idx = np.stack(np.meshgrid(np.arange(200), np.arange(200), [0], indexing="ij"), -1).reshape(-1, 3)
    rows = grid_rows(idx, np.arange(len(idx)), 4000)
    assert len(rows) == 4000
    # every 10 x 10 block of the floor keeps voxels: the downsample is spread, not a corner
    blocks = np.unique((idx[rows, 0] // 10) * 20 + idx[rows, 1] // 10)
    assert len(blocks) == 400
    # matches beyond the budget keep their extent: the corners of a matched 150 x 150 patch stay
    keep = (idx[:, 0] >= 30) & (idx[:, 0] < 180) & (idx[:, 1] >= 20) & (idx[:, 1] < 170)
    rows = budget_rows(idx, None, 2000, keep=keep)
    k = idx[rows]
    assert len(rows) == 2000 and keep[rows].all()
    assert k[:, 0].min() <= 33 and k[:, 0].max() >= 176 and k[:, 1].min() <= 23 and k[:, 1].max() >= 166


def test_check_budget():
    assert check_budget(100_000) == 100_000
    for bad in (0, 10, -5, 2.5, "100000", None, 10**9):
        with pytest.raises(LSMError):
            check_budget(bad)


# ------------------------------------------------------------------------------------------ a scene
def _grid_map(nx: int = 400, ny: int = 300) -> LatentMap:
    """A flat floor of nx * ny voxels at 0.05 m, a few wall voxels, labels with a rare one."""
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), [0], indexing="ij"), -1).reshape(-1, 3)
    wall = np.stack(np.meshgrid([0], np.arange(ny), np.arange(1, 20), indexing="ij"), -1).reshape(-1, 3)
    idx = np.concatenate([g, wall]).astype(np.int32)
    labels = np.where(idx[:, 2] == 0, 2, 1).astype(np.int16)
    labels[12345] = 30  # one voxel of a rare label
    f = np.ones((len(idx), 4), np.float16)
    return LatentMap(idx, f, 0.05, np.zeros(3), labels, None, None, None, MapMeta(method="t", encoder="table"))


def test_scene_under_budget_draws_overview_matches_and_keeps_picking_full():
    m = _grid_map()
    scene = Scene(geometry=GeometryCache(), points=20_000)
    (c,) = scene.show([m], cut=None)
    st_ = scene.points_state()
    assert st_["overview"] and st_["total"] == m.n and 0 < st_["shown"] <= 20_000
    assert len(c.rows) == m.n and len(c.shown_positions()) == m.n  # picking and selections: every voxel
    assert 30 in set(m.labels[c.drawn_rows()])
    # a query's matches (a 10k-voxel patch): all drawn, beside the overview, within the budget
    keep = np.zeros(m.n, bool)
    keep[(m.indices[:, 0] < 100) & (m.indices[:, 1] < 100) & (m.indices[:, 2] == 0)] = True
    scene.set_colors(0, np.zeros((m.n, 3), np.uint8), keep=keep)
    drawn = c.drawn_rows()
    assert keep[drawn].sum() == keep.sum() and len(drawn) <= 20_000 and len(np.unique(drawn)) == len(drawn)
    # matches beyond the budget: a downsample of them that spans their extent
    keep[:] = m.indices[:, 2] == 0
    scene.set_colors(0, np.zeros((m.n, 3), np.uint8), keep=keep)
    drawn = c.drawn_rows()
    assert len(drawn) <= 20_000 + 3 and keep[drawn].sum() >= 19_000
    k = m.indices[drawn[keep[drawn]]]
    assert k[:, 0].min() <= 5 and k[:, 0].max() >= 394 and k[:, 1].min() <= 5 and k[:, 1].max() >= 294
    # a height cut hides the walls: the overview is made of the rest; a budget they fit: every one drawn
    scene.set_cut(0.03)
    assert len(c.rows) == 120_000 and np.all(m.indices[c.drawn_rows(), 2] == 0) and scene.points_state()["overview"]
    assert scene.set_budget(150_000) == 150_000 and not scene.points_state()["overview"] and c.n_drawn == 120_000
    scene.set_budget(20_000)
    scene.set_cut(None)
    # a focus (box selection, zoom): its voxels drawn at full resolution, in chunks, on a worker thread
    scene.set_colors(0, np.zeros((m.n, 3), np.uint8), keep=None)
    region = np.flatnonzero((m.indices[:, 0] >= 200) & (m.indices[:, 0] < 220) & (m.indices[:, 2] == 0))
    scene.set_focus(0, region)
    t0 = time.time()
    while not np.isin(region, c.drawn_rows()).all():
        assert time.time() - t0 < 20, "the focused region was never drawn whole"
        time.sleep(0.05)
    assert scene.points_state()["detail"] > 0 and len(c._detail) >= 1 and c.n_drawn <= 20_000
    scene.set_focus(0, None)
    assert scene.points_state()["detail"] == 0


# ------------------------------------------------------------------------------------------ a real server
@pytest.fixture(scope="module")
def big_dash(tmp_path_factory):
    """A real dashboard on a ~280k-voxel room (0.02 m) with a point budget of 100k."""
    from _server import LIGHT_EVAL, make_room_map, running_dashboard

    folder = tmp_path_factory.mktemp("bigroom")
    path = make_room_map(folder / "room01_sim-a.lsm.h5", cell=0.02)
    with running_dashboard([path], eval_options=LIGHT_EVAL, export_dir=tmp_path_factory.mktemp("exports"),
                           points=100_000) as d:  # as `lsm serve --points 100000`
        t0 = time.time()
        while not httpx.get(d.url + "api/status", timeout=60).json()["ready"]:
            assert time.time() - t0 < 120, "encoder never became ready"
            time.sleep(0.2)
        yield d


def _decoded(vc) -> list[tuple[int, dict, bytes, list[int]]]:
    """(frame number, message, the frame's binary tail, its buffer sizes) of every message a viewer client got,
    in order. viser appends the arrays of a frame after its msgpack; ``binaryBufferLengths`` sizes them."""
    import msgspec
    import zstandard

    out = []
    for k, raw in enumerate(vc.raw()):
        n, nc = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
        inner = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(raw[16:16 + nc], max_output_size=n))
        for m in inner["messages"]:
            out.append((k, m, raw, [16 + nc, *inner["binaryBufferLengths"]]))
    return out


def _array(m: dict, key: str, raw: bytes, sizes: list[int]) -> np.ndarray:
    """A message's array ``key`` (e.g. a point cloud's points) decoded from its frame: the buffers follow
    the compressed msgpack (``sizes[0]`` bytes in), each at an 8-byte aligned offset of the frame."""
    a = m["props"][key] if "props" in m else m["updates"][key]
    offset = sizes[0]
    for i, length in enumerate(sizes[1:]):
        offset += (8 - offset % 8) % 8
        if i == a["__binary_index"]:
            return np.frombuffer(raw[offset:offset + length], dtype=np.dtype(a["dtype"])).reshape(-1, 3)
        offset += length
    raise IndexError(a)


def _clouds(vc) -> dict[str, int]:
    """Points of each point cloud node a viewer client has now, by name (a later message replaces a
    node). viser appends the arrays of a frame after its msgpack; ``binaryBufferLengths`` sizes them."""
    import msgspec
    import zstandard

    out: dict[str, int] = {}
    for raw in vc.raw():
        n, nc = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
        inner = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(raw[16:16 + nc], max_output_size=n))
        sizes = inner["binaryBufferLengths"]
        for m in inner["messages"]:
            if m.get("type") == "PointCloudMessage":
                p = m["props"]["points"]
                out[m["name"]] = sizes[p["__binary_index"]] // (3 * np.dtype(p["dtype"]).itemsize)
            elif m.get("type") == "RemoveSceneNodeMessage":
                out.pop(m.get("name"), None)
    return out


def _wait(pred, what: str, timeout: float = 30.0):
    t0 = time.time()
    while True:
        out = pred()
        if out:
            return out
        assert time.time() - t0 < timeout, what
        time.sleep(0.1)


def test_server_sends_an_overview_within_the_budget(big_dash):
    from _server import ViewerClient, session_headers

    d = big_dash
    h = session_headers()
    sid = h["X-LSM-Session"]
    c = httpx.Client(base_url=d.url, headers=h, timeout=120)
    main_id = c.get("/api/maps").json()["maps"][0]["id"]
    assert c.post("/api/view", json={"main_id": main_id}).status_code == 200
    s = d.services.sessions.peek(sid)
    cloud = s.scene.clouds[0]
    n = cloud.latent_map.n
    assert n > 250_000 and len(cloud.rows) == n  # the room has no ceiling: nothing cut
    st_ = c.get("/api/view/style").json()["points"]
    assert st_["overview"] and st_["budget"] == 100_000 and st_["total"] == n and st_["shown"] <= 100_000
    # the tab's 3D view, looking at the whole room from far: it receives the overview only
    vc = ViewerClient(d.url, f"/viewer/s/{sid}", position=(3.0, -12.0, 12.0), look_at=(3.0, 2.0, 0.0))
    try:
        _wait(lambda: "/maps/m0" in _clouds(vc), "the overview at the viewer")
        time.sleep(1.0)
        got = _clouds(vc)
        assert 50_000 <= sum(got.values()) <= 100_000, got
        # a query: its matches all drawn (the sofa beyond the overview is its own node), colours arrive
        r = c.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.3})
        assert r.status_code == 200, r.text
        lp = r.json()["legend"]["points"]  # the answer says what the view draws
        assert lp["budget"] == 100_000 and lp["total"] == n and lp["overview"] and lp["shown"] <= 100_000, lp
        mask = s.slots[0].result.mask
        drawn = cloud.drawn_rows()
        assert mask.sum() > 1000 and mask[drawn].sum() == mask.sum() and len(drawn) <= 100_000
        base = cloud._node_colors(cloud._drawn).tobytes()
        _wait(lambda: vc.has_bytes(base), "the query's colours of the overview at the viewer")
        assert len(cloud._extra) > 0  # the sofa lies mostly beyond the overview: its own node
        _wait(lambda: "/maps/m0_matches" in _clouds(vc), "the matches beyond the overview at the viewer")
        # the colours of the drawn points went out first, on their own, before the points the query adds
        seen = _decoded(vc)
        recol = next(k for k, m, _, _ in seen if m.get("type") == "SceneNodeUpdateMessage"
                     and m.get("name") == "/maps/m0" and "colors" in m.get("updates", {}))
        added = next(k for k, m, _, _ in seen if m.get("type") == "PointCloudMessage"
                     and m.get("name") == "/maps/m0_matches")
        assert recol < added, (recol, added)
        # points packed around the node's centre as float16, within an eighth of a voxel of the map's centres
        k, m0, tail, sizes = next(x for x in reversed(seen) if x[1].get("type") == "PointCloudMessage"
                                  and x[1].get("name") == "/maps/m0")
        assert m0["props"]["points"]["dtype"] == "<f2" and m0["props"]["precision"] == "float16"
        got = _array(m0, "points", tail, sizes).astype(np.float64)
        (handles,) = [h for _, h in s.scene._handles.values()]  # this tab's one viewer client
        node = np.asarray(handles["/maps/m0"].position, np.float64)  # where viser places the node
        want = cloud.latent_map.positions[cloud._drawn]
        assert np.abs(got + node - want).max() <= cloud.latent_map.cell_size / 8
        st_ = c.get("/api/view/style").json()["points"]
        assert st_["overview"] and st_["shown"] == len(drawn) <= 100_000
        # picking a voxel that is not drawn: answered from the full map
        not_drawn = np.setdiff1d(np.arange(n), drawn)
        pos = cloud.latent_map.positions
        up = not_drawn[np.argmax(pos[not_drawn, 2])]  # a top wall voxel: nothing above it
        o = pos[up] + np.array([0.0, 0.0, 3.0])
        hit = s.pick_ray(tuple(o), (0.0, 0.0, -1.0))
        assert hit is not None and hit["row"] == int(up), hit
        # a box selection counts every voxel inside, drawn or not, and refines it to full resolution
        from app.viewer import camera_looking_at

        cam = camera_looking_at((1.3, 0.75, 6.0), (1.3, 0.76, 0.0), fov=0.6, aspect=1.0)
        sel = s.select_rect((0.3, 0.3), (0.7, 0.7), cam)
        from app.viewer import rect_select

        truth = int(rect_select(cloud.shown_positions(), cam, (0.3, 0.3), (0.7, 0.7)).sum())
        assert sel["n_selected"] == truth > 1000
        _wait(lambda: s.scene.points_state()["detail"] > 0, "the selected box refined")
        assert s.scene.points_state()["shown"] <= 100_000
        _wait(lambda: any(k.startswith("/maps/m0_detail") for k in _clouds(vc)), "detail chunks at the viewer")
        # the tab's own budget: 300k draws the whole room
        assert c.post("/api/view/style", json={"points": 300_000}).json()["points"]["overview"] is False
        assert c.post("/api/view/style", json={"points": 5}).status_code == 400
    finally:
        vc.close()


def test_shade_of_a_subset_equals_the_whole_maps():
    """Under a budget only the drawn voxels' light is computed; it is the light the whole map's has."""
    m = _grid_map(120, 90)
    g = GeometryCache()(m)
    rows = np.sort(np.random.default_rng(1).choice(m.n, 3000, replace=False))
    part = g.shade_of(rows).copy()
    assert g._shade_missing == m.n - 3000
    full = GeometryCache()(m).shade
    assert np.array_equal(part, full[rows]) and np.array_equal(g.shade, full)


def test_a_zoomed_camera_refines_what_it_sees():
    """Scene.look (a client's camera report): a camera that sees a small part of the map gets that part
    drawn at full resolution; one that sees the whole map again drops the detail."""
    from app.viewer import camera_looking_at

    m = _grid_map()
    scene = Scene(geometry=GeometryCache(), points=20_000)
    (c,) = scene.show([m], cut=None)
    near = camera_looking_at((2.0, 2.0, 1.5), (2.0, 2.01, 0.0), fov=0.5, aspect=1.0)
    scene.look(near)
    _ = _wait(lambda: scene.points_state()["detail"] > 0, "the zoomed view refined")
    uv, z = __import__("app.viewer.geometry", fromlist=["project"]).project(c.shown_positions(), near)
    seen = np.flatnonzero((z > 0) & (uv >= 0).all(axis=1) & (uv <= 1).all(axis=1))
    _wait(lambda: np.isin(seen, c.drawn_rows()).mean() > 0.99, "every voxel the camera sees drawn")
    assert c.n_drawn <= 20_000
    far = camera_looking_at((10.0, -20.0, 25.0), (10.0, 7.5, 0.0), fov=1.2, aspect=1.6)
    scene.look(far)
    _wait(lambda: scene.points_state()["detail"] == 0, "the detail dropped")


def test_pack_points_keeps_an_eighth_of_a_voxel():
    """Points go to the viewer relative to their centre, as float16 only when that keeps every point within
    an eighth of a voxel of where it is (a house at 0.02 m), else float32 (far out, or finer voxels)."""
    from app.viewer.geometry import pack_points

    rng = np.random.default_rng(0)
    house = rng.uniform([0, 0, 0], [15, 12, 3], (20_000, 3)).astype(np.float32)
    for cell, dtype in ((0.02, np.float16), (0.05, np.float16), (0.002, np.float32)):
        centre, arr = pack_points(house, cell)
        assert arr.dtype == dtype and arr.shape == house.shape
        assert np.abs(arr.astype(np.float64) + centre - house).max() <= cell / 8
    wide = np.concatenate([house, house + 40.0])  # 55 m across: float16 would round by 8 mm at 16-32 m
    centre, arr = pack_points(wide, 0.02)
    assert arr.dtype == np.float32 and np.abs(arr.astype(np.float64) + centre - wide).max() < 1e-5
    centre, arr = pack_points(np.zeros((0, 3), np.float32), 0.02)
    assert arr.shape == (0, 3)


def test_the_default_camera_of_a_new_tab_is_not_refined(big_dash, monkeypatch):
    """A tab's viewer reports viser's default camera before the scene moves it to the preset: that camera
    (here zoomed onto a corner) is not looked through, so no detail is sent in the middle of the first
    picture; reports at the pose the scene moved it to, and later ones, are."""
    import app.viewer.scene as scene_mod
    from _server import ViewerClient, session_headers

    monkeypatch.setattr(scene_mod, "PLACE_S", 120.0)  # the test's pauses never end the placement by time
    d = big_dash
    h = session_headers()
    c = httpx.Client(base_url=d.url, headers=h, timeout=120)
    main_id = c.get("/api/maps").json()["maps"][0]["id"]
    assert c.post("/api/view", json={"main_id": main_id}).status_code == 200
    s = d.services.sessions.peek(h["X-LSM-Session"])
    near = dict(position=(1.0, 1.0, 0.8), look_at=(1.0, 1.05, 0.0))  # a corner of the room, from 0.8 m
    vc = ViewerClient(d.url, f"/viewer/s/{s.id}", **near)
    try:
        _wait(lambda: any(m.get("type") == "SetCameraPositionMessage" for _, m, _, _ in _decoded(vc)),
              "the scene moves the new client's camera")
        time.sleep(1.0)  # the last move is where the client ends up (a show and an attach may both move it)
        moved = [m for _, m, _, _ in _decoded(vc) if m.get("type") == "SetCameraPositionMessage"][-1]
        looks = [m for _, m, _, _ in _decoded(vc) if m.get("type") == "SetCameraLookAtMessage"]
        vc.send_camera(**near)  # still the default camera (a report sent before the move arrived)
        time.sleep(2.0)
        assert s.scene.points_state()["detail"] == 0 and not any(
            k.startswith("/maps/m0_detail") for k in _clouds(vc))
        vc.send_camera(moved["position"], looks[-1]["look_at"])  # the client got to the preset
        # (viser's camera callbacks read the handle's latest pose: the next report only once this one counted)
        _wait(lambda: not s.scene._placing, "the report at the preset's pose counted")
        vc.send_camera(**near)  # and the user zooms in: now refined
        _wait(lambda: s.scene.points_state()["detail"] > 0, "the zoomed view refined")
    finally:
        vc.close()


def test_a_map_prepared_at_load_is_shown_without_new_work():
    """Viewer.prepare (run when the first map has loaded): a new tab's scene draws the very overview, packed
    points and light made then (shared arrays, no second computation), and the light of every voxel follows."""
    from app.viewer import Viewer

    m = _grid_map()
    v = Viewer(points=20_000)
    try:
        v.prepare(m)
        g = v.geometry(m)
        rows, pts = g.overview(None, 12_000)  # 60 % of the budget, as the scene plans it
        packed = g.packed(pts)
        assert packed[1].dtype == np.float16 and not np.isnan(g._shade[rows]).any()
        assert g._shade_missing == m.n - len(rows)  # only the overview's light so far
        (c,) = v.scene().show([m], cut="auto")
        assert c._drawn is rows and c._drawn_points is pts and g.packed(c._drawn_points) is packed
        v.prepare_shade(m, chunk=7_000)
        assert g._shade_missing == 0 and np.array_equal(g.shade, GeometryCache()(m).shade)
    finally:
        v.stop()


def test_the_top_of_a_wall_is_not_darkened_by_the_next_rows_floor():
    """voxel_shade looks a few cells up for something just above a top: above the grid there is nothing
    (a key past the grid's top used to alias the floor of the next row, darkening every wall top by 12 %)."""
    from app.viewer.geometry import voxel_shade

    floor = np.stack(np.meshgrid(np.arange(10), np.arange(10), [0], indexing="ij"), -1).reshape(-1, 3)
    wall = np.stack(np.meshgrid([0], np.arange(10), np.arange(1, 6), indexing="ij"), -1).reshape(-1, 3)
    idx = np.concatenate([floor, wall])
    sh = voxel_shade(idx, idx * 0.05)
    tops = np.flatnonzero((idx[:, 0] == 0) & (idx[:, 2] == 5))
    assert np.all(sh[tops] == 1.0), sh[tops]
