"""The dashboard's services without uvicorn or viser: sessions, their bounds and follow links, the
shared catalogue, colouring and legends, inspecting voxels, events.

Every session has a headless scene here (no viewer clients), which holds exactly what a viewer
client would be sent, so the checks are on real colours, rows and offsets.
"""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from _server import make_room_set

from app.services import Services
from app.services.colouring import Colouring, SlotInput, base_colours, colour_slots
from app.services.exports import default_stem, metrics_rows
from app.services.jobs import EventBus
from app.services.session import SessionManager
from app.viewer import camera_looking_at, colours as pal, rect_select
from backend.errors import LSMError
from backend.query import QueryParams, TruthParams, resolve_truth, run

A, B, C, D = "sessionA01", "sessionB02", "sessionC03", "sessionD04"


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    return make_room_set(tmp_path_factory.mktemp("maps"))


@pytest.fixture
def services(maps, tmp_path):
    sv = Services([maps[0].parent], export_dir=tmp_path)
    yield sv
    sv.close()


@pytest.fixture(scope="module")
def enc():
    from backend.encoders import get_encoder

    return get_encoder("minilm")


def q(text, **kw):
    return QueryParams(text, **kw)


# ------------------------------------------------------------------------------------------ catalogue
def test_catalogue_from_headers_and_shared_maps(services, maps):
    cat = services.catalogue
    assert list(cat.infos) == ["room01_sim-a", "room01_sim-b"] and cat.loaded() == []  # headers only
    info = cat.info("room01_sim-a")
    assert info.header.n_voxels > 5000 and info.name == "room01/room-sim-a/0.1m" and info.as_dict()["dim"] == 384
    for bad in ("nope", "../etc", "", None, 3):
        with pytest.raises(LSMError) as e:
            cat.info(bad)
        assert e.value.status == 404 and e.value.field == "map_id"
    m = cat.get("room01_sim-a")
    assert cat.get("room01_sim-a") is m and cat.loaded() == ["room01_sim-a"]
    # a map still in use is found again after falling out of the LRU: never read twice
    cat.max_loaded = 1
    cat.get("room01_sim-b")
    assert cat.get("room01_sim-a") is m
    # label embeddings are cached per (encoder, templates, label set)
    enc = cat.encoder_for(m)
    e = cat.label_embeddings(m, enc, "none")
    assert cat.label_embeddings(m, enc, "none") is e and e.shape == (len(m.label_set.query_ids), 384)


# ------------------------------------------------------------------------------------------ sessions
def test_sessions_are_isolated_and_share_the_heavy_parts(services, maps, enc):
    sa, sb = services.session(A), services.session(B)
    ra = sa.run(q("sofa", mode="threshold", threshold=0.3))
    rb = sb.run(q("bed", mode="threshold", threshold=0.35))
    m = services.catalogue.get("room01_sim-a")
    want_a = run(m, q("sofa", mode="threshold", threshold=0.3), enc)
    want_b = run(m, q("bed", mode="threshold", threshold=0.35), enc)
    assert ra["slots"][0]["n_matches"] == want_a.n_matches and rb["slots"][0]["n_matches"] == want_b.n_matches
    assert sa.summary()["query"]["text"] == "sofa" and sb.summary()["query"]["text"] == "bed"
    np.testing.assert_array_equal((sa.scene.clouds[0].colors == pal.MATCH).all(axis=1), want_a.mask)
    np.testing.assert_array_equal((sb.scene.clouds[0].colors == pal.MATCH).all(axis=1), want_b.mask)
    sa.set_colour("gt")
    assert sb.colouring.colour_by == "match" and sb.legend["colour_by"] == "match"
    assert metrics_rows(sa)[0]["query"] == "sofa" and metrics_rows(sb)[0]["query"] == "bed"
    assert default_stem(sa) == "room01_sim-a_sofa_threshold"
    # shared: the map object, its points (the very array every scene hands to its clients)
    ca, cb = sa.scene.clouds[0], sb.scene.clouds[0]
    assert ca.latent_map is cb.latent_map and ca._points is cb._points and ca._points.dtype == np.float32
    # per session: a few bytes per voxel (colours, scores, mask, truth), nothing of the features
    slot = sa.slots[0]
    own = ca.colors.nbytes + slot.result.scores.nbytes + slot.result.mask.nbytes + slot.truth.truth.nbytes \
        + slot.truth.evaluated.nbytes + slot.tq.nbytes
    assert own / m.n < 16 and m.features.nbytes / m.n >= 384 * 2


