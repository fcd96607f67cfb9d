"""Evaluation runs: every metric of methods.md §3-6 over a set of maps, as tables.

    >>> from backend.evaluation import evaluate, write_results
    >>> res = evaluate(maps)                      # the paper's choices (preset "paper")
    >>> res = evaluate(maps, preset="reference")  # the authors' released code (methods.md §8)
    >>> write_results(res, "results/")

Tables are lists of dicts (one dict per row, the CSV columns of :data:`COLUMNS`); the pairs of the
inter-map W2 are columnar (a dict of numpy arrays) because there are tens of thousands.
Maps are grouped by their (method, encoder) metadata: aggregation, distinctness pairs and
resolution curves are per group.
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import math
import platform
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from . import __version__
from .errors import Cancelled, LSMError
from .io.atomic import atomic_path
from .labels import LabelSet
from .latent_map import LatentMap
from .metrics import (aggregate_by, all_pairs_w2, count_above_one, fit_gaussian, intra_map, label_kruskal,
                      separation, subsample_labels, threshold_free)
from .metrics.queryability import confusion_counts, ratios
from .resolution import cell_factor, map_bits, revoxelise

Progress = Callable[[float, str], object] | None
MODES = ("threshold", "vlmaps", "segmentation", "relevancy")
PRESETS = ("paper", "reference")
QUERY_SETS = ("mpcat40", "mpcat40+void")

# ============================================================================================ options


@dataclass(frozen=True)
class Query:
    """A query text and the label ids that are its ground truth."""

    text: str
    labels: tuple[int, ...]


@dataclass(frozen=True)
class EvalOptions:
    """Every choice an evaluation run makes. :func:`make_options` builds the two presets.

    - ``modes``: query modes evaluated (methods.md §2).
    - ``queries``: ``"mpcat40"`` (the 40 labels wall..misc), ``"mpcat40+void"`` (all 42 labels,
      void and unlabeled included, as the reference code averages) or a tuple of :class:`Query`.
    - ``templates``: template set of the text embeddings for threshold / vlmaps / relevancy;
      ``segmentation_templates`` the one for segmentation (None: the same).
    - ``threshold``: tau of ``threshold`` mode. Threshold-free summaries use the same scores.
    - ``negatives``, ``postprocess``: vlmaps mode (``other`` / ``labels``; ``3d`` / ``topdown`` / ``none``).
    - ``absent``: ``skip`` (paper: rows with an empty truth are not averaged) or ``zero``.
    - ``include_void``: void/unlabeled voxels count as negatives instead of being excluded.
    - ``subsample`` (ratio, None = every voxel), ``subsample_min``, ``seed``: §4.1 sampling of the
      embedding sets; ``normalise``: L2-normalise embeddings before dispersions and W2.
    - ``w2_mean_term``: ``squared`` (paper) or ``norm`` (reference code).
    - ``resolutions``: cell sizes of the sweep (§6); sizes that are not an integer multiple of a
      map's cell size are skipped for that map and listed in ``EvalResult.skipped``.
    """

    preset: str = "paper"
    modes: tuple[str, ...] = ("segmentation", "vlmaps", "threshold")
    queries: str | tuple[Query, ...] = "mpcat40"
    templates: str = "none"
    segmentation_templates: str | None = None
    threshold: float = 0.25
    negatives: str = "other"
    postprocess: str = "3d"
    absent: str = "skip"
    include_void: bool = False
    subsample: float | None = 0.1
    subsample_min: int = 10
    seed: int = 0
    normalise: bool = False
    w2_mean_term: str = "squared"
    resolutions: tuple[float, ...] = (0.05, 0.1, 0.2)
    otsu_bins: int = 256

    def to_dict(self) -> dict:
        d = asdict(self)
        if not isinstance(self.queries, str):
            d["queries"] = [{"text": q.text, "labels": list(q.labels)} for q in self.queries]
        d["modes"] = list(self.modes)
        d["resolutions"] = list(self.resolutions)
        return d


def make_options(name: str = "paper", **overrides) -> EvalOptions:
    """Options of a preset with explicit ``overrides`` (None values are ignored).

    ``paper``: the paper's text (methods.md §2-7). ``reference``: every compatibility option of
    methods.md §8 at once: W2 mean term ``norm``; vlmaps with ``negatives=labels``, the 63 VLMaps
    templates and ``postprocess=topdown``; segmentation with bare names; macro averages over 42
    labels with absent labels as 0 (``absent=zero``, ``include_void``); every voxel (no
    subsampling) and raw embeddings.
    """
    if name == "paper":
        base = EvalOptions()
    elif name == "reference":
        base = EvalOptions(preset="reference", queries="mpcat40+void", templates="vlmaps",
                           segmentation_templates="none",
                           negatives="labels", postprocess="topdown", absent="zero", include_void=True,
                           subsample=None, normalise=False, w2_mean_term="norm")
    else:
        raise LSMError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}", field="preset")
    opts = replace(base, **{k: v for k, v in overrides.items() if v is not None})
    _validate(opts)
    return opts


def _validate(o: EvalOptions) -> None:
    bad = [m for m in o.modes if m not in MODES]
    if bad or not o.modes:
        raise LSMError(f"unknown mode {', '.join(bad) or '(none)'}; expected some of {', '.join(MODES)}", field="modes")
    if o.negatives not in ("other", "labels"):
        raise LSMError(f"unknown negatives {o.negatives!r}; expected other or labels", field="negatives")
    if o.postprocess not in ("3d", "topdown", "none"):
        raise LSMError(f"unknown postprocess {o.postprocess!r}; expected 3d, topdown or none", field="postprocess")
    if o.absent not in ("skip", "zero"):
        raise LSMError(f"unknown absent policy {o.absent!r}; expected skip or zero", field="absent")
    if o.w2_mean_term not in ("squared", "norm"):
        raise LSMError(f"unknown w2_mean_term {o.w2_mean_term!r}; expected squared or norm", field="w2_mean_term")
    if o.subsample is not None and not (0 < o.subsample <= 1):
        raise LSMError(f"subsample ratio must be in (0, 1], got {o.subsample}", field="subsample")
    if not all(r > 0 and math.isfinite(r) for r in o.resolutions):
        raise LSMError(f"resolutions must be positive cell sizes in metres, got {list(o.resolutions)}",
                       field="resolutions")
    if not math.isfinite(o.threshold):
        raise LSMError("threshold must be a finite number", field="threshold")
    from .labels import get_templates

    get_templates(o.templates)
    if o.segmentation_templates is not None:
        get_templates(o.segmentation_templates)


def label_queries(ls: LabelSet, include_void: bool = False) -> tuple[Query, ...]:
    """One query per label of ``ls`` (1..40 for mpcat40; with ``include_void`` also 0 and 41)."""
    ids = list(range(len(ls))) if include_void else ls.query_ids
    return tuple(Query(ls.names[i], (i,)) for i in ids)


def load_queries(path: str | Path, ls: LabelSet) -> tuple[Query, ...]:
    """Read a query file: one query per line, ``text`` or ``text: label, label, ...``.

    A bare ``text`` must be a label name (its ground truth is that label); with ``:`` the labels
    after it are the ground truth (e.g. ``place to sit: chair, sofa, stool, seating``). Blank
    lines and lines starting with ``#`` are ignored.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise LSMError(f"cannot read the query file ({e.__class__.__name__}: {e})", path=p, field="queries") from None
    out = []
    for k, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        q, sep, gt = line.partition(":")
        q = q.strip()
        if not q:
            raise LSMError(f"line {k}: empty query text", path=p, field="queries")
        if sep:
            names = [g.strip() for g in gt.split(",") if g.strip()]
            if not names:
                raise LSMError(f"line {k}: no ground-truth labels after ':'", path=p, field="queries")
            ids = []
            for g in names:
                i = ls.find(g)
                if i is None:
                    raise LSMError(f"line {k}: unknown label {g!r}; expected {ls.name} names", path=p, field="queries")
                ids.append(i)
        else:
            i = ls.find(q)
            if i is None:
                raise LSMError(f"line {k}: {q!r} is not a {ls.name} label; give its ground truth as "
                               f"'{q}: label, label'", path=p, field="queries")
            ids = [i]
        out.append(Query(q, tuple(dict.fromkeys(ids))))
    if not out:
        raise LSMError("the query file has no queries", path=p, field="queries")
    return tuple(out)


