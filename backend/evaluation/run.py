"""An evaluation run: :func:`evaluate` checks its inputs and orders the stages; the stages
(queryability.py, distinctness.py, resolution.py) compute, tables.py holds the result."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import LSMError
from ..labels import UNLABELED, VOID, LabelSet
from ..latent_map import LatentMap
from ..metrics import sample_size
from ..progress import Progress, tick
from ..resolution import map_bits
from ..threads import torch_threads
from .distinctness import InterMap, LabelSets, pair_work
from .options import EvalOptions, Query, query_set, resolve_options
from .queryability import summarise
from .resolution import Sweep, built_versions, resolution_table
from .tables import EvalResult, versions
from .stages import BIG_MAP_BYTES, _encoders, release_pages

# Seconds per unit of each stage's work model (_plan), measured on the sample set as the dashboard's
# worker runs it (two threads, segmentation mode, load 8-9: sets 12 s, W2 103 s, queries 63 s): they
# only weigh the stages against each other, so that the bar keeps a steady pace.
SECONDS_PER = {"sets": 5.5e-10, "w2": 5.0e-11, "queries": 8.3e-10}
MODE_COST = {"vlmaps": 6.0}  # per-query cost of a mode relative to one scoring pass (others: 1)
STAGES = ("sets", "w2", "queries")  # the order of a run: the distinctness panels first, the query stages last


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


class Plan:
    """One progress bar over every stage of a run, weighed up front: the fraction is
    sum(weight_s * f_s) / sum(weight_s) with each stage's own fraction f_s never lowered, so the bar
    only moves forward by construction (whatever order threads report in). Each report carries an
    estimate of the time left, ``elapsed / done * (1 - done)`` over the work done so far.

    ``weights``: {stage: weight}; :meth:`stage` gives the callback of one stage (or of one item of
    it: ``stage(name, key)``, the mean over the stage's ``n`` items, each never lowered)."""

    def __init__(self, progress: Progress, weights: dict[str, float], items: dict[str, int] | None = None) -> None:
        self.progress = progress
        total = sum(weights.values()) or 1.0
        self.weights = {k: v / total for k, v in weights.items()}
        self.items = dict(items or {})
        self.fractions: dict[tuple[str, object], float] = {}
        self.done = 0.0
        self.t0 = time.perf_counter()
        self.lock = threading.Lock()

    def stage(self, name: str, key: object = None) -> Progress:
        """Progress callback of stage ``name`` (item ``key`` of it)."""
        if self.progress is None:
            return None

        def report(fraction: float, message: str = "") -> object:
            with self.lock:
                f = min(1.0, max(0.0, float(fraction)))
                self.fractions[(name, key)] = max(self.fractions.get((name, key), 0.0), f)
                self.done = max(self.done, self._total())
                return self.progress(self.done, _with_eta(message, self.done, time.perf_counter() - self.t0))
        return report

    def finish(self, name: str) -> None:
        """Mark stage ``name`` (every item of it) done."""
        tick(self.stage(name, "*"), 1.0)

    def _total(self) -> float:
        acc = 0.0
        for name, w in self.weights.items():
            if (name, "*") in self.fractions:
                acc += w * self.fractions[(name, "*")]
                continue
            fs = [f for (n, _), f in self.fractions.items() if n == name]
            acc += w * sum(fs) / max(self.items.get(name, 1), len(fs), 1)
        return min(1.0, acc)


def _with_eta(message: str, done: float, elapsed: float) -> str:
    """``message`` plus "about N min left" (elapsed / done * (1 - done)), once 2 % and 3 s are done."""
    if done < 0.02 or elapsed < 3 or done >= 1:
        return message
    left = elapsed / done * (1 - done)
    eta = f"about {max(10, int(round(left / 10)) * 10)} s left" if left < 90 else f"about {round(left / 60)} min left"
    return f"{message} · {eta}" if message else eta


def _plan(maps: Sequence[LatentMap], queries: Sequence[Query], opts: EvalOptions,
          built: Sequence[dict]) -> dict[str, float]:
    """The seconds each stage is expected to take (:data:`SECONDS_PER` times a work model), from
    what is known before any is computed: the label counts (the sampled sets and their ranks), the
    map sizes, the queries, modes and resolution sweep."""
    sets = w2 = queries_w = 0.0
    ranks: dict[tuple, list] = {}
    for k, m in enumerate(maps):
        counts = np.bincount(np.asarray(m.labels, np.int64), minlength=len(m.label_set))
        drop = () if opts.void_sets else (VOID, UNLABELED)
        n_s = np.array([sample_size(int(c), opts.subsample, opts.subsample_min)
                        for lab, c in enumerate(counts) if c and lab not in drop], np.float64)
        n_s = n_s[n_s >= 2]
        sets += float((n_s * m.dim * (1 + np.minimum(n_s, m.dim))).sum())
        g = ranks.setdefault((m.meta.method, m.meta.encoder), [[], [], m.dim])
        g[0].extend(np.minimum(n_s - 1, m.dim).tolist())
        g[1].extend([k] * len(n_s))
        per_query = sum(MODE_COST.get(mode, 1.0) for mode in opts.modes) + 1  # + the threshold-free scores
        sizes = [m.n] + [mb.n for mb, _ in (built[k] or {}).values()]
        n_sweep = max(0, len([r for r in opts.resolutions if abs(r - m.cell_size) > 1e-9 * m.cell_size])
                      - len(sizes) + 1)
        n_all = sum(sizes) + n_sweep * m.n / 4  # a level not built: about a quarter of the voxels per doubling
        queries_w += n_all * (m.dim + 64) * per_query * len(queries)
    for r, g, dim in ranks.values():
        if len(set(g)) >= 2:
            w2 += pair_work(r, g, dim)
    return {"sets": sets * SECONDS_PER["sets"], "w2": w2 * SECONDS_PER["w2"],
            "queries": queries_w * SECONDS_PER["queries"]}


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
             progress: Progress = None, partial=None, executor="local", address: str | None = None,
             **kw) -> EvalResult:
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
    ``progress(fraction, message)``: returning False cancels (raises :class:`Cancelled`); the
    fraction only grows (:class:`Plan`) and the message ends with the time left ("about 2 min left").
    The stages run in the order of :data:`STAGES`: distinctness sets, W2 pairs, queries and sweep.
    ``partial(tables)``, if given, gets the distinctness tables as they are ready, before the run
    ends: ``{"stage": "sets", "intra": rows}`` once every map's sets are done, then ``{"stage":
    "w2", "intra", "inter_pairs", "inter_summary"}`` as blocks of W2 pairs finish (the pairs so
    far; ``"final": True`` with the complete tables, equal to the result's).
    All numeric work runs with one torch thread per job (``jobs`` Python threads over maps and W2
    pairs), which is fastest when cores are shared.
    ``executor``: "local" (default: threads of this process) or "ray" (Ray tasks, on the cluster at
    ``address``: "auto", "ray://HOST:PORT", or None for a Ray started on this machine), or an
    executor object (:mod:`backend.evaluation.executors`, left open); the tables are the same.
    """
    from .executors import make_executor

    ex, owned = make_executor(executor, jobs=jobs, address=address)
    try:
        return _evaluate(ex, maps, options, preset, modes, queries, templates, subsample, seed, resolutions, encoder,
                         force_encoder, jobs, progress, partial, kw)
    finally:
        if owned:
            ex.close()


def _evaluate(ex, maps, options, preset, modes, queries, templates, subsample, seed, resolutions, encoder,
              force_encoder, jobs, progress, partial, kw) -> EvalResult:
    """:func:`evaluate` on executor ``ex``."""
    with torch_threads(1):
        t_start = time.perf_counter()
        if not maps:
            raise LSMError("no maps to evaluate", field="maps")
        opts = resolve_options(options, preset=preset, subsample=subsample, modes=modes, queries=queries,
                               templates=templates, seed=seed, resolutions=resolutions, **kw)
        jobs = max(1, int(jobs))
        ls = _check_maps(maps)
        for m in maps:  # reading a map touched every feature (its validation): that need not stay resident
            release_pages(m)
        qs = query_set(opts, ls)
        # the text encoders load (seconds: a model import) beside the distinctness sets, which need none;
        # an incompatible encoder is reported when the sets are done, before the long W2 stage
        loader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lsm-eval-encoders")
        encs_f = loader.submit(_encoders, maps, encoder, force_encoder)
        loader.shutdown(wait=False)
        all_names = map_names(maps)
        keep, other_sizes, notes = built_versions(maps, all_names)
        built = [{c: (maps[j], all_names[j]) for c, j in other_sizes.get(i, {}).items()} for i in keep]
        maps, names = [maps[i] for i in keep], [all_names[i] for i in keep]
        plan = Plan(progress, _plan(maps, qs, opts, built), items={"sets": len(maps), "queries": len(maps)})
        tick(plan.stage("sets"), 0.0, "distinctness: label sets")

        # 1. the distinctness sets of every map (the intra panel), 2. the W2 pairs (the W2 panels, in
        # blocks), 3. the queries and the resolution sweep: a page shows the first panels early
        sets_t = ex.sets(maps, names, opts, plan)
        plan.finish("sets")
        sets = [s for s, _ in sets_t]
        intra = [r for s in sets for r in s.intra]
        if partial is not None:
            partial({"stage": "sets", "intra": intra})
        encs = [encs_f.result()[i] for i in keep]
        t_sets = time.perf_counter()

        def inter_partial(im: InterMap) -> None:
            partial({"stage": "w2", "intra": intra, "inter_pairs": im.pairs, "inter_summary": im.summary})

        inter = ex.w2(maps, names, sets, opts, plan.stage("w2"), None if partial is None else inter_partial)
        plan.finish("w2")
        if partial is not None:
            partial({"stage": "w2", "intra": intra, "inter_pairs": inter.pairs, "inter_summary": inter.summary,
                     "final": True})
        t_w2 = time.perf_counter()

        # a query pass keeps its map's features resident: with a big map, one map at a time (the
        # query products run on the product workers' threads anyway)
        q_jobs = 1 if max(m.features.nbytes for m in maps) > BIG_MAP_BYTES else jobs
        qr = ex.queries(maps, names, qs, encoder, encs, opts, force_encoder, plan, built, q_jobs)
        plan.finish("queries")
        per = [MapRun(rows, sets[k], sw, {"queries": sec["queries"], "distinctness_sets": sets_t[k][1],
                                          "resolution": sec["resolution"]})
               for k, (rows, sw, sec) in enumerate(qr)]
        qrows = [r for p in per for r in p.query_rows]
        q = summarise(qrows, absent=opts.absent)
        resolution = resolution_table([p.sweep for p in per], opts.modes, absent=opts.absent)
        timings = {"maps": (t_sets - t_start) + (time.perf_counter() - t_w2), "sets": t_sets - t_start,
                   "w2": inter.w2_seconds, "queries": time.perf_counter() - t_w2,
                   "total": time.perf_counter() - t_start,
                   "per_map": {names[k]: p.seconds for k, p in enumerate(per)}}
        tick(progress, 1.0, "done")
        rows = [dict(_map_row(m, names[k], encs[k]), sweep_maps=[n for _, (_, n) in sorted(built[k].items())])
                for k, m in enumerate(maps)]
        return EvalResult(opts, rows, qrows, q.table1,
                          q.per_map, q.per_class, intra, inter.pairs, inter.summary,
                          resolution, notes + [s for p in per for s in p.skipped] + inter.skipped, versions(), timings,
                          {names[k]: encs[k].id for k in range(len(maps))})
