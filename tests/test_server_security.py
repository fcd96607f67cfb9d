"""Access control of the dashboard (issue 12 §4) against a real uvicorn server and a real viser viewer.

One dashboard bound to 127.0.0.1 with a token forced (loopback needs none by default) and one extra
allowed host name: the token guards every route (taken from the app's own route table, so a new
route is covered without editing this file), the static files, /docs and the viewer's websocket;
the Host allow-list and the same-origin check come first; no GET writes anything; bodies are capped.
"""

from __future__ import annotations

import os
import re
import stat
import time

import httpx
import pytest
import websockets.exceptions
import websockets.sync.client
from fastapi.routing import APIRoute, APIWebSocketRoute
from starlette.routing import WebSocketRoute

from _server import LIGHT_EVAL, running_dashboard, session_headers, viser_frame
from _server import maps  # noqa: F401 - pytest fixture

pytestmark = pytest.mark.timeout(300)

TOKEN = "test-token-" + "0123456789abcdef"
EXTRA_HOST = "demo.example"


@pytest.fixture(scope="module")
def sdash(maps, tmp_path_factory):
    exports = tmp_path_factory.mktemp("exports")
    with running_dashboard([maps[0].parent], export_dir=exports, eval_options=LIGHT_EVAL, token=TOKEN,
                           allow_hosts=[EXTRA_HOST]) as d:
        d.export_dir = exports
        auth = {"Authorization": f"token {TOKEN}"}
        t0 = time.time()
        while not httpx.get(d.url + "api/status", headers=auth, timeout=60).json()["ready"]:
            assert time.time() - t0 < 120, "encoder never became ready"
            time.sleep(0.2)
        yield d


def authed(d, **kw) -> httpx.Client:
    return httpx.Client(base_url=d.url, timeout=60, headers={**session_headers(), "Authorization": f"token {TOKEN}"},
                        **kw)


def anon(d) -> httpx.Client:
    return httpx.Client(base_url=d.url, timeout=60, headers=session_headers())


def json_err(r, status, field):
    assert r.status_code == status, (r.status_code, r.text[:300])
    body = r.json()
    assert set(body) == {"error", "field"} and body["field"] == field and body["error"], body
    assert TOKEN not in r.text
    return body


def concrete(path: str) -> str:
    """A route path with its parameters filled in."""
    fill = {"{row}": "0", "{map_id}": "room01_sim-a", "{path:path}": "x"}
    return re.sub(r"\{[^}]+\}", lambda m: fill.get(m.group(0), "abcdefgh12"), path)


def _routes():
    from app.server.routers import ALL

    return [r for router in ALL for r in router.routes]


def http_routes(d) -> list[tuple[str, str]]:
    """(method, path) of every HTTP route the app mounts (the routers of app.server.routers.ALL)."""
    return [(m, concrete(r.path)) for r in _routes() if isinstance(r, APIRoute) for m in sorted(r.methods - {"HEAD"})]


def ws_routes(d) -> list[str]:
    return [concrete(r.path) for r in _routes() if isinstance(r, (APIWebSocketRoute, WebSocketRoute))]


def ws_url(d, path: str) -> str:
    return d.url.replace("http://", "ws://").rstrip("/") + path


def viser_proto() -> list[str]:
    import viser

    return [f"viser-v{viser.__version__}"]


# ------------------------------------------------------------------------------------------ no GET side effect
def test_no_get_has_a_side_effect(sdash, maps):
    """Every GET route, authorised, with a fresh tab: nothing written, the evaluation not started."""
    eval_dir = maps[0].parent / "_eval"
    gets = [p for m, p in http_routes(sdash) if m == "GET" and p != "/api/events"]  # the stream never ends
    assert len(gets) > 25 and "/api/eval" in gets and "/api/export/voxels.ply" in gets
    folders = {str(maps[0].parent), str(maps[0].parent.resolve()), str(sdash.export_dir)}
    with authed(sdash) as c:
        for path in gets:
            r = c.get(path)
            assert r.status_code < 500, (path, r.status_code, r.text[:300])
            if "json" in r.headers.get("content-type", ""):  # no absolute paths in responses
                assert not any(f in r.text for f in folders), (path, r.text[:300])
        assert c.get("/api/eval").json()["status"] == "idle"
    cache = sdash.services.eval.cache_dir()
    assert not eval_dir.exists() and (cache is None or not cache.exists()) and list(sdash.export_dir.iterdir()) == []