# ============================================================================================ result

COLUMNS = {
    "queryability": ["map", "method", "encoder", "cell_size", "mode", "query", "n_true", "n_pred", "tp", "fp", "fn",
                     "tn", "precision", "recall", "f1", "iou", "ap", "best_threshold", "best_f1", "otsu_threshold",
                     "otsu_f1"],
    "queryability_summary": ["method", "encoder", "mode", "n_maps", "n_rows", "n_absent", "f1", "precision", "recall",
                             "iou", "micro_f1", "micro_precision", "micro_recall", "micro_iou", "n_nan_f1",
                             "n_nan_precision", "n_nan_recall", "n_nan_iou", "tp", "fp", "fn", "mean_ap",
                             "mean_best_f1"],
    "intra": ["map", "method", "encoder", "label", "n", "n_sampled", "d_label", "d_map", "ratio"],
    "inter_pairs": ["method", "encoder", "map_a", "label_a", "n_a", "map_b", "label_b", "n_b", "w2", "matching"],
    "inter_summary": ["kind", "method", "encoder", "label", "rank", "n_sets", "n_skipped_sets", "n_voxels", "n_pairs",
                      "n_matching", "n_non_matching", "median_matching", "median_non_matching", "ratio", "H", "p",
                      "n_labels", "n_above_one", "mean_intra_ratio"],
    "resolution": ["method", "encoder", "cell_size", "mode", "n_maps", "n_voxels", "map_bits", "map_gb", "n_rows", "f1",
                   "precision", "recall", "iou", "micro_f1", "micro_precision", "micro_recall", "micro_iou",
                   "n_nan_f1", "mean_ap"],
}
FILES = {"queryability": "queryability.csv", "queryability_summary": "queryability_summary.csv",
         "intra": "intra.csv", "inter_pairs": "inter_pairs.csv.gz", "inter_summary": "inter_summary.csv",
         "resolution": "resolution.csv"}


