"""LatentMap: the one map type that crosses every boundary of LSM Inspector."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import LSMError
from .labels import LabelSet, get_label_set
from .pages import release

# backend.products (torch, native kernels) is imported where a product is made, never at import time:
# header reads (`lsm info`, backend.io.read_header) import this module and stay free of torch.


MAX_EXTENT_M = 1e9  # voxel centres, origin and cell size must lie within this many metres


def check_frame(origin, cell_size, *, path=None) -> None:
    """The map frame alone (no indices needed, so header reads can apply it): ``cell_size`` a
    positive number below :data:`MAX_EXTENT_M` and ``origin`` 3 finite numbers within it. A map
    whose frame fails cannot have its voxel centres within 1e9 m of (0, 0, 0)."""
    cell = float(cell_size)
    if not (cell > 0 and np.isfinite(cell)):
        raise LSMError(f"expected a positive number of metres, got {cell_size}", path=path, field="cell_size")
    if cell > MAX_EXTENT_M:
        raise LSMError(f"voxel centres reach beyond 1e9 m with a cell size of {cell:.3g} m; expected a map within "
                       f"1e9 m of the origin (is the cell size wrong?)", path=path, field="cell_size")
    o = np.asarray(origin, dtype=np.float64)
    if o.shape != (3,) or not np.all(np.isfinite(o)):
        raise LSMError("expected 3 finite numbers", path=path, field="origin")
    if np.abs(o).max() > MAX_EXTENT_M:
        raise LSMError(f"voxel centres reach about {np.abs(o).max():.3g} m (the origin); expected a map within 1e9 m "
                       f"of (0, 0, 0) (is the origin wrong?)", path=path, field="origin")


@dataclass
class MapMeta:
    """What produced a map and where it came from."""

    method: str = "unknown"
    encoder: str = "unknown"
    label_set: str = "mpcat40"
    scene: str = "unnamed"
    sources: tuple[str, ...] = ()
    simulated: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(eq=False)
class LatentMap:
    """A voxel map whose occupied voxels carry raw visual-language features.

    Arrays (N voxels, D feature dimensions):

    - ``indices``: (N, 3) int32 integer grid indices, unique rows.
    - ``features``: (N, D) float16 or float32, stored exactly as the mapping method produced them
      (not normalised). Score by cosine; zero rows have similarity 0 with everything.
    - ``labels``: optional (N,) int16 ground-truth ids of ``meta.label_set`` (mpcat40).
    - ``instances``: optional (N,) int32 instance ids, -1 = none.
    - ``rgb``: optional (N, 3) uint8.
    - ``weights``: optional (N,) float32 observation weights (used when re-voxelising).

    The metric centre of voxel i is ``origin + (indices[i] + 0.5) * cell_size``; centres must lie
    within 1e9 m of (0, 0, 0) and weights be >= 0 (anything else is a wrong cell size, origin or file).
    Voxels are found by a sorted-key lookup (:meth:`lookup`) whose size follows N, never a dense volume.
    """

    indices: np.ndarray
    features: np.ndarray
    cell_size: float
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    labels: np.ndarray | None = None
    instances: np.ndarray | None = None
    rgb: np.ndarray | None = None
    weights: np.ndarray | None = None
    meta: MapMeta = field(default_factory=MapMeta)
    path: Path | None = None
    validate: bool = True

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._norms: np.ndarray | None = None
        self._inv_norms: np.ndarray | None = None
        self._grid: tuple | None = None  # see _index
        self._fastpath = None  # backend/query/fastpath.py: the basis of this map, once made
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
        self.cell_size = float(self.cell_size)
        if self.validate:
            self._check()

    # ------------------------------------------------------------------ validation
    def _err(self, fld: str, msg: str) -> LSMError:
        return LSMError(msg, path=self.path, field=fld)

    def _check(self) -> None:
        idx, f = self.indices, self.features
        if not isinstance(idx, np.ndarray) or idx.ndim != 2 or idx.shape[1] != 3:
            raise self._err("indices", f"expected an integer array (N, 3), got shape {getattr(idx, 'shape', None)}")
        if not np.issubdtype(idx.dtype, np.integer):
            raise self._err("indices", f"expected integers, got {idx.dtype}")
        if idx.dtype != np.int32:
            if idx.size and (idx.min() < np.iinfo(np.int32).min or idx.max() > np.iinfo(np.int32).max):
                raise self._err("indices", "values do not fit in int32")
            self.indices = idx = idx.astype(np.int32)
        n = idx.shape[0]
        if n == 0:
            raise self._err("indices", "the map has no voxels (N = 0)")
        if not isinstance(f, np.ndarray) or f.ndim != 2 or f.shape[0] != n:
            raise self._err("features", f"expected (N={n}, D), got shape {getattr(f, 'shape', None)}")
        if f.dtype not in (np.float16, np.float32):
            if np.issubdtype(f.dtype, np.floating):
                self.features = f = f.astype(np.float32)
            else:
                raise self._err("features", f"expected float16 or float32, got {f.dtype}")
        if f.shape[1] < 1:
            raise self._err("features", "feature dimension D is 0")
        check_frame(self.origin, self.cell_size, path=self.path)
        corners = self.origin + (np.stack([idx.min(axis=0), idx.max(axis=0)]).astype(np.float64) + 0.5) * self.cell_size
        if not np.all(np.isfinite(corners)) or np.abs(corners).max() > MAX_EXTENT_M:
            raise self._err("cell_size", f"voxel centres reach {np.abs(corners).max():.3g} m; expected a map "
                                         f"within 1e9 m of the origin (is the cell size or origin wrong?)")
        # NaN / Inf, and norms in one chunked pass
        norms = self.norms  # raises on non-finite rows
        if not np.any(norms > 0):
            raise self._err("features", "every feature vector is zero; nothing can be queried")
        self.labels = self._opt(self.labels, "labels", (n,), np.int16, integer=True)
        if self.labels is not None and self.labels.size:
            ls = self.label_set
            lo, hi = int(self.labels.min()), int(self.labels.max())
            if lo < 0 or hi >= len(ls):
                raise self._err("labels", f"ids must be in 0..{len(ls) - 1} ({ls.name}), got {lo}..{hi}")
        self.instances = self._opt(self.instances, "instances", (n,), np.int32, integer=True)
        self.rgb = self._opt(self.rgb, "rgb", (n, 3), np.uint8, integer=True)
        self.weights = self._opt(self.weights, "weights", (n,), np.float32, integer=False)
        if self.weights is not None and not np.all(np.isfinite(self.weights)):
            raise self._err("weights", "contains NaN or Inf")
        if self.weights is not None and self.weights.size and float(self.weights.min()) < 0:
            raise self._err("weights", f"negative weight {float(self.weights.min()):g} at row "
                                       f"{int(np.argmin(self.weights))}; expected observation weights >= 0")
        # unique voxels
        if not self._unique():
            raise self._err("indices", "duplicate voxel indices (every occupied voxel must appear once)")

    def _opt(self, a, name, shape, dtype, *, integer: bool):
        if a is None:
            return None
        a = np.asarray(a)
        if a.ndim == 2 and len(shape) == 1 and a.shape[1] == 1:
            a = a[:, 0]
        if a.shape != shape:
            raise self._err(name, f"expected shape {shape}, got {a.shape}")
        if integer and not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.bool_)):
            if name == "rgb" and np.issubdtype(a.dtype, np.floating):
                if not np.all(np.isfinite(a)):
                    raise self._err(name, "contains NaN or Inf")
                scale = 255.0 if a.size and a.max() <= 1.0 else 1.0
                return np.clip(np.rint(a * scale), 0, 255).astype(np.uint8)
            raise self._err(name, f"expected integers, got {a.dtype}")
        if a.dtype != dtype:
            if integer and a.size:
                info = np.iinfo(dtype)
                if a.min() < info.min or a.max() > info.max:
                    raise self._err(name, f"values {a.min()}..{a.max()} do not fit in {np.dtype(dtype).name}")
            a = a.astype(dtype)
        return a

    # ------------------------------------------------------------------ basic properties
    @property
    def n(self) -> int:
        return int(self.indices.shape[0])

    @property
    def dim(self) -> int:
        return int(self.features.shape[1])

    @property
    def label_set(self) -> LabelSet:
        return get_label_set(self.meta.label_set)

    @property
    def name(self) -> str:
        """Short display name: scene / method / cell size."""
        return f"{self.meta.scene}/{self.meta.method}/{self.cell_size:g}m"

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) float64 metric voxel centres."""
        return self.origin + (self.indices.astype(np.float64) + 0.5) * self.cell_size

    # ------------------------------------------------------------------ features
    @property
    def norms(self) -> np.ndarray:
        """(N,) float32 L2 norms of the raw features (computed once, in blocks)."""
        if self._norms is None:
            with self._lock:
                if self._norms is None:
                    from .products import row_norms

                    out = row_norms(self.features)
                    bad = ~np.isfinite(out)
                    if bad.any():
                        raise self._err("features", f"row {int(np.argmax(bad))} contains NaN or Inf")
                    self._norms = out
        return self._norms

    def release_pages(self) -> bool:
        """Drop the pages of memory-mapped features from this process (``madvise(DONTNEED)``,
        backend/pages.py): they stay in the page cache (shared with other readers) and come back on
        the next access as minor faults. The passes of backend/products.py already do this block by
        block; this is for whatever read rows another way (a sample, a gather). Features read into
        memory, and mappings not opened read-only, are left alone (False)."""
        return release(self.features)

    @property
    def n_zero_features(self) -> int:
        return int((self.norms == 0).sum())

    def dot(self, vectors: np.ndarray) -> np.ndarray:
        """Raw features times ``vectors`` (D,) or (D, K): float32 result (N,) or (N, K).

        Float16 features are converted to float32 block by block and multiplied in float32 (never
        a float16 product, and ``vectors`` are used in float32).
        """
        v = np.ascontiguousarray(vectors, dtype=np.float32)
        if v.ndim not in (1, 2) or v.shape[0] != self.dim:
            raise LSMError(f"vector dimension {v.shape[0] if v.ndim else '()'} does not match the map's feature "
                           f"dimension {self.dim}", path=self.path, field="features")
        from .products import dot

        return dot(self.features, v)

    @property
    def inv_norms(self) -> np.ndarray:
        """(N,) float32 1 / norm of every feature row, 0 for zero rows (a zero vector has cosine 0)."""
        if self._inv_norms is None:
            n = self.norms
            self._inv_norms = np.where(n > 0, 1.0 / np.maximum(n, 1e-30), 0.0).astype(np.float32)
        return self._inv_norms

    def cosine(self, vectors: np.ndarray) -> np.ndarray:
        """Cosine similarity of every voxel with unit ``vectors`` (D,) or (D, K); zero rows give 0."""
        d = self.dot(vectors)
        inv = self.inv_norms
        return d * (inv if d.ndim == 1 else inv[:, None])

    # ------------------------------------------------------------------ grid
    _MAX_KEYS = 1 << 62  # bounding-box cells a linear int64 key can address

    @property
    def offset(self) -> np.ndarray:
        """(3,) int64 smallest index per axis: the corner of the bounding box."""
        return self._index[2]

    @property
    def _index(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int]]:
        """(sorted linear keys, their rows, offset, bounding-box shape): a sorted-key lookup whose size
        follows N, not the bounding box, so sparse or far-apart maps cost nothing extra."""
        if self._grid is None:
            with self._lock:
                if self._grid is None:
                    off = self.indices.min(axis=0).astype(np.int64)  # int64: int32 extents overflow int32
                    shape = tuple(int(x) for x in self.indices.max(axis=0).astype(np.int64) - off + 1)
                    if float(shape[0]) * shape[1] * shape[2] >= self._MAX_KEYS:
                        raise self._err("indices", f"bounding box of {shape} cells is too large to index; "
                                                   f"expected a map spanning fewer than 2^62 cells")
                    keys = self._keys(self.indices, off, shape)
                    order = np.argsort(keys, kind="stable").astype(np.int32)
                    self._grid = (keys[order], order, off, shape)
        return self._grid

    @staticmethod
    def _keys(indices: np.ndarray, off: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
        loc = np.asarray(indices, dtype=np.int64) - off
        return (loc[:, 0] * shape[1] + loc[:, 1]) * shape[2] + loc[:, 2]

    def _unique(self) -> bool:
        keys = self._index[0]
        return not bool(np.any(keys[1:] == keys[:-1]))

    def lookup(self, indices: np.ndarray) -> np.ndarray:
        """Row of each given grid index (M, 3), -1 where no voxel is occupied."""
        keys, rows, off, shape = self._index
        loc = np.asarray(indices, dtype=np.int64).reshape(-1, 3) - off
        inside = np.all((loc >= 0) & (loc < np.array(shape)), axis=1)
        out = np.full(len(loc), -1, dtype=np.int32)
        q = self._keys(loc[inside], np.zeros(3, np.int64), shape)
        pos = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
        hit = keys[pos] == q
        out[np.flatnonzero(inside)[hit]] = rows[pos[hit]]
        return out

    def to_dense(self, values: np.ndarray, fill=0) -> np.ndarray:
        """Scatter per-voxel ``values`` (N,) into a dense bounding-box volume (allocated on request only)."""
        _, _, off, shape = self._index
        out = np.full(shape, fill, dtype=np.asarray(values).dtype)
        loc = self.indices - off
        out[loc[:, 0], loc[:, 1], loc[:, 2]] = values
        return out

    def from_dense(self, volume: np.ndarray) -> np.ndarray:
        """Read a dense bounding-box volume back on occupied voxels only."""
        loc = self.indices - self.offset
        return volume[loc[:, 0], loc[:, 1], loc[:, 2]]

    # ------------------------------------------------------------------ misc
    def label_counts(self) -> dict[str, int]:
        """Voxels per ground-truth label name (labels present only, in id order); {} without labels."""
        return {} if self.labels is None else self.label_set.counts(self.labels)

    def summary(self) -> dict[str, Any]:
        return {
            "path": str(self.path) if self.path else None,
            "scene": self.meta.scene,
            "method": self.meta.method,
            "encoder": self.meta.encoder,
            "dim": self.dim,
            "n_voxels": self.n,
            "cell_size": self.cell_size,
            "origin": [float(x) for x in self.origin],
            "labels": self.label_counts(),
        }

    def __repr__(self) -> str:
        return (f"LatentMap({self.name}, N={self.n}, D={self.dim}, {self.features.dtype}, "
                f"encoder={self.meta.encoder!r})")

