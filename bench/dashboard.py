"""Dashboard responsiveness: query -> new colours at the viewer, through the real HTTP API.

The map is a sample map (``backend.samples.generate_samples``: one simulated house, vlmaps-sim,
minilm 384-d features) at the cell size that gives about 300k voxels (0.033 m: 321,860 voxels);
a real dashboard (uvicorn + viser) serves it, the benchmark is one browser tab (session), and a
websocket client connected through the dashboard's ``/viewer/s/<session>`` proxy path (reporting a
camera, as a browser does) stands in for that tab's 3D view.

Measured for 50 different queries (warm text cache: every text was embedded before timing, by a
pass of threshold-mode queries; no query result is cached anywhere, so the timed queries compute
everything but the text embeddings):

- ``http``: from sending ``POST /api/query`` to its response. The route returns only after the
  new colours were set on the viser point cloud and the message was flushed to the connection.
- ``ws``: from sending the request to the last websocket message of the burst that follows it
  arriving at the stand-in viewer (the colour update on the wire, through the proxy).

and for 50 threshold-slider moves (``POST /api/query/threshold``). Targets (issue 5): query
median <= 300 ms and p95 <= 600 ms; slider median <= 100 ms.

    python bench/dashboard.py [--cell-size 0.033] [--modes vlmaps,threshold,segmentation,relevancy]
                              [--keep DIR] [--synthetic N]

The 3D view in a real browser (issue 9, the point budget): :func:`measure_view` serves one map, opens
the page in headless Chromium (software WebGL) and measures the first picture (page opened -> voxels
on screen) and, after a query typed into the page, when its colours reach the browser (the last
websocket frame of the burst the query causes, relative to the HTTP answer the page got) and when
orange is on screen. ``bench/scale.py`` calls it on the real-size maps:

    python bench/dashboard.py --view MAP.lsm.h5 [--points N] [--query sofa] [--mode vlmaps]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

FREE_TEXT = ["place to sit", "a white fabric sofa", "something to sleep on", "where to wash hands", "kitchen counter",
             "a striped cushion", "a wooden dining table", "a potted plant", "a flat screen", "storage for clothes"]


def make_map(path: Path, n_target: int, seed: int = 0) -> Path:
    """A house-like map of about ``n_target`` voxels at 0.05 m with minilm label features."""
    from backend.encoders import embed_texts, get_encoder
    from backend.io import write_map
    from backend.labels import mpcat40
    from backend.latent_map import LatentMap, MapMeta

    rng = np.random.default_rng(seed)
    ls = mpcat40()
    cell = 0.05
    occupied: dict[int, tuple[int, int]] = {}
    W, D, H = 420, 320, 52  # 21 m x 16 m x 2.6 m
    key = lambda x, y, z: (x * D + y) * H + z  # noqa: E731

    def put(xs, ys, zs, lab, inst):
        for x, y, z in zip(xs.ravel(), ys.ravel(), zs.ravel()):
            occupied[key(x, y, z)] = (lab, inst)

    gx, gy = np.meshgrid(np.arange(W), np.arange(D), indexing="ij")
    put(gx, gy, np.zeros_like(gx), ls.id_of("floor"), 1)
    inst = 2
    for wx in range(0, W, 105):  # walls on a grid of rooms
        zz, yy = np.meshgrid(np.arange(1, H), np.arange(D), indexing="ij")
        put(np.full_like(zz, wx), yy, zz, ls.id_of("wall"), inst)
        inst += 1
    for wy in range(0, D, 80):
        zz, xx = np.meshgrid(np.arange(1, H), np.arange(W), indexing="ij")
        put(xx, np.full_like(zz, wy), zz, ls.id_of("wall"), inst)
        inst += 1
    objects = [i for i in ls.query_ids if ls.names[i] not in ("wall", "floor", "ceiling")]
    while len(occupied) < n_target:
        lab = int(rng.choice(objects))
        sx, sy, sz = rng.integers(6, 36), rng.integers(6, 30), rng.integers(6, 34)
        x0, y0 = rng.integers(2, W - sx - 2), rng.integers(2, D - sy - 2)
        xs, ys, zs = np.meshgrid(np.arange(x0, x0 + sx), np.arange(y0, y0 + sy), np.arange(1, 1 + sz), indexing="ij")
        shell = (xs == x0) | (xs == x0 + sx - 1) | (ys == y0) | (ys == y0 + sy - 1) | (zs == sz)
        put(xs[shell], ys[shell], zs[shell], lab, inst)
        inst += 1
    keys = np.array(sorted(occupied), np.int64)[:n_target]
    idx = np.stack([keys // (D * H), (keys // H) % D, keys % H], axis=1).astype(np.int32)
    labels = np.array([occupied[k][0] for k in keys.tolist()], np.int16)
    insts = np.array([occupied[k][1] for k in keys.tolist()], np.int32)
    enc = get_encoder("minilm")
    table = embed_texts(enc, [ls.names[i] if i not in (0, 41) else "object" for i in range(len(ls))])
    f = table[labels.astype(int)] + 3.0 * rng.standard_normal((len(labels), 384)).astype(np.float32) / np.sqrt(384)
    f *= rng.uniform(0.5, 2.0, (len(labels), 1)).astype(np.float32)
    rgb = ls.colors_rgb()[labels.astype(int)]
    m = LatentMap(idx, f.astype(np.float16), cell, np.zeros(3), labels, insts, rgb, None,
                  MapMeta(method="bench-sim", encoder="minilm", scene="bench", simulated=True))
    return write_map(m, path)


class StandInViewer:
    """A websocket client on a tab's /viewer/s/<session> proxy path that timestamps every message."""

    def __init__(self, url: str) -> None:
        import msgspec
        import viser
        import websockets.sync.client
        from viser import _messages

        self.ws = websockets.sync.client.connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                                                 open_timeout=20)
        cam = _messages.ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(3.0, -3.0, 3.0), fov=1.2, near=0.01,
                                            far=1000.0, image_height=600, image_width=960, look_at=(0.0, 0.0, 0.0),
                                            up_direction=(0.0, 0.0, 1.0))
        self.ws.send(msgspec.msgpack.encode(cam.as_serializable_dict()))  # viser's clients count once they report one
        self.times: list[float] = []
        self.sizes: list[int] = []
        self._lock = threading.Lock()
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                msg = self.ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - closed
                return
            with self._lock:
                self.times.append(time.perf_counter())
                self.sizes.append(len(msg))

    def last_after(self, t0: float, quiet: float = 0.04, timeout: float = 5.0) -> float | None:
        """Timestamp of the last message of the burst arriving after ``t0`` (quiet for ``quiet`` s)."""
        end = time.perf_counter() + timeout
        while time.perf_counter() < end:
            with self._lock:
                ts = [t for t in self.times if t > t0]
            if ts and time.perf_counter() - ts[-1] > quiet:
                return ts[-1]
            time.sleep(0.005)
        return None

    def close(self) -> None:
        self._stop = True
        self.ws.close()


