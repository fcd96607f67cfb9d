"""The embedding projector's service: projections of a tab's main map, shared and cached, and what the panel draws.

One :class:`Projections` per map catalogue (so per server, shared by every tab, like the
segmentation cache): a projection (``backend.projection``, PCA by default) of a map is computed
once per (map, method, subsample seed, subsample size) and kept for the next ``max_entries``
keys. The panel's payloads are functions of a :class:`~app.services.session.Session`:

- ``view``: the subsample's 2D coordinates, its rows and ground-truth label ids with the label
  legend in the one palette (``LabelSet.colors``), and a line saying what was projected;
- ``scores``: only the current query's cosine scores and mask of the subsample (what a new query
  changes), so a recolour never resends the coordinates; computed on the subsample's rows only
  (not the whole map's cosine, which the query panels compute at the same moment). With
  ``after`` (the ``token`` of the result the page shows) it waits for the next result: the page
  asks when it sends a query, and the scores are ready the moment the query's result exists,
  before its answer reaches the page (no second round trip after it);
- ``coordinates``: every voxel's place in the plane (PCA), float32 bytes, fetched once by the page
  so that a pick in 3D is marked without a request (``locate`` for the rest);
- ``locate``: where a voxel (a pick in the 3D view) falls in the plane;
- ``select``: the voxels of a region of the plane (a lasso or box in the panel) or given rows,
  handed to ``Session.select_rows`` (the 3D view draws them in the selection colour).

``row_selection`` is the selection summary of given rows (counts, matches, metrics inside, label
histogram), the same fields as a box selection's.
"""

from __future__ import annotations

import threading
import time
import weakref
from collections import OrderedDict
from typing import Any, Sequence

import numpy as np

from backend.errors import LSMError
from backend.jsonsafe import clean
from backend.latent_map import LatentMap
from backend.projection import DEFAULT_SIZE, METHODS, Projection, available_methods, inside_polygon, project, subsample

from .maps import MapCatalogue
from .inspect import selection_summary

MAX_SIZE = 100_000  # largest subsample a request may ask for (the page draws every point)
MAX_VERTICES = 1000  # vertices of a selection polygon
WAIT_S = 60.0  # longest a scores request waits for the next query result (``after``)
POLL_S = 0.005
MAX_COORDINATES = 2_000_000  # largest map whose every voxel's place the page may fetch (16 MB of float32)
DECIMALS = 4  # coordinates and scores are sent rounded (the plot needs no more)


class Projections:
    """Projections of the catalogue's maps, computed once per (map, method, seed, size), least recently used dropped."""

    def __init__(self, catalogue: MapCatalogue, *, max_entries: int = 8) -> None:
        self.catalogue = catalogue
        self.max_entries = max(1, int(max_entries))
        self._lock = threading.Lock()
        self._cache: OrderedDict[tuple, Projection] = OrderedDict()
        self._key_locks: dict[tuple, threading.Lock] = {}
        self._tokens: dict[int, tuple[weakref.ref, int]] = {}  # id(result) -> (the result, its token)
        self._next_token = 1
        self._waits: dict[str, int] = {}  # session id -> number of its latest waiting scores request
        self._n_waits = 0

    def wait_number(self, sid: str) -> int:
        """Register a scores request of session ``sid`` that waits for the next result; an earlier one of the
        same session still waiting then gives up (``still_waiting``), so a session blocks one server thread."""
        with self._lock:
            self._n_waits += 1
            self._waits[sid] = self._n_waits
            return self._n_waits

    def still_waiting(self, sid: str, number: int) -> bool:
        with self._lock:
            return self._waits.get(sid) == number

    def done_waiting(self, sid: str, number: int) -> None:
        with self._lock:
            if self._waits.get(sid) == number:
                del self._waits[sid]

    def token(self, result: Any) -> int:
        """A number naming a query result (a session's ``slot.result``) while it lives: a new query or
        threshold move makes a new result object, so a new token; 0 for no result."""
        if result is None:
            return 0
        with self._lock:
            got = self._tokens.get(id(result))
            if got is not None and got[0]() is result:
                return got[1]
            for k in [k for k, (ref, _) in self._tokens.items() if ref() is None]:
                del self._tokens[k]
            t, self._next_token = self._next_token, self._next_token + 1
            self._tokens[id(result)] = (weakref.ref(result), t)
            return t

    def get(self, map_id: str, *, method: str = "pca", seed: int = 0, size: int = DEFAULT_SIZE) -> tuple[Projection, bool]:
        """(projection, whether it came from the cache) of map ``map_id``."""
        check_request(method, seed, size)
        key = (map_id, method, int(seed), int(size))
        with self._lock:
            p = self._cache.get(key)
            if p is not None:
                self._cache.move_to_end(key)
                return p, True
            kl = self._key_locks.setdefault(key, threading.Lock())
        with kl:  # two tabs asking at once compute it once
            with self._lock:
                p = self._cache.get(key)
            if p is not None:
                return p, True
            m = self.catalogue.get(map_id)
            t0 = time.perf_counter()
            rows = subsample(m.n, size=size, seed=seed)
            p = project(m.features, rows, method=method, seed=seed, n_total=m.n)
            p.timing["compute_ms"] = (time.perf_counter() - t0) * 1e3
            with self._lock:
                self._cache[key] = p
                self._key_locks.pop(key, None)
                while len(self._cache) > self.max_entries:
                    self._cache.popitem(last=False)
        return p, False


