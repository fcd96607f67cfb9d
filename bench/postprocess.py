"""VLMaps post-processing before and after issue 14, in one process (methods.md §2.2).

For each map, query (label names) and negatives set: the raw vlmaps mask once, then for each way
of ``postprocess`` (``none``, ``3d-dense`` = the 3D steps before issue 14, ``3d`` = on the occupied
voxels, sizes in metres) the recall, precision and F1 against the map's labels (void excluded),
the matched voxels and the seconds the post-processing took. First the issue's check: the grid
operations alone on a one-cell 30 x 30 plane (how many of its 900 voxels survive, the blur at its
centre). The load average is printed (the machine may be shared).

Run: .venv/bin/python bench/postprocess.py MAP... [--queries floor,wall] [--negatives other,labels]
     [--ways none,3d-dense,3d]
e.g. maps from `lsm samples --out /tmp/s05 --houses 2` and `lsm samples --cell-size 0.02 --houses 1
--out /tmp/s02`.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from scipy import ndimage

from backend import LatentMap
from backend.encoders import get_encoder
from backend.io import read_map
from backend.metrics.queryability import confusion_metrics
from backend.query import PostProcess, postprocess, run_query, truth_mask


def load() -> str:
    try:
        return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "load average unknown"


def plane() -> None:
    """The issue's check on a one-cell plane, dense grid against occupied voxels."""
    idx = np.stack(np.meshgrid(np.arange(30), np.arange(30), [0], indexing="ij"), -1).reshape(-1, 3)
    m = LatentMap(idx, np.ones((len(idx), 4), np.float32), 0.05)
    mask = np.ones(len(idx), bool)
    g = np.pad(np.ones((30, 30, 1), np.float32), 8)
    centre = ndimage.gaussian_filter(g, sigma=0.8, truncate=3.0)[23, 23, 8]
    for where in ("3d-dense", "3d"):
        n = int(postprocess(m, mask, PostProcess(where=where, dilation=False)).sum())
        print(f"one-cell plane, closing + blur + threshold ({where}): {n} of 900 voxels survive")
    print(f"dense blur at the plane's centre: {centre:.4f} (threshold 0.5)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("maps", nargs="+")
    ap.add_argument("--queries", default="floor,wall")
    ap.add_argument("--negatives", default="other,labels")
    ap.add_argument("--ways", default="none,3d-dense,3d")
    a = ap.parse_args()
    plane()
    enc = get_encoder("minilm")
    print(load())
    print(f"{'map':42s} {'query':6s} {'neg':6s} {'way':8s} {'recall':>6s} {'prec':>6s} {'F1':>6s} "
          f"{'matched':>9s} {'seconds':>7s}")
    for path in a.maps:
        m = read_map(path, mmap=True)
        for text in a.queries.split(","):
            truth, ev = truth_mask(m, [text])
            for neg in a.negatives.split(","):
                raw = run_query(m, text, enc, mode="vlmaps", negatives=neg,
                                postprocess_opts=PostProcess(where="none")).mask
                for where in a.ways.split(","):
                    t = time.perf_counter()
                    mask = postprocess(m, raw, PostProcess(where=where))
                    dt = time.perf_counter() - t
                    r = confusion_metrics(mask, truth, ev)
                    print(f"{os.path.basename(path):42s} {text:6s} {neg:6s} {where:8s} {r['recall']:6.3f} "
                          f"{r['precision']:6.3f} {r['f1']:6.3f} {int(mask.sum()):9d} {dt:7.2f}", flush=True)
    print(load())


if __name__ == "__main__":
    main()