@dataclass
class EvalResult:
    """Tables of one evaluation run (see :data:`COLUMNS` for each table's columns).

    - ``queryability``: one row per (map, mode, query) at the maps' own cell size.
    - ``queryability_summary``: Table I, one row per (method, encoder, mode): macro and micro.
    - ``per_map`` / ``per_class``: the same aggregation per (map, mode) / (method, encoder, mode, query).
    - ``intra``: one row per (map, label); ``inter_pairs``: columnar, one entry per W2 pair;
      ``inter_summary``: ``kind`` = ``method`` rows (median matching / non-matching, ratio, count of
      intra ratios above 1) and ``label`` rows (Kruskal-Wallis H, p, rank by H).
    - ``resolution``: one row per (method, encoder, cell size, mode).
    - ``maps``: a summary of each map; ``skipped``: what could not be computed and why.
    """

    options: EvalOptions
    maps: list[dict]
    queryability: list[dict]
    queryability_summary: list[dict]
    per_map: list[dict]
    per_class: list[dict]
    intra: list[dict]
    inter_pairs: dict[str, np.ndarray]
    inter_summary: list[dict]
    resolution: list[dict]
    skipped: list[str] = field(default_factory=list)
    versions: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    encoders: dict = field(default_factory=dict)

    @property
    def simulated(self) -> bool:
        """True when any evaluated map is simulated (every page and file says so)."""
        return any(m.get("simulated") for m in self.maps)

    @property
    def groups(self) -> list[tuple[str, str]]:
        return list(dict.fromkeys((m["method"], m["encoder"]) for m in self.maps))

    def table(self, name: str) -> list[dict]:
        if name == "inter_pairs":
            cols = COLUMNS["inter_pairs"]
            return [dict(zip(cols, vals)) for vals in zip(*(self.inter_pairs[c].tolist() for c in cols))]
        return getattr(self, name)


def versions() -> dict:
    import scipy
    import torch

    return {"lsm_inspector": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "torch": torch.__version__, "platform": platform.platform()}


# ============================================================================================ per map


def _map_names(maps: Sequence[LatentMap]) -> list[str]:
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