def check_request(method: str, seed: int, size: int) -> None:
    if method not in METHODS:
        raise LSMError(f"unknown projection method {method!r}; expected one of {', '.join(METHODS)}", field="method")
    if not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise LSMError("the subsample seed must be an integer in 0..2^32-1", field="seed")
    if not isinstance(size, int) or not 2 <= size <= MAX_SIZE:
        raise LSMError(f"the subsample size must be an integer in 2..{MAX_SIZE}", field="size")


def describe(p: Projection) -> str:
    """The line the panel shows: what was projected, from how many voxels, how."""
    what = "PCA" if p.method == "pca" else "UMAP"
    n = len(p.rows)
    sample = (f"a seeded random subsample of {n:,} of the {p.n_total:,} voxels (seed {p.seed})"
              if n < p.n_total else f"all {p.n_total:,} voxels")
    unit = "; features scaled to unit length (cosine geometry)" if p.normalise else ""
    return f"{what} of {sample}{unit}"


def _rounded(a: np.ndarray) -> list:
    return np.round(np.asarray(a, np.float64), DECIMALS).tolist()


def view(projections: Projections, s: Any, *, method: str = "pca", seed: int = 0, size: int = DEFAULT_SIZE) -> dict:
    """GET /api/projection: the tab's main map projected (coordinates, rows, labels, legend, what and how long)."""
    t0 = time.perf_counter()
    with s.lock:
        map_id = s.main_id
    p, cached = projections.get(map_id, method=method, seed=seed, size=size)
    m = projections.catalogue.get(map_id)
    out: dict[str, Any] = {
        "map_id": map_id, "map": projections.catalogue.info(map_id).name, "method": method,
        "methods": list(METHODS), "available_methods": list(available_methods()), "seed": p.seed, "n_sample": int(len(p.rows)), "n_voxels": p.n_total,
        "normalised": p.normalise, "places_every_voxel": p.places_every_voxel, "description": describe(p),
        "coordinates": p.places_every_voxel and p.n_total <= MAX_COORDINATES,
        "explained": _rounded(p.fit.explained_ratio) if p.fit is not None else None,
        "rows": p.rows.tolist(), "x": _rounded(p.xy[:, 0]), "y": _rounded(p.xy[:, 1]), "cached": cached}
    if m.labels is not None:
        ids = m.labels[p.rows].astype(np.int64)
        ls = m.label_set
        cnt = np.bincount(ids, minlength=len(ls))
        out["labels"] = ids.tolist()
        out["legend"] = [{"id": int(i), "label": ls.names[i], "color": ls.colors[i], "count": int(cnt[i])}
                         for i in np.argsort(-cnt, kind="stable") if cnt[i] > 0]
    else:
        out["labels"], out["legend"] = None, []
    out["timing_ms"] = {"compute": p.timing.get("compute_ms") if not cached else 0.0,
                        "total": (time.perf_counter() - t0) * 1e3}
    return out


