"""Load: concurrent clients, each its own session, for a while against a sample map (issue 12 §6).

A real ``lsm serve`` runs in a child process on a free port (its resident memory is read from
/proc, apart from the clients'); it serves the simulated house of ``lsm samples --houses 1``
(made in a temporary folder, about 10 s, unless ``--maps`` names a map or folder). Each client
is a thread with its own HTTP connection and its own session (``X-LSM-Session``, as every
browser tab), sending a mix of requests without pause:

- queries (``POST /api/query``) of different texts in every mode the server lists (modes come
  from ``GET /api/schema``, never written here);
- GETs of the tab's state (``/api/session``, ``/api/query`` with its legend), voxel details
  (``/api/voxels/{map}/{row}``), metrics (``/api/export/metrics.csv`` / ``metrics.json``);
- exports saved by the server (``POST /api/export``, CSV/JSON/PLY, unique names) into a
  temporary ``--export-dir``.

Reported: requests served and per second, errors (any non-2xx or transport error; target 0),
p50/p95 latency overall and per kind, the server's RSS at start (ready, before any client), after
the warm-up (every session made and every mode run once) and at the end (growth after warm-up
should stay <= 10 %), and the load average (the machine may be shared: say so with the figures).

    python bench/load.py [--clients 20] [--seconds 60] [--warmup 10] [--maps PATH]
"""

from __future__ import annotations

import argparse
import os
import random
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import defaultdict
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TEXTS = ["sofa", "bed", "chair", "table", "cabinet", "plant", "cushion", "tv monitor", "wall", "floor", "toilet",
         "sink", "place to sit", "something to sleep on", "a lamp", "kitchen counter"]
# kind -> weight of the request mix
MIX = {"query": 4, "state": 3, "legend": 2, "voxel": 3, "metrics": 2, "export": 1}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def sample_map(folder: Path) -> Path:
    """The first map of ``lsm samples --houses 1`` made in ``folder``."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "app.cli", "samples", "--houses", "1", "--out", str(folder)], cwd=ROOT,
                   check=True, stdout=subprocess.DEVNULL)
    maps = sorted(folder.glob("*.lsm.h5"))
    print(f"sample maps made in {time.perf_counter() - t0:.0f} s: {', '.join(p.name for p in maps)}")
    return maps[0]


class Server:
    """``lsm serve MAP`` in a child process, ready when its encoder is."""

    def __init__(self, map_path: Path, export_dir: Path, log: Path) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._log = open(log, "wb")
        env = {**os.environ, "HF_HUB_OFFLINE": "1"}
        self.proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", str(map_path), "--port", str(self.port),
                                      "--export-dir", str(export_dir), "--max-sessions", "64"], cwd=ROOT, env=env,
                                     stdout=self._log, stderr=subprocess.STDOUT)

    def wait_ready(self, timeout: float = 300.0) -> float:
        t0 = time.perf_counter()
        while True:
            if self.proc.poll() is not None:
                raise SystemExit(f"lsm serve exited with {self.proc.returncode}; see {self._log.name}")
            try:
                st = httpx.get(self.url + "/api/status", timeout=10).json()
                if st["ready"] and st["maps_loaded"]:
                    return time.perf_counter() - t0
            except (httpx.HTTPError, ValueError, KeyError):
                pass
            if time.perf_counter() - t0 > timeout:
                raise SystemExit(f"lsm serve not ready after {timeout:g} s")
            time.sleep(0.25)

    def rss(self) -> float:
        return rss_mib(self.proc.pid)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._log.close()


class Client(threading.Thread):
    """One browser tab's worth of requests, recorded as (start time, kind, seconds, ok)."""

    def __init__(self, k: int, url: str, info: dict, stop_at: float, warm: threading.Barrier) -> None:
        super().__init__(daemon=True, name=f"client{k}")
        self.k, self.info, self.stop_at, self.warm = k, info, stop_at, warm
        self.http = httpx.Client(base_url=url, headers={"X-LSM-Session": uuid.uuid4().hex}, timeout=120)
        self.rng = random.Random(k)
        self.records: list[tuple[float, str, float, bool]] = []
        self.errors: list[str] = []
        self.n_exports = 0

    def request(self, kind: str) -> None:
        info, rng = self.info, self.rng
        if kind == "query":
            call = ("POST", "/api/query", {"text": rng.choice(TEXTS), "mode": rng.choice(info["modes"])})
        elif kind == "state":
            call = ("GET", "/api/session", None)
        elif kind == "legend":
            call = ("GET", "/api/query", None)
        elif kind == "voxel":
            call = ("GET", f"/api/voxels/{info['map_id']}/{rng.randrange(info['n_voxels'])}", None)
        elif kind == "metrics":
            call = ("GET", rng.choice(["/api/export/metrics.csv", "/api/export/metrics.json"]), None)
        else:
            self.n_exports += 1
            call = ("POST", "/api/export", {"kind": rng.choice(["csv", "json", "ply"]),
                                            "name": f"load-{self.k}-{self.n_exports}"})
        method, path, body = call
        t0 = time.perf_counter()
        try:
            r = self.http.request(method, path, json=body)
            ok = r.status_code < 300
            if not ok:
                self.errors.append(f"{method} {path} -> {r.status_code} {r.text[:200]}")
        except httpx.HTTPError as e:
            ok = False
            self.errors.append(f"{method} {path} -> {e.__class__.__name__}: {e}")
        self.records.append((t0, kind, time.perf_counter() - t0, ok))

    def run(self) -> None:
        for mode in self.info["modes"]:  # warm-up: this session made, every mode run once
            self.http.post("/api/query", json={"text": self.rng.choice(TEXTS), "mode": mode})
        self.warm.wait()
        kinds, weights = list(MIX), list(MIX.values())
        while time.perf_counter() < self.stop_at:
            self.request(self.rng.choices(kinds, weights)[0])
        self.http.close()


