"""Memory per browser tab: the dashboard's resident memory with 1 and with 10 open tabs.

A real dashboard (uvicorn + viser, in this process) serves one sample map; headless Chromium
opens tabs one after the other, each in its own browser context (so each is its own session
with its own 3D view), and runs a different query in each. After every tab, once its view has
its colours, the server's resident set size is read (VmRSS of this process: Chromium and
Playwright's driver are other processes). A measured tab's view then stops painting (hidden;
its viewer connection stays open), so that ten software-rendered WebGL views do not starve the
machine. The first tab pays for loading the map, the encoder and the caches every session
shares; the increment per extra tab is what a session costs. Raw RSS moves by tens of MiB with
allocator noise (free pages glibc keeps in per-thread arenas), so RSS is also read after
malloc_trim, and the least-squares slope over every tab count is printed beside the 1-to-10
difference.

    python bench/sessions.py [--map sample|room] [--cell-size 0.05] [--tabs 10] [--keep DIR]

``--map sample``: the simulated house of ``lsm samples`` (house00, vlmaps-sim) at ``--cell-size``;
``--map room``: the labelled test room of tests/_server.py at ``--cell-size``.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

CHROMIUM = "/usr/bin/chromium"
QUERIES = ["sofa", "bed", "chair", "table", "cabinet", "plant", "cushion", "tv monitor", "wall", "floor",
           "place to sit", "something to sleep on"]


def rss_mib() -> float:
    """Resident set size of this process (the in-process server), MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def settled_rss(wait: float = 2.0) -> tuple[float, float]:
    """RSS after the tab's colours went out and a garbage collection, then again after glibc
    returned its free heap pages (malloc_trim): the first is what the OS sees, the second
    leaves out memory the allocator holds for reuse (per-thread arenas of the worker pool)."""
    time.sleep(wait)
    gc.collect()
    raw = rss_mib()
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        return raw, float("nan")
    return raw, rss_mib()


def make_map(kind: str, cell: float, folder: Path) -> Path:
    if kind == "room":
        from _server import make_room_map

        path = folder / f"room01_sim-a_{cell:g}.lsm.h5"
        return path if path.exists() else make_room_map(path, cell=cell)
    from backend.samples import generate_samples, map_filename

    path = folder / map_filename("house00", "vlmaps-sim", cell)
    if not path.exists():
        generate_samples(folder, houses=1, cell_size=cell, methods=["vlmaps-sim"])
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--map", choices=("sample", "room"), default="sample")
    ap.add_argument("--cell-size", type=float, default=0.05)
    ap.add_argument("--tabs", type=int, default=10)
    ap.add_argument("--keep", default=None, help="folder to keep the generated map in (reused when present)")
    args = ap.parse_args()
    if args.tabs < 2:
        ap.error("--tabs must be at least 2")

    import httpx
    from playwright.sync_api import sync_playwright

    from _server import CHROMIUM_ARGS
    from app.server.runner import Dashboard
    from backend.io import read_header

    folder = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="lsm-bench-sessions-"))
    folder.mkdir(parents=True, exist_ok=True)
    path = make_map(args.map, args.cell_size, folder)
    h = read_header(path)
    print(f"map: {path.name}: {h.n_voxels:,} voxels, {h.dim}-d {h.dtype}, cell {h.cell_size:g} m "
          f"({'simulated sample house' if args.map == 'sample' else 'test room'})")
    dash = Dashboard([path], host="127.0.0.1", port=0).start()
    rows: list[tuple[int, tuple[float, float], int]] = []
    try:
        api = httpx.Client(base_url=dash.url, timeout=120)
        while not api.get("/api/status").json()["ready"]:
            time.sleep(0.2)
        print(f"dashboard {dash.url}; server RSS before any tab: {settled_rss(0.5)[0]:.1f} MiB")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            contexts = []
            for k in range(args.tabs):
                # a small window: ten software-rendered WebGL views share two cores
                ctx = browser.new_context(viewport={"width": 900, "height": 600})
                contexts.append(ctx)
                pg = ctx.new_page()
                pg.goto(dash.url)
                pg.wait_for_function("document.body.dataset.ready === '1'", timeout=120_000)
                sid = pg.evaluate("window.LSM.sid")
                t0 = time.time()
                while api.get("/api/session", headers={"X-LSM-Session": sid}).json()["viewer_clients"] < 1:
                    if time.time() - t0 > 240:
                        raise RuntimeError(f"tab {k + 1}: its 3D view never connected")
                    time.sleep(0.3)
                pg.fill("#query-text", QUERIES[k % len(QUERIES)])
                pg.press("#query-text", "Enter")
                pg.wait_for_function("document.body.dataset.queryState === 'done'", timeout=120_000)
                n_sessions = len(api.get("/api/sessions", headers={"X-LSM-Session": sid}).json()["sessions"])
                rows.append((k + 1, settled_rss(), n_sessions))
                # the tab stays open with its view connected, but stops painting: ten software-rendered
                # WebGL canvases would otherwise starve two cores and the next tab's start-up
                pg.evaluate("document.querySelector('.viewer-wrap').style.display = 'none'")
            for ctx in contexts:
                ctx.close()
            browser.close()
    finally:
        dash.stop()
    print(f"{'open tabs':>10} {'sessions':>9} {'server RSS (MiB)':>17} {'after malloc_trim':>18}")
    for n, (raw, trimmed), s in rows:
        print(f"{n:>10} {s:>9} {raw:>17.1f} {trimmed:>18.1f}")
    (n1, a, _), (n2, b, _) = rows[0], rows[-1]
    tabs = np.array([r[0] for r in rows], float)
    for what, k in (("RSS", 0), ("RSS after malloc_trim", 1)):
        slope = np.polyfit(tabs, [r[1][k] for r in rows], 1)[0]
        print(f"per extra tab ({what}): {(b[k] - a[k]) / (n2 - n1):.2f} MiB from {n1} to {n2} tabs "
              f"({b[k] - a[k]:+.1f} MiB); least-squares slope over every count {slope:.2f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
