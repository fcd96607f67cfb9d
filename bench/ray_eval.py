"""Benchmark: the inter-map W2 of bench/inter_map.py (10 maps x 40 labels, D = 512, about 72,000
cross-map pairs) through ``--executor ray`` against the local executor, on this machine or a cluster.

In one process, on the same sets (made and fitted as bench/inter_map.py does):

- local: :func:`backend.metrics.all_pairs_w2` with ``--jobs`` threads (what ``lsm eval --jobs N`` runs);
- ray: every fit put into the object store once (as a sets task leaves it there), then the block
  tasks of :func:`backend.evaluation.executors.ray_all_pairs` on the Ray at ``--address`` (default:
  a Ray started here with ``--jobs`` CPUs); the blocks per node id, for a cluster.

Prints both times, wall and CPU seconds (this process and every process it started: on a shared
machine the CPU seconds measure the work, the wall time also the share of the cores it got), the
overhead of ray against local, the load average beside each time, and the largest difference
between the two results (0 expected). With ``--address`` the cluster's CPU seconds are not counted.

Usage: python bench/ray_eval.py [--maps 10] [--labels 40] [--dim 512] [--jobs 2] [--address 127.0.0.1:6390]
                                [--skip-local]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from inter_map import make_problem, make_set, problem_args  # noqa: E402

from backend.metrics import all_pairs_w2, fit_gaussian  # noqa: E402
from backend.threads import torch_threads  # noqa: E402


def load() -> str:
    return f"load {os.getloadavg()[0]:.1f}"


def cpu_seconds() -> float:
    """CPU seconds (user + system) of this process and of every process it started (a Ray
    started here: its workers, raylet, GCS, object store): on a loaded machine a fairer measure
    of the work than wall time, which depends on the share of the cores the run got."""
    import psutil

    me = psutil.Process()
    total = sum(me.cpu_times()[:2])
    for p in me.children(recursive=True):
        try:
            total += sum(p.cpu_times()[:2])
        except psutil.Error:
            pass
    return total


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    problem_args(ap)
    ap.add_argument("--jobs", type=int, default=2, help="local threads, and the CPUs of a Ray started here")
    ap.add_argument("--address", default=None, help="a running Ray cluster (default: start one here)")
    ap.add_argument("--object-store-mb", type=int, default=1500)
    ap.add_argument("--skip-local", action="store_true", help="only the Ray run (a cluster run)")
    args = ap.parse_args()
    _, sizes, groups, labels, label_means = make_problem(args)
    D = args.dim
    n_sets = args.maps * args.labels
    t = time.perf_counter()
    with torch_threads(1):
        fits = [fit_gaussian(make_set(args.seed, k, labels[k], sizes[k], D, label_means)) for k in range(n_sets)]
    ranks = np.array([f.rank for f in fits])
    fbytes = int(sum(D * r * 8 + D * 8 + 8 for r in ranks))
    print(f"{args.maps} maps x {args.labels} labels, D = {D}: {n_sets} sets (made and fitted in "
          f"{time.perf_counter() - t:.0f} s), ranks median {np.median(ranks):.0f}, factors {fbytes / 2**20:.0f} MiB")

    if not args.skip_local:
        print(f"local: start, {load()}")
        t, c = time.perf_counter(), cpu_seconds()
        I0, J0, W0 = all_pairs_w2(fits, groups, jobs=args.jobs)
        t_local, c_local = time.perf_counter() - t, cpu_seconds() - c
        print(f"local: {len(W0):,} pairs in {t_local:.1f} s ({c_local:.1f} CPU s) with {args.jobs} threads, {load()}")

    import ray

    from backend.evaluation.executors import RayExecutor, SetRef, ray_all_pairs

    init = {} if args.address else {"object_store_memory": args.object_store_mb * 2**20}
    ex = RayExecutor(address=args.address, num_cpus=None if args.address else args.jobs, init=init)
    try:
        nodes = [n["NodeID"] for n in ray.nodes() if n["Alive"]]
        t = time.perf_counter()
        workers = ex.warm_up()
        print(f"ray: {len(nodes)} node(s), {ex.cpus()} CPUs; {workers} worker processes started in "
              f"{time.perf_counter() - t:.1f} s (once per run, not counted below), {load()}")
        t = time.perf_counter()
        refs = [SetRef(f.rank, f.dim, ray.put((f.mean, f.trace, f.factor.numpy()))) for f in fits]
        t_put = time.perf_counter() - t
        t, c = time.perf_counter(), cpu_seconds()
        I1, J1, W1 = ray_all_pairs(ex, refs, groups)
        t_ray, c_ray = time.perf_counter() - t, cpu_seconds() - c
        print(f"ray: {len(W1):,} pairs in {t_ray:.1f} s ({c_ray:.1f} CPU s{' of the driver' if args.address else ''}; "
              f"{sum(ex.nodes.values())} blocks) + {t_put:.1f} s to put the factors, {load()}")
        for k, node in enumerate(sorted(ex.nodes)):
            print(f"  node {node[:12]}: {ex.nodes[node]} blocks")
    finally:
        ex.close()
    if not args.skip_local:
        assert np.array_equal(I0, I1) and np.array_equal(J0, J1)
        rel = float(np.max(np.abs(W0 - W1) / np.maximum(np.abs(W0), 1e-300)))
        print(f"overhead of ray against local: pairs {100 * (t_ray / t_local - 1):+.1f} % wall, "
              f"{100 * (c_ray / c_local - 1):+.1f} % CPU; with the puts {100 * ((t_ray + t_put) / t_local - 1):+.1f} % "
              f"wall; max relative difference {rel:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