def _current(s: Any) -> tuple[Any, Any]:
    """(main slot, its result) of session ``s`` without the session lock: a query replaces ``s.slots`` and a
    threshold move ``slot.result`` whole (one assignment each), so the two references are consistent; the
    lock is held meanwhile by the query itself and by the query panels' pass over the whole map."""
    slots = s.slots
    slot = slots[0] if slots else None
    return slot, (slot.result if slot is not None else None)


def scores(projections: Projections, s: Any, *, method: str = "pca", seed: int = 0, size: int = DEFAULT_SIZE,
           after: int | None = None) -> dict:
    """GET /api/projection/scores: the current query's cosine scores and mask on the subsample (409 without a
    query). With ``after``: those of the first result whose token differs from ``after`` (waiting up to
    WAIT_S for it, 408 past that; 409 if a newer such request of the session came meanwhile), so a page
    that asks as it sends a query gets its scores at once.

    The scores are ``Projection.cosine`` (the subsample's unit rows, kept with the projection, times
    the query's unit text embedding): a new query's recolour costs one product of 20k rows, not a
    pass over the whole map, and does not wait for the query panels' own pass.
    """
    t0 = time.perf_counter()
    slot, res = _current(s)
    if after is not None:
        number = projections.wait_number(s.id)
        try:
            while projections.token(res) == after or res is None:
                if not projections.still_waiting(s.id, number):
                    raise LSMError("a newer scores request of this tab waits for the next result", field="after",
                                   status=409)
                if time.perf_counter() - t0 > WAIT_S:
                    raise LSMError(f"no new query result within {WAIT_S:.0f} s", field="after", status=408)
                time.sleep(POLL_S)
                slot, res = _current(s)
        finally:
            projections.done_waiting(s.id, number)
    waited = time.perf_counter() - t0
    if res is None:
        raise LSMError("no query yet: run a query first", status=409)
    map_id, tq, mask, text = slot.map_id, slot.tq, res.mask, res.text
    p, _ = projections.get(map_id, method=method, seed=seed, size=size)
    sc = p.cosine(tq)
    lo, hi = (float(v) for v in np.percentile(sc, [1, 99])) if len(sc) else (0.0, 1.0)
    out = clean({"map_id": map_id, "query": text, "token": projections.token(res), "score_name": "cosine similarity",
                 "n_sample": int(len(p.rows)), "range": [lo, hi if hi > lo else lo + 1e-6],
                 "n_matches": int(mask[p.rows].sum()), "n_matches_map": int(mask.sum())})
    # the two long lists are finite by construction (zero rows score 0): not walked by clean()
    out["scores"], out["match"] = _rounded(sc), mask[p.rows].astype(np.uint8).tolist()
    out["timing_ms"] = {"waited": waited * 1e3, "total": (time.perf_counter() - t0 - waited) * 1e3}
    return out


def coordinates(projections: Projections, s: Any, *, method: str = "pca", seed: int = 0, size: int = DEFAULT_SIZE
                ) -> tuple[str, np.ndarray]:
    """GET /api/projection/coordinates: (map id, (N, 2) little-endian float32) places of every voxel of the
    tab's main map (PCA places them all; 409 for a method that does not, or a map above MAX_COORDINATES)."""
    with s.lock:
        map_id = s.main_id
    p, _ = projections.get(map_id, method=method, seed=seed, size=size)
    if not p.places_every_voxel:
        raise LSMError(f"a {p.method} projection places only its subsample", field="method", status=409)
    if p.n_total > MAX_COORDINATES:
        raise LSMError(f"the map has {p.n_total:,} voxels; the page fetches every voxel's place only up to "
                       f"{MAX_COORDINATES:,} (use /api/projection/point)", field="map_id", status=409)
    m = projections.catalogue.get(map_id)
    return map_id, np.ascontiguousarray(p.all_xy(m.dot, m.inv_norms), dtype="<f4")