def test_new_session_has_the_defaults(services):
    sa = services.session(A)
    sa.run(q("bed", mode="threshold", threshold=0.4), TruthParams(mode="none"))
    sa.set_colour("score", score_range="fixed", fixed_range=(0.1, 0.2))
    sa.set_cut("height", 1.0)
    s = services.session(B).state()
    assert s["query"] is None and s["colour_by"] == "match" and s["cut"]["mode"] == "auto"
    assert s["gt"] == TruthParams().to_dict() and s["main_id"] == services.catalogue.first_id
    assert services.session(B).scene.clouds[0].latent_map is services.catalogue.get(services.catalogue.first_id)


def test_sessions_bounded_least_recently_used_first(services):
    mgr = SessionManager(services._make_session, EventBus(), max_sessions=2)
    a, b = mgr.get(A), mgr.get(B)
    a.ensure_view()
    mgr.get(A)  # A used again: B is now the least recently used
    mgr.get(C)
    assert mgr.ids() == [A, C] and mgr.peek(B) is None
    mgr.get(D)
    assert mgr.ids() == [C, D] and a.scene.clouds == []  # dropped: its scene is emptied (nodes removed)
    assert mgr.get(A) is not a  # a new session with the defaults
    with pytest.raises(LSMError, match="session id") as e:
        mgr.get("bad id")
    assert e.value.field == "X-LSM-Session"
    for kw, flag in (({"timeout": 0}, "--session-timeout"), ({"max_sessions": 0}, "--max-sessions")):
        with pytest.raises(LSMError) as e:
            SessionManager(services._make_session, EventBus(), **kw)
        assert e.value.field == flag


def test_idle_sessions_dropped_after_the_timeout(services):
    alive = {C}
    mgr = SessionManager(services._make_session, EventBus(), timeout=0.3, active=lambda sid: sid in alive)
    mgr.get(A), mgr.get(B), mgr.get(C)
    time.sleep(0.2)
    mgr.get(B)  # a request: B is not idle
    time.sleep(0.2)
    assert mgr.sweep() == [A] and sorted(mgr.ids()) == [B, C]
    time.sleep(0.35)
    assert mgr.sweep() == [B] and mgr.ids() == [C]  # C has a viewer client or an event stream open


def test_follow_is_read_only_and_shows_the_presenter(services):
    mgr = services.sessions
    sa, sb, sc = services.session(A), services.session(B), services.session(C)
    sa.run(q("sofa", mode="threshold", threshold=0.3))
    sb.run(q("bed"))
    st = mgr.follow(B, A)
    assert st["id"] == B and st["following"] == A and st["query"]["text"] == "sofa" and st["followers"] == 0
    assert mgr.state(sa)["followers"] == 1 and mgr.shown(sb) is sa and mgr.shown(sa) is sa
    with pytest.raises(LSMError) as e:
        mgr.read_only(sb)
    assert e.value.status == 409 and e.value.field == "follow" and A in str(e.value)
    mgr.read_only(sa)  # the presenter changes its state as usual
    # chains resolve to the presenter; cycles and self are refused
    assert mgr.follow(C, B)["following"] == A
    for who, whom, status in ((A, B, 400), (A, A, 400), (B, "nosuchsession", 404)):
        with pytest.raises(LSMError) as e:
            mgr.follow(who, whom)
        assert e.value.status == status and e.value.field == "presenter"
    # the presenter's scene is shown to its followers' clients (the audience), theirs to nobody
    assert mgr.audience(B) == [] and sorted(mgr.followers(A)) == [B, C]
    # stop: own state back; the presenter gone: its followers stand alone again
    assert mgr.follow(B, None)["query"]["text"] == "bed"
    mgr.drop(A)
    assert sc.following is None and mgr.state(sc)["query"] is None


def test_events_per_session_and_forwarded_to_followers(services):
    async def scenario():
        bus = services.bus
        sub_a, sub_b, sub_c, sub_g = bus.subscribe(A), bus.subscribe(B), bus.subscribe(C), bus.subscribe(None)
        sa, sb = services.session(A), services.session(B)
        services.sessions.follow(B, A)
        await asyncio.to_thread(sa.run, q("sofa"))
        await asyncio.sleep(0.05)

        def drain(sub):
            out = []
            while not sub.queue.empty():
                out.append(sub.queue.get_nowait())
            return out

        ea, eb, ec, eg = drain(sub_a), drain(sub_b), drain(sub_c), drain(sub_g)
        assert [e["data"]["query"]["text"] for e in ea if e["type"] == "query"] == ["sofa"]
        assert [e["session"] for e in eb if e["type"] == "query"] == [A]  # the presenter's, forwarded
        assert [e["data"].get("following") for e in eb if e["type"] == "follow"] == [A]
        assert not [e for e in eb if e["type"] == "follow" and "followers" in e["data"]]  # A's own, not forwarded
        assert not [e for e in ec if e["type"] == "query"] and not [e for e in eg if e["session"] is not None]
        bus.publish("status", {"ready": True})
        await asyncio.sleep(0.05)
        assert all(any(e["type"] == "status" for e in drain(s)) for s in (sub_a, sub_b, sub_c, sub_g))
        assert bus.n_streams(A) == 1
        sb.touch()

    asyncio.run(scenario())


