"""The per-map stages of an evaluation (label sets, queries and the resolution sweep), the helpers that
run them over maps, and the memory they hold: shared by :func:`backend.evaluation.run.evaluate` and the
executors of :mod:`backend.evaluation.executors` (which run them locally or as Ray tasks)."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from typing import Sequence

from ..encoders import check_compatible, resolve_encoder
from ..latent_map import LatentMap
from ..progress import Progress, scaled, tick
from ..threads import single_thread_worker
from .distinctness import LabelSets, label_sets
from .options import EvalOptions, Query
from .queryability import query_rows
from .resolution import Sweep, sweep

BIG_MAP_BYTES = 512 * 2**20  # feature bytes above which the query stage runs its maps one at a time


def _encoders(maps: Sequence[LatentMap], encoder, force: bool) -> list:
    """The text encoder of each map: ``encoder`` (an id or a TextEncoder) or the map's own."""
    encs = []
    for m in maps:
        if encoder is None or isinstance(encoder, str):
            encs.append(resolve_encoder(m, encoder, force=force))
        else:
            check_compatible(m.meta.encoder, m.dim, encoder, force=force, map_name=str(m.path or m.name))
            encs.append(encoder)
    return encs


def release_pages(m: LatentMap) -> None:
    """Drop the pages of a memory-mapped feature matrix from this process (``madvise(DONTNEED)``,
    :meth:`LatentMap.release_pages`): they stay in the page cache, shared with any other reader (the
    dashboard's server), and come back on the next access as minor faults. The product passes
    already drop theirs block by block; this drops what other reads (samples of rows) left, so
    every map a run has seen does not count in its resident memory until the end. Arrays read
    into memory, and maps not opened read-only, are left alone."""
    m.release_pages()


def _releasing(progress: Progress, maps: Sequence[LatentMap]) -> Progress:
    """``progress`` that first drops the pages of ``maps`` (:func:`release_pages`): called after
    each query, it keeps a stage's resident memory near one pass over one map's features."""
    def report(fraction: float, message: str = "") -> object:
        for x in maps:
            release_pages(x)
        return None if progress is None else progress(fraction, message)
    return report


def _each_map(fn, maps, names, jobs: int):
    """``fn(k)`` for every map index, on ``jobs`` threads (in order with one job)."""
    if jobs == 1 or len(maps) == 1:
        return [fn(k) for k in range(len(maps))]
    with ThreadPoolExecutor(max_workers=min(jobs, len(maps)), thread_name_prefix="lsm-eval",
                            initializer=single_thread_worker) as ex:
        futs = [ex.submit(fn, k) for k in range(len(maps))]
        try:
            return [f.result() for f in futs]
        except BaseException:
            for f in futs:
                f.cancel()
            raise


def _sets_of(m: LatentMap, name: str, opts: EvalOptions, progress: Progress) -> tuple[LabelSets, float]:
    """The distinctness sets of one map (intra rows and fits) and the seconds they took."""
    t = time.perf_counter()
    sets = label_sets(m, name, opts)
    release_pages(m)
    tick(progress, 1.0, name)
    return sets, time.perf_counter() - t


def _queries_of(m: LatentMap, name: str, queries: Sequence[Query], enc, opts: EvalOptions, force: bool,
                progress: Progress, built: dict[float, tuple[LatentMap, str]] | None) -> tuple[list, Sweep, dict]:
    """Queries at the map's cell size, then the resolution sweep (``built``: the same scene built at
    other cell sizes, {cell size: (map, name)}); their rows and seconds."""
    t0 = time.perf_counter()
    n_levels = 1 + len(opts.resolutions)
    progress = _releasing(progress, [m] + [mb for mb, _ in (built or {}).values()])
    rows = query_rows(m, name, queries, enc, opts, force, scaled(progress, 0.0, 1 / n_levels, f"queries: {name}"))
    t1 = time.perf_counter()
    sw = sweep(m, name, queries, enc, opts, force, rows, scaled(progress, 1 / n_levels, 1.0, f"queries: {name} (cell sizes)"),
               built=built)
    tick(progress, 1.0, name)
    return rows, sw, {"queries": t1 - t0, "resolution": time.perf_counter() - t1}
