"""Benchmark: `lsm eval` on the default sample set (6 houses x 2 simulated methods at 0.05, 0.1 and 0.2 m;
the 0.05 m maps are evaluated, the others are the built levels of their resolution sweeps).

Uses the maps in --maps (default sample_maps/; generated there with the default `lsm samples`
arguments when missing), runs the same code path as the command line (`lsm eval MAPS --out TMP`)
in this process and prints the wall time with the per-stage split recorded in summary.json.

Usage: python bench/eval_samples.py [--maps sample_maps] [--jobs 2] [--no-figures] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from app.cli import main as lsm  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default="sample_maps")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--keep", default=None, help="write the results here instead of a temporary folder")
    args = ap.parse_args()
    maps = Path(args.maps)
    if not list(maps.glob("*.lsm.h5")):
        print(f"generating the default sample set in {maps}/ ...", flush=True)
        t = time.perf_counter()
        assert lsm(["samples", "--out", str(maps), "--quiet"]) == 0
        print(f"  {time.perf_counter() - t:.0f} s")
    files = sorted(maps.glob("*.lsm.h5"))
    size = sum(p.stat().st_size for p in files)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.keep) if args.keep else Path(tmp) / "results"
        cmd = ["eval", str(maps), "--out", str(out), "--jobs", str(args.jobs), "--quiet"]
        if args.no_figures:
            cmd.append("--no-figures")
        t = time.perf_counter()
        rc = lsm(cmd)
        wall = time.perf_counter() - t
        assert rc == 0, rc
        doc = json.loads((out / "summary.json").read_text())
        tm = doc["timings"]
        n_vox = sum(m["n_voxels"] for m in doc["maps"])
        print(f"lsm {' '.join(cmd)}")
        print(f"{len(files)} maps, {n_vox:,} voxels, {size / 1e9:.2f} GB of maps; jobs = {args.jobs}")
        print(f"wall time {wall:.1f} s, in the run's order: distinctness sets {tm['sets']:.1f} s, all W2 pairs "
              f"{tm['w2']:.1f} s ({len(doc['inter_pairs']['w2']):,} pairs), queries at the native cell size and the "
              f"resolution sweep {tm['queries']:.1f} s, tables + report + figures {wall - tm['total']:.1f} s; "
              f"load average {open('/proc/loadavg').read().split()[0]}")
        per = tm["per_map"]
        q = sum(v["queries"] for v in per.values())
        r = sum(v["resolution"] for v in per.values())
        d = sum(v["distinctness_sets"] for v in per.values())
        print(f"summed over maps (thread time): queries {q:.1f} s, resolution sweep {r:.1f} s, "
              f"distinctness sets {d:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
