"""Where the stages of an evaluation run (run.py: sets -> W2 pairs -> queries and sweep) execute.

- :class:`LocalExecutor` (``--executor local``, the default): threads in this process, as always.
- :class:`RayExecutor` (``--executor ray``, the optional ``ray`` extra): the per-map work runs as
  Ray tasks where the data is (each task opens its map by path on its worker), the all-pairs W2
  runs as tasks over blocks of pairs sized from the factor ranks, and only the compact per-set
  factors travel (docs/cluster.md). Its tables equal the local executor's.

Ray is imported only by :class:`RayExecutor`; nothing here imports it otherwise.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from ..errors import Cancelled, LSMError
from ..labels import UNLABELED, VOID
from ..latent_map import LatentMap
from ..metrics import subsample_labels
from ..metrics.distinctness import _check_mean_term, _nuclear, assemble_pairs, column_blocks
from ..progress import Progress, tick
from ..threads import torch_threads
from .distinctness import GroupSet, InterMap, LabelFit, LabelSets, _Tables, _group_tables, inter_map, pair_work
from .options import EvalOptions, Query
from .stages import BIG_MAP_BYTES, _each_map, _encoders, _queries_of, _sets_of, release_pages

EXECUTORS = ("local", "ray")


class LocalExecutor:
    """The stages on ``jobs`` threads of this process (the behaviour of every run before executors)."""

    name = "local"

    def __init__(self, jobs: int = 1) -> None:
        self.jobs = max(1, int(jobs))

    def sets(self, maps, names, opts, plan) -> list[tuple[LabelSets, float]]:
        return _each_map(lambda k: _sets_of(maps[k], names[k], opts, plan.stage("sets", k)), maps, names, self.jobs)

    def w2(self, maps, names, sets, opts, progress, partial) -> InterMap:
        return inter_map(maps, names, sets, opts, jobs=self.jobs, progress=progress, partial=partial)

    def queries(self, maps, names, qs, encoder, encs, opts, force, plan, built, q_jobs) -> list:
        return _each_map(lambda k: _queries_of(maps[k], names[k], qs, encs[k], opts, force,
                                               plan.stage("queries", k), built[k]), maps, names, q_jobs)

    def close(self) -> None:
        pass


def make_executor(executor, *, jobs: int = 1, address: str | None = None):
    """An executor from its name ("local", "ray") or an executor object (returned as is, not closed
    by the run). Returns (executor, owned): ``owned`` executors are closed when the run ends."""
    if executor is None or executor == "local":
        if address is not None:
            raise LSMError("--address needs --executor ray", field="--address")
        return LocalExecutor(jobs), True
    if executor == "ray":
        return RayExecutor(address=address), True
    if isinstance(executor, str):
        raise LSMError(f"unknown executor {executor!r}; expected one of {', '.join(EXECUTORS)}", field="--executor")
    return executor, False


# ============================================================================================ Ray
# What a task computes is a plain function of this module (a worker imports it by name); RayExecutor
# wraps them with ray.remote when it starts.

@dataclass(frozen=True)
class SetRef:
    """The driver's view of one (map, label) set whose factor stays in the Ray object store:
    what the tables and the block sizing need (``rank``, ``dim``), and ``ref`` to the
    (mean, trace, factor) object made where the map was read."""

    rank: int
    dim: int
    ref: object


def expected_fits(m: LatentMap, opts: EvalOptions) -> list[tuple[int, int]]:
    """(label, sampled voxels) of every set of ``m`` that gets a Gaussian fit, in the order
    :func:`backend.evaluation.distinctness.label_sets` fits them: computed from the labels alone
    (the driver's copy), so a task knows its number of returns before it runs."""
    exclude = () if opts.void_sets else (VOID, UNLABELED)
    samples = subsample_labels(m.labels, ratio=opts.subsample, minimum=opts.subsample_min, seed=opts.seed,
                               exclude=exclude)
    return [(lab, len(idx)) for lab, idx in samples.items() if len(idx) >= 2]


def _open(path: str, n: int | None = None, dim: int | None = None) -> LatentMap:
    """A map opened by path on this worker (memory-mapped features), checked against the driver's copy."""
    from ..io import read_map
    from ..io.probe import probe

    if not os.path.exists(path):
        raise LSMError(f"the map is not on this Ray node ({os.uname().nodename}); the workers need the same "
                       f"path (a shared file system or a copy per node, docs/cluster.md)", path=path)
    m = read_map(probe(path), mmap=True)
    if (n is not None and m.n != n) or (dim is not None and m.dim != dim):
        raise LSMError(f"the map on node {os.uname().nodename} has {m.n} x {m.dim} features, the driver's "
                       f"{n} x {dim}: the copies differ", path=path)
    release_pages(m)  # reading validated every feature: that need not stay resident
    return m


def task_sets(path: str, n: int, dim: int, name: str, opts: EvalOptions, expected: int):
    """Ray task: one map's distinctness sets. Returns ``1 + expected`` objects: (intra rows,
    [(label, n, rank)], skipped, seconds), then one (mean, trace, factor) per fitted set."""
    with torch_threads(1):
        m = _open(path, n, dim)
        sets, seconds = _sets_of(m, name, opts, None)
    if len(sets.fits) != expected:
        raise LSMError(f"the map gave {len(sets.fits)} label sets on its worker, {expected} on the driver: "
                       f"the copies differ", path=path)
    meta = (sets.intra, [(f.label, f.n, f.fit.rank) for f in sets.fits], sets.skipped, seconds)
    factors = [(f.fit.mean, f.fit.trace, f.fit.factor.numpy()) for f in sets.fits]
    return meta if expected == 0 else (meta, *factors)


def task_queries(path: str, n: int, dim: int, name: str, queries: Sequence[Query], encoder, opts: EvalOptions,
                 force: bool, built: dict):
    """Ray task: one map's queries at its cell size and its resolution sweep (``built``: {cell size:
    (path, name)} of the same scene's other maps). Returns (rows, sweep, seconds)."""
    with torch_threads(1):
        m = _open(path, n, dim)
        others = {c: (_open(p), nm) for c, (p, nm) in built.items()}
        enc = _encoders([m], encoder, force)[0]
        return _queries_of(m, name, queries, enc, opts, force, None, others)


def block_w2(rows: Sequence[tuple], cols: Sequence[tuple], mean_term: str) -> np.ndarray:
    """Squared W2 of every (row set, column set) pair, row-major ((len(rows), len(cols))).

    Each set is (mean, trace, factor (D, r)); the arithmetic is the one of
    :func:`backend.metrics.all_pairs_w2` for the same column block (one GEMM of a row factor against
    the block's factors side by side, then :func:`_nuclear` per pair), so the values are the same."""
    _check_mean_term(mean_term)
    if not rows or not cols:
        return np.zeros((len(rows), len(cols)))
    D = int(cols[0][0].shape[0])
    ranks = np.array([c[2].shape[1] for c in cols], np.int64)
    offs = np.r_[0, np.cumsum(ranks)]
    Fn = np.empty((D, int(offs[-1])))  # the block's factors side by side (objects from the store are read-only)
    for k, c in enumerate(cols):
        Fn[:, offs[k]:offs[k + 1]] = c[2]
    F = torch.from_numpy(Fn)
    means = np.stack([np.asarray(c[0]) for c in cols])
    traces = np.array([c[1] for c in cols])
    out = np.empty((len(rows), len(cols)))
    with torch_threads(1):
        for r, (mu, tr, fac) in enumerate(rows):
            Fi = torch.from_numpy(np.array(fac))  # a private copy, as above
            dm = np.sum((means - np.asarray(mu)) ** 2, axis=1)
            if mean_term == "norm":
                dm = np.sqrt(dm)
            rest = dm + tr + traces
            B = Fi.T @ F
            for j in range(len(cols)):
                C = B[:, offs[j]:offs[j + 1]]
                out[r, j] = max(rest[j] - 2 * _nuclear(C, float(rest[j])), 0.0)
    return out


def task_block(mean_term: str, n_rows: int, *sets):
    """Ray task: :func:`block_w2` of the first ``n_rows`` sets against the others (Ray resolved the
    set objects, fetching them to this node if they were made elsewhere). Also returns the node
    id, for the spread of blocks over nodes."""
    import ray

    W = block_w2(sets[:n_rows], sets[n_rows:], mean_term)
    return W, ray.get_runtime_context().get_node_id()


def task_warm() -> int:
    """Ray task: nothing but this module's imports (torch, the metrics); a started worker process."""
    return os.getpid()


@dataclass
class Block:
    """A block of W2 pairs of one group: sorted-order row sets ``i0:i1`` (of one map group) against
    the column sets ``a:b`` (one column block of their partners); ``work`` as :func:`pair_work`."""

    group: int
    i0: int
    i1: int
    a: int
    b: int
    work: float


def plan_blocks(ranks: np.ndarray, g: np.ndarray, dim: int, target: float, group: int = 0) -> list[Block]:
    """Blocks of the pairs of sets sorted by map (``g``: their map, non-decreasing): for the sets of
    each map, every column block of their partners (the sets of the later maps), with the rows cut
    so that a block's work (2 r_i r_j D + 6 min(r_i, r_j)^3 summed over its pairs) is about ``target``."""
    n = len(ranks)
    r = ranks.astype(np.float64)
    offs = np.r_[0, np.cumsum(ranks)]
    first = np.searchsorted(g, g, side="right")
    blocks = []
    start = 0
    while start < n:
        end = int(first[start])  # the sets of this map are start:end, their partners end:n
        for a, b in column_blocks(offs, end, n):
            rc = r[a:b]
            w = np.array([2 * r[i] * rc.sum() * dim + 6 * (np.minimum(rc, r[i]) ** 3).sum() for i in range(start, end)])
            i0, acc = start, 0.0
            for i in range(start, end):
                acc += w[i - start]
                if acc >= target or i == end - 1:
                    blocks.append(Block(group, i0, i + 1, a, b, acc))
                    i0, acc = i + 1, 0.0
        start = end
    return blocks


class _GroupPairs:
    """The W2 pairs of one (method, encoder) group as blocks finish."""

    def __init__(self, refs: Sequence[SetRef], map_index: Sequence[int], dim: int, target: float, gi: int) -> None:
        groups = np.asarray(map_index)
        _, ginv = np.unique(groups, return_inverse=True)
        self.perm = np.argsort(ginv, kind="stable")
        g = ginv[self.perm]
        self.refs = [refs[k] for k in self.perm]
        self.n = len(refs)
        ranks = np.array([s.rank for s in self.refs], np.int64)
        self.first = np.searchsorted(g, g, side="right")
        self.blocks = plan_blocks(ranks, g, dim, target, gi) if self.n else []
        # results[i]: the W2 of set i against its partners, filled block by block
        self.results = [np.full(self.n - self.first[i], np.nan) for i in range(self.n)]
        self.missing = [len(column_blocks(np.r_[0, np.cumsum(ranks)], int(self.first[i]), self.n))
                        for i in range(self.n)]
        self.finished = [i for i in range(self.n) if self.missing[i] == 0]

    def put(self, blk: Block, W: np.ndarray) -> None:
        for i in range(blk.i0, blk.i1):
            j0 = int(self.first[i])
            self.results[i][blk.a - j0:blk.b - j0] = W[i - blk.i0]
            self.missing[i] -= 1
            if self.missing[i] == 0:
                self.finished.append(i)

    def pairs(self, sets: Sequence[int] | None = None):
        return assemble_pairs(self.results, self.perm, self.first, range(self.n) if sets is None else sets)


class RayExecutor:
    """The stages as Ray tasks (docs/cluster.md). ``address``: None starts a Ray on this machine
    (``num_cpus`` CPUs, default all), "auto" or "ray://HOST:PORT" joins a running cluster; if Ray is
    already initialised in this process (tests, notebooks) that instance is used and left running.
    ``max_retries``: Ray's retries of a task whose worker died (an error in the task itself is not
    retried: it would fail again). ``block_seconds``: the W2 work per block at :data:`FLOPS`."""

    name = "ray"
    FLOPS = 2e9  # flops per second of one core in the W2 kernel (GEMM and eigensolver mixed): sizes blocks only

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None, max_retries: int = 3,
                 block_seconds: float = 2.0, partial_seconds: float = 10.0, init: dict | None = None) -> None:
        try:
            import ray
        except ImportError:
            raise LSMError("--executor ray needs Ray: pip install 'lsm-inspector[ray]' (docs/cluster.md)",
                           field="--executor") from None
        self.ray = ray
        self.owned = False
        if not ray.is_initialized():
            kw = dict(log_to_driver=False)  # task errors come back as exceptions; worker logs stay in Ray's log folder
            if address is None:  # a Ray of our own: no dashboard (it is not needed, and costs a core for seconds)
                kw.update(num_cpus=num_cpus, include_dashboard=False, configure_logging=False)
            kw.update(init or {})
            try:
                ray.init(address=address, **kw)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise LSMError(f"could not start or join Ray at {address or 'this machine'}: {e}",
                               field="--address") from None
            self.owned = True
        self.max_retries = int(max_retries)
        self.block_seconds = float(block_seconds)
        self.partial_seconds = float(partial_seconds)
        opts = dict(max_retries=self.max_retries, retry_exceptions=False, num_cpus=1)
        self._sets = ray.remote(**opts)(task_sets)
        self._queries = ray.remote(**opts)(task_queries)
        self._block = ray.remote(**opts)(task_block)
        self._warm = ray.remote(**opts)(task_warm)
        self.nodes: dict[str, int] = {}  # W2 blocks per node id, for the record

    def block_work(self, total: float) -> float:
        """The work of one W2 block: a quarter of a CPU's share of ``total`` (so every CPU gets
        several blocks and the tables fill as they finish), within [0.1 s, ``block_seconds``] of
        work at :data:`FLOPS`: big enough that a task's overhead (milliseconds) does not count."""
        share = total / (4 * self.cpus())
        return min(self.block_seconds * self.FLOPS, max(0.1 * self.FLOPS, share))

    def warm_up(self) -> int:
        """Start a worker per CPU with this module imported (bench/ray_eval.py times it apart from
        the work: a run pays it once, in its first stage). Returns the number of worker processes."""
        n = self.cpus()
        return len(set(self.ray.get([self._warm.remote() for _ in range(2 * n)])))

    def cpus(self) -> int:
        return max(1, int(self.ray.cluster_resources().get("CPU", 1)))

    def close(self) -> None:
        if self.owned and self.ray.is_initialized():
            self.ray.shutdown()
            self.owned = False

    # ---------------------------------------------------------------- waiting on tasks
    def _wait(self, refs: dict, on_done, what) -> None:
        """Wait for every ref of ``refs`` ({ref: key}), calling ``on_done(key, value)`` as each
        finishes. A task that failed for good raises (its own error, or an LSMError naming
        ``what(key)``); on any error, Ctrl-C or a cancelled progress the others are cancelled."""
        ray = self.ray
        pending = list(refs)
        try:
            while pending:
                # every task finished in the next 0.2 s at once: one wait per batch, not per task
                # (a wait scans its whole list), and the bar and the tables keep up
                ready, pending = ray.wait(pending, num_returns=len(pending), timeout=0.2)
                for r in ready:
                    try:
                        value = ray.get(r)
                    except ray.exceptions.RayTaskError as e:
                        cause = getattr(e, "cause", None)
                        if isinstance(cause, (LSMError, Cancelled)):
                            raise cause from None
                        raise LSMError(f"{what(refs[r])}: {cause!r}") from None
                    except ray.exceptions.RayError as e:  # the worker or node died on every retry
                        raise LSMError(f"{what(refs[r])}: its Ray task failed after {self.max_retries} retries "
                                       f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
                    on_done(refs[r], value)
        except BaseException:
            for r in pending:
                try:
                    ray.cancel(r, force=True)
                except Exception:  # already finished or gone: nothing to stop
                    pass
            raise

    # ---------------------------------------------------------------- stages
    def sets(self, maps, names, opts, plan) -> list[tuple[LabelSets, float]]:
        for m in maps:
            if m.path is None:
                raise LSMError("--executor ray opens every map by its path on a worker; this map has no file",
                               field="maps")
        out: list = [None] * len(maps)
        refs = {}
        for k, m in enumerate(maps):
            exp = expected_fits(m, opts)
            r = self._sets.options(num_returns=1 + len(exp), name=f"lsm-sets:{names[k]}").remote(
                str(m.path), m.n, m.dim, names[k], opts, len(exp))
            r = [r] if not isinstance(r, list) else r
            refs[r[0]] = (k, exp, r[1:])

        def done(key, meta) -> None:
            k, exp, frefs = key
            intra, fits, skipped, seconds = meta
            dim = maps[k].dim
            out[k] = (LabelSets(intra, [LabelFit(lab, n, SetRef(rank, dim, fr))
                                        for (lab, n, rank), fr in zip(fits, frefs)], skipped), seconds)
            tick(plan.stage("sets", k), 1.0, names[k])

        self._wait(refs, done, lambda key: f"map {names[key[0]]} ({maps[key[0]].path})")
        return out

    def w2(self, maps, names, sets, opts, progress, partial) -> InterMap:
        """The W2 pairs of every group as block tasks, all submitted at once; the tables are those of
        :func:`backend.evaluation.distinctness.inter_map`."""
        t0 = time.perf_counter()
        ls = maps[0].label_set
        intra = [r for s in sets for r in s.intra]
        groups: dict[tuple[str, str], list[int]] = {}
        for k, m in enumerate(maps):
            groups.setdefault((m.meta.method, m.meta.encoder), []).append(k)
        members = {key: [GroupSet(k, f) for k in ks for f in sets[k].fits] for key, ks in groups.items()}
        work = [pair_work([s.fit.fit.rank for s in g], [s.map_index for s in g], maps[ks[0]].dim)
                if len(ks) >= 2 else 0.0 for g, ks in zip(members.values(), groups.values())]
        total = sum(work) or 1.0
        target = self.block_work(total)
        gp: list[_GroupPairs | None] = []
        refs = {}
        todo: list[tuple[Block, str]] = []
        for gi, ((method, enc_id), ks) in enumerate(groups.items()):
            group = members[(method, enc_id)]
            if len(ks) < 2 or not group:
                gp.append(None)
                continue
            p = _GroupPairs([s.fit.fit for s in group], [s.map_index for s in group], maps[ks[0]].dim, target, gi)
            gp.append(p)
            todo.extend((blk, method) for blk in p.blocks)
        for blk, method in sorted(todo, key=lambda t: -t[0].work):  # biggest first balances the workers
            p = gp[blk.group]
            args = [p.refs[i].ref for i in range(blk.i0, blk.i1)] + [p.refs[j].ref for j in range(blk.a, blk.b)]
            r = self._block.options(name=f"lsm-w2:{method}").remote(opts.w2_mean_term, blk.i1 - blk.i0, *args)
            refs[r] = blk
        keys = list(groups)
        done_work = [0.0]
        all_work = sum(b.work for b in refs.values()) or 1.0
        n_done = [0]
        last = [time.monotonic()]

        def tables(upto_all: bool, skipped: list[str]) -> InterMap:
            acc = _Tables()
            for gi, (method, enc_id) in enumerate(keys):
                ks = groups[(method, enc_id)]
                group = members[(method, enc_id)]
                n_skipped = sum(len(sets[k].skipped) for k in ks)
                if gp[gi] is not None:
                    I, J, W = gp[gi].pairs(None if upto_all else gp[gi].finished)
                else:
                    I = J = np.zeros(0, np.int64)
                    W = np.zeros(0)
                acc = acc.plus(_group_tables(maps, names, ls, method, enc_id, ks, group, n_skipped, intra, opts,
                                             I, J, W))
            return acc.inter(skipped, time.perf_counter() - t0)

        def done(blk: Block, value) -> None:
            W, node = value
            gp[blk.group].put(blk, W)
            self.nodes[node] = self.nodes.get(node, 0) + 1
            done_work[0] += blk.work
            n_done[0] += 1
            tick(progress, done_work[0] / all_work, f"W2 pairs: block {n_done[0]}/{len(refs)}")
            now = time.monotonic()
            if partial is not None and now - last[0] >= self.partial_seconds and done_work[0] < total:
                last[0] = now
                partial(tables(False, []))

        self._wait(refs, done, lambda blk: f"W2 block of {keys[blk.group][0]}")
        skipped = [f"{method} / {enc_id}: only one map, so no inter-map W2 pairs"
                   for (method, enc_id), ks in groups.items() if len(ks) < 2]
        return tables(True, skipped)

    def queries(self, maps, names, qs, encoder, encs, opts, force, plan, built, q_jobs) -> list:
        out: list = [None] * len(maps)
        refs = {}
        node_memory = max([n.get("Resources", {}).get("memory", 0) for n in self.ray.nodes() if n.get("Alive")] or [0])
        for k, m in enumerate(maps):
            b = {c: (str(mb.path), nm) for c, (mb, nm) in (built[k] or {}).items()}
            # a query pass keeps its maps' feature pages resident (run.py: BIG_MAP_BYTES): Ray is told
            # so, and runs no more big maps at once on a node than its memory holds (never more than
            # the biggest node has, or the task could not be placed at all)
            feat = m.features.nbytes + sum(mb.features.nbytes for mb, _ in (built[k] or {}).values())
            kw = {"memory": int(min(feat, node_memory))} if feat > BIG_MAP_BYTES and node_memory else {}
            r = self._queries.options(name=f"lsm-queries:{names[k]}", **kw).remote(
                str(m.path), m.n, m.dim, names[k], qs, encoder, opts, force, b)
            refs[r] = k

        def done(k, value) -> None:
            out[k] = value
            tick(plan.stage("queries", k), 1.0, names[k])

        self._wait(refs, done, lambda k: f"map {names[k]} ({maps[k].path})")
        return out


def ray_all_pairs(executor: RayExecutor, set_refs: Sequence[SetRef], groups: Sequence, *, mean_term: str = "squared",
                  progress: Progress = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`backend.metrics.all_pairs_w2` of sets already in the object store, as block tasks
    (bench/inter_map.py --executor ray): (i, j, w2) in the same order with the same values."""
    if not set_refs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    dim = set_refs[0].dim
    target = executor.block_work(pair_work([s.rank for s in set_refs], groups, dim))
    p = _GroupPairs(set_refs, groups, dim, target, 0)
    refs = {}
    for blk in sorted(p.blocks, key=lambda b: -b.work):
        args = [p.refs[i].ref for i in range(blk.i0, blk.i1)] + [p.refs[j].ref for j in range(blk.a, blk.b)]
        refs[executor._block.remote(mean_term, blk.i1 - blk.i0, *args)] = blk
    done_work = [0.0]
    all_work = sum(b.work for b in p.blocks) or 1.0

    def done(blk, value) -> None:
        W, node = value
        p.put(blk, W)
        executor.nodes[node] = executor.nodes.get(node, 0) + 1
        done_work[0] += blk.work
        tick(progress, done_work[0] / all_work, "W2 blocks")

    executor._wait(refs, done, lambda blk: "W2 block")
    return p.pairs()