def test_post_eval_starts_it(sdash, maps):
    with authed(sdash) as c:
        assert c.get("/api/eval").json()["status"] == "idle"
        assert c.post("/api/eval").json()["status"] in ("running", "done")
        t0 = time.time()
        while (r := c.get("/api/eval").json())["status"] == "running":
            assert time.time() - t0 < 240
            time.sleep(1.0)
        assert r["status"] == "done", r
    assert not (maps[0].parent / "_eval").exists() and (sdash.services.eval.cache_dir() / "summary.json").is_file()


# ------------------------------------------------------------------------------------------ token
def test_token_guards_every_http_route(sdash):
    routes = http_routes(sdash) + [("GET", "/static/app.css"), ("GET", "/static/js/api.js"), ("GET", "/openapi.json"),
                                   ("GET", "/docs"), ("GET", "/no/such/page")]
    assert len(routes) > 35 and ("POST", "/api/eval") in routes and ("GET", "/viewer/s/abcdefgh12/x") in routes
    with anon(sdash) as c:
        for method, path in routes:
            json_err(c.request(method, path, json={}), 401, "token")
            json_err(c.request(method, path, json={}, headers={"Authorization": "token wrong-token-123"}), 401,
                     "token")
            json_err(c.request(method, path, json={}, cookies={f"lsm-token-{sdash.port}": TOKEN[:-1]}), 401, "token")
    with authed(sdash) as c:  # the same pages with the token
        for path in ("/", "/static/app.css", "/openapi.json", "/docs", "/api/status", "/viewer/"):
            assert c.get(path).status_code == 200, path


def test_token_query_once_then_cookie(sdash):
    with httpx.Client(base_url=sdash.url, timeout=60) as browser:
        r = browser.get(f"/?token={TOKEN}&map=room01_sim-a")
        assert r.status_code == 303 and r.headers["location"] == "/?map=room01_sim-a"  # the token leaves the URL
        cookie = r.headers["set-cookie"]
        assert cookie.startswith(f"lsm-token-{sdash.port}={TOKEN};")
        assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and "Path=/" in cookie
        assert browser.get("/?map=room01_sim-a").status_code == 200  # the cookie from now on
        r = browser.get(f"/no such/page?token={TOKEN}")  # the redirect target is quoted
        assert r.status_code == 303 and r.headers["location"] == "/no%20such/page"
        assert browser.get("/api/status").status_code == 200
        r = browser.get("/viewer/s/abcdefgh12/?hideViserLogo")
        assert r.status_code == 200 and "<html" in r.text.lower()
    with httpx.Client(base_url=sdash.url, timeout=60) as script:  # an API URL with the token: answered directly
        r = script.get(f"/api/status?token={TOKEN}")
        assert r.status_code == 200 and "HttpOnly" in r.headers["set-cookie"]
    assert sdash.login_url == f"{sdash.url}?token={TOKEN}"


def test_token_guards_the_viewer_websocket(sdash):
    paths = ws_routes(sdash)
    assert {"/viewer", "/viewer/", "/viewer/s/abcdefgh12"} <= set(paths)
    for path in paths:
        with pytest.raises(websockets.exceptions.InvalidStatus) as e:
            websockets.sync.client.connect(ws_url(sdash, path), subprotocols=viser_proto(), open_timeout=10)
        assert e.value.response.status_code == 403
    cookie = {"Cookie": f"lsm-token-{sdash.port}={TOKEN}"}
    for url, headers in ((ws_url(sdash, "/viewer/s/wstoken001"), cookie),
                         (ws_url(sdash, f"/viewer/s/wstoken002?token={TOKEN}"), {})):
        with websockets.sync.client.connect(url, subprotocols=viser_proto(), open_timeout=10, max_size=None,
                                            additional_headers=headers) as ws:
            msg = ws.recv(timeout=10)
            assert isinstance(msg, bytes) and viser_frame(msg)


