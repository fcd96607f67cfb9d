"""What every session shares, loaded once: the map catalogue, loaded maps, text encoders, caches.

- the catalogue: one :class:`MapInfo` per file given to ``lsm serve``, read with
  ``backend.io.read_header`` (attributes and shapes only, no feature data) once
  ``backend.io.probe`` has opened the file in a killable child (a corrupt file could hang the
  HDF5 library); a file that cannot be read is listed in ``load_errors`` with its one-line
  reason (file name only) and the others are served;
- loaded maps: read on first use, at most ``max_loaded`` kept (least recently used dropped
  first); a map a session still shows stays alive through that session and is found again
  (weak references), so it is never read twice;
- text encoders: loaded in background threads at start-up; ``encoder_for`` waits for one;
- label embeddings per (encoder, templates, label set), and one
  ``backend.query.SegmentationCache`` (segmentation-mode label queries of every session).

Sessions only read from here. Thread-safe: one lock for the catalogue, one per map file
(so two sessions asking for the same map read it once).
"""

from __future__ import annotations

import re
import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from backend.encoders import cache_id, check_compatible, embed_texts, get_encoder
from backend.errors import LSMError
from backend.io import MapHeader, find_maps, read_header, read_map
from backend.io.probe import probe
from backend.labels import get_label_set
from backend.latent_map import LatentMap
from backend.query import PostProcess, SegmentationCache, prepare_postprocess

MAP_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


@dataclass(frozen=True)
class MapInfo:
    """What the map picker shows: a map file's header and the id the API names it by."""

    id: str
    header: MapHeader

    @property
    def path(self) -> Path:
        return self.header.path

    @property
    def name(self) -> str:
        h = self.header
        return f"{h.scene}/{h.method}/{h.cell_size:g}m"

    @property
    def title(self) -> str:
        h = self.header
        return f"{h.scene} / {h.method} / {h.encoder} / {h.cell_size:g} m / {h.n_voxels:,} voxels"

    def as_dict(self) -> dict:
        h = self.header
        return {"id": self.id, "path": str(h.path), "name": self.name, "title": self.title, "scene": h.scene,
                "method": h.method, "encoder": h.encoder, "cell_size": h.cell_size, "n_voxels": h.n_voxels,
                "dim": h.dim, "dtype": h.dtype, "simulated": h.simulated, "has_labels": h.has_labels,
                "label_set": h.label_set}


def _map_id(path: Path, taken: set[str]) -> str:
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", path.name.removesuffix(".lsm.h5")).strip("._-") or "map"
    base = base[:120]
    cand, k = base, 2
    while cand in taken:
        cand, k = f"{base}-{k}", k + 1
    return cand


def _without_folder(message: str, path: Path) -> str:
    """``message`` with the folder of ``path`` left out (the API shows file names, never folders)."""
    for folder in {str(path.parent), str(path.resolve().parent)}:
        message = message.replace(folder + "/", "")
    return message


def labels_payload(label_set: str = "mpcat40") -> dict:
    """The label set as the page shows it: names, readable names, colours, which are real classes."""
    ls = get_label_set(label_set)
    return {"name": ls.name, "labels": [{"id": i, "name": n, "readable": ls.readable(i), "color": ls.colors[i],
                                         "query": i in ls.query_ids} for i, n in enumerate(ls.names)]}


class Encoders:
    """Text encoders loaded in background threads; ``encoder_for(m)`` waits for the one a map needs."""

    def __init__(self, *, encoder_id: str | None = None, force_encoder: bool = False,
                 on_change=lambda: None) -> None:
        self.encoder_id = encoder_id
        self.force_encoder = bool(force_encoder)
        self._on_change = on_change
        self._lock = threading.Lock()
        self._loaded: dict[str, Any] = {}
        self._errors: dict[str, str] = {}
        self._events: dict[str, threading.Event] = {}

    def start(self, enc_id: str) -> threading.Event:
        """Start loading ``enc_id`` (once); the event is set when it is ready or failed."""
        with self._lock:
            ev = self._events.get(enc_id)
            if ev is not None:
                return ev
            ev = self._events[enc_id] = threading.Event()

        def load() -> None:
            try:
                enc = get_encoder(enc_id)
                embed_texts(enc, ["other"], "none")  # warm the model's first call
                with self._lock:
                    self._loaded[enc_id] = enc
            except Exception as e:  # noqa: BLE001 - reported via /api/status
                with self._lock:
                    self._errors[enc_id] = str(e) if isinstance(e, LSMError) else f"{e.__class__.__name__}: {e}"
            finally:
                ev.set()
                self._on_change()

        threading.Thread(target=load, daemon=True, name=f"lsm-encoder-{enc_id}").start()
        return ev

    def encoder_for(self, m: LatentMap, *, timeout: float = 120.0):
        """The encoder for map ``m`` (``--encoder`` or the one the map records), checked compatible."""
        enc_id = self.encoder_id or m.meta.encoder
        if not self.start(enc_id).wait(timeout):
            raise LSMError(f"the text encoder {enc_id!r} is still loading; try again in a moment", field="encoder",
                           status=503)
        with self._lock:
            if enc_id in self._errors:
                raise LSMError(self._errors[enc_id], field="encoder")
            enc = self._loaded[enc_id]
        check_compatible(m.meta.encoder, m.dim, enc, force=self.force_encoder, map_name=m.name)
        return enc

    def status(self) -> dict:
        with self._lock:
            encs = {k: ("ready" if k in self._loaded else "error" if k in self._errors else "loading")
                    for k in self._events}
            return {"encoders": encs, "encoder_errors": dict(self._errors),
                    "ready": bool(encs) and all(v == "ready" for v in encs.values())}


