"""An evaluation run: :func:`evaluate` checks its inputs and orders the stages; the stages
(queryability.py, distinctness.py, resolution.py) compute, tables.py holds the result."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Sequence

from ..encoders import check_compatible, resolve_encoder
from ..errors import LSMError
from ..labels import LabelSet
from ..latent_map import LatentMap
from ..progress import Progress, scaled, tick
from ..resolution import map_bits
from ..threads import single_thread_worker, torch_threads
from .distinctness import LabelSets, inter_map, label_sets
from .options import EvalOptions, Query, query_set, resolve_options
from .queryability import query_rows, summarise
from .resolution import Sweep, built_versions, resolution_table, sweep
from .tables import EvalResult, versions

PER_MAP_SHARE = 0.7  # of the progress bar: the per-map stages; then W2 pairs up to 0.95, then tables


@dataclass
class MapRun:
    """What the per-map stages give for one map."""

    query_rows: list[dict]  # at the map's own cell size
    sets: LabelSets
    sweep: Sweep
    seconds: dict  # queries, distinctness_sets, resolution

    @property
    def skipped(self) -> list[str]:
        return self.sets.skipped + self.sweep.skipped


def map_names(maps: Sequence[LatentMap]) -> list[str]:
    """A unique name per map: its file name without ``.lsm.h5`` (``#2``, ``#3`` for repeats)."""
    names = []
    for m in maps:
        base = m.path.name[:-len(".lsm.h5")] if m.path is not None and m.path.name.endswith(".lsm.h5") else (
            m.path.stem if m.path is not None else m.name)
        names.append(base)
    seen: dict[str, int] = {}
    out = []
    for n in names:
        k = seen.get(n, 0)
        seen[n] = k + 1
        out.append(n if k == 0 else f"{n}#{k + 1}")
    return out


def _check_maps(maps: Sequence[LatentMap]) -> LabelSet:
    """The label set all ``maps`` share; every map needs ground-truth labels."""
    label_sets = {m.meta.label_set for m in maps}
    if len(label_sets) > 1:
        raise LSMError(f"maps use different label sets ({', '.join(sorted(label_sets))}); evaluate them separately",
                       field="label_set")
    for m in maps:
        if m.labels is None:
            raise LSMError("the map has no ground-truth labels; an evaluation needs them", path=m.path, field="labels")
    return maps[0].label_set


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


def _one_map(m: LatentMap, name: str, queries: Sequence[Query], enc, opts: EvalOptions, force: bool,
             progress: Progress, built: dict[float, tuple[LatentMap, str]] | None = None) -> MapRun:
    """Queries at the map's cell size, its label sets, then the resolution sweep (``built``: the same
    scene built at other cell sizes, {cell size: (map, name)})."""
    t0 = time.perf_counter()
    rows = query_rows(m, name, queries, enc, opts, force, scaled(progress, 0.0, 0.5))
    t1 = time.perf_counter()
    sets = label_sets(m, name, opts)
    tick(progress, 0.65)
    t2 = time.perf_counter()
    sw = sweep(m, name, queries, enc, opts, force, rows, scaled(progress, 0.65, 1.0), built=built)
    seconds = {"queries": t1 - t0, "distinctness_sets": t2 - t1, "resolution": time.perf_counter() - t2}
    tick(progress, 1.0)
    return MapRun(rows, sets, sw, seconds)


def _per_map(maps, names, queries, encs, opts: EvalOptions, force: bool, jobs: int, progress: Progress,
             built: Sequence[dict] | None = None) -> list[MapRun]:
    """:func:`_one_map` of every map, on ``jobs`` threads; progress = the mean over maps.
    ``built[k]``: map k's versions at other cell sizes ({cell size: (map, name)})."""
    built = built or [None] * len(maps)
    fractions = [0.0] * len(maps)
    lock = threading.Lock()

    def progress_of(k: int) -> Progress:
        def report(f: float, message: str = "") -> None:
            with lock:
                fractions[k] = f
                total = sum(fractions) / len(maps)
            tick(progress, total, names[k])
        return report

    if jobs == 1 or len(maps) == 1:
        return [_one_map(m, names[k], queries, encs[k], opts, force, progress_of(k), built[k])
                for k, m in enumerate(maps)]
    with ThreadPoolExecutor(max_workers=min(jobs, len(maps)), thread_name_prefix="lsm-eval",
                            initializer=single_thread_worker) as ex:
        futs = [ex.submit(_one_map, m, names[k], queries, encs[k], opts, force, progress_of(k), built[k])
                for k, m in enumerate(maps)]
        try:
            return [f.result() for f in futs]
        except BaseException:
            for f in futs:
                f.cancel()
            raise


def _map_row(m: LatentMap, name: str, enc) -> dict:
    """The ``maps`` entry of one map in the result."""
    return {"map": name, "path": str(m.path) if m.path else None, "scene": m.meta.scene,
            "method": m.meta.method, "encoder": m.meta.encoder, "dim": m.dim, "cell_size": m.cell_size,
            "n_voxels": m.n, "map_bits": map_bits(m), "dtype": str(m.features.dtype),
            "simulated": bool(m.meta.simulated), "query_encoder": enc.id}


def evaluate(maps: Sequence[LatentMap], *, options: EvalOptions | None = None, preset: str | None = None,
             modes: Sequence[str] | None = None, queries: str | Sequence[Query] | None = None,
             templates: str | None = None, subsample: float | None | str = "default", seed: int | None = None,
             resolutions: Sequence[float] | None = None, encoder=None, force_encoder: bool = False, jobs: int = 1,
             progress: Progress = None, **kw) -> EvalResult:
    """Evaluate ``maps`` (each with ground-truth labels) and return every table of an eval run.

    Maps of the same scene, method and encoder at several cell sizes are one map built at several
    sizes (:func:`backend.evaluation.resolution.built_versions`): the finest is evaluated and the
    others are the built levels of its resolution sweep (``maps[...]["sweep_maps"]`` names them).

    ``options`` (an :class:`EvalOptions`, e.g. from :func:`make_options`) or ``preset`` ("paper"
    default, "reference") plus the explicit keyword overrides (``modes``, ``queries``,
    ``templates``, ``subsample`` (a ratio or None for every voxel), ``seed``, ``resolutions``, and
    any other :class:`EvalOptions` field by name). ``encoder``: an encoder id or a TextEncoder that
    overrides the maps' recorded encoders (``force_encoder`` accepts a different id of the same
    dimension, as ``lsm query``). ``jobs``: threads over maps and over W2 pairs.
    ``progress(fraction, message)``: returning False cancels (raises :class:`Cancelled`).
    All numeric work runs with one torch thread per job (``jobs`` Python threads over maps and W2
    pairs), which is fastest when cores are shared.
    """
    with torch_threads(1):
        t_start = time.perf_counter()
        if not maps:
            raise LSMError("no maps to evaluate", field="maps")
        opts = resolve_options(options, preset=preset, subsample=subsample, modes=modes, queries=queries,
                               templates=templates, seed=seed, resolutions=resolutions, **kw)
        jobs = max(1, int(jobs))
        ls = _check_maps(maps)
        qs = query_set(opts, ls)
        encs = _encoders(maps, encoder, force_encoder)
        all_names = map_names(maps)
        keep, other_sizes, notes = built_versions(maps, all_names)
        built = [{c: (maps[j], all_names[j]) for c, j in other_sizes.get(i, {}).items()} for i in keep]
        maps, names, encs = [maps[i] for i in keep], [all_names[i] for i in keep], [encs[i] for i in keep]
        tick(progress, 0.0, "starting")

        per = _per_map(maps, names, qs, encs, opts, force_encoder, jobs, scaled(progress, 0.0, PER_MAP_SHARE), built)
        t_maps = time.perf_counter()
        qrows = [r for p in per for r in p.query_rows]
        q = summarise(qrows, absent=opts.absent)
        resolution = resolution_table([p.sweep for p in per], opts.modes, absent=opts.absent)
        tick(progress, PER_MAP_SHARE, "distinctness: W2 pairs")

        inter = inter_map(maps, names, [p.sets for p in per], opts, jobs=jobs,
                          progress=scaled(progress, PER_MAP_SHARE, 0.95))
        tick(progress, 0.97, "tables")
        timings = {"maps": t_maps - t_start, "w2": inter.w2_seconds, "total": time.perf_counter() - t_start,
                   "per_map": {names[k]: p.seconds for k, p in enumerate(per)}}
        tick(progress, 1.0, "done")
        rows = [dict(_map_row(m, names[k], encs[k]), sweep_maps=[n for _, (_, n) in sorted(built[k].items())])
                for k, m in enumerate(maps)]
        return EvalResult(opts, rows, qrows, q.table1,
                          q.per_map, q.per_class, [r for p in per for r in p.sets.intra], inter.pairs, inter.summary,
                          resolution, notes + [s for p in per for s in p.skipped] + inter.skipped, versions(), timings,
                          {names[k]: encs[k].id for k in range(len(maps))})
