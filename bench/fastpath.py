"""The exact fast path of masks (docs/methods.md §2.5) against one read of the features, in one process.

For each map: the time of one read of the feature matrix (the faster of a numpy integer sum and a
torch float32 sum over the same bytes, page cache warm), the basis (built, or loaded from the
cache), then per query the mask through the fast path and through the full product (median of
interleaved repeats), both as a ratio to the read, whether the masks (and predicted labels) are
identical, and the fraction of voxels recomputed in full. Post-processing is off here (its cost is
bench/postprocess.py's). The load average is printed (the machine may be shared).

Run: .venv/bin/python bench/fastpath.py MAP [MAP...] --table TABLE.npz [--repeat 3]
     (maps with a ``table:`` encoder; e.g. those of bench/scale.py generate). Run big maps under
     ``flock /tmp/lsm-big.lock``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from backend.encoders import TableEncoder
from backend.errors import LSMError
from backend.io import read_map
from backend.query import PostProcess, QueryParams, fastpath, run


def load() -> str:
    try:
        return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "load average unknown"


def read_once(m) -> float:
    """Seconds of the faster of two plain passes over the feature bytes (best of 3 each)."""
    raw = np.asarray(m.features).reshape(-1).view(np.uint8)
    words = raw[: len(raw) // 8 * 8].view(np.uint64)
    f32 = torch.from_numpy(np.asarray(m.features)) if m.features.dtype == np.float32 else None
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        words.sum()
        best = min(best, time.perf_counter() - t)
        if f32 is not None:
            t = time.perf_counter()
            f32.sum()
            best = min(best, time.perf_counter() - t)
    return best


QUERIES = [("threshold 0.25", QueryParams("sofa", mode="threshold", threshold=0.25)),
           ("vlmaps other", QueryParams("sofa", mode="vlmaps", postprocess=PostProcess(where="none"))),
           ("vlmaps labels", QueryParams("sofa", mode="vlmaps", negatives="labels", postprocess=PostProcess(where="none"))),
           ("segmentation", QueryParams("sofa", mode="segmentation")),
           ("segmentation free text", QueryParams("place to sit", mode="segmentation"))]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("maps", nargs="+")
    ap.add_argument("--table", required=True)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    enc = TableEncoder(a.table)
    for path in a.maps:
        m = read_map(path, mmap=True)
        enc.id = m.meta.encoder
        t_read = read_once(m)
        print(f"{os.path.basename(path)}: N={m.n:,} D={m.dim} {m.features.dtype} "
              f"({m.features.nbytes / 2**30:.2f} GiB); one read {t_read * 1e3:.0f} ms "
              f"({m.features.nbytes / t_read / 1e9:.1f} GB/s); {load()}", flush=True)
        t = time.perf_counter()
        b = fastpath.basis(m)
        print(f"  basis: rank {b.rank}, {b.source} in {time.perf_counter() - t:.1f} s "
              f"(coordinates {b.coords.nbytes / m.features.nbytes:.3f}x the feature bytes)", flush=True)
        for name, q in QUERIES:
            try:
                run(m, q, enc)  # warm (and: are its texts in the table?)
            except LSMError as e:
                print(f"  {name:24s} skipped: {e}")
                continue
            ts = {"fast": [], "full": []}
            res = {}
            for _ in range(a.repeat):
                for way, env in (("fast", "1"), ("full", "0")):
                    os.environ["LSM_FASTPATH"] = env
                    t = time.perf_counter()
                    res[way] = run(m, q, enc)
                    ts[way].append(time.perf_counter() - t)
                    if way == "fast":
                        st = fastpath.last_stats()
            os.environ["LSM_FASTPATH"] = "1"
            same = np.array_equal(res["fast"].mask, res["full"].mask)
            if res["full"].predicted is not None:
                same &= np.array_equal(res["fast"].predicted, res["full"].predicted)
            tf, tu = np.median(ts["fast"]), np.median(ts["full"])
            print(f"  {name:24s} fast {tf / t_read:5.2f}x ({tf * 1e3:6.0f} ms)  full {tu / t_read:5.2f}x "
                  f"({tu * 1e3:6.0f} ms)  identical masks {same}  rechecked {st.fraction:.4f} "
                  f"({st.rechecked:,} rows, K={st.columns})  matches {res['fast'].n_matches:,}", flush=True)
        print(f"  {load()}")


if __name__ == "__main__":
    main()