def pct(values, q) -> float:
    return float(np.percentile(values, q)) * 1000 if len(values) else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=60.0, help="measured time after the warm-up")
    ap.add_argument("--warmup", type=float, default=10.0, help="seconds of load before the 'after warm-up' RSS")
    ap.add_argument("--maps", default=None, help="a map to serve (default: a fresh `lsm samples --houses 1`)")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="lsm-load-") as tmp:
        tmp = Path(tmp)
        map_path = Path(args.maps) if args.maps else sample_map(tmp / "maps")
        if map_path.is_dir():
            map_path = sorted(map_path.glob("*.lsm.h5"))[0]
        (tmp / "exports").mkdir()
        print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())} ({os.cpu_count()} cores)")
        server = Server(map_path, tmp / "exports", tmp / "serve.log")
        try:
            print(f"lsm serve {map_path.name} ready in {server.wait_ready():.1f} s")
            rss_start = server.rss()
            maps = httpx.get(server.url + "/api/maps", timeout=30).json()
            first = next(m for m in maps["maps"] if m["id"] == maps["main_id"])
            modes = [m["name"] for m in httpx.get(server.url + "/api/schema", timeout=30).json()["query"]["modes"]]
            info = {"map_id": first["id"], "n_voxels": first["n_voxels"], "modes": modes}
            print(f"map {first['id']}: {first['n_voxels']:,} voxels; modes {', '.join(modes)}; {args.clients} clients")

            warm = threading.Barrier(args.clients + 1)
            t_start = time.perf_counter()
            stop_at = t_start + 1e9  # set once every client has warmed up
            clients = [Client(k, server.url, info, stop_at, warm) for k in range(args.clients)]
            for c in clients:
                c.start()
            warm.wait()
            t_load = time.perf_counter()
            for c in clients:
                c.stop_at = t_load + args.warmup + args.seconds
            print(f"warm-up: {args.clients} sessions made, every mode run once, in {t_load - t_start:.1f} s")
            rss_samples = []
            rss_warm = None
            while any(c.is_alive() for c in clients):
                time.sleep(1.0)
                now = time.perf_counter() - t_load
                if server.proc.poll() is None:
                    rss_samples.append((now, server.rss()))
                if rss_warm is None and now >= args.warmup:
                    rss_warm = server.rss()
            rss_end = server.rss()
            loadavg = os.getloadavg()
            alive = server.proc.poll() is None
            n_exports = len(list((tmp / "exports").iterdir()))
        finally:
            server.stop()

    recs = [r for c in clients for r in c.records]
    errors = [e for c in clients for e in c.errors]
    measured = [r for r in recs if r[0] - t_load >= args.warmup]
    lat = [r[2] for r in measured]
    print(f"\nmeasured {args.seconds:g} s after {args.warmup:g} s of load: {len(measured):,} requests "
          f"({len(measured) / args.seconds:.1f}/s), errors {sum(not r[3] for r in measured)}; "
          f"all {len(recs):,} requests incl. warm-up, errors {len(errors)}")
    print(f"latency p50 {pct(lat, 50):.0f} ms, p95 {pct(lat, 95):.0f} ms, max {max(lat) * 1000 if lat else 0:.0f} ms")
    by = defaultdict(list)
    for r in measured:
        by[r[1]].append(r[2])
    print(f"{'kind':8s} {'n':>6s} {'p50 ms':>7s} {'p95 ms':>7s}")
    for kind in MIX:
        v = by.get(kind, [])
        print(f"{kind:8s} {len(v):6d} {pct(v, 50):7.0f} {pct(v, 95):7.0f}")
    growth = 100 * (rss_end - rss_warm) / rss_warm if rss_warm else float("nan")
    peak = max((v for _, v in rss_samples), default=float("nan"))
    print(f"server RSS: start {rss_start:.0f} MiB, after warm-up {rss_warm:.0f} MiB, end {rss_end:.0f} MiB "
          f"(growth after warm-up {growth:+.1f} %, target <= 10 %), peak {peak:.0f} MiB")
    print(f"exports written: {n_exports}; server alive at the end: {alive}")
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in loadavg)}")
    for e in errors[:10]:
        print("error:", e)


if __name__ == "__main__":
    main()