def _query_rows(m: LatentMap, name: str, queries: Sequence[Query], enc, opts: EvalOptions, force: bool,
                tick: Callable[[float], None]) -> list[dict]:
    """Queryability rows of one map at its own cell size, every mode and query."""
    from .query import PostProcess, label_candidates, run_query, segment, truth_mask

    ls = m.label_set
    lprime = set(label_candidates(m)[0])
    seg_tpl = opts.segmentation_templates or opts.templates
    pp = PostProcess(where=opts.postprocess)
    rows = []
    pred = None
    if "segmentation" in opts.modes and any(len(q.labels) and q.text and ls.find(q.text) in lprime for q in queries):
        pred = segment(m, enc, templates=seg_tpl, force_encoder=force)
    base = {"map": name, "method": m.meta.method, "encoder": m.meta.encoder, "cell_size": m.cell_size}
    for qi, q in enumerate(queries):
        truth, ev = truth_mask(m, list(q.labels), include_void=opts.include_void)
        thr = run_query(m, q.text, enc, mode="threshold", templates=opts.templates, threshold=opts.threshold,
                        force_encoder=force)
        tf = threshold_free(thr.scores, truth, ev, bins=opts.otsu_bins)
        n_true = int(truth.sum())
        for mode in opts.modes:
            if mode == "threshold":
                mask = thr.mask
            elif mode == "segmentation":
                lab = ls.find(q.text)
                if pred is not None and lab in lprime:
                    mask = pred == lab
                else:
                    mask = run_query(m, q.text, enc, mode="segmentation", templates=seg_tpl,
                                     force_encoder=force).mask
            elif mode == "vlmaps":
                mask = run_query(m, q.text, enc, mode="vlmaps", templates=opts.templates, negatives=opts.negatives,
                                 postprocess_opts=pp, force_encoder=force).mask
            else:
                mask = run_query(m, q.text, enc, mode=mode, templates=opts.templates, force_encoder=force).mask
            c = confusion_counts(mask, truth, ev)
            rows.append({**base, "mode": mode, "query": q.text, "n_true": n_true, "n_pred": int((mask & ev).sum()),
                         **c, **ratios(c["tp"], c["fp"], c["fn"]), **tf})
        tick((qi + 1) / len(queries))
    return rows


def _intra_and_fits(m: LatentMap, name: str, opts: EvalOptions):
    """Intra rows and Gaussian fits of the (subsampled) label sets of one map."""
    ls = m.label_set
    samples = subsample_labels(m.labels, ratio=opts.subsample, minimum=opts.subsample_min, seed=opts.seed)
    rows = intra_map(m.features, m.labels, samples=samples, normalise=opts.normalise)
    base = {"map": name, "method": m.meta.method, "encoder": m.meta.encoder}
    intra = [{**base, **r, "label": ls.names[r["label"]]} for r in rows]
    fits, skipped = [], []
    for lab, idx in samples.items():
        if len(idx) < 2:
            skipped.append((lab, len(idx)))
            continue
        X = np.asarray(m.features[idx], dtype=np.float64)
        if opts.normalise:
            nrm = np.linalg.norm(X, axis=1, keepdims=True)
            X = np.where(nrm > 0, X / np.maximum(nrm, 1e-300), X)
        fits.append((lab, len(idx), fit_gaussian(X)))
    return intra, fits, skipped


def _one_map(k: int, m: LatentMap, name: str, queries, enc, opts: EvalOptions, force: bool, tick) -> dict:
    out: dict[str, Any] = {"skipped": []}
    t0 = time.perf_counter()
    out["query_rows"] = _query_rows(m, name, queries, enc, opts, force, lambda f: tick(0.5 * f))
    t1 = time.perf_counter()
    out["intra"], out["fits"], sk = _intra_and_fits(m, name, opts)
    for lab, n in sk:
        out["skipped"].append(f"{name}: label {m.label_set.names[lab]} has {n} sampled voxel(s); "
                              f"a Gaussian fit needs 2 (set skipped)")
    tick(0.65)
    t2 = time.perf_counter()
    res_rows = []
    sizes = [r for r in opts.resolutions if abs(r - m.cell_size) > 1e-9 * m.cell_size]
    native = {"cell_size": m.cell_size, "n_voxels": m.n, "map_bits": map_bits(m), "rows": out["query_rows"]}
    res_rows.append(native)
    for si, r in enumerate(sizes):
        try:
            cell_factor(m, r)
        except LSMError:
            out["skipped"].append(f"{name}: resolution {r:g} m is not an integer multiple of the map's "
                                  f"{m.cell_size:g} m (skipped)")
            continue
        mv = revoxelise(m, r)
        rows = _query_rows(mv, name, queries, enc, opts, force,
                           lambda f, si=si: tick(0.65 + 0.35 * (si + f) / max(1, len(sizes))))
        res_rows.append({"cell_size": float(r), "n_voxels": mv.n, "map_bits": map_bits(mv), "rows": rows})
    out["resolution"] = res_rows
    out["time"] = {"queries": t1 - t0, "distinctness_sets": t2 - t1, "resolution": time.perf_counter() - t2}
    tick(1.0)
    return out