def stats(xs: list[float]) -> str:
    xs = sorted(xs)
    med = statistics.median(xs)
    p95 = xs[min(len(xs) - 1, int(round(0.95 * (len(xs) - 1))))]
    return f"median {med:7.1f} ms   p95 {p95:7.1f} ms   min {xs[0]:6.1f}   max {xs[-1]:7.1f}   (n={len(xs)})"


CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--enable-unsafe-swiftshader"]  # as tests/_server.py
_SHOT_CSS = "body.lsm-shot .legend, body.lsm-shot .match-box, body.lsm-shot .view-help, " \
            "body.lsm-shot .mask-warning, body.lsm-shot .busy { visibility: hidden !important; }"


# The page's timing hooks, installed in every frame before its own scripts (the viewer's iframe too):
# when each batch of viewer messages reaches the viewer's page (viser's websocket lives in a worker that
# posts them; bytes of their arrays, points of their point clouds) and when each answer of POST
# /api/query reaches the page, on the browser's wall clock (Date.now(): the same in every frame and here).
TIMING_HOOKS = """(() => {
  if (window.__lsmFrames) return;
  window.__lsmFrames = []; window.__lsmAnswers = [];
  const size = (v, depth) => {  // bytes of the typed arrays in a message (two levels down)
    if (!v || typeof v !== "object") return 0;
    if (v.byteLength !== undefined) return v.byteLength;
    let n = 0;
    if (depth > 0) for (const k in v) n += size(v[k], depth - 1);
    return n;
  };
  const Wk = window.Worker;  // viser's client runs its websocket in a worker and posts the messages
  if (Wk) window.Worker = class extends Wk {
    constructor(...a) {
      super(...a);
      this.addEventListener("message", (e) => {
        const d = e.data;
        let n = 0, pts = 0, cols = 0;
        for (const m of (d && d.messages) || []) {
          n += size(m, 3);
          if (m.type === "PointCloudMessage" && m.props && m.props.points) pts += m.props.points.length / 3;
          if (m.type === "SceneNodeUpdateMessage" && m.updates && m.updates.colors) cols += m.updates.colors.length / 3;
        }
        window.__lsmFrames.push([Date.now(), n, pts, cols]);
      });
    }
  };
  const F = window.fetch;
  if (F) window.fetch = async (...a) => {
    const r = await F(...a);
    const u = String((a[0] && a[0].url) || a[0]);
    if (u.endsWith("/api/query")) window.__lsmAnswers.push(Date.now());
    return r;
  };
})();"""


