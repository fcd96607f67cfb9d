"""The dashboard's progressive distinctness panels on the sample set (issue 9): the background
evaluation worker run exactly as the dashboard starts it (``app.services.eval_panels``: the same
command, options, environment, two threads at nice 10), timed from its start:

- first panel: the first ``PARTIAL`` table (the intra-map rows; limit 30 s);
- the last partial table (the W2 pairs as blocks finish) and ``DONE`` (every panel; limit 180 s);
- the progress bar: every ``PROGRESS`` fraction, checked never to go backwards, and how far the
  time estimate of the message was from the real end at 25 %, 50 % and 75 %.

Maps: every map of ``--maps`` with labels (the dashboard evaluates all its loaded maps; the default
sample set is 6 houses x 2 methods at 0.05 m plus the 0.1 and 0.2 m levels of their sweeps).

Usage: python bench/eval_panels.py --maps /tmp/s5-samples [--nice 10] [--jobs 2]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def load() -> str:
    return "load " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", required=True, type=Path)
    ap.add_argument("--nice", type=int, default=10, help="as the dashboard (default 10)")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args()
    from app.services.eval_panels import DEFAULT_OPTIONS

    maps = sorted(str(p) for p in a.maps.glob("*.lsm.h5"))
    if not maps:
        ap.error(f"no .lsm.h5 maps in {a.maps}")
    options = {"preset": "paper", **DEFAULT_OPTIONS}
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}
    with tempfile.TemporaryDirectory(prefix="lsm-panels-") as tmp:
        pdir = Path(tmp) / "partial"
        pdir.mkdir()
        cmd = [sys.executable, "-m", "app.services.evalworker", "--out", str(Path(tmp) / "out"),
               "--options", json.dumps(options, default=list), "--partial", str(pdir), "--nice", str(a.nice),
               "--jobs", str(a.jobs), *maps]
        print(f"{len(maps)} maps of {a.maps}; worker at nice {a.nice}, {a.jobs} threads; {load()}", flush=True)
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        progress, partial, done, error = [], [], None, None
        for line in proc.stdout:
            t = time.perf_counter() - t0
            line = line.rstrip("\n")
            if line.startswith("PROGRESS "):
                _, frac, *msg = line.split(" ", 2)
                progress.append((t, float(frac), msg[0] if msg else ""))
            elif line.startswith("PARTIAL "):
                partial.append(t)
                if len(partial) == 1:
                    print(f"  first panel (intra) at {t:.1f} s  [{load()}]", flush=True)
            elif line.startswith("DONE"):
                done = t
            elif line.startswith("ERROR "):
                error = line[6:]
        rc = proc.wait()
        if rc != 0 or error or done is None:
            print(f"worker failed ({rc}): {error or proc.stderr.read()[-800:]}")
            return 1
    back = [(p[0], q[1], p[1]) for q, p in zip(progress, progress[1:]) if p[1] < q[1]]
    print(f"  partial tables: {len(partial)}, the last at {partial[-1]:.1f} s" if partial else "  no partial table")
    print(f"  all panels (DONE) at {done:.1f} s")
    print(f"  progress: {len(progress)} updates, {'never backwards' if not back else f'{len(back)} BACKWARDS: {back[:3]}'}")
    for q in (0.25, 0.5, 0.75):
        hit = next((p for p in progress if p[1] >= q), None)
        if hit:
            print(f"    at {hit[1]:.0%} ({hit[0]:.0f} s): '{hit[2][-40:]}'; the real end {done - hit[0]:.0f} s later")
    lim = [("first panel", partial[0] if partial else float("nan"), 30.0), ("all panels", done, 180.0)]
    for what, v, limit in lim:
        print(f"  {what:<12} {v:7.1f} s  limit {limit:5.0f} s -> {v / limit:.2f}x of the limit"
              f"{'' if v <= limit else '  (over)'}")
    print(f"  {load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