# ============================================================================================ evaluate


def evaluate(maps: Sequence[LatentMap], *, options: EvalOptions | None = None, preset: str | None = None,
             modes: Sequence[str] | None = None, queries: str | Sequence[Query] | None = None,
             templates: str | None = None, subsample: float | None | str = "default", seed: int | None = None,
             resolutions: Sequence[float] | None = None, encoder=None, force_encoder: bool = False, jobs: int = 1,
             progress: Progress = None, **kw) -> EvalResult:
    """Evaluate ``maps`` (each with ground-truth labels) and return every table of an eval run.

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
    from .metrics.distinctness import torch_threads

    with torch_threads(1):
        return _evaluate(maps, options=options, preset=preset, modes=modes, queries=queries, templates=templates,
                         subsample=subsample, seed=seed, resolutions=resolutions, encoder=encoder,
                         force_encoder=force_encoder, jobs=jobs, progress=progress, **kw)


def _evaluate(maps, *, options, preset, modes, queries, templates, subsample, seed, resolutions, encoder,
              force_encoder, jobs, progress, **kw) -> EvalResult:
    t_start = time.perf_counter()
    if not maps:
        raise LSMError("no maps to evaluate", field="maps")
    over = dict(kw)
    if modes is not None:
        over["modes"] = tuple(modes)
    if queries is not None:
        over["queries"] = queries if isinstance(queries, str) else tuple(queries)
    if templates is not None:
        over["templates"] = templates
    if seed is not None:
        over["seed"] = int(seed)
    if resolutions is not None:
        over["resolutions"] = tuple(float(r) for r in resolutions)
    if options is None:
        opts = make_options(preset or "paper", **over)
        if subsample != "default":
            opts = replace(opts, subsample=subsample)
    else:
        if preset is not None and preset != options.preset:
            raise LSMError(f"options are of preset {options.preset!r} but preset {preset!r} was asked", field="preset")
        opts = replace(options, **over)
        if subsample != "default":
            opts = replace(opts, subsample=subsample)
    _validate(opts)
    jobs = max(1, int(jobs))

    def report(frac: float, msg: str) -> None:
        if progress is not None and progress(min(1.0, max(0.0, frac)), msg) is False:
            raise Cancelled("evaluation cancelled")

    # ---- checks and encoders
    label_sets = {m.meta.label_set for m in maps}
    if len(label_sets) > 1:
        raise LSMError(f"maps use different label sets ({', '.join(sorted(label_sets))}); evaluate them separately",
                       field="label_set")
    for m in maps:
        if m.labels is None:
            raise LSMError("the map has no ground-truth labels; an evaluation needs them", path=m.path, field="labels")
    ls = maps[0].label_set
    if isinstance(opts.queries, str):
        if opts.queries not in QUERY_SETS:
            raise LSMError(f"unknown query set {opts.queries!r}; expected {' or '.join(QUERY_SETS)} or a list of "
                           f"queries", field="queries")
        qs = label_queries(ls, include_void=opts.queries.endswith("+void"))
    else:
        qs = tuple(opts.queries)
        if not qs:
            raise LSMError("empty query list", field="queries")
    from .encoders import check_compatible, resolve_encoder

    encs = []
    for m in maps:
        if encoder is None or isinstance(encoder, str):
            encs.append(resolve_encoder(m, encoder, force=force_encoder))
        else:
            check_compatible(m.meta.encoder, m.dim, encoder, force=force_encoder, map_name=str(m.path or m.name))
            encs.append(encoder)
    names = _map_names(maps)
    report(0.0, "starting")

    # ---- per map (queries, intra, fits, resolution sweep): 70 % of the bar
    fractions = [0.0] * len(maps)
    import threading

    lock = threading.Lock()

    def tick_for(k):
        def tick(f):
            with lock:
                fractions[k] = f
                tot = sum(fractions) / len(maps)
            report(0.7 * tot, f"{names[k]}")
        return tick

    per: list[dict | None] = [None] * len(maps)
    if jobs == 1 or len(maps) == 1:
        for k, m in enumerate(maps):
            per[k] = _one_map(k, m, names[k], qs, encs[k], opts, force_encoder, tick_for(k))
    else:
        import torch

        with ThreadPoolExecutor(max_workers=min(jobs, len(maps)), thread_name_prefix="lsm-eval",
                                initializer=torch.set_num_threads, initargs=(1,)) as ex:
            futs = [ex.submit(_one_map, k, m, names[k], qs, encs[k], opts, force_encoder, tick_for(k))
                    for k, m in enumerate(maps)]
            try:
                for k, f in enumerate(futs):
                    per[k] = f.result()
            except BaseException:
                for f in futs:
                    f.cancel()
                raise
    skipped = [s for p in per for s in p["skipped"]]
    t_maps = time.perf_counter()

    # ---- queryability tables
    qrows = [r for p in per for r in p["query_rows"]]
    absent = opts.absent
    summary = aggregate_by(qrows, ["method", "encoder", "mode"], absent=absent, extra_means=["ap", "best_f1"])
    n_maps = {}
    for r in qrows:
        n_maps.setdefault((r["method"], r["encoder"], r["mode"]), set()).add(r["map"])
    for s in summary:
        s["n_maps"] = len(n_maps[(s["method"], s["encoder"], s["mode"])])
    per_map = aggregate_by(qrows, ["map", "method", "encoder", "mode"], absent=absent, extra_means=["ap"])
    per_class = aggregate_by(qrows, ["method", "encoder", "mode", "query"], absent=absent, extra_means=["ap"])

    # ---- resolution table
    res_acc: dict[tuple, dict] = {}
    for p in per:
        for lvl in p["resolution"]:
            for mode in opts.modes:
                rows = [r for r in lvl["rows"] if r["mode"] == mode]
                if not rows:
                    continue
                key = (rows[0]["method"], rows[0]["encoder"], round(lvl["cell_size"], 9), mode)
                a = res_acc.setdefault(key, {"rows": [], "n_voxels": [], "bits": []})
                a["rows"].extend(rows)
                a["n_voxels"].append(lvl["n_voxels"])
                a["bits"].append(lvl["map_bits"])
    resolution = []
    order = sorted(res_acc, key=lambda k: (k[0], k[1], k[3], k[2]))  # method, encoder, mode, cell size
    for method, enc_id, cs, mode in order:
        a = res_acc[(method, enc_id, cs, mode)]
        agg = aggregate_by(a["rows"], ["method"], absent=absent, extra_means=["ap"])[0]
        bits = float(np.mean(a["bits"]))
        resolution.append({"method": method, "encoder": enc_id, "cell_size": cs, "mode": mode,
                           "n_maps": len(a["n_voxels"]), "n_voxels": float(np.mean(a["n_voxels"])),
                           "map_bits": bits, "map_gb": bits / 1e9,
                           **{k: agg[k] for k in ("n_rows", "f1", "precision", "recall", "iou", "micro_f1",
                                                  "micro_precision", "micro_recall", "micro_iou", "n_nan_f1",
                                                  "mean_ap")}})
    report(0.7, "distinctness: W2 pairs")

    # ---- intra + inter per (method, encoder) group
    intra = [r for p in per for r in p["intra"]]
    groups: dict[tuple[str, str], list[int]] = {}
    for k, m in enumerate(maps):
        groups.setdefault((m.meta.method, m.meta.encoder), []).append(k)
    pair_cols: dict[str, list] = {c: [] for c in COLUMNS["inter_pairs"]}
    inter_summary = []
    n_groups = len(groups)
    t_w2 = 0.0
    for gi, ((method, enc_id), ks) in enumerate(groups.items()):
        sets = [(k, lab, n, f) for k in ks for (lab, n, f) in per[k]["fits"]]
        n_skipped = sum(1 for k in ks for s in per[k]["skipped"] if "Gaussian fit" in s)
        if len(ks) >= 2 and sets:
            t = time.perf_counter()
            sub = lambda f, msg, gi=gi: report(0.7 + 0.25 * (gi + f) / n_groups, f"{method}: {msg}")
            I, J, W = all_pairs_w2([s[3] for s in sets], [s[0] for s in sets], mean_term=opts.w2_mean_term,
                                   jobs=jobs, progress=sub)
            t_w2 += time.perf_counter() - t
        else:
            I = J = np.zeros(0, np.int64)
            W = np.zeros(0)
        la = np.array([sets[i][1] for i in I], np.int64)
        lb = np.array([sets[j][1] for j in J], np.int64)
        match = la == lb
        pair_cols["method"].extend([method] * len(W))
        pair_cols["encoder"].extend([enc_id] * len(W))
        pair_cols["map_a"].extend(names[sets[i][0]] for i in I)
        pair_cols["label_a"].extend(ls.names[x] for x in la)
        pair_cols["n_a"].extend(sets[i][2] for i in I)
        pair_cols["map_b"].extend(names[sets[j][0]] for j in J)
        pair_cols["label_b"].extend(ls.names[x] for x in lb)
        pair_cols["n_b"].extend(sets[j][2] for j in J)
        pair_cols["w2"].extend(W.tolist())
        pair_cols["matching"].extend(match.tolist())
        sep = separation(W, match)
        ratios_g = [r["ratio"] for r in intra if r["method"] == method and r["encoder"] == enc_id]
        finite = [x for x in ratios_g if not math.isnan(x)]
        inter_summary.append({"kind": "method", "method": method, "encoder": enc_id, "label": "", "rank": None,
                              "n_sets": len(sets), "n_skipped_sets": n_skipped, "n_voxels": None,
                              "n_pairs": len(W), **sep, "H": None, "p": None, "n_labels": len(ratios_g),
                              "n_above_one": count_above_one(ratios_g),
                              "mean_intra_ratio": float(np.mean(finite)) if finite else math.nan})
        present = sorted({s[1] for s in sets})
        counts = np.zeros(len(ls), np.int64)
        for k in ks:
            counts += np.bincount(maps[k].labels.astype(np.int64), minlength=len(ls))
        for r in label_kruskal(la, lb, W, labels=present):
            mm, mn = r["median_matching"], r["median_non_matching"]
            inter_summary.append({"kind": "label", "method": method, "encoder": enc_id, "label": ls.names[r["label"]],
                                  "rank": r["rank"], "n_sets": sum(1 for s in sets if s[1] == r["label"]),
                                  "n_skipped_sets": None, "n_voxels": int(counts[r["label"]]),
                                  "n_pairs": r["n_matching"] + r["n_non_matching"], "n_matching": r["n_matching"],
                                  "n_non_matching": r["n_non_matching"], "median_matching": mm,
                                  "median_non_matching": mn, "ratio": mn / mm if mm > 0 else math.nan,
                                  "H": r["H"], "p": r["p"], "n_labels": None, "n_above_one": None,
                                  "mean_intra_ratio": None})
        if len(ks) < 2:
            skipped.append(f"{method} / {enc_id}: only one map, so no inter-map W2 pairs")
    inter_pairs = {c: np.asarray(v) for c, v in pair_cols.items()}
    if not len(inter_pairs["w2"]):
        inter_pairs = {c: np.asarray([], dtype=object if c in ("method", "encoder", "map_a", "map_b", "label_a",
                                                               "label_b") else np.float64)
                       for c in COLUMNS["inter_pairs"]}
    report(0.97, "tables")

    map_info = []
    for k, m in enumerate(maps):
        map_info.append({"map": names[k], "path": str(m.path) if m.path else None, "scene": m.meta.scene,
                         "method": m.meta.method, "encoder": m.meta.encoder, "dim": m.dim, "cell_size": m.cell_size,
                         "n_voxels": m.n, "map_bits": map_bits(m), "dtype": str(m.features.dtype),
                         "simulated": bool(m.meta.simulated), "query_encoder": encs[k].id})
    timings = {"maps": t_maps - t_start, "w2": t_w2, "total": time.perf_counter() - t_start,
               "per_map": {names[k]: p["time"] for k, p in enumerate(per)}}
    report(1.0, "done")
    return EvalResult(opts, map_info, qrows, summary, per_map, per_class, intra, inter_pairs, inter_summary,
                      resolution, skipped, versions(), timings, {names[k]: encs[k].id for k in range(len(maps))})


# ============================================================================================ writing


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        return repr(v)
    return str(v)


def _csv_text(rows: Sequence[dict], cols: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in cols])
    return buf.getvalue()


def _pairs_csv(pairs: dict[str, np.ndarray]) -> str:
    cols = COLUMNS["inter_pairs"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    cols_vals = [pairs[c].tolist() for c in cols]
    for vals in zip(*cols_vals):
        w.writerow([_cell(v) for v in vals])
    return buf.getvalue()


def _json_clean(x):
    if isinstance(x, dict):
        return {str(k): _json_clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json_clean(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def summary_dict(result: EvalResult) -> dict:
    """Everything of a run in one JSON-able object (NaN -> null)."""
    return _json_clean({
        "simulated": result.simulated,
        "note": ("SIMULATED maps: numbers describe the simulated benchmark, not real scans"
                 if result.simulated else None),
        "versions": result.versions,
        "options": result.options.to_dict(),
        "encoders": result.encoders,
        "maps": result.maps,
        "columns": COLUMNS,
        "queryability": result.queryability,
        "queryability_summary": result.queryability_summary,
        "per_map": result.per_map,
        "per_class": result.per_class,
        "intra": result.intra,
        "inter_pairs": {c: result.inter_pairs[c] for c in COLUMNS["inter_pairs"]},
        "inter_summary": result.inter_summary,
        "resolution": result.resolution,
        "skipped": result.skipped,
        "timings": result.timings,
    })


def write_results(result: EvalResult, out_dir: str | Path) -> list[Path]:
    """Write the tables of :data:`FILES` and ``summary.json`` into ``out_dir``; returns the paths.

    Every file is written under a temporary name and renamed, so an interruption never leaves a
    partial file under a real name.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise LSMError("expected a directory for the results", path=out, field="--out")
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, fname in FILES.items():
        target = out / fname
        if name == "inter_pairs":
            data = _pairs_csv(result.inter_pairs).encode("utf-8")
            with atomic_path(target) as tmp:
                with open(tmp, "wb") as fh, gzip.GzipFile(filename="", mode="wb", fileobj=fh, mtime=0) as gz:
                    gz.write(data)
        else:
            with atomic_path(target) as tmp:
                tmp.write_text(_csv_text(getattr(result, name), COLUMNS[name]), encoding="utf-8")
        written.append(target)
    target = out / "summary.json"
    with atomic_path(target) as tmp:
        tmp.write_text(json.dumps(summary_dict(result), indent=1, allow_nan=False), encoding="utf-8")
    written.append(target)
    return written


