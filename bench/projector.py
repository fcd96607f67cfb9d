"""The embedding projector's speed in a real browser (issue 10 §4: "under 1 s to update on a sample map").

A real dashboard (``app.server.runner.Dashboard``: uvicorn + viser) serves a sample map, headless
Chromium (software WebGL, the flags of tests/_server.py) opens the page, and every time is from the
user's action to the panel's end (the card's ``data-done-at``, on the browser's clock, which is
the wall clock this script reads too), for:

- ``first draw``: the projector scrolled into view -> PCA plot drawn (a fresh tab each time; the
  server's PCA cache is warm after the first);
- ``colour``: the colour picker changed (GT label -> score -> match -> GT ...);
- ``query``: a query submitted in the form while the panel colours by score -> recoloured (the
  query itself included); the query's own answer time is printed beside it;
- ``pick``: a click in the 3D view -> the voxel marked in the plot;
- ``box``: a box dragged in the plot -> the panel's count (``done``), the selection line under the
  3D view (``line``) and the selection overlay's points reaching the viewer's page (``overlay``).

With each figure: the card's ``data-path`` and ``data-requests``, and the page's main-thread long tasks
during it (PerformanceObserver ``longtask``: what the 3D view's software-WebGL frames cost the page).
Per fresh tab also the page's start-up: its ``ready`` flag, when the viewer iframe began loading
(its navigation start) and when the viewer's page got its first points, all from the page's
navigation start. The 1-min load average is printed with every line.

    python bench/projector.py [--maps DIR_OR_FILE] [--repeat 5] [--isolated] [--out FILE.json]

Without ``--maps``: sample_maps/ if its manifest.json exists, else one house generated into a temp dir
(``lsm samples --houses 1 --cell-sizes 0.05``: 135k voxels). ``--isolated``: the page opened with
``?viewer=isolated`` (on 127.0.0.1, its 3D view from localhost: a cross-site iframe, its own renderer process).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.dashboard import CHROMIUM, CHROMIUM_ARGS, TIMING_HOOKS  # noqa: E402

VIEWPORT = {"width": 1500, "height": 940}  # the tests' size: the projector off screen at first; scrolled in, both show
QUERIES = ["sofa", "bed", "table", "chair", "toilet", "cabinet", "plant", "sink", "floor", "stairs"]

# in the top page only: the main thread's long tasks and when the selection line changes
PAGE_HOOKS = """(() => {
  if (window.top !== window || window.__lsmLong) return;
  window.__lsmLong = [];
  try {
    new PerformanceObserver((l) => { for (const e of l.getEntries())
      window.__lsmLong.push([performance.timeOrigin + e.startTime, e.duration]); })
      .observe({ type: "longtask", buffered: true });
  } catch (e) { /* no longtask timing */ }
  window.__lsmLoaf = [];  // long animation frames: tasks and the rendering after them (a WebGL frame's commit)
  try {
    new PerformanceObserver((l) => { for (const e of l.getEntries())
      window.__lsmLoaf.push([performance.timeOrigin + e.startTime, e.duration,
                             e.renderStart ? e.startTime + e.duration - e.renderStart : 0]); })
      .observe({ type: "long-animation-frame", buffered: true });
  } catch (e) { /* no LoAF timing */ }
  window.__lsmSelLine = [];
  document.addEventListener("DOMContentLoaded", () => {
    new MutationObserver(() => { if (document.body.dataset.ready === "1" && !window.__lsmReadyAt)
      window.__lsmReadyAt = performance.timeOrigin + performance.now(); })
      .observe(document.body, { attributes: true, attributeFilter: ["data-ready"] });
    const el = document.getElementById("selection-info");
    if (el) new MutationObserver(() => window.__lsmSelLine.push([Date.now(), el.textContent]))
      .observe(el, { childList: true, subtree: true, attributes: true });
  });
})();"""


def load1() -> float:
    return os.getloadavg()[0]


def find_maps(arg: str | None) -> list[Path]:
    if arg:
        return [Path(arg)]
    if (ROOT / "sample_maps" / "manifest.json").exists():
        return [ROOT / "sample_maps"]
    out = Path(tempfile.mkdtemp(prefix="lsm-projector-"))
    subprocess.run([sys.executable, "-m", "app.cli", "samples", "--houses", "1", "--cell-sizes", "0.05", "--out",
                    str(out), "--quiet"], check=True, cwd=ROOT)
    return [out]


class Tab:
    """One page of the dashboard in its own browser context (its own session)."""

    def __init__(self, browser, dash, *, isolated: bool = False) -> None:
        self.dash = dash
        self.ctx = browser.new_context(viewport=VIEWPORT)
        self.ctx.add_init_script(TIMING_HOOKS)
        self.ctx.add_init_script(PAGE_HOOKS)
        self.pg = self.ctx.new_page()
        self.errors: list[str] = []
        self.pg.on("pageerror", lambda e: self.errors.append(str(e)))
        url = dash.url
        if isolated:
            url += "?viewer=isolated"
        self.t_open = time.time()
        self.pg.goto(url)
        self.pg.wait_for_function("document.body.dataset.ready === '1' && "
                                  "document.querySelector('#encoder-badge').classList.contains('ready')",
                                  timeout=180_000)
        self.sid = self.pg.evaluate("window.LSM.sid")
        t0 = time.time()
        while self.session()["viewer_clients"] < 1:
            assert time.time() - t0 < 120, "the 3D view never connected"
            time.sleep(0.1)
        # start-up: the page's ready, the viewer's navigation start and its first points (ms from navigation)
        nav = self.pg.evaluate("performance.timeOrigin")
        self.startup = {"ready_ms": self.pg.evaluate(
            "window.__lsmReadyAt ? window.__lsmReadyAt - performance.timeOrigin : null")}
        t0 = time.time()
        while True:
            fr = self.viewer_frame()
            pts = [t for t, _, k in (fr.evaluate("window.__lsmFrames || []") if fr else []) if k]
            if pts:
                break
            assert time.time() - t0 < 120, "no points reached the viewer"
            time.sleep(0.1)
        self.startup["viewer_nav_ms"] = fr.evaluate("performance.timeOrigin") - nav
        self.startup["viewer_origin"] = self.pg.get_attribute("#viewer", "data-origin")
        self.startup["viewer_points_ms"] = pts[0] - nav
        try:  # viser's notice about software WebGL is not part of the page
            fr.add_style_tag(content='[class*="mantine-Notification"] { display: none !important; }')
        except Exception:  # noqa: BLE001
            pass

    def viewer_frame(self):
        return next((f for f in self.pg.frames if "/viewer/" in f.url), None)

    def session(self) -> dict:
        import httpx

        return httpx.get(self.dash.url + "api/session", headers={"X-LSM-Session": self.sid}, timeout=60).json()

    def card(self, k: str) -> str | None:
        return self.pg.get_attribute("#projection-card", k)

    def wait_update(self, seq: str | None, timeout: float = 60.0) -> dict:
        self.pg.wait_for_function(f"document.querySelector('#projection-card').dataset.seq !== {json.dumps(seq)}"
                                  " && document.querySelector('#projection-card').dataset.seq !== undefined",
                                  timeout=timeout * 1000)
        return {k: self.card(f"data-{k}") for k in ("done-at", "path", "requests", "update-ms", "updated", "scores",
                                                     "request-ms", "server-ms")}

    def long_ms(self, t0: float, t1: float) -> float:
        """Main-thread long tasks of the top page that started in [t0, t1] (ms since the epoch)."""
        return sum(d for s, d in self.pg.evaluate("window.__lsmLong || []") if t0 <= s <= t1)

    def loaf_ms(self, t0: float, t1: float) -> tuple[float, float]:
        """(duration, rendering part) of the top page's long animation frames that started in [t0, t1]."""
        got = [(d, r) for s, d, r in self.pg.evaluate("window.__lsmLoaf || []") if t0 <= s <= t1]
        return sum(d for d, _ in got), sum(r for _, r in got)

    def now(self) -> float:
        return self.pg.evaluate("Date.now()")

    def close(self) -> None:
        self.ctx.close()