class MapCatalogue:
    """The maps the server was started with, the loaded ones, and the caches every session shares."""

    def __init__(self, paths: Sequence[str | Path], *, encoder_id: str | None = None, force_encoder: bool = False,
                 max_loaded: int = 4, on_change=lambda: None) -> None:
        self.lock = threading.Lock()
        self.max_loaded = max(1, int(max_loaded))
        self.infos: dict[str, MapInfo] = {}
        self.load_errors: list[str] = []
        for p in find_maps(paths):
            try:
                mid = _map_id(p, set(self.infos))
                self.infos[mid] = MapInfo(mid, read_header(probe(p)))
            except LSMError as e:  # listed as broken with its reason, by file name (no folders in responses)
                self.load_errors.append(_without_folder(str(e), p))
        if not self.infos:
            raise LSMError("none of the given files is a readable map: " + "; ".join(self.load_errors))
        self.encoders = Encoders(encoder_id=encoder_id, force_encoder=force_encoder, on_change=on_change)
        self.segmentation = SegmentationCache(max_entries=4)
        self._recent: OrderedDict[str, LatentMap] = OrderedDict()  # strong references, LRU
        self._alive: "weakref.WeakValueDictionary[str, LatentMap]" = weakref.WeakValueDictionary()
        self._file_locks = {mid: threading.Lock() for mid in self.infos}
        self._broken: set[str] = set()  # maps whose header read but whose data did not (LSMError)
        self._label_emb: dict[tuple[str, str, str], np.ndarray] = {}
        self._on_change = on_change

    @property
    def first_id(self) -> str:
        """The map a new session shows: the first one not known to be unreadable."""
        with self.lock:
            return next((mid for mid in self.infos if mid not in self._broken), next(iter(self.infos)))

    @property
    def encoder_id(self) -> str | None:
        return self.encoders.encoder_id

    @property
    def force_encoder(self) -> bool:
        return self.encoders.force_encoder

    def info(self, map_id: str) -> MapInfo:
        if not isinstance(map_id, str) or not MAP_ID_RE.match(map_id) or map_id not in self.infos:
            raise LSMError(f"unknown map {map_id!r}; GET /api/maps lists the loaded maps", field="map_id", status=404)
        return self.infos[map_id]

    def get(self, map_id: str) -> LatentMap:
        """The loaded map ``map_id`` (read on first use)."""
        info = self.info(map_id)
        with self.lock:
            m = self._recent.get(map_id)
            if m is None:
                m = self._alive.get(map_id)
            if m is not None:
                self._keep(map_id, m)
                return m
        with self._file_locks[map_id]:
            with self.lock:
                m = self._alive.get(map_id)
            if m is None:
                try:
                    # probed again only if the file changed since start-up; features memory-mapped (the
                    # pages are the page cache's: a background eval of the same file shares them)
                    m = read_map(probe(info.path), mmap=True)
                except LSMError:
                    with self.lock:
                        self._broken.add(map_id)
                    raise
                _ = m.offset  # the voxel lookup, built once here rather than in the first query
            with self.lock:
                self._alive[map_id] = m
                self._keep(map_id, m)
        self._on_change()
        return m

    def _keep(self, map_id: str, m: LatentMap) -> None:
        self._recent[map_id] = m
        self._recent.move_to_end(map_id)
        while len(self._recent) > self.max_loaded:
            self._recent.popitem(last=False)

    def loaded(self) -> list[str]:
        with self.lock:
            return [k for k in self.infos if k in self._alive]

    def encoder_for(self, m: LatentMap, *, timeout: float = 120.0):
        return self.encoders.encoder_for(m, timeout=timeout)

    def label_embeddings(self, m: LatentMap, enc, templates: str) -> np.ndarray:
        """(K, D) unit text embeddings of the map's query labels (``label_set.query_ids`` order)."""
        key = (cache_id(enc), templates, m.meta.label_set)
        with self.lock:
            e = self._label_emb.get(key)
        if e is None:
            ls = m.label_set
            e = embed_texts(enc, [ls.names[i] for i in ls.query_ids], templates)
            with self.lock:
                self._label_emb[key] = e
        return e

    def start_encoders(self) -> None:
        """Start loading (in background threads) every text encoder the maps need."""
        for enc_id in sorted({self.encoder_id or i.header.encoder for i in self.infos.values()}):
            self.encoders.start(enc_id)

    def warm(self, map_id: str | None = None) -> None:
        """Read the first map and prepare what its first queries need (label embeddings, segmentation,
        the post-processing's voxel graph and occupancy blur).

        Without ``map_id``: the first map whose data can be read (one that cannot is listed in
        ``load_errors`` and is no longer the map new sessions show)."""
        for mid in [map_id] if map_id else list(self.infos):
            if mid in self._broken:
                continue
            try:
                m = self.get(mid)
            except Exception as e:  # noqa: BLE001 - reported via /api/status
                self._warm_error(mid, e)
                continue
            try:
                enc = self.encoder_for(m)
                self.label_embeddings(m, enc, "none")
                self.segmentation.predicted(m, enc, "none")
                prepare_postprocess(m, PostProcess())  # the default vlmaps post-processing's voxel structures
            except Exception as e:  # noqa: BLE001 - reported via /api/status
                self._warm_error(mid, e)
            return

    def _warm_error(self, map_id: str, e: Exception) -> None:
        with self.lock:
            self.load_errors.append(f"{map_id}: {_without_folder(str(e), self.infos[map_id].path)}")

    def status(self) -> dict:
        with self.lock:
            errors = list(self.load_errors)
        return {**self.encoders.status(), "maps_loaded": self.loaded(), "load_errors": errors}


__all__ = ["MAP_ID_RE", "Encoders", "MapCatalogue", "MapInfo", "labels_payload"]