def _view_pixels(pg) -> np.ndarray:
    import io

    from PIL import Image

    pg.evaluate("document.body.classList.add('lsm-shot')")
    try:
        png = pg.locator("#viewer").screenshot(timeout=120_000)
    finally:
        pg.evaluate("document.body.classList.remove('lsm-shot')")
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def measure_view(maps: list, *, points: int | None = None, query: str = "sofa", mode: str = "vlmaps",
                 encoder: str | None = None,
                 viewport: tuple[int, int] = (1200, 800), timeout: float = 400.0, log=print) -> dict:
    """First picture and colours-after-query of the dashboard's 3D view in headless Chromium.

    The clock starts when the server is ready (encoder loaded, first map read: ``server_ready_s``)
    and the page is opened. ``maps``: what ``lsm serve`` would get; ``points``: the point budget (None: the default);
    ``encoder``: as ``lsm serve --encoder`` (e.g. ``table:/tmp/scale/scale-table-512.npz``). Returns
    ``first_picture_s`` (page opened -> more than 2,000 voxel pixels in the view), ``first_bytes``
    (websocket bytes the browser had received by then), ``query_server_ms`` (the route's own time),
    ``colours_after_answer_ms`` (the frame that recolours the points drawn when the query was asked,
    minus the moment the page got the query's HTTP answer: negative when the colours came first),
    ``burst_after_answer_ms`` (the same for the last frame of the burst that follows the query: the
    points a query adds, its matches beyond the overview or a new overview), ``first_frame_s`` (page
    opened -> the viewer's first websocket frame), ``points_arrived_s`` (-> the last frame with points
    before the first picture),
    ``orange_after_answer_s`` (answer -> orange on screen; screenshots of a software-WebGL view
    are slow, so this is an upper bound), ``shown`` / ``total`` (voxels drawn / in the map) and the
    load average. Frames and answers are timed in the browser by :data:`TIMING_HOOKS` (the page's
    and the viewer's own scripts see them then), on one clock.
    """
    from playwright.sync_api import sync_playwright

    from app.server.runner import Dashboard

    out: dict = {"points": points, "load_before": os.getloadavg()}
    dash = Dashboard(maps, host="127.0.0.1", port=0, encoder=encoder, points=points)
    dash.start()
    try:
        import httpx

        t = time.perf_counter()
        while not (st := httpx.get(dash.url + "api/status", timeout=120).json())["ready"] or not st["maps_loaded"]:
            assert time.perf_counter() - t < timeout and not st.get("encoder_errors"), f"encoder not ready: {st}"
            time.sleep(0.2)
        out["server_ready_s"] = time.perf_counter() - t  # encoder and first map loaded (not in the first picture)
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                ctx = b.new_context(viewport={"width": viewport[0], "height": viewport[1]})
                ctx.add_init_script(TIMING_HOOKS)
                pg = ctx.new_page()

                def viewer_frames() -> list[tuple[float, int, int, int]]:
                    """(s on time.time's clock, bytes, points sent, points recoloured) of each viewer frame."""
                    fr = next((f for f in pg.frames if "/viewer/" in f.url), None)
                    return [(t / 1e3, n, k, c) for t, n, k, c in (fr.evaluate("window.__lsmFrames || []") if fr else [])]

                t0 = time.time()
                pg.goto(dash.url)
                pg.wait_for_function("document.body.dataset.ready === '1'", timeout=timeout * 1000)
                out["page_ready_s"] = time.time() - t0
                pg.add_style_tag(content=_SHOT_CSS)
                frame = pg.locator("#viewer").element_handle().content_frame()
                frame.wait_for_load_state()
                # viser's notice about software WebGL and its panel are not voxels
                frame.add_style_tag(content='[class*="mantine-Notification"], [data-floating-window] '
                                            '{ display: none !important; }')
                while not any(k for _, _, k, _ in viewer_frames()):
                    # no screenshots before point clouds reached the viewer: before, viser's own page can pass
                    # the pixel test, and a screenshot of a software-WebGL page takes 0.2-2 s of the CPU the
                    # page and the server are using to get there
                    assert time.time() - t0 < timeout, "no points"
                    time.sleep(0.05)
                while True:
                    ts = time.time()
                    img = _view_pixels(pg)
                    if (np.abs(img - 255).max(axis=2) > 40).sum() > 2000:
                        break
                    assert time.time() - t0 < timeout, "no picture"
                    time.sleep(0.2)
                out["first_picture_s"] = time.time() - t0
                out["first_picture_shot_s"] = time.time() - ts  # the last screenshot took this long
                frames = viewer_frames()
                out["first_bytes"] = sum(n for _, n, _, _ in frames)
                out["first_points"] = sum(k for _, _, k, _ in frames)
                big = [f for f, _, k, _ in frames if k]  # the messages with the points
                out["first_frame_s"] = (frames[0][0] - t0) if frames else None  # the viewer's socket is up
                out["points_arrived_s"] = (big[-1] - t0) if big else None
                out["api_ms"] = {e["name"].split("/api/")[-1]: round(e["end"]) for e in pg.evaluate(
                    "performance.getEntriesByType('resource').filter(e => e.name.includes('/api/'))"
                    ".map(e => ({name: e.name, end: e.responseEnd}))")}  # since the page's navigation
                log(f"  first picture {out['first_picture_s']:.1f} s ({out['first_bytes'] / 1e6:.1f} MB over the "
                    f"viewer's websocket; page ready {out['page_ready_s']:.1f} s, the viewer's first frame "
                    f"{out['first_frame_s']:.1f} s, its points {out['points_arrived_s']:.1f} s, the last screenshot "
                    f"took {out['first_picture_shot_s']:.1f} s; load {os.getloadavg()[0]:.1f})")
                time.sleep(2.0)  # the camera's first reports and their refinements settle
                pg.select_option("#mode", mode)
                time.sleep(0.5)
                pg.evaluate("document.body.dataset.queryState = 'submitted'")
                t_req = time.time()
                pg.fill("#query-text", query)
                pg.press("#query-text", "Enter")
                pg.wait_for_function("document.body.dataset.queryState === 'done'", timeout=timeout * 1000)
                t_ans = max(pg.evaluate("window.__lsmAnswers") or [time.time() * 1e3]) / 1e3
                lq = pg.evaluate("window.LSM.UI.lastQuery && window.LSM.UI.lastQuery.timing_ms")
                out["query_server_ms"] = (lq or {}).get("total")
                while True:  # the burst of frames after the request: over once the socket is quiet for 1 s
                    frames = viewer_frames()
                    ts = [f for f, _, _, _ in frames if f > t_req]
                    if ts and time.time() - ts[-1] > 1.0:
                        break
                    assert time.time() - t_req < timeout, "no frames after the query"
                    time.sleep(0.1)
                after = [fr for fr in frames if fr[0] > t_req]
                # the colours of the points drawn when the query was asked: the last frame recolouring them
                # (the server sends them first, on their own); new points (matches beyond the overview, a
                # new overview) may follow: the burst's last frame
                recol = [f for f, _, _, c in after if c]
                out["colours_after_answer_ms"] = ((recol[-1] if recol else ts[-1]) - t_ans) * 1e3
                out["burst_after_answer_ms"] = (ts[-1] - t_ans) * 1e3
                out["query_bytes"] = sum(n for _, n, _, _ in after)
                out["query_points"] = sum(k for _, _, k, _ in after)  # point clouds (re)sent
                out["query_recoloured"] = sum(c for _, _, _, c in after)
                orange = np.array([255, 127, 14])
                while True:
                    ts = time.time()
                    img = _view_pixels(pg)
                    if (np.abs(img - orange).max(axis=2) <= 18).sum() >= 50:
                        break
                    assert time.time() - t_ans < timeout, "no orange"
                    time.sleep(0.1)
                out["orange_after_answer_s"] = time.time() - t_ans
                out["orange_shot_s"] = time.time() - ts
                sty = httpx.get(dash.url + "api/view/style", timeout=60,
                                headers={"X-LSM-Session": pg.evaluate("window.LSM.sid")}).json()
                out.update({k: sty.get("points", {}).get(k) for k in ("shown", "total", "budget")})
            finally:
                b.close()
    finally:
        dash.stop()
    out["load_after"] = os.getloadavg()
    log(f"  query: server {out['query_server_ms']} ms; colours of the drawn points {out['colours_after_answer_ms']:.0f} ms "
        f"after the answer, the burst's last frame (new points) {out['burst_after_answer_ms']:.0f} ms "
        f"({out['query_bytes'] / 1e6:.2f} MB, {out['query_points']:,} points sent, {out['query_recoloured']:,} recoloured); orange on screen {out['orange_after_answer_s']:.1f} s after it; "
        f"drawn {out.get('shown')} of {out.get('total')}; load {out['load_before']} -> {out['load_after']}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cell-size", type=float, default=0.033, help="cell size of the sample house (0.033 m: ~320k voxels)")
    ap.add_argument("--synthetic", type=int, default=0,
                    help="instead of a sample house, a synthetic floor plan with this many voxels")
    ap.add_argument("--modes", default="vlmaps,threshold,segmentation,relevancy")
    ap.add_argument("--keep", default=None, help="folder to keep the generated map in (reused when present)")
    ap.add_argument("--view", default=None, metavar="MAP", help="measure the 3D view in Chromium on MAP instead")
    ap.add_argument("--points", type=int, default=None, help="with --view: the point budget (default: the server's)")
    ap.add_argument("--query", default="sofa", help="with --view: the query typed into the page")
    ap.add_argument("--mode", default="vlmaps", help="with --view: its mode")
    ap.add_argument("--encoder", default=None, help="with --view: as lsm serve --encoder (table:/path/file.npz)")
    args = ap.parse_args()
    if args.view:
        print(f"3D view of {args.view} in headless Chromium (points={args.points or 'default'}):")
        print(measure_view([args.view], points=args.points, query=args.query, mode=args.mode, encoder=args.encoder))
        return 0

    import httpx

    from app.server.runner import Dashboard
    from backend.labels import mpcat40

    folder = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="lsm-bench-"))
    folder.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    if args.synthetic:
        path = folder / f"bench_{args.synthetic}.lsm.h5"
        if not path.exists():
            make_map(path, args.synthetic)
    else:
        from backend.samples import generate_samples

        path = folder / f"house00_vlmaps-sim_{args.cell_size:g}.lsm.h5"
        if not path.exists():
            generate_samples(folder, houses=1, cell_size=args.cell_size, methods=["vlmaps-sim"])
    from backend.io import read_map

    mm = read_map(path, mmap=True)
    n_vox = mm.n
    print(f"map: {path.name}: {n_vox:,} voxels, {mm.dim}-d {mm.features.dtype}, bounding box {tuple(int(v) for v in mm.indices.max(axis=0) - mm.offset + 1)} cells "
          f"({'simulated sample house' if not args.synthetic else 'synthetic'}; ready in {time.perf_counter() - t:.1f} s)")
    del mm
    ls = mpcat40()
    queries = [ls.readable(i) for i in ls.query_ids] + FREE_TEXT
    assert len(queries) == 50
    dash = Dashboard([path], host="127.0.0.1", port=0).start()
    try:
        sid = uuid.uuid4().hex
        c = httpx.Client(base_url=dash.url, timeout=120, headers={"X-LSM-Session": sid})
        while not c.get("/api/status").json()["ready"]:
            time.sleep(0.2)
        c.post("/api/view", json={"main_id": path.name.removesuffix(".lsm.h5")})
        viewer = StandInViewer(dash.url.replace("http://", "ws://") + f"viewer/s/{sid}")
        time.sleep(1.0)
        print(f"dashboard {dash.url}  viser 127.0.0.1:{dash.viewer.port}  torch threads: "
              f"{__import__('torch').get_num_threads()}  cpu count: {os.cpu_count()}")
        for q in queries + ["other", "object"]:  # warm the text cache (embeddings only matter)
            c.post("/api/query", json={"text": q, "mode": "threshold"})
        c.post("/api/query", json={"text": "sofa", "mode": "relevancy"})  # and the relevancy negatives
        for mode in args.modes.split(","):
            http_ms, ws_ms, server_ms = [], [], []
            for q in queries:
                t0 = time.perf_counter()
                r = c.post("/api/query", json={"text": q, "mode": mode})
                t1 = time.perf_counter()
                assert r.status_code == 200, r.text
                last = viewer.last_after(t0)
                http_ms.append((t1 - t0) * 1e3)
                server_ms.append(r.json()["timing_ms"]["total"])
                if last is not None:
                    ws_ms.append((last - t0) * 1e3)
            print(f"\nquery, {mode} mode, 50 queries, warm text cache ({n_vox:,} voxels)")
            print(f"  http (response after colours queued): {stats(http_ms)}")
            print(f"  ws   (colours at the stand-in viewer): {stats(ws_ms)}")
            print(f"  server time inside the route:           {stats(server_ms)}")
            med, p95 = statistics.median(ws_ms), sorted(ws_ms)[int(round(0.95 * (len(ws_ms) - 1)))]
            print(f"  target median <= 300 ms: {med / 300:.2f}x of budget; p95 <= 600 ms: {p95 / 600:.2f}x of budget")
        # threshold slider
        c.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.25})
        vals = np.linspace(0.05, 0.7, 50)
        sl_http, sl_ws = [], []
        for v in vals:
            t0 = time.perf_counter()
            r = c.post("/api/query/threshold", json={"value": float(v)})
            t1 = time.perf_counter()
            assert r.status_code == 200, r.text
            last = viewer.last_after(t0)
            sl_http.append((t1 - t0) * 1e3)
            if last is not None:
                sl_ws.append((last - t0) * 1e3)
        print(f"\nthreshold slider, 50 moves ({n_vox:,} voxels)")
        print(f"  http: {stats(sl_http)}")
        print(f"  ws:   {stats(sl_ws)}")
        print(f"  target median <= 100 ms: {statistics.median(sl_ws) / 100:.2f}x of budget")
        viewer.close()
    finally:
        dash.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
