"""One in-process application state shared by the FastAPI server and the viser viewer.

Everything here can be touched from three kinds of threads at once: FastAPI's worker threads
(routes run heavy work off the event loop), viser's callback thread pool (clicks, box selects,
camera updates) and background jobs (encoder loading, per-class tables, the eval run). All
mutable state is guarded by ``AppState.lock`` (re-entrant); long computations are done outside
it where possible and their results swapped in under it.

Nothing in this module knows about HTTP: routes translate requests into the typed calls below,
and every user-facing problem is a ``backend.errors.LSMError``.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import math
import re
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from backend.encoders import embed_texts, get_encoder, check_compatible
from backend.errors import LSMError
from backend.io import find_maps, read_map
from backend.labels import UNLABELED, VOID, get_label_set
from backend.latent_map import LatentMap
from backend.query import MODES, DEFAULT_RELEVANCY_NEGATIVES, PostProcess, default_truth, run_query, truth_mask

from app import viewer as vw
from app.server import stats

MAP_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")
SLOTS = ("main", "compare")


# =============================================================================================
# maps

@dataclass(frozen=True)
class MapInfo:
    """What the map picker shows, read from the file's attributes without loading features."""

    id: str
    path: str
    scene: str
    method: str
    encoder: str
    cell_size: float
    n_voxels: int
    dim: int
    dtype: str
    simulated: bool
    has_labels: bool
    label_set: str = "mpcat40"

    @property
    def title(self) -> str:
        return f"{self.scene} / {self.method} / {self.encoder} / {self.cell_size:g} m / {self.n_voxels:,} voxels"

    def as_dict(self) -> dict:
        return {**self.__dict__, "title": self.title, "name": f"{self.scene}/{self.method}/{self.cell_size:g}m"}


def _attr(h, name, default=None):
    v = h.attrs.get(name, default)
    return v.decode() if isinstance(v, bytes) else v


def peek_map(path: Path, map_id: str) -> MapInfo:
    """Read a native map's attributes and dataset shapes (no feature data)."""
    import h5py

    try:
        with h5py.File(path, "r") as h:
            if _attr(h, "format") != "lsm-inspector-map" or "features" not in h or "indices" not in h:
                raise LSMError("not an LSM Inspector map (attribute 'format' missing or wrong)", path=path)
            f = h["features"]
            return MapInfo(
                id=map_id, path=str(path), scene=str(_attr(h, "scene", path.name.removesuffix(".lsm.h5"))),
                method=str(_attr(h, "method", "unknown")), encoder=str(_attr(h, "encoder", "unknown")),
                cell_size=float(_attr(h, "cell_size", math.nan)), n_voxels=int(f.shape[0]), dim=int(f.shape[1]),
                dtype=str(f.dtype), simulated=bool(_attr(h, "simulated", False)), has_labels="labels" in h,
                label_set=str(_attr(h, "label_set", "mpcat40")))
    except LSMError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as e:
        raise LSMError(f"not a readable map ({e.__class__.__name__}: {e})", path=path) from None


def _map_id(path: Path, taken: set[str]) -> str:
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", path.name.removesuffix(".lsm.h5")).strip("._-") or "map"
    base = base[:120]
    cand, k = base, 2
    while cand in taken:
        cand, k = f"{base}-{k}", k + 1
    return cand


def check_name(name: str, *, field: str = "name") -> str:
    """A file name chosen by the user: letters, digits, '.', '_', '-'; no paths, no '..'."""
    if not isinstance(name, str) or not NAME_RE.match(name) or ".." in name:
        raise LSMError(f"invalid name {name!r}: use 1-100 letters, digits, '.', '_' or '-' "
                       f"(no '/', no '..')", field=field)
    return name


# =============================================================================================
# events (server-sent to the page)