def test_token_file_is_private(tmp_path):
    from app.server.security import new_token

    old = os.umask(0o002)
    try:
        token, path = new_token(tmp_path / "sub" / "token")
    finally:
        os.umask(old)
    assert path.read_text().strip() == token and len(token) >= 32
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert new_token(path)[0] != token  # a new one per server start


def test_short_token_refused(maps):
    from app.server.runner import Dashboard
    from backend.errors import LSMError

    for bad in ("short", "has space in it", "semi;colon=x", "x" * 300):
        with pytest.raises(LSMError, match="at least 8"):
            Dashboard([maps[0]], port=0, token=bad)


# ------------------------------------------------------------------------------------------ Host and Origin
def test_host_allow_list(sdash):
    port = sdash.port
    with authed(sdash) as c:
        for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"LOCALHOST:{port}", f"[::1]:{port}",
                     f"{EXTRA_HOST}:{port}", "localhost"):
            assert c.get("/api/status", headers={"Host": host}).status_code == 200, host
        for host in (f"evil.example:{port}", f"localhost.evil.example:{port}", f"10.1.2.3:{port}", "", f":{port}",
                     f"127.0.0.1.nip.io:{port}"):
            body = json_err(c.get("/api/status", headers={"Host": host}), 400, "Host")
            assert "--allow-host" in body["error"]
    with anon(sdash) as c:  # checked before the token: a rebinding page learns nothing else
        json_err(c.get("/", headers={"Host": f"evil.example:{port}"}), 400, "Host")
    with pytest.raises(websockets.exceptions.InvalidStatus):
        websockets.sync.client.connect(ws_url(sdash, f"/viewer/s/hostcheck1?token={TOKEN}"), open_timeout=10,
                                       subprotocols=viser_proto(), additional_headers={"Host": "evil.example"})


def test_foreign_origin_refused(sdash):
    own = f"http://127.0.0.1:{sdash.port}"
    with authed(sdash) as c:
        for origin in ("http://evil.example", f"http://localhost:{sdash.port}", "null", f"https://127.0.0.1:1"):
            json_err(c.post("/api/query", json={"text": "sofa"}, headers={"Origin": origin}), 403, "Origin")
            json_err(c.get("/api/eval", headers={"Origin": origin}), 403, "Origin")
        assert c.post("/api/query", json={"text": "sofa"}, headers={"Origin": own}).status_code == 200
    for origin in ("http://evil.example", "null"):
        with pytest.raises(websockets.exceptions.InvalidStatus) as e:
            websockets.sync.client.connect(ws_url(sdash, f"/viewer/s/origin0001?token={TOKEN}"), origin=origin,
                                           subprotocols=viser_proto(), open_timeout=10)
        assert e.value.response.status_code == 403
    with websockets.sync.client.connect(ws_url(sdash, f"/viewer/s/origin0002?token={TOKEN}"), origin=own,
                                        subprotocols=viser_proto(), open_timeout=10, max_size=None) as ws:
        assert viser_frame(ws.recv(timeout=10))


def test_loopback_needs_no_token_and_other_binds_do(maps):
    from app.server.security import allowed_hosts, is_loopback

    assert all(is_loopback(h) for h in ("127.0.0.1", "localhost", "::1", "[::1]", "127.0.0.2"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "::", "192.168.1.5", "example.org"))
    assert {"localhost", "127.0.0.1", "::1", "192.168.1.5", "lab.example"} == set(
        allowed_hosts("192.168.1.5", ["Lab.Example:8000"]))
    with running_dashboard([maps[0]]) as d:
        assert d.token is None and d.login_url == d.url
        assert httpx.get(d.url + "api/status", timeout=30).status_code == 200


def _serve(args, env_extra):
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", **env_extra}
    p = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", *args, "--port", str(port)],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    return p, port