def record(out: dict, what: str, t0: float, upd: dict, tab: Tab, **extra) -> dict:
    end = float(upd["done-at"])
    loaf, render = tab.loaf_ms(t0, end)
    row = {"ms": end - t0, "path": upd["path"], "requests": upd["requests"], "long_ms": tab.long_ms(t0, end),
           "loaf_ms": loaf, "render_ms": render, "request_ms": float(upd.get("request-ms") or 0),
           "server_ms": float(upd["server-ms"]) if upd.get("server-ms") else None, "load": load1(), **extra}
    out.setdefault(what, []).append(row)
    more = " ".join(f"{k} {v:.0f} ms" if isinstance(v, float) else f"{k} {v}" for k, v in extra.items())
    srv = f"{row['server_ms']:.0f}" if row["server_ms"] is not None else "-"
    print(f"  {what:10s} {row['ms']:7.0f} ms  path {row['path']:8s} req {row['requests']} ({row['request_ms']:.0f} ms,"
          f" server {srv})  long tasks {row['long_ms']:5.0f}  LoAF {row['loaf_ms']:5.0f} (render {row['render_ms']:4.0f})"
          f"  {more}  load {row['load']:.2f}", flush=True)
    return row


def show(tab: Tab) -> dict:
    """Scroll the projector into view (the 3D view stays on screen): time to its first draw."""
    seq = tab.card("data-seq")
    t0 = tab.pg.evaluate("(() => { document.getElementById('projection-card').scrollIntoView({block: 'end'});"
                         " return Date.now(); })()")
    upd = tab.wait_update(seq)
    tab.pg.wait_for_function("document.querySelector('#projection-card').dataset.coordinates", timeout=60_000)
    return {"t0": t0, "upd": upd}