class EventBus:
    """Fan-out of small JSON events to every open page (thread-safe publish)."""

    def __init__(self) -> None:
        self._subs: list[tuple[asyncio.AbstractEventLoop, asyncio.Queue]] = []
        self._lock = threading.Lock()
        self.seq = 0
        self.last: dict[str, dict] = {}

    def subscribe(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(maxsize=256)
        with self._lock:
            self._subs.append((asyncio.get_running_loop(), q))
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        with self._lock:
            self._subs = [(lp, s) for lp, s in self._subs if s is not q]

    def publish(self, kind: str, data: dict) -> None:
        with self._lock:
            self.seq += 1
            ev = {"type": kind, "seq": self.seq, "data": stats.clean(data)}
            self.last[kind] = ev
            subs = list(self._subs)
        for loop, q in subs:
            try:
                loop.call_soon_threadsafe(_put, q, ev)
            except RuntimeError:  # loop closed
                pass


def _put(q: asyncio.Queue, ev: dict) -> None:
    if q.full():
        try:
            q.get_nowait()
        except asyncio.QueueEmpty:
            pass
    q.put_nowait(ev)


# =============================================================================================
# query parameters and per-slot results

@dataclass
class QueryParams:
    """Everything that defines a query on the page (and in the share link)."""

    text: str
    mode: str = "vlmaps"
    templates: str = "none"
    threshold: float = 0.25
    negatives: str = "other"
    postprocess: str = "3d"
    closing: bool = True
    blur: bool = True
    thr: bool = True
    dilation: bool = True
    relevancy_negatives: tuple[str, ...] = DEFAULT_RELEVANCY_NEGATIVES
    temperature: float = 0.1
    cutoff: float = 0.5
    gt_mode: str = "auto"  # auto | labels | none
    gt_labels: tuple[str, ...] = ()
    include_void: bool = False

    def kwargs(self, force_encoder: bool) -> dict:
        pp = PostProcess(where=self.postprocess, closing=self.closing, blur=self.blur, threshold=self.thr,
                         dilation=self.dilation)
        return dict(mode=self.mode, templates=self.templates, threshold=self.threshold, negatives=self.negatives,
                    postprocess_opts=pp, relevancy_negatives=list(self.relevancy_negatives),
                    temperature=self.temperature, cutoff=self.cutoff, force_encoder=force_encoder)

    def options_key(self) -> tuple:
        """Key of the options that change per-class results (everything but the text and GT)."""
        return (self.mode, self.templates, round(self.threshold, 6), self.negatives, self.postprocess, self.closing,
                self.blur, self.thr, self.dilation, tuple(self.relevancy_negatives), self.temperature,
                self.cutoff, self.include_void)

    def validate(self) -> None:
        if self.mode not in MODES:
            raise LSMError(f"unknown mode {self.mode!r}; expected one of {', '.join(MODES)}", field="mode")
        if self.gt_mode not in ("auto", "labels", "none"):
            raise LSMError(f"unknown ground-truth mode {self.gt_mode!r}; expected auto, labels or none",
                           field="gt_mode")
        if self.gt_mode == "labels" and not self.gt_labels:
            raise LSMError("ground truth 'labels' needs at least one label", field="gt_labels")
        for name in ("threshold", "temperature", "cutoff"):
            if not math.isfinite(getattr(self, name)):
                raise LSMError(f"{name} must be a finite number", field=name)


@dataclass
class SlotState:
    """The current query's result on one shown map."""

    map_id: str
    result: Any = None  # backend.query.QueryResult
    cosine: np.ndarray | None = None
    tq: np.ndarray | None = None  # unit text embedding of the query (templates applied)
    truth: np.ndarray | None = None
    evaluated: np.ndarray | None = None
    gt_ids: list[int] | None = None
    metrics: dict | None = None
    timing: dict = field(default_factory=dict)


# =============================================================================================
# background jobs

class Job:
    """A background computation with a progress fraction, shown by the page."""

    def __init__(self, name: str, func: Callable[[Callable[[float, str], None]], Any], bus: EventBus) -> None:
        self.name = name
        self.status = "running"
        self.progress = 0.0
        self.message = "starting"
        self.result: Any = None
        self.error: str | None = None
        self.started = time.time()
        self.finished: float | None = None
        self._bus = bus
        self._func = func
        self._thread = threading.Thread(target=self._run, name=f"lsm-job-{name}", daemon=True)
        self._thread.start()

    def _progress(self, fraction: float, message: str = "") -> None:
        self.progress = float(max(0.0, min(1.0, fraction)))
        self.message = message
        self._bus.publish("job", self.as_dict())

    def _run(self) -> None:
        try:
            self.result = self._func(self._progress)
            self.status, self.progress, self.message = "done", 1.0, "done"
        except LSMError as e:
            self.status, self.error = "error", str(e)
        except Exception as e:  # noqa: BLE001 - reported to the page, never crashes the server
            self.status, self.error = "error", f"{e.__class__.__name__}: {e}"
        self.finished = time.time()
        self._bus.publish("job", self.as_dict())

    def wait(self, timeout: float | None = None) -> bool:
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def as_dict(self) -> dict:
        return {"name": self.name, "status": self.status, "progress": self.progress, "message": self.message,
                "error": self.error, "elapsed_s": (self.finished or time.time()) - self.started}


# =============================================================================================
# the state

class AppState:
    """Maps, encoders, the current view and query, caches and background jobs."""

    def __init__(self, paths: Sequence[str | Path], *, encoder_id: str | None = None, force_encoder: bool = False,
                 eval_dir: str | Path | None = None, export_dir: str | Path | None = None, max_loaded: int = 4,
                 viewer: "vw.Viewer | None" = None, eval_options: dict | None = None) -> None:
        self.lock = threading.RLock()
        self.events = EventBus()
        self.encoder_id = encoder_id
        self.force_encoder = bool(force_encoder)
        self.eval_dir = Path(eval_dir) if eval_dir else None
        self.eval_options = dict(eval_options or {})  # keyword arguments of backend.evaluation.evaluate
        self.export_dir = Path(export_dir) if export_dir else Path.cwd() / "exports"
        self.max_loaded = max(2, int(max_loaded))
        self.viewer = viewer
        self.started = time.time()

        self.infos: dict[str, MapInfo] = {}
        self.load_errors: list[str] = []
        files = find_maps(paths)
        for p in files:
            try:
                mid = _map_id(p, set(self.infos))
                self.infos[mid] = peek_map(p, mid)
            except LSMError as e:
                self.load_errors.append(str(e))
        if not self.infos:
            raise LSMError("none of the given files is a readable map: " + "; ".join(self.load_errors))

        self._maps: OrderedDict[str, LatentMap] = OrderedDict()
        self._map_locks: dict[str, threading.Lock] = {mid: threading.Lock() for mid in self.infos}
        self._encoders: dict[str, Any] = {}
        self._encoder_errors: dict[str, str] = {}
        self._encoder_events: dict[str, threading.Event] = {}
        self._label_emb: dict[tuple[str, str, str], np.ndarray] = {}

        # view
        first = next(iter(self.infos))
        self.main_id: str = first
        self.compare_id: str | None = None
        self.colour_by: str = "match"
        self.cut_mode: str = "auto"  # auto (hide the ceiling) | none | height
        self.cut_z: float | None = None
        self.score_range: str = "query"  # query | fixed
        self.fixed_range: tuple[float, float] = (0.0, 0.6)
        self.query: QueryParams | None = None
        self.slots: list[SlotState] = []
        self.last_pick: dict | None = None
        self.last_selection: dict | None = None
        self.camera: dict | None = None
        self._shown: tuple[str, str | None] | None = None
        self._legend: dict | None = None

        # caches and jobs
        self._class_jobs: OrderedDict[tuple, Job] = OrderedDict()
        self.eval_job: Job | None = None
        self.eval_result: dict | None = None
        self._eval_figs = None
        self.eval_process = None  # the child process of a background eval run
        self.closing = False

        if viewer is not None:
            self.attach_viewer(viewer)

    def attach_viewer(self, viewer: "vw.Viewer") -> None:
        """Use ``viewer`` for the 3D view: its clicks, box selections and cameras come here."""
        self.viewer = viewer
        viewer.on_click(self._on_click)
        viewer.on_rect_select(self._on_rect)
        viewer.on_camera(self._on_camera)

    # ------------------------------------------------------------------ start-up
    def start_encoders(self) -> None:
        """Start loading (in background threads) every text encoder the maps need."""
        for enc_id in sorted({self.encoder_id or i.encoder for i in self.infos.values()}):
            self._start_encoder(enc_id)

    def start_background(self) -> None:
        """Load the encoders the maps need and the first map, without blocking start-up."""
        self.start_encoders()
        threading.Thread(target=self._warm_first, daemon=True, name="lsm-warm").start()

    def _warm_first(self) -> None:
        try:
            self.show(self.main_id, None)
            # one throw-away query so the user's first one does not pay for first-call set-up
            m = self.get_map(self.main_id)
            enc = self.encoder_for(m)
            ls = m.label_set
            embed_texts(enc, [ls.names[i] for i in ls.query_ids] + ["other", *DEFAULT_RELEVANCY_NEGATIVES], "none")
            self._query(m, "wall", enc, QueryParams(text="wall"))
        except Exception as e:  # noqa: BLE001 - reported via /api/status
            self.load_errors.append(f"{self.main_id}: {e}")

    def _start_encoder(self, enc_id: str) -> threading.Event:
        with self.lock:
            ev = self._encoder_events.get(enc_id)
            if ev is not None:
                return ev
            ev = self._encoder_events[enc_id] = threading.Event()

        def load() -> None:
            try:
                enc = get_encoder(enc_id)
                embed_texts(enc, ["other"], "none")  # warm the model's first call
                with self.lock:
                    self._encoders[enc_id] = enc
            except LSMError as e:
                with self.lock:
                    self._encoder_errors[enc_id] = str(e)
            except Exception as e:  # noqa: BLE001
                with self.lock:
                    self._encoder_errors[enc_id] = f"{e.__class__.__name__}: {e}"
            finally:
                ev.set()
                self.events.publish("status", self.status())

        threading.Thread(target=load, daemon=True, name=f"lsm-encoder-{enc_id}").start()
        return ev

    def encoder_for(self, m: LatentMap, *, timeout: float = 120.0):
        enc_id = self.encoder_id or m.meta.encoder
        ev = self._start_encoder(enc_id)
        if not ev.wait(timeout):
            raise LSMError(f"the text encoder {enc_id!r} is still loading; try again in a moment", field="encoder",
                           status=503)
        with self.lock:
            if enc_id in self._encoder_errors:
                raise LSMError(self._encoder_errors[enc_id], field="encoder")
            enc = self._encoders[enc_id]
        check_compatible(m.meta.encoder, m.dim, enc, force=self.force_encoder, map_name=m.name)
        return enc

    def status(self) -> dict:
        with self.lock:
            encs = {k: ("ready" if k in self._encoders else "error" if k in self._encoder_errors else "loading")
                    for k in self._encoder_events}
            return {"encoders": encs, "encoder_errors": dict(self._encoder_errors),
                    "ready": bool(encs) and all(v == "ready" for v in encs.values()),
                    "maps_loaded": list(self._maps), "load_errors": list(self.load_errors),
                    "viewer_clients": self.viewer.n_clients if self.viewer else 0,
                    "uptime_s": time.time() - self.started}

    # ------------------------------------------------------------------ maps
    def info(self, map_id: str) -> MapInfo:
        if not isinstance(map_id, str) or not MAP_ID_RE.match(map_id) or map_id not in self.infos:
            raise LSMError(f"unknown map {map_id!r}; GET /api/maps lists the loaded maps", field="map_id", status=404)
        return self.infos[map_id]

    def get_map(self, map_id: str) -> LatentMap:
        info = self.info(map_id)
        with self.lock:
            m = self._maps.get(map_id)
            if m is not None:
                self._maps.move_to_end(map_id)
                return m
        with self._map_locks[map_id]:
            with self.lock:
                if map_id in self._maps:
                    return self._maps[map_id]
            m = read_map(info.path)
            _ = m.grid  # dense index, used by post-processing and lookups
            with self.lock:
                self._maps[map_id] = m
                keep = {self.main_id, self.compare_id, map_id}
                while len(self._maps) > self.max_loaded:
                    victim = next((k for k in self._maps if k not in keep), None)
                    if victim is None:
                        break
                    self._maps.pop(victim)
            return m

    def label_palette(self, m: LatentMap) -> np.ndarray:
        return m.label_set.colors_rgb()

    # ------------------------------------------------------------------ view
    def shown_maps(self) -> list[tuple[str, LatentMap]]:
        ids = [self.main_id] + ([self.compare_id] if self.compare_id else [])
        return [(i, self.get_map(i)) for i in ids]

    def show(self, main_id: str, compare_id: str | None = None) -> dict:
        """Show ``main_id`` (and ``compare_id`` beside it) in the viewer; re-run the current query."""
        self.info(main_id)
        if compare_id:
            self.info(compare_id)
            if compare_id == main_id:
                raise LSMError("the compare map must differ from the main map", field="compare_id")
        ms = [self.get_map(main_id)] + ([self.get_map(compare_id)] if compare_id else [])
        with self.lock:
            changed = self._shown != (main_id, compare_id)
            self.main_id, self.compare_id = main_id, compare_id or None
            self.last_pick = self.last_selection = None
            self.slots = [SlotState(i) for i in [main_id] + ([compare_id] if compare_id else [])]
            if self.viewer is not None and changed:
                names = [self.infos[i].as_dict()["name"] for i in [main_id] + ([compare_id] if compare_id else [])]
                cut = "auto" if self.cut_mode == "auto" else (None if self.cut_mode == "none" else self.cut_z)
                self.viewer.show(ms, names=names, colors=[self._base_colours(m) for m in ms], cut=cut)
                self._shown = (main_id, compare_id)
            q = self.query
        out = {"main_id": main_id, "compare_id": compare_id}
        if self.viewer is not None:
            out["cut"] = self.cut_state()
        if q is not None:
            out["query"] = self.run(q)
        else:
            out["legend"] = self.recolour()
        return out

    def set_cut(self, mode: str, z: float | None = None) -> dict:
        """Height cut of the 3D view: ``auto`` hides the ceiling, ``none`` shows all, ``height`` cuts at ``z``."""
        if mode not in ("auto", "none", "height"):
            raise LSMError(f"unknown cut mode {mode!r}; expected auto, none or height", field="mode")
        if mode == "height" and (z is None or not math.isfinite(z)):
            raise LSMError("a height cut needs a finite z (metres)", field="z")
        if self.viewer is None:
            raise LSMError("no viewer is running", status=409)
        with self.lock:
            self.cut_mode, self.cut_z = mode, (float(z) if mode == "height" else None)
            if mode == "auto":
                cut = vw.ceiling_cut(self.viewer.clouds)
            else:
                cut = self.cut_z
            self.viewer.set_cut(cut)
            self.viewer.clear_overlays()
            return self.cut_state()

    def cut_state(self) -> dict:
        zr = self.viewer.z_range() if self.viewer is not None else None
        return {"mode": self.cut_mode, "z": self.viewer.cut if self.viewer is not None else None,
                "z_min": zr[0] if zr else None, "z_max": zr[1] if zr else None,
                "auto_z": vw.ceiling_cut(self.viewer.clouds) if self.viewer is not None else None}

    def _base_colours(self, m: LatentMap) -> np.ndarray:
        return vw.colour_rgb(m.rgb, m.n) if m.rgb is not None else vw.colour_labels(m.labels, self.label_palette(m), m.n)

    # ------------------------------------------------------------------ queries
    def run(self, q: QueryParams, *, main_id: str | None = None) -> dict:
        """Run query ``q`` on every shown map, recolour the viewer, return the summary."""
        q.validate()
        if main_id is not None and main_id != self.main_id:
            self.show(main_id, self.compare_id if self.compare_id != main_id else None)
        t0 = time.perf_counter()
        shown = self.shown_maps()
        new_slots = []
        for map_id, m in shown:
            ts = time.perf_counter()
            enc = self.encoder_for(m)
            res = self._query(m, q.text, enc, q)
            slot = SlotState(map_id, res)
            slot.tq = embed_texts(enc, [res.text], q.templates)[0]
            if q.mode == "threshold":
                slot.cosine = res.scores
            self._ground_truth(slot, m, q, res.text)
            slot.timing["query_ms"] = (time.perf_counter() - ts) * 1e3
            new_slots.append(slot)
        with self.lock:
            self.query = q
            self.slots = new_slots
            self.last_pick = None
            if self.viewer is not None:
                self.viewer.clear_overlays()
            legend = self.recolour()
            t_sent = time.perf_counter()
            out = self.summary()
        out["legend"] = legend
        out["timing_ms"] = {"total": (t_sent - t0) * 1e3, **{f"{s.map_id}": s.timing for s in new_slots}}
        return out

    def _query(self, m: LatentMap, text: str, enc, q: QueryParams):
        """``run_query``, with label queries in segmentation mode answered from the cached segmentation."""
        kw = q.kwargs(self.force_encoder)
        if q.mode == "segmentation":
            res = self._segmentation_query(m, text, enc, q.templates)
            if res is not None:
                return res
        return run_query(m, text, enc, **kw)

    def _segmentation_query(self, m: LatentMap, text: str, enc, templates: str):
        """Segmentation of a label-name query from the map's cached segmentation.

        The predicted labels do not depend on the query when it is a label name (methods.md §2.3:
        argmax over L'), so the map is segmented once per template set (as ``lsm eval`` does) and
        each label query is a comparison. The result is what ``run_query(mode="segmentation")``
        returns (same ``segment`` call, same scores). Free-text queries add themselves as a
        candidate and go through ``run_query``.
        """
        from backend.encoders import check_texts
        from backend.query import QueryResult, label_candidates, segment

        (text,) = check_texts([text])
        lab = m.label_set.find(text)
        if lab is None or lab in (VOID, UNLABELED):
            return None
        key = (id(m), enc.id, templates)
        with self.lock:
            cache = getattr(self, "_seg_cache", None)
            if cache is None:
                cache = self._seg_cache = OrderedDict()
            hit = cache.get(key)
        if hit is None:
            pred, cos = segment(m, enc, templates=templates, force_encoder=True, return_scores=True)
            top2 = -np.partition(-cos, 1, axis=1)[:, :2]  # best and second-best cosine of each voxel
            hit = (pred, cos, np.argmax(cos, axis=1), top2[:, 0].copy(), top2[:, 1].copy())
            with self.lock:
                cache[key] = hit
                while len(cache) > 2:
                    cache.popitem(last=False)
        pred, cos, arg1, best1, best2 = hit
        col = label_candidates(m)[0].index(lab)
        others = np.where(arg1 == col, best2, best1)
        s = (cos[:, col] - others).astype(np.float32)
        return QueryResult(text, "segmentation", s, pred == lab, "cos(q) - max cos(other labels)", predicted=pred,
                           options={"templates": templates})

    def _ground_truth(self, slot: SlotState, m: LatentMap, q: QueryParams, text: str) -> None:
        gt: list[Any] | None = None
        if m.labels is not None:
            if q.gt_mode == "auto":
                gt = default_truth(m, text)
            elif q.gt_mode == "labels":
                gt = list(q.gt_labels)
        if gt:
            slot.truth, slot.evaluated = truth_mask(m, gt, include_void=q.include_void)
            ls = m.label_set
            slot.gt_ids = [g if isinstance(g, int) else ls.id_of(g) for g in gt]
            slot.metrics = stats.confusion(slot.result.mask, slot.truth, slot.evaluated)
        else:
            slot.truth = slot.evaluated = slot.gt_ids = slot.metrics = None

    def set_threshold(self, value: float) -> dict:
        """Move the threshold (threshold mode: tau; relevancy mode: cut-off) without re-embedding."""
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise LSMError("threshold must be a finite number", field="value")
        with self.lock:
            q = self.query
            if q is None:
                raise LSMError("no query yet: run a query first", field="value", status=409)
            if q.mode not in ("threshold", "relevancy"):
                raise LSMError(f"the {q.mode} mode has no threshold to move (threshold and relevancy modes do)",
                               field="mode", status=409)
            t0 = time.perf_counter()
            if q.mode == "threshold":
                q.threshold = float(value)
            else:
                q.cutoff = float(value)
            for slot in self.slots:
                res = slot.result
                m = self.get_map(slot.map_id)
                if q.mode == "threshold":
                    res.mask = res.scores >= q.threshold
                    res.options["threshold"] = q.threshold
                else:
                    res.mask = (res.scores >= q.cutoff) & (m.norms > 0)
                    res.options["cutoff"] = q.cutoff
                if slot.truth is not None:
                    slot.metrics = stats.confusion(res.mask, slot.truth, slot.evaluated)
            legend = self.recolour()
            out = self.summary()
            out["legend"] = legend
            out["timing_ms"] = {"total": (time.perf_counter() - t0) * 1e3}
            return out

    def cosine(self, slot: SlotState) -> np.ndarray:
        """Cosine similarity of every voxel of the slot's map with the query (threshold-mode scores)."""
        if slot.cosine is None:
            m = self.get_map(slot.map_id)
            slot.cosine = m.cosine(slot.tq)
        return slot.cosine

    def summary(self) -> dict:
        with self.lock:
            q = self.query
            out: dict[str, Any] = {"main_id": self.main_id, "compare_id": self.compare_id,
                                   "colour_by": self.colour_by, "query": q.__dict__.copy() if q else None,
                                   "slots": []}
            for slot in self.slots:
                info = self.infos[slot.map_id]
                res = slot.result
                d: dict[str, Any] = {"map_id": slot.map_id, "map": info.as_dict(), "n_voxels": info.n_voxels}
                if res is not None:
                    m = self.get_map(slot.map_id)
                    d.update(text=res.text, mode=res.mode, n_matches=res.n_matches, score_name=res.score_name,
                             metrics=slot.metrics,
                             gt_labels=[m.label_set.names[i] for i in slot.gt_ids] if slot.gt_ids else None,
                             gt_note=None if slot.gt_ids else (
                                 "the map has no ground-truth labels" if m.labels is None else
                                 "no ground truth: the query is not a label name (choose labels)"
                                 if q and q.gt_mode == "auto" else "ground truth switched off"),
                             timing=slot.timing)
                out["slots"].append(d)
            if q is not None:
                out["query"]["relevancy_negatives"] = list(q.relevancy_negatives)
                out["query"]["gt_labels"] = list(q.gt_labels)
            return stats.clean(out)

    # ------------------------------------------------------------------ colours
    def set_colour(self, colour_by: str, *, score_range: str | None = None,
                   fixed_range: tuple[float, float] | None = None) -> dict:
        if colour_by not in vw.COLOUR_MODES:
            raise LSMError(f"unknown colour mode {colour_by!r}; expected one of {', '.join(vw.COLOUR_MODES)}",
                           field="colour_by")
        if score_range is not None and score_range not in ("query", "fixed"):
            raise LSMError("score_range must be 'query' or 'fixed'", field="score_range")
        if fixed_range is not None:
            lo, hi = (float(v) for v in fixed_range)
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise LSMError("fixed range must be two finite numbers with min < max", field="fixed_range")
        with self.lock:
            self.colour_by = colour_by
            if score_range:
                self.score_range = score_range
            if fixed_range is not None:
                self.fixed_range = (lo, hi)
            return self.recolour()

    def recolour(self) -> dict:
        """Compute and send the colours of every shown map; returns the legend the page draws."""
        with self.lock:
            cb = self.colour_by
            slots = self.slots
            has_query = bool(slots) and slots[0].result is not None
            if cb in ("match", "score", "confusion") and not has_query:
                cb_eff = "rgb"
            elif cb == "confusion" and slots[0].truth is None:
                cb_eff = "match"
            else:
                cb_eff = cb
            rng = None
            if cb_eff == "score":
                if self.score_range == "fixed":
                    rng = self.fixed_range
                else:
                    allc = np.concatenate([self.cosine(s) for s in slots])
                    lo, hi = np.percentile(allc, [1, 99])
                    rng = (float(lo), float(hi) if hi > lo else float(lo) + 1e-3)
            counts: dict[str, int] = {}
            for k, slot in enumerate(slots):
                m = self.get_map(slot.map_id)
                res = slot.result
                if cb_eff == "match":
                    col = vw.colour_match(res.mask)
                    counts["match"] = counts.get("match", 0) + int(res.mask.sum())
                    counts["no match"] = counts.get("no match", 0) + int(m.n - res.mask.sum())
                elif cb_eff == "score":
                    col = vw.colour_heat(self.cosine(slot), *rng)
                elif cb_eff == "gt":
                    col = vw.colour_labels(m.labels, self.label_palette(m), m.n)
                elif cb_eff == "confusion":
                    if slot.truth is None:
                        col = vw.colour_match(res.mask)
                    else:
                        col = vw.colour_confusion(res.mask, slot.truth, slot.evaluated)
                        if slot.metrics:
                            for key in ("tp", "fp", "fn", "tn"):
                                counts[key.upper()] = counts.get(key.upper(), 0) + int(slot.metrics[key])
                        counts["not evaluated"] = counts.get("not evaluated", 0) + int((~slot.evaluated).sum())
                else:
                    col = vw.colour_rgb(m.rgb, m.n) if m.rgb is not None else self._base_colours(m)
                if self.viewer is not None:
                    self.viewer.set_colors(k, col)
            if self.viewer is not None:
                self.viewer.flush()
            legend = self._make_legend(cb, cb_eff, rng, counts)
            self._legend = legend
            return legend

    def _make_legend(self, requested: str, cb: str, rng, counts: dict) -> dict:
        h = vw.hex_of
        items: list[dict] = []
        if cb == "match":
            items = [{"color": h(vw.MATCH), "label": "match", "count": counts.get("match")},
                     {"color": h(vw.NON_MATCH), "label": "no match", "count": counts.get("no match")}]
        elif cb == "confusion":
            items = [{"color": h(vw.TP), "label": "TP", "count": counts.get("TP")},
                     {"color": h(vw.FP), "label": "FP", "count": counts.get("FP")},
                     {"color": h(vw.FN), "label": "FN", "count": counts.get("FN")},
                     {"color": h(vw.TN), "label": "TN", "count": counts.get("TN")},
                     {"color": h(vw.NOT_EVALUATED), "label": "void / unlabeled", "count": counts.get("not evaluated")}]
        elif cb == "gt":
            tally: dict[int, int] = {}
            ls = None
            for slot in self.slots:
                m = self.get_map(slot.map_id)
                ls = m.label_set
                if m.labels is not None:
                    for i, c in enumerate(np.bincount(m.labels.astype(np.int64), minlength=len(ls))):
                        if c:
                            tally[i] = tally.get(i, 0) + int(c)
            if ls is not None:
                for i, c in sorted(tally.items(), key=lambda kv: -kv[1]):
                    items.append({"color": ls.colors[i], "label": ls.names[i], "count": c})
        elif cb == "rgb":
            items = [{"color": None, "label": "voxel RGB colour", "count": None}]
        out: dict[str, Any] = {"colour_by": cb, "requested": requested, "items": items}
        if cb == "score":
            lut = vw.heat_lut()
            out["colorbar"] = {"min": rng[0], "max": rng[1], "range": self.score_range,
                               "label": "cosine similarity to the query",
                               "stops": [h(lut[k]) for k in range(0, 256, 32)] + [h(lut[255])]}
        if requested != cb:
            out["note"] = {"match": "confusion colours need a ground truth; showing match / no match",
                           "rgb": "run a query first; showing voxel colours"}.get(cb)
        return stats.clean(out)

    def legend(self) -> dict | None:
        with self.lock:
            return self._legend

    # ------------------------------------------------------------------ panels
    def panels(self, slot_index: int = 0) -> dict:
        """PR curve (of threshold-mode cosine scores), Otsu, histograms split GT+/GT-."""
        with self.lock:
            if not self.slots or self.slots[0].result is None:
                raise LSMError("no query yet: run a query first", status=409)
            if not 0 <= slot_index < len(self.slots):
                raise LSMError(f"slot {slot_index} is not shown (0 = main, 1 = compare)", field="slot")
            slot = self.slots[slot_index]
            q = self.query
        s = self.cosine(slot)
        m = self.get_map(slot.map_id)
        # Otsu over the evaluated voxels with a ground truth (as backend.metrics.threshold_free), else all
        pool = slot.evaluated if slot.evaluated is not None else (m.norms > 0)
        out: dict[str, Any] = {"map_id": slot.map_id, "text": slot.result.text, "mode": q.mode,
                               "score_name": "cosine similarity", "otsu": stats.otsu(s[pool])}
        lo, hi = float(np.min(s)), float(np.max(s))
        out["hist"] = stats.histograms(s, slot.truth, slot.evaluated, bins=60, lo=lo, hi=hi)
        if slot.truth is not None:
            out["pr"] = stats.pr_curve(s, slot.truth, slot.evaluated)
            cur = slot.metrics or {}
            out["current"] = {"precision": cur.get("precision"), "recall": cur.get("recall"),
                              "threshold": q.threshold if q.mode == "threshold" else None}
            if q.mode == "threshold":
                out["current"]["threshold"] = q.threshold
            ot = out["otsu"]
            if ot is not None and math.isfinite(ot):
                out["otsu_point"] = stats.confusion(s >= ot, slot.truth, slot.evaluated)
        return stats.clean(out)

    # ------------------------------------------------------------------ voxels
    def label_embeddings(self, m: LatentMap, enc, templates: str) -> np.ndarray:
        key = (enc.id, templates, m.meta.label_set)
        with self.lock:
            e = self._label_emb.get(key)
        if e is None:
            ls = m.label_set
            e = embed_texts(enc, [ls.names[i] for i in ls.query_ids], templates)
            with self.lock:
                self._label_emb[key] = e
        return e

    def voxel(self, map_id: str, row: int, *, highlight: bool = False) -> dict:
        m = self.get_map(map_id)
        if not isinstance(row, int) or not 0 <= row < m.n:
            raise LSMError(f"voxel row {row} out of range 0..{m.n - 1}", field="row", status=404)
        ls = m.label_set
        feat = np.asarray(m.features[row], np.float32)
        nrm = float(m.norms[row])
        d: dict[str, Any] = {"map_id": map_id, "row": row, "index": m.indices[row].tolist(),
                             "position": [float(v) for v in m.positions[row]], "feature_norm": nrm}
        if m.labels is not None:
            lab = int(m.labels[row])
            d.update(label=ls.names[lab], label_id=lab, label_color=ls.colors[lab])
        d["instance"] = int(m.instances[row]) if m.instances is not None else None
        d["rgb"] = vw.hex_of(m.rgb[row]) if m.rgb is not None else None
        with self.lock:
            slot = next((s for s in self.slots if s.map_id == map_id), None)
            q = self.query
        templates = q.templates if q else "none"
        try:
            enc = self.encoder_for(m, timeout=30)
        except LSMError:
            enc = None
        if enc is not None:
            e = self.label_embeddings(m, enc, templates)
            sims = (e @ feat) / nrm if nrm > 0 else np.zeros(len(e), np.float32)
            top = np.argsort(-sims)[:5]
            ids = ls.query_ids
            d["nearest_labels"] = [{"label": ls.names[ids[k]], "similarity": float(sims[k])} for k in top]
        if slot is not None and slot.result is not None:
            d["similarity"] = float(feat @ slot.tq / nrm) if nrm > 0 else 0.0
            d["score"] = float(slot.result.scores[row])
            d["score_name"] = slot.result.score_name
            d["match"] = bool(slot.result.mask[row])
            d["query"] = slot.result.text
            if slot.truth is not None:
                d["gt_positive"] = bool(slot.truth[row])
        if highlight and self.viewer is not None:
            rows = np.array([row])
            if m.instances is not None and d["instance"] is not None and d["instance"] >= 0:
                rows = np.flatnonzero(m.instances == d["instance"])
            d["instance_size"] = int(len(rows))
            with self.lock:
                k = next((i for i, s in enumerate(self.slots) if s.map_id == map_id), 0)
                text = f"{d.get('label', 'voxel')} #{d['instance']}" if d["instance"] is not None else None
                self.viewer.highlight("pick", k, rows, text=text)
                self.viewer.flush()
        return stats.clean(d)

    def pick_ray(self, origin: Sequence[float], direction: Sequence[float]) -> dict | None:
        """The voxel a click ray hits first across the shown maps, with its instance highlighted."""
        if self.viewer is None:
            raise LSMError("no viewer is running", status=409)
        best = None
        for cloud in self.viewer.clouds:
            m = cloud.latent_map
            shown = cloud.rows
            k = vw.ray_pick(cloud.positions[shown], origin, direction, cell_size=m.cell_size)
            if k is None:
                continue
            row = int(shown[k])
            t = float(np.dot(cloud.positions[row] - np.asarray(origin), np.asarray(direction)))
            if best is None or t < best[0]:
                best = (t, cloud.slot, row)
        if best is None:
            with self.lock:
                self.last_pick = None
                self.viewer.remove_overlay("pick")
            self.events.publish("pick", {"hit": False})
            return None
        _, slot_i, row = best
        with self.lock:
            map_id = self.slots[slot_i].map_id if slot_i < len(self.slots) else self.main_id
        d = self.voxel(map_id, row, highlight=True)
        d["hit"] = True
        with self.lock:
            self.last_pick = d
        self.events.publish("pick", d)
        return d

    def select_rect(self, screen_min: Sequence[float], screen_max: Sequence[float],
                    camera: "vw.CameraPose | None" = None) -> dict:
        """Counts and label histogram of the voxels inside a screen rectangle (shift-drag)."""
        if self.viewer is None:
            raise LSMError("no viewer is running", status=409)
        if camera is None:
            latest = self.viewer.latest_camera()
            if latest is None:
                raise LSMError("no browser camera known yet: open the dashboard", status=409)
            camera = latest[1]
        out: dict[str, Any] = {"screen_min": list(screen_min), "screen_max": list(screen_max), "maps": []}
        boxes = []
        for cloud in self.viewer.clouds:
            m = cloud.latent_map
            shown = cloud.rows
            sel = np.zeros(m.n, bool)
            sel[shown] = vw.rect_select(cloud.positions[shown], camera, screen_min, screen_max)
            n = int(sel.sum())
            with self.lock:
                slot = self.slots[cloud.slot] if cloud.slot < len(self.slots) else None
            d: dict[str, Any] = {"map_id": slot.map_id if slot else None, "name": cloud.name, "n_selected": n}
            if slot is not None and slot.result is not None:
                d["n_matches"] = int((slot.result.mask & sel).sum())
                if slot.truth is not None:
                    d["metrics"] = stats.confusion(slot.result.mask[sel], slot.truth[sel], slot.evaluated[sel])
            if m.labels is not None and n:
                ls = m.label_set
                cnt = np.bincount(m.labels[sel].astype(np.int64), minlength=len(ls))
                order = np.argsort(-cnt)
                d["labels"] = [{"label": ls.names[i], "color": ls.colors[i], "count": int(cnt[i])}
                               for i in order if cnt[i] > 0][:15]
            if n:
                p = cloud.positions[sel]
                boxes.append((p.min(axis=0) - m.cell_size / 2, p.max(axis=0) + m.cell_size / 2))
            out["maps"].append(d)
        out["n_selected"] = sum(d["n_selected"] for d in out["maps"])
        with self.lock:
            self.last_selection = stats.clean(out)
            self.viewer.show_boxes("selection", boxes)
        self.events.publish("selection", self.last_selection)
        return self.last_selection

    def clear_selection(self) -> None:
        with self.lock:
            self.last_selection = None
            self.last_pick = None
            if self.viewer is not None:
                self.viewer.clear_overlays()

    # ------------------------------------------------------------------ viewer callbacks (thread pool)
    def _on_click(self, client_id: int, origin: tuple, direction: tuple) -> None:
        try:
            self.pick_ray(origin, direction)
        except Exception as e:  # noqa: BLE001 - a callback must never take the viewer down
            self.events.publish("error", {"where": "pick", "error": str(e)})

    def _on_rect(self, client_id: int, smin: tuple, smax: tuple, cam) -> None:
        try:
            self.select_rect(smin, smax, cam)
        except Exception as e:  # noqa: BLE001
            self.events.publish("error", {"where": "selection", "error": str(e)})

    def _on_camera(self, client_id: int, pose: "vw.CameraPose") -> None:
        now = time.time()
        with self.lock:
            self.camera = pose.as_dict()
            due = now - getattr(self, "_camera_published", 0.0) > 0.5
            if due:
                self._camera_published = now
        if due:
            self.events.publish("camera", self.camera)

    # ------------------------------------------------------------------ per-class table
    def classes(self, *, start: bool = True) -> dict:
        """Per-class queryability of the main map under the current mode and options (background job)."""
        with self.lock:
            q = self.query or QueryParams(text="sofa")
            key = (self.main_id,) + q.options_key()
            job = self._class_jobs.get(key)
            if job is None and start:
                map_id = self.main_id
                qq = QueryParams(**{**q.__dict__})
                job = Job("classes", lambda progress: self._class_table(map_id, qq, progress), self.events)
                self._class_jobs[key] = job
                while len(self._class_jobs) > 16:
                    self._class_jobs.popitem(last=False)
        if job is None:
            return {"status": "idle"}
        out = job.as_dict()
        out["map_id"] = key[0]
        out["mode"] = q.mode
        if job.status == "done":
            out["rows"] = job.result
        return stats.clean(out)

    def _class_table(self, map_id: str, q: QueryParams, progress) -> list[dict]:
        m = self.get_map(map_id)
        if m.labels is None:
            raise LSMError("the map has no ground-truth labels, so there is no per-class table", field="labels")
        enc = self.encoder_for(m)
        ls = m.label_set
        present = [i for i in ls.query_ids if np.any(m.labels == i)]
        names = [ls.names[i] for i in present]
        evaluated = np.ones(m.n, bool) if q.include_void else ~np.isin(m.labels, [VOID, UNLABELED])
        t_all = embed_texts(enc, names, q.templates)
        cos = m.cosine(t_all.T)  # (N, K): threshold-mode scores of every class, one GEMM
        pred = None
        if q.mode == "segmentation":
            from backend.query import segment
            pred = segment(m, enc, templates=q.templates, force_encoder=True)
        rows = []
        for k, (lab, name) in enumerate(zip(present, names)):
            truth = (m.labels == lab) & evaluated
            if q.mode == "threshold":
                mask = cos[:, k] >= q.threshold
            elif q.mode == "segmentation":
                mask = pred == lab
            else:
                mask = self._query(m, name, enc, q).mask
            c = stats.confusion(mask, truth, evaluated)
            tf = stats.threshold_free(cos[:, k], truth, evaluated)
            rows.append({"label": name, "label_id": lab, "color": ls.colors[lab], "n_true": int(truth.sum()),
                         "n_pred": int(mask.sum()), **c, "ap": tf["ap"], "best_f1": tf["best_f1"],
                         "best_threshold": tf["best_threshold"], "otsu_threshold": tf["otsu_threshold"],
                         "otsu_f1": tf["otsu_f1"]})
            progress((k + 1) / len(present), f"{name} ({k + 1}/{len(present)})")
        return rows

    # ------------------------------------------------------------------ exports
    def export_name(self, name: str | None, default: str) -> str:
        return check_name(name, field="name") if name else default

    def default_export_stem(self) -> str:
        with self.lock:
            q = self.query
            base = self.main_id + (f"_{re.sub(r'[^A-Za-z0-9]+', '-', q.text).strip('-')[:40]}_{q.mode}" if q else "")
        return re.sub(r"[^A-Za-z0-9._-]", "_", base)[:100] or "export"

    def metrics_rows(self) -> list[dict]:
        s = self.summary()
        rows = []
        q = s.get("query") or {}
        for slot in s["slots"]:
            mt = slot.get("metrics") or {}
            rows.append({"map": slot["map_id"], "scene": slot["map"]["scene"], "method": slot["map"]["method"],
                         "encoder": slot["map"]["encoder"], "cell_size": slot["map"]["cell_size"],
                         "simulated": slot["map"]["simulated"], "query": q.get("text"), "mode": q.get("mode"),
                         "templates": q.get("templates"), "threshold": q.get("threshold"),
                         "gt": ";".join(slot.get("gt_labels") or []), "n_voxels": slot["n_voxels"],
                         "n_matches": slot.get("n_matches"),
                         **{k: mt.get(k) for k in ("tp", "fp", "fn", "tn", "precision", "recall", "f1", "iou")}})
        return rows

    def colours_now(self) -> list[tuple[LatentMap, np.ndarray, np.ndarray]]:
        """(map, world positions, colours) of every shown cloud, as the viewer has them."""
        if self.viewer is None:
            raise LSMError("no viewer is running", status=409)
        with self.lock:
            return [(c.latent_map, c.positions, np.array(c.colors)) for c in self.viewer.clouds]

    # ------------------------------------------------------------------ eval (distinctness etc.)
    def eval_key(self) -> str:
        h = hashlib.sha256()
        for i in sorted(self.infos.values(), key=lambda x: x.path):
            p = Path(i.path)
            st = p.stat()
            h.update(f"{p.resolve()}|{st.st_size}|{int(st.st_mtime)}\n".encode())
        return h.hexdigest()[:16]

    def eval_status(self, *, start: bool = True) -> dict:
        """Status (and, when done, the figures) of the distinctness/resolution evaluation."""
        from app.server import evalcache

        return evalcache.status(self, start=start)

    def close(self) -> None:
        self.closing = True
        proc = self.eval_process
        if proc is not None and proc.poll() is None:
            proc.terminate()  # our own child: the background eval run
            try:
                proc.wait(timeout=5)
            except Exception:  # noqa: BLE001
                proc.kill()
        if self.viewer is not None:
            self.viewer.stop()


def params_from_dict(d: dict) -> QueryParams:
    """QueryParams from a plain dict (e.g. a Pydantic model's ``model_dump``)."""
    d = dict(d)
    if "relevancy_negatives" in d and d["relevancy_negatives"] is not None:
        d["relevancy_negatives"] = tuple(d["relevancy_negatives"])
    if "gt_labels" in d and d["gt_labels"] is not None:
        d["gt_labels"] = tuple(d["gt_labels"])
    keys = QueryParams.__dataclass_fields__.keys()
    return QueryParams(**{k: v for k, v in d.items() if k in keys and v is not None})


def labels_payload(label_set: str = "mpcat40") -> dict:
    ls = get_label_set(label_set)
    return {"name": ls.name, "labels": [{"id": i, "name": n, "readable": ls.readable(i), "color": ls.colors[i],
                                         "query": i in ls.query_ids} for i, n in enumerate(ls.names)]}


def dumps(obj: Any) -> str:
    return json.dumps(stats.clean(obj))