# ------------------------------------------------------------------------------------------ queries
def test_threshold_moves_and_wide_mask_warning(services, enc):
    s = services.session(A)
    m = services.catalogue.get(s.main_id)
    with pytest.raises(LSMError) as e:
        s.set_threshold(0.3)
    assert e.value.status == 409
    s.run(q("table", mode="threshold", threshold=0.2))
    scores = run(m, q("table", mode="threshold"), enc).scores
    out = s.set_threshold(0.45)
    assert out["slots"][0]["n_matches"] == int((scores >= 0.45).sum()) and out["query"]["threshold"] == 0.45
    out = s.set_threshold(-1.0)
    assert out["slots"][0]["warning"].startswith("the mask covers 100% of the map")
    with pytest.raises(LSMError) as e:
        s.set_threshold(2.0)
    assert e.value.field == "value"
    s.run(q("table"))  # segmentation: nothing to move
    with pytest.raises(LSMError) as e:
        s.set_threshold(0.3)
    assert e.value.status == 409 and "threshold and relevancy" in str(e.value)


def test_latest_colour_request_wins(services):
    """Request 1 waits for the session; request 2 is applied meanwhile; 1 then must not undo 2."""
    s = services.session(A)
    s.run(q("sofa", mode="threshold", threshold=0.3))
    got = {}
    with s.lock:
        t = threading.Thread(target=lambda: got.setdefault("first", s.set_colour("score")))
        t.start()
        time.sleep(0.2)  # request 1 has its number and waits for the lock
        got["second"] = s.set_colour("gt")  # re-entrant: this thread holds the lock
    t.join(10)
    assert got["second"]["colour_by"] == "gt" and got["second"]["seq"] == 2
    assert got["first"]["colour_by"] == "gt" and got["first"]["seq"] == 2  # told what is shown
    assert s.colouring.colour_by == "gt" and s.state()["colour_seq"] == 2
    m = s.scene.clouds[0].latent_map
    np.testing.assert_array_equal(s.scene.clouds[0].colors, m.label_set.colors_rgb()[m.labels])


def test_per_class_table_shared_between_sessions(services, enc):
    sa, sb = services.session(A), services.session(B)
    sa.run(q("sofa"))
    sb.run(q("bed"))  # other text, same mode and options: the same table
    r = services.classes(sa)
    job = services._class_jobs[next(iter(services._class_jobs))]
    assert job.wait(120)
    ra, rb = services.classes(sa), services.classes(sb)
    assert len(services._class_jobs) == 1 and job.sessions == {A, B}
    assert r["mode"] == "segmentation" and ra["status"] == "done" and ra["rows"] == rb["rows"]
    m = services.catalogue.get(sa.main_id)
    rows = {x["label"]: x for x in ra["rows"]}
    assert rows["chair"]["n_pred"] == run(m, q("chair"), enc).n_matches