def locate(projections: Projections, s: Any, map_id: str, row: int, *, method: str = "pca", seed: int = 0,
           size: int = DEFAULT_SIZE) -> dict:
    """GET /api/projection/point: where voxel ``row`` of the projected map lies in the plane."""
    t0 = time.perf_counter()
    with s.lock:
        main = s.main_id
    if map_id != main:
        raise LSMError(f"the projector shows the main map {main!r}, not {map_id!r}", field="map_id", status=409)
    m = projections.catalogue.get(map_id)
    if not isinstance(row, int) or not 0 <= row < m.n:
        raise LSMError(f"voxel row {row} out of range 0..{m.n - 1}", field="row", status=404)
    p, _ = projections.get(map_id, method=method, seed=seed, size=size)
    k = int(np.searchsorted(p.rows, row))
    in_sample = k < len(p.rows) and int(p.rows[k]) == row
    if in_sample:
        xy = p.xy[k]
    elif p.places_every_voxel:
        xy = p.transform(np.asarray(m.features[row:row + 1], np.float32))[0]
    else:
        return {"map_id": map_id, "row": row, "in_sample": False, "x": None, "y": None,
                "timing_ms": {"total": (time.perf_counter() - t0) * 1e3}}
    return clean({"map_id": map_id, "row": row, "in_sample": bool(in_sample), "x": float(xy[0]), "y": float(xy[1]),
                  "timing_ms": {"total": (time.perf_counter() - t0) * 1e3}})


def region_rows(m: LatentMap, p: Projection, polygon: Sequence[Sequence[float]], *, every_voxel: bool = True
                ) -> np.ndarray:
    """Rows of the voxels whose projection lies inside ``polygon``: of the whole map when the method places
    every voxel (PCA) and ``every_voxel``, else of the subsample only."""
    poly = np.asarray(polygon, np.float64)
    if poly.ndim != 2 or poly.shape[1:] != (2,) or not 3 <= len(poly) <= MAX_VERTICES:
        raise LSMError(f"polygon must be 3..{MAX_VERTICES} [x, y] vertices", field="polygon")
    if every_voxel and p.places_every_voxel:
        return np.flatnonzero(inside_polygon(p.all_xy(m.dot, m.inv_norms), poly))
    return p.rows[inside_polygon(p.xy, poly)]


def select(projections: Projections, s: Any, *, polygon: Sequence[Sequence[float]] | None = None,
           rows: Sequence[int] | None = None, every_voxel: bool = True, method: str = "pca", seed: int = 0,
           size: int = DEFAULT_SIZE) -> dict:
    """POST /api/projection/selection: select a region of the plane (``polygon``) or ``rows`` of the main map;
    the session draws them in the selection colour in 3D and publishes the selection."""
    if (polygon is None) == (rows is None):
        raise LSMError("give either polygon (a region of the projection) or rows", field="polygon")
    t0 = time.perf_counter()
    with s.lock:
        map_id = s.main_id
    m = projections.catalogue.get(map_id)
    if polygon is not None:
        p, _ = projections.get(map_id, method=method, seed=seed, size=size)
        sel_rows = region_rows(m, p, polygon, every_voxel=every_voxel)
        scope = "map" if every_voxel and p.places_every_voxel else "subsample"
    else:
        sel_rows = np.asarray(list(rows), np.int64)
        scope = "rows"
    t1 = time.perf_counter()
    out = s.select_rows(sel_rows, map_id=map_id)
    return {**out, "scope": scope, "timing_ms": {"region": (t1 - t0) * 1e3, "total": (time.perf_counter() - t0) * 1e3}}


def row_selection(m: LatentMap, rows: np.ndarray, *, map_ids: Sequence[str], names: Sequence[str], slot: int,
                  slots: Sequence[Any]) -> dict:
    """The selection summary of ``rows`` of the shown map ``slot`` (the other shown maps: nothing selected).

    The same fields as a box selection (``inspect.select``): per map the count, the matches and
    metrics inside under the current query, the label histogram (15 largest); ``screen_min`` and
    ``screen_max`` are empty (not a screen rectangle) and ``source`` says where it came from.
    """
    out: dict[str, Any] = {"screen_min": [], "screen_max": [], "source": "projection", "maps": []}
    for k, mid in enumerate(map_ids):
        d: dict[str, Any] = {"map_id": mid, "name": names[k], "n_selected": 0}
        if k == slot:
            sel = np.zeros(m.n, bool)
            sel[rows] = True
            selection_summary(m, sel, slots[k] if k < len(slots) else None, d)
        out["maps"].append(d)
    out["n_selected"] = sum(d["n_selected"] for d in out["maps"])
    return clean(out)


__all__ = ["MAX_COORDINATES", "MAX_SIZE", "WAIT_S", "Projections", "coordinates", "describe", "locate", "region_rows", "row_selection",
           "scores", "select", "view"]