def read_table(path: str | Path) -> list[dict]:
    """Read one of the CSV tables back (``.csv`` or ``.csv.gz``); values stay strings."""
    p = Path(path)
    opener = gzip.open if p.name.endswith(".gz") else open
    with opener(p, "rt", encoding="utf-8", newline="") as fh:
        return list(csv.DictReader(fh))


def staged_output(out_dir: str | Path):
    """A context manager giving a temporary folder beside ``out_dir``; on success its files are
    moved into ``out_dir`` (each rename atomic) and the folder removed; on any error or Ctrl-C
    the folder is removed and ``out_dir`` is untouched."""
    import contextlib
    import os

    @contextlib.contextmanager
    def cm():
        out = Path(out_dir)
        if out.exists() and not out.is_dir():
            raise LSMError("expected a directory for the results", path=out, field="--out")
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
        try:
            yield tmp
            out.mkdir(parents=True, exist_ok=True)
            for src in sorted(tmp.rglob("*")):
                if src.is_dir():
                    (out / src.relative_to(tmp)).mkdir(parents=True, exist_ok=True)
            umask = os.umask(0)
            os.umask(umask)
            for src in sorted(tmp.rglob("*")):
                if src.is_file():
                    os.chmod(src, 0o666 & ~umask)  # temporary files are private; results are not
                    os.replace(src, out / src.relative_to(tmp))
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return cm()
