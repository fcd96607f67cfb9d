"""Streaming release: what dropping each finished block's pages costs a pass (issue 9; backend/pages.py).

The product passes of backend/products.py drop the pages of every block of a read-only memory-mapped
matrix when its job is done (``products.STREAM_RELEASE``), so a pass holds one block per worker, not
the matrix; the next pass maps the pages again as minor faults (from the page cache: no disk read).
This measures, in one process on a mapped map, each pass with the release (every pass takes the
faults) against the same pass without it with the pages already mapped (the fastest a pass can be:
no faults at all), interleaved, median of ``--repeat``, with the process's file-backed resident
memory (RssFile) after each and the load average:

- the norms (``row_norms``), one vector (``dot`` K=1: the pass with the least work per byte, where
  faults weigh most), 5 vectors (K=5) and a 41-column GEMM (segmentation's candidates).

Target: the release costs < 5 % of a pass. Maps above ~1 GB: run under the shared lock.

    flock /tmp/lsm-big.lock .venv/bin/python bench/release.py /tmp/scale/scale-2.5M-512.lsm.h5 [--repeat 7]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from backend import products  # noqa: E402
from backend.io import read_map  # noqa: E402


def _rss_file() -> int:
    for line in open("/proc/self/status"):
        if line.startswith("RssFile:"):
            return int(line.split()[1]) * 1024
    return 0


def load() -> str:
    return "load " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def measure(m, fn, repeat: int) -> dict:
    """Interleaved: (release on) then (release off, pages kept mapped from the warm-up)."""
    res = {True: [], False: []}
    rss = {True: 0, False: 0}
    products.STREAM_RELEASE = False
    fn()  # warm: every page mapped, the kernels built
    for _ in range(repeat):
        for on in (True, False):
            products.STREAM_RELEASE = on
            if not on:
                fn()  # map every page again (the release pass dropped them): the steady state without release
            t = time.perf_counter()
            fn()
            res[on].append(time.perf_counter() - t)
            rss[on] = max(rss[on], _rss_file())
    products.STREAM_RELEASE = True
    m.release_pages()
    return {k: (float(np.median(res[k])), rss[k]) for k in (True, False)}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("map", type=Path)
    p.add_argument("--repeat", type=int, default=7)
    a = p.parse_args(argv)
    m = read_map(a.map, mmap=True)
    f = m.features
    rng = np.random.default_rng(0)
    d = f.shape[1]
    v1, v5, v41 = (rng.standard_normal((d, k)).astype(np.float32) for k in (1, 5, 41))
    print(f"{a.map.name}: {f.shape[0]:,} x {d} {f.dtype}, {f.nbytes / 1e9:.2f} GB mapped; {os.cpu_count()} cores; "
          f"{load()}", flush=True)
    passes = {"norms": lambda: products.row_norms(f), "dot K=1": lambda: products.dot(f, v1[:, 0]),
              "dot K=5": lambda: products.dot(f, v5), "GEMM K=41": lambda: products.dot(f, v41)}
    worst = 0.0
    for name, fn in passes.items():
        r = measure(m, fn, a.repeat)
        (t_on, rss_on), (t_off, rss_off) = r[True], r[False]
        worst = max(worst, t_on / t_off - 1)
        print(f"  {name:<10} release {t_on:7.3f} s (file RSS after <= {rss_on / 1e9:5.2f} GB) | "
              f"kept {t_off:7.3f} s (file RSS {rss_off / 1e9:5.2f} GB) -> "
              f"{100 * (t_on / t_off - 1):+6.1f} %   [{load()}]", flush=True)
    print(f"largest cost of the release: {100 * worst:+.1f} % of a pass (target < 5 %); {load()}")


if __name__ == "__main__":
    main()