def _wait_answering(p, port: int, token_of) -> str | None:
    """Poll /api/status with the token ``token_of()`` gives (None: not there yet) until the server
    answers 200 (then the token) or 120 s pass or the server exits (then None)."""
    t0 = time.time()
    while time.time() - t0 < 120 and p.poll() is None:
        time.sleep(0.3)
        token = token_of()
        if token is None:
            continue
        try:
            if httpx.get(f"http://127.0.0.1:{port}/api/status", timeout=2,
                         headers={"Authorization": f"token {token}"}).status_code == 200:
                return token
        except httpx.HTTPError:
            pass
    return None


def test_serve_token_from_the_environment(tmp_path, maps):
    import signal

    p, port = _serve([str(maps[0]), "--host", "127.0.0.1", "--export-dir", str(tmp_path)],
                     {"LSM_INSPECTOR_TOKEN": TOKEN})
    try:
        assert _wait_answering(p, port, lambda: TOKEN), "dashboard never answered"
        json_err(httpx.get(f"http://127.0.0.1:{port}/api/status", timeout=5), 401, "token")
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert f"127.0.0.1:{port}/?token={TOKEN}" in out and "WARNING" not in out  # loopback: nothing exposed


def test_serve_on_all_interfaces_generates_a_token(tmp_path, maps):
    """`lsm serve --host 0.0.0.0`: a token is generated, kept 0600, printed with the URL and what is exposed."""
    import signal

    cache = tmp_path / "cache"
    p, port = _serve([str(maps[0]), "--host", "0.0.0.0", "--export-dir", str(tmp_path / "exports")],
                     {"XDG_CACHE_HOME": str(cache)})
    token_path = cache / "lsm-inspector" / "token"
    try:
        token = _wait_answering(p, port, lambda: token_path.read_text().strip() if token_path.exists() else None)
        assert token, "dashboard never answered"
        assert stat.S_IMODE(token_path.stat().st_mode) == 0o600 and len(token) >= 32
        json_err(httpx.get(f"http://127.0.0.1:{port}/api/status", timeout=5), 401, "token")
        json_err(httpx.get(f"http://127.0.0.1:{port}/", timeout=5, headers={"Host": f"rebind.example:{port}"}),
                 400, "Host")
        r = httpx.get(f"http://127.0.0.1:{port}/?token={token}", timeout=5)
        assert r.status_code == 303 and "HttpOnly" in r.headers["set-cookie"]
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert f":{port}/?token={token}" in out and "every network interface" in out and str(token_path) in out
    assert out.count(token) == 1, "the token is printed once, in the URL, and logged nowhere"


# ------------------------------------------------------------------------------------------ bounded requests
def test_body_cap(sdash):
    from app.server.security import MAX_BODY

    big = b'{"text": "' + b"x" * (MAX_BODY + 10) + b'"}'
    with authed(sdash) as c:
        json_err(c.post("/api/query", content=big, headers={"Content-Type": "application/json"}), 413, "body")

        def chunks():  # no Content-Length: counted while it arrives
            for k in range(0, len(big), 64 * 1024):
                yield big[k:k + 64 * 1024]

        json_err(c.post("/api/query", content=chunks(), headers={"Content-Type": "application/json"}), 413, "body")
        r = c.post("/api/query", content=b'{"text": "sofa"}', headers={"Content-Type": "application/json"})
        assert r.status_code == 200  # a normal body still goes through