def in_view(tab: Tab, sel: str) -> float:
    return tab.pg.evaluate(f"""(() => {{ const r = document.querySelector({json.dumps(sel)}).getBoundingClientRect();
      const h = Math.min(r.bottom, innerHeight) - Math.max(r.top, 0); return Math.max(0, h) / r.height; }})()""")


def colour(tab: Tab, by: str) -> tuple[float, dict]:
    seq = tab.card("data-seq")
    t0 = tab.pg.evaluate(f"""(() => {{ const s = document.getElementById('proj-colour'); s.value = {json.dumps(by)};
      const t = Date.now(); s.dispatchEvent(new Event('change')); return t; }})()""")
    return t0, tab.wait_update(seq)


def query(tab: Tab, text: str, *, panel: bool = True) -> tuple[float, dict | None, float]:
    seq = tab.card("data-seq")
    tab.pg.fill("#query-text", text)
    t0 = tab.pg.evaluate("(() => { document.body.dataset.queryState = 'submitted'; const t = Date.now();"
                         " document.getElementById('query-form').requestSubmit(); return t; })()")
    upd = tab.wait_update(seq) if panel else None
    tab.pg.wait_for_function("document.body.dataset.queryState === 'done'", timeout=60_000)
    answered = max(tab.pg.evaluate("window.__lsmAnswers") or [0])
    return t0, upd, answered - t0


def pick(tab: Tab, fx: float, fy: float) -> tuple[float, dict] | None:
    seq = tab.card("data-seq")
    row = tab.pg.get_attribute("#voxel-info", "data-row")
    vb = tab.pg.locator("#viewer").bounding_box()
    t0 = time.time() * 1e3
    tab.pg.mouse.click(vb["x"] + vb["width"] * fx, vb["y"] + vb["height"] * fy)
    try:
        tab.pg.wait_for_function(f"document.querySelector('#voxel-info').dataset.row !== {json.dumps(row)}",
                                 timeout=30_000)
    except Exception:  # noqa: BLE001 - a click on nothing
        return None
    if not tab.pg.get_attribute("#voxel-info", "data-row"):
        return None
    return t0, tab.wait_update(seq)


def box(tab: Tab, k: int) -> tuple[float, dict, float | None, float | None]:
    """A box dragged over part of the plot; (t0, update, selection line at, overlay points at) in ms."""
    import httpx

    httpx.delete(tab.dash.url + "api/selection", headers={"X-LSM-Session": tab.sid}, timeout=60)
    tab.pg.evaluate("Plotly.relayout('proj-plot', {dragmode: 'select'})")
    time.sleep(0.3)
    seq = tab.card("data-seq")
    n_line = len(tab.pg.evaluate("window.__lsmSelLine"))
    fr = tab.viewer_frame()
    n_frames = len(fr.evaluate("window.__lsmFrames || []"))
    b = tab.pg.locator("#proj-plot .nsewdrag").first.bounding_box()
    fx, fy = 0.3 + 0.08 * (k % 5), 0.35 + 0.1 * (k % 4)
    tab.pg.mouse.move(b["x"] + 3, b["y"] + 3)
    tab.pg.mouse.down()
    tab.pg.mouse.move(b["x"] + b["width"] * fx, b["y"] + b["height"] * fy, steps=6)
    t0 = time.time() * 1e3
    tab.pg.mouse.up()
    upd = tab.wait_update(seq)
    line = overlay = None
    t_end = time.time() + 30
    while time.time() < t_end and (line is None or overlay is None):
        ls = tab.pg.evaluate("window.__lsmSelLine")[n_line:]
        done = [t for t, txt in ls if "projector selection" in txt]
        if done and line is None:
            line = done[0] - t0
        pts = [t for t, _, n in fr.evaluate("window.__lsmFrames || []")[n_frames:] if n]
        if pts and overlay is None:
            overlay = pts[-1] - t0
        time.sleep(0.1)
    return t0, upd, line, overlay