# ------------------------------------------------------------------------------------------ colouring
def test_colouring_and_legend(services, enc):
    m = services.catalogue.get("room01_sim-a")
    res = run(m, q("sofa", mode="threshold", threshold=0.3), enc)
    t = resolve_truth(m, "sofa")
    from backend.metrics import confusion_metrics

    met = confusion_metrics(res.mask, t.truth, t.evaluated)
    cos = res.scores  # threshold mode: the cosine similarity
    slot = SlotInput(m, res.mask, t, met, cosine=lambda: cos)
    (col,), leg = colour_slots([slot], Colouring("match"))
    assert {i["label"]: i["count"] for i in leg["items"]} == {"match": res.n_matches, "no match": m.n - res.n_matches}
    assert leg["colour_by"] == leg["requested"] == "match" and "note" not in leg
    (col,), leg = colour_slots([slot], Colouring("confusion"))
    counts = {i["label"]: i["count"] for i in leg["items"]}
    assert counts["TP"] == met["tp"] == int((col == pal.TP).all(axis=1).sum())
    assert counts["void / unlabeled"] == int((~t.evaluated).sum()) == int((col == pal.NOT_EVALUATED).all(axis=1).sum())
    (col,), leg = colour_slots([slot], Colouring("score"))
    lo, hi = np.percentile(cos, [1, 99])
    assert leg["colorbar"]["min"] == pytest.approx(lo) and leg["colorbar"]["max"] == pytest.approx(hi)
    (col,), leg = colour_slots([slot], Colouring("score", score_range="fixed", fixed_range=(0.0, 1.0)))
    assert leg["colorbar"]["range"] == "fixed" and (col[np.argmax(cos)] == pal.heat_lut()[int(cos.max() * 255)]).all()
    # fallbacks say so
    (col,), leg = colour_slots([SlotInput(m)], Colouring("match"))
    assert leg["colour_by"] == "rgb" and "run a query" in leg["note"]
    np.testing.assert_array_equal(col, base_colours(m))
    (col,), leg = colour_slots([SlotInput(m, res.mask, None, None, cosine=lambda: cos)], Colouring("confusion"))
    assert leg["colour_by"] == "match" and "ground truth" in leg["note"]
    (col,), leg = colour_slots([slot], Colouring("gt"))
    assert sum(i["count"] for i in leg["items"]) == m.n
    with pytest.raises(LSMError) as e:
        Colouring().with_request("rainbow")
    assert e.value.field == "colour_by"
    with pytest.raises(LSMError) as e:
        Colouring().with_request("score", fixed_range=(1, 0))
    assert e.value.field == "fixed_range"


# ------------------------------------------------------------------------------------------ inspect
def test_pick_select_and_voxel(services, maps):
    s = services.session(A)
    s.show("room01_sim-a", "room01_sim-b")
    s.run(q("sofa", mode="threshold", threshold=0.3))
    a, b = s.scene.clouds
    assert b.offset[0] > 0 and b.positions[:, 0].min() > a.positions[:, 0].max()
    m = a.latent_map
    sofa = np.flatnonzero(m.labels == m.label_set.id_of("sofa"))
    row = int(sofa[np.argmax(m.indices[sofa, 2])])
    top = m.positions[row]
    d = s.pick_ray([top[0], top[1], top[2] + 3.0], [0, 0, -1])
    assert d["hit"] and d["row"] == row and d["map_id"] == "room01_sim-a" and d["label"] == "sofa"
    assert d["instance_size"] == int((m.instances == m.instances[row]).sum()) and s.last_pick == d
    assert "pick" in s.scene._overlays and len(d["nearest_labels"]) == 5
    # the compare map is picked at its offset
    mb = b.latent_map
    rb = int(np.argmax(mb.positions[:, 2]))
    d = s.pick_ray(list(b.positions[rb] + [0, 0, 5.0]), [0, 0, -1])
    assert d["map_id"] == "room01_sim-b" and d["position"][2] == pytest.approx(mb.positions[rb, 2])
    assert s.pick_ray([100, 100, 100], [0, 0, 1]) is None and "pick" not in s.scene._overlays
    # box selection under a given camera, on both maps
    cam = camera_looking_at([3.0, 2.0, 8.0], [3.0, 2.0001, 0.0], fov=1.0, aspect=1.5)
    sel = s.select_rect((0.3, 0.3), (0.6, 0.7), cam)
    want = rect_select(a.positions, cam, (0.3, 0.3), (0.6, 0.7))
    assert sel["maps"][0]["n_selected"] == int(want.sum()) > 0
    assert sel["maps"][0]["n_matches"] == int((s.slots[0].result.mask & want).sum())
    assert "selection" in s.scene._overlays
    s.clear_selection()
    assert s.last_selection is None and not s.scene._overlays
    # the height cut hides voxels from picking and selection
    s.set_cut("height", 1.0)
    assert len(a.rows) == int((m.positions[:, 2] <= 1.0).sum())
    d = s.pick_ray([top[0], top[1], 10.0], [0, 0, -1])
    assert d["position"][2] <= 1.0
    with pytest.raises(LSMError) as e:
        s.voxel("room01_sim-a", m.n)
    assert e.value.status == 404 and e.value.field == "row"


def test_viser_internals_fail_loudly():
    """The two viser internals the viewer relies on raise a clear error when they are not there."""
    from app.viewer import client_request_path, share_points

    with pytest.raises(RuntimeError, match="client_request_path"):
        client_request_path(object(), 0)
    with pytest.raises(RuntimeError, match="share_points"):
        share_points(object(), np.zeros((3, 3), np.float32))