def test_slow_and_half_sent_requests_time_out(sdash):
    """A half-sent head, a head dripped one byte at a time and a half-sent body are all let go in time."""
    import socket
    import threading

    from app.server.security import BODY_TIMEOUT, HEAD_TIMEOUT

    host, port = "127.0.0.1", sdash.port
    head = (f"POST /api/query HTTP/1.1\r\nHost: {host}:{port}\r\nAuthorization: token {TOKEN}\r\n"
            f"X-LSM-Session: slowclient1\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n").encode()
    results: dict[str, tuple[float, bytes]] = {}

    def run(name, send):
        s = socket.create_connection((host, port), timeout=HEAD_TIMEOUT + BODY_TIMEOUT + 10)
        t0 = time.time()
        try:
            send(s)
            data, first = b"", None
            while chunk := s.recv(65536):
                first = first or time.time()
                data += chunk
        except OSError:
            data = b"<reset>"
        results[name] = ((first or time.time()) - t0, data)  # until the answer, or the close when none
        s.close()

    def half_head(s):
        s.sendall(head[:30])

    def drip(s):
        for b in head[:60]:
            try:
                s.sendall(bytes([b]))
            except OSError:
                return
            time.sleep(1.0)

    def half_body(s):
        s.sendall(head + b'{"text": ')

    threads = [threading.Thread(target=run, args=(n, f)) for n, f in
               (("head", half_head), ("drip", drip), ("body", half_body))] + \
              [threading.Thread(target=run, args=(f"head{k}", half_head)) for k in range(20)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(HEAD_TIMEOUT + BODY_TIMEOUT + 20)
    assert len(results) == len(threads)
    for name, (dt, data) in results.items():
        if name == "body":
            assert data.startswith(b"HTTP/1.1 408") and b'"field": "body"' in data, data[:200]
            assert dt < BODY_TIMEOUT + 3
        else:  # closed without an answer once the head deadline passed
            assert HEAD_TIMEOUT - 1 < dt < HEAD_TIMEOUT + 3 and b"200 OK" not in data, (name, dt, data[:200])
    with authed(sdash) as c:  # the server is fine
        assert c.get("/api/status").status_code == 200


def test_5xx_bodies_carry_no_exception_text(sdash):
    """An unexpected exception in a route: 500 with a generic message, the details only in the log."""
    from fastapi import APIRouter

    secret = "/very/secret/path/internal-detail"
    router = APIRouter()

    @router.get("/api/_test_boom")
    def boom():
        raise RuntimeError(f"failure reading {secret}")

    sdash.app.include_router(router)
    with authed(sdash) as c:
        body = json_err(c.get("/api/_test_boom"), 500, None)
    assert secret not in body["error"] and "RuntimeError" not in body["error"] and "internal error" in body["error"]


def test_lsm_error_bodies_name_files_not_folders(sdash, maps):
    with authed(sdash) as c:
        r = c.post("/api/query", json={"text": "sofa", "map_id": "no-such-map"})
        assert r.status_code == 404 and str(maps[0].parent) not in r.text


# ------------------------------------------------------------------------------------------ a real browser
@pytest.mark.browser
def test_browser_with_the_token_url(sdash):
    """Chromium opens the printed URL once: the token leaves the address bar, the page, its event
    stream and the 3D view's websocket (inside the viewer iframe) all work on the HttpOnly cookie."""
    from playwright.sync_api import sync_playwright

    from _browser import CHROMIUM
    from _server import CHROMIUM_ARGS

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            pg = b.new_context().new_page()
            errors: list[str] = []
            pg.on("pageerror", lambda e: errors.append(str(e)))
            pg.goto(sdash.login_url)
            pg.wait_for_function("document.body.dataset.ready === '1' && "
                                 "document.querySelector('#encoder-badge').classList.contains('ready')",
                                 timeout=120_000)
            assert TOKEN not in pg.url and TOKEN not in pg.evaluate("document.cookie")  # HttpOnly
            sid = pg.evaluate("window.LSM.sid")
            with authed(sdash) as c:
                t0 = time.time()
                while c.get("/api/session", headers={"X-LSM-Session": sid}).json()["viewer_clients"] < 1:
                    assert time.time() - t0 < 60, "the viewer websocket never connected with the cookie"
                    time.sleep(0.3)
            assert not errors, errors
            # another browser without the cookie gets nothing
            other = b.new_context().new_page()
            r = other.goto(sdash.url)
            assert r.status == 401 and "token" in other.content()
        finally:
            b.close()


def test_response_models_strip_folders():
    """The response models map every path field to a name (what the routes return goes through them)."""
    import app.server.models as M

    r = M.EvalResponse.model_validate({"status": "done", "progress": 1.0, "source": "--eval /home/u/runs/r1",
                                       "out_dir": "/home/u/runs/r1"})
    assert (r.source, r.out_dir) == ("--eval r1", "r1")
    assert M.EvalResponse.model_validate({"status": "done", "progress": 1.0, "source": "cache"}).source == "cache"
    assert M.ExportResponse(kind="csv", path="/srv/exports/a.csv", bytes=3).path == "a.csv"