def summary(out: dict) -> None:
    print("\nsummary (ms from the action to the panel's end; median / max; long tasks median):")
    for what, rows in out.items():
        if not isinstance(rows, list) or not rows or "ms" not in rows[0]:
            continue
        ms = [r["ms"] for r in rows]
        lt = [r["long_ms"] for r in rows]
        lf = [r["loaf_ms"] for r in rows]
        loads = [r["load"] for r in rows]
        print(f"  {what:10s} median {statistics.median(ms):6.0f}  max {max(ms):6.0f}  (n={len(ms)})  long tasks "
              f"{statistics.median(lt):5.0f}  LoAF {statistics.median(lf):5.0f}  paths "
              f"{sorted({r['path'] for r in rows})}  load {min(loads):.1f}-"
              f"{max(loads):.1f}")
        for k in ("line", "overlay", "answer"):
            vs = [r[k] for r in rows if r.get(k) is not None]
            if vs:
                print(f"  {'':10s} {k}: median {statistics.median(vs):6.0f}  max {max(vs):6.0f}")
    st = out.get("startup") or []
    if st:
        for k in ("ready_ms", "viewer_nav_ms", "viewer_points_ms"):
            vs = [s[k] for s in st if s.get(k) is not None]
            if vs:
                print(f"  start-up {k}: median {statistics.median(vs):6.0f}  max {max(vs):6.0f}  (n={len(vs)})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maps", default=None, help="a map file or folder (default: sample_maps/ or one generated house)")
    ap.add_argument("--repeat", type=int, default=5, help="times each action is measured")
    ap.add_argument("--isolated", action="store_true",
                    help="open the page with ?viewer=isolated (the 3D view from the other loopback name: cross-site)")
    ap.add_argument("--only", default="startup,colour,query,pick,box", help="which measurements")
    ap.add_argument("--out", default=None, help="write every figure to this JSON file")
    args = ap.parse_args()
    only = set(args.only.split(","))

    import httpx
    from playwright.sync_api import sync_playwright

    from app.server.runner import Dashboard

    maps = find_maps(args.maps)
    dash = Dashboard(maps, host="127.0.0.1", port=0)
    dash.start()
    out: dict = {"maps": [str(m) for m in maps], "isolated": args.isolated, "load_before": os.getloadavg()}
    try:
        t = time.time()
        while not (st := httpx.get(dash.url + "api/status", timeout=120).json())["ready"] or not st["maps_loaded"]:
            assert time.time() - t < 300, st
            time.sleep(0.2)
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                n_first = args.repeat if "startup" in only else 1
                tab = None
                for i in range(n_first):
                    if tab is not None:
                        tab.close()
                    tab = Tab(b, dash, isolated=args.isolated)
                    out.setdefault("startup", []).append(tab.startup)
                    print(f"  start-up   viewer from {tab.startup['viewer_origin']}: ready {tab.startup['ready_ms']:.0f} ms, viewer loads at "
                          f"{tab.startup['viewer_nav_ms']:.0f} ms, its first points at "
                          f"{tab.startup['viewer_points_ms']:.0f} ms  load {load1():.2f}", flush=True)
                    if i == 0:
                        sess = tab.session()
                        out["session"] = {k: sess.get(k) for k in ("main_id", "viewer_clients")}
                    time.sleep(1.0)
                    s = show(tab)
                    record(out, "first draw", s["t0"], s["upd"], tab)
                assert in_view(tab, "#viewer") > 0.5 and in_view(tab, "#proj-plot") >= 0.5, \
                    "the 3D view and the projector must both be on screen"
                time.sleep(1.0)
                query(tab, "sofa", panel=False)  # a result to colour by
                time.sleep(1.0)
                if "colour" in only:
                    for i in range(args.repeat):
                        for by in ("score", "match", "gt"):
                            t0, upd = colour(tab, by)
                            record(out, "colour", t0, upd, tab, to=by)
                            time.sleep(0.7)
                if "query" in only:
                    t0, upd = colour(tab, "score")
                    time.sleep(0.7)
                    for i in range(args.repeat):
                        t0, upd, ans = query(tab, QUERIES[(i + 1) % len(QUERIES)])
                        record(out, "query", t0, upd, tab, answer=ans, scores=upd["scores"])
                        time.sleep(1.0)
                if "pick" in only:
                    tab.pg.click("[data-cam=top]")
                    time.sleep(3.0)
                    got, k = 0, 0
                    while got < args.repeat and k < 4 * args.repeat:
                        fx, fy = 0.35 + 0.3 * ((k * 0.37) % 1), 0.35 + 0.3 * ((k * 0.61) % 1)
                        k += 1
                        r = pick(tab, fx, fy)
                        if r is None:
                            continue
                        got += 1
                        record(out, "pick", r[0], r[1], tab)
                        time.sleep(1.0)
                if "box" in only:
                    for i in range(args.repeat):
                        t0, upd, line, overlay = box(tab, i)
                        record(out, "box", t0, upd, tab, line=line, overlay=overlay,
                               selected=int(tab.card("data-selected") or 0))
                        time.sleep(1.0)
                out["errors"] = tab.errors
                tab.close()
            finally:
                b.close()
    finally:
        dash.stop()
    out["load_after"] = os.getloadavg()
    summary(out)
    print(f"load average {out['load_before']} -> {out['load_after']}")
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
