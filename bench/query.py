"""Query speed against physical limits, in one process (issue 2 §8).

Builds a 1M-voxel, 512-d float16 map and prints:
- one `vlmaps` query (query + "other", no post-processing) against the time to read the feature
  matrix once (a plain sum over the same bytes viewed as float32: memory bandwidth), and the ratio;
- 40-label `segmentation` against a plain float32 GEMM of the same shape on the same data;
- the peak memory of reading the map back from a .lsm.h5 file, as a multiple of the feature bytes.
Targets: vlmaps ratio <= 1.5, segmentation ratio <= 1.3, read memory <= 1.2x.
Timings are medians of interleaved repeats (the machine may be shared); the load average is printed.

Run: .venv/bin/python bench/query.py [--n 1000000] [--dim 512]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

from backend import LatentMap, MapMeta, products
from backend.encoders import TableEncoder
from backend.io import write_map
from backend.labels import mpcat40
from backend.query import PostProcess, QueryParams, run, segment


def timeit(fns: dict, repeat=9) -> dict:
    """Median seconds of each function, measured interleaved (A, B, C, A, B, C, ...) so that a
    change of load on a shared machine hits all of them alike."""
    for fn in fns.values():
        fn()  # warm
    ts = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t)
    return {k: float(np.median(v)) for k, v in ts.items()}


def load() -> str:
    try:
        return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "load average unknown"


def read_peak(path: str) -> dict:
    """Peak RSS of reading the map in a fresh process, minus the RSS after imports."""
    code = (
        "import json, sys\n"
        "def hwm():\n"
        "    for line in open('/proc/self/status'):\n"
        "        if line.startswith('VmHWM:'):\n"
        "            return int(line.split()[1])\n"
        "from backend.io import read_map\n"
        "import numpy as np, torch\n"
        "base = hwm()\n"
        "m = read_map(sys.argv[1])\n"
        "print(json.dumps({'base_kb': base, 'peak_kb': hwm(), 'feature_bytes': m.features.nbytes}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code, path], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--no-memory", action="store_true")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    n, d = a.n, a.dim
    side = int(np.ceil(n ** (1 / 3))) + 1
    cells = rng.choice(side ** 3, n, replace=False)
    idx = np.stack(np.unravel_index(cells, (side,) * 3), 1).astype(np.int32)
    feats = np.empty((n, d), np.float16)
    for s in range(0, n, 100_000):
        feats[s:s + 100_000] = rng.standard_normal((min(100_000, n - s), d), dtype=np.float32) * 14.3
    names = [mpcat40().names[i] for i in mpcat40().query_ids] + ["other"]
    with tempfile.TemporaryDirectory() as tmp:
        table = os.path.join(tmp, "t.npz")
        np.savez(table, texts=np.array(names), vectors=rng.standard_normal((len(names), d)).astype(np.float32))
        enc = TableEncoder(table)
        m = LatentMap(idx, feats, 0.05, meta=MapMeta(encoder=enc.id, method="bench"))
        native = products._native_for(m.features)
        print(f"map: N={n:,} D={d} float16 ({feats.nbytes / 2**30:.2f} GiB), torch threads "
              f"{torch.get_num_threads()}, cores {os.cpu_count()}, native kernels "
              f"{'yes' if native is not None else 'no'}; {load()}")

        view = feats.view(np.float32)
        tv = torch.from_numpy(view)
        q = QueryParams("sofa", mode="vlmaps", postprocess=PostProcess(where="none"))
        t = timeit({"np": lambda: view.sum(), "torch": lambda: tv.sum(), "vlmaps": lambda: run(m, q, enc)})
        t_np, t_torch, t_vl = t["np"], t["torch"], t["vlmaps"]
        t_read = min(t_np, t_torch)
        print(f"read once (sum of the bytes as float32): numpy {t_np * 1e3:.1f} ms, torch {t_torch * 1e3:.1f} ms "
              f"-> {feats.nbytes / t_read / 1e9:.2f} GB/s")
        print(f"vlmaps query (query + other, no post-processing): {t_vl * 1e3:.1f} ms; "
              f"ratio to one read {t_vl / t_read:.2f} (target <= 1.5)")

        f32 = torch.from_numpy(feats.astype(np.float32))
        lab = torch.from_numpy(np.ascontiguousarray(enc.encode(names[:40]).T))
        t = timeit({"gemm": lambda: torch.matmul(f32, lab), "seg": lambda: segment(m, enc)}, repeat=7)
        t_gemm, t_seg = t["gemm"], t["seg"]
        print(f"40-label segmentation: {t_seg * 1e3:.1f} ms; float32 GEMM ({n:,}x{d})@({d}x40) on the same data "
              f"{t_gemm * 1e3:.1f} ms; ratio {t_seg / t_gemm:.2f} (target <= 1.3)")
        del f32
        print(load())
        if not a.no_memory:
            path = os.path.join(tmp, "bench.lsm.h5")
            write_map(m, path)
            r = read_peak(path)
            extra = (r["peak_kb"] - r["base_kb"]) * 1024
            print(f"read_map of the {r['feature_bytes'] / 2**30:.2f} GiB feature matrix: peak memory "
                  f"+{extra / 2**30:.2f} GiB = {extra / r['feature_bytes']:.2f}x the feature bytes (target <= 1.2)")


if __name__ == "__main__":
    main()
