"""2D projections of voxel features for the embedding projector (docs/dashboard.md, "Embedding projector").

What is projected: a seeded subsample of a map's voxels (``subsample``: at most ``size`` rows,
the same rows for the same map size, size and seed), each feature scaled to unit length first
(``normalise=True``, the default: queries score by cosine, so the direction of a feature is what
a query sees and its norm, which the mapping methods leave arbitrary, would otherwise dominate
the variance). PCA (``pca``) is exact: the leading eigenvectors of the covariance of the centred
float32 subsample (the same components as numpy's or scikit-learn's SVD of the centred data),
with a deterministic sign: the largest-magnitude loading of every component is positive
(scikit-learn's ``svd_flip`` convention for the components). Any voxel of the map, in the
subsample or not, is then placed by the same affine map (``Projection.transform``), so a voxel
picked in the 3D view can be marked and a region of the plane selects every voxel of the map.
The subsample's unit feature rows are kept with the projection (``unit``: float32, 30 MB for
20k rows of 384-d), so a new query's cosine scores on the subsample (``Projection.cosine``) cost
one small product (about 3 ms), not a gather and float16 conversion (about 50 ms on this shared
machine) or a pass over the whole map.

UMAP (``method="umap"``) is an optional extra: used only when ``umap-learn`` is importable
(:func:`available_methods`); it embeds the subsample only, so voxels outside it have no place.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from .errors import LSMError
from .threads import torch_threads

METHODS = ("pca", "umap")
DEFAULT_SIZE = 20_000


def available_methods() -> tuple[str, ...]:
    """The projection methods this installation can run: PCA always, UMAP when umap-learn is installed."""
    try:
        import umap  # noqa: F401 - an optional extra
    except Exception:  # noqa: BLE001 - any import failure means "not available"
        return ("pca",)
    return METHODS


def subsample(n: int, *, size: int = DEFAULT_SIZE, seed: int = 0) -> np.ndarray:
    """Sorted rows of a seeded uniform subsample of ``n`` rows without replacement (all rows if n <= size)."""
    if size < 1:
        raise LSMError("the subsample size must be at least 1", field="size")
    if n <= size:
        return np.arange(n, dtype=np.int64)
    rng = np.random.default_rng(int(seed))
    return np.sort(rng.choice(n, size=int(size), replace=False)).astype(np.int64)


def unit_rows(x: np.ndarray) -> np.ndarray:
    """float32 rows scaled to unit length (zero rows stay zero)."""
    x = np.asarray(x, np.float32)
    nrm = np.linalg.norm(x, axis=1, keepdims=True)
    return np.divide(x, nrm, out=np.zeros_like(x), where=nrm > 0)


@dataclass(frozen=True)
class PCA:
    """A fitted PCA: ``mean`` (D,), ``components`` (K, D) unit rows, their variances and variance shares."""

    mean: np.ndarray
    components: np.ndarray
    explained_variance: np.ndarray
    explained_ratio: np.ndarray

    def transform(self, x: np.ndarray) -> np.ndarray:
        """(M, K) float32 coordinates of rows ``x`` (M, D) (already normalised the way the fit's rows were)."""
        return ((np.asarray(x, np.float32) - self.mean) @ self.components.T).astype(np.float32)


def pca(x: np.ndarray, *, components: int = 2) -> PCA:
    """Exact PCA of the rows of ``x`` (M, D): eigenvectors of the covariance, largest first, signs fixed.

    The covariance (D x D) is the float32 product of the centred data, decomposed in float64
    (``torch.linalg.eigh``, one thread): exact where a randomised SVD (``torch.pca_lowrank``) is
    not, and about 0.2 s for 20k rows of 384-d features on this shared machine, where a thin SVD
    of the data took 5 s.
    """
    x = np.asarray(x, np.float32)
    if x.ndim != 2 or x.shape[0] < 2:
        raise LSMError(f"PCA needs at least 2 rows of features, got shape {x.shape}", field="features")
    k = int(components)
    if not 1 <= k <= x.shape[1]:
        raise LSMError(f"components must be in 1..{x.shape[1]}, got {k}", field="components")
    with torch_threads(1):  # several BLAS threads on shared cores are slower and erratic (backend/threads.py)
        t = torch.from_numpy(np.ascontiguousarray(x))
        mean = t.mean(dim=0, dtype=torch.float64)
        xc = t - mean.to(torch.float32)
        cov = (xc.T @ xc).to(torch.float64) / (x.shape[0] - 1)
        w, v = torch.linalg.eigh(cov)  # ascending
    w, v, mean = w.numpy(), v.numpy(), mean.numpy()
    comp = v[:, ::-1][:, :k].T.copy()  # (K, D), largest variance first
    big = np.argmax(np.abs(comp), axis=1)
    comp *= np.where(comp[np.arange(k), big] < 0, -1.0, 1.0)[:, None]
    var = np.clip(w[::-1][:k], 0.0, None)
    total = float(np.clip(w, 0.0, None).sum())
    return PCA(mean.astype(np.float32), comp.astype(np.float32), var, var / total if total > 0 else np.zeros(k))


@dataclass
class Projection:
    """A map's subsample projected to 2D: ``rows`` of the map, their ``xy`` and how to place other voxels."""

    method: str
    seed: int
    rows: np.ndarray  # (S,) int64 map rows, sorted
    xy: np.ndarray  # (S, 2) float32
    n_total: int  # voxels in the map
    normalise: bool = True
    fit: PCA | None = None  # PCA only: places any voxel
    unit: np.ndarray | None = None  # (S, D) float32 the subsample's feature rows scaled to unit length
    timing: dict = field(default_factory=dict)
    _all: np.ndarray | None = None

    @property
    def places_every_voxel(self) -> bool:
        return self.fit is not None

    def transform(self, features: np.ndarray) -> np.ndarray:
        """(M, 2) coordinates of raw feature rows (normalised as the fit's were); PCA only."""
        if self.fit is None:
            raise LSMError(f"a {self.method} projection places only its subsample", field="method", status=409)
        f = np.asarray(features, np.float32)
        return self.fit.transform(unit_rows(f) if self.normalise else f)

    def cosine(self, unit_query: np.ndarray) -> np.ndarray:
        """(S,) float32 cosine of the subsample's rows with a unit query vector (D,): ``LatentMap.cosine`` on
        those rows only (to float32 rounding; zero rows give 0)."""
        if self.unit is None:
            raise LSMError("this projection keeps no subsample features", field="features")
        return self.unit @ np.asarray(unit_query, np.float32)

    def all_xy(self, dot: Callable[[np.ndarray], np.ndarray], inv_norms: np.ndarray | None) -> np.ndarray:
        """(N, 2) coordinates of every voxel, computed once from the map's blocked ``dot`` (raw features
        times the components) and its ``inv_norms``: x' C^T = (x C^T) / |x| - mean C^T."""
        if self._all is None:
            if self.fit is None:
                raise LSMError(f"a {self.method} projection places only its subsample", field="method", status=409)
            c = self.fit.components
            d = np.asarray(dot(np.ascontiguousarray(c.T)), np.float32)
            if self.normalise:
                d = d * inv_norms[:, None]
            self._all = (d - self.fit.mean @ c.T).astype(np.float32)
        return self._all


def project(features: np.ndarray, rows: np.ndarray, *, method: str = "pca", seed: int = 0, n_total: int | None = None,
            normalise: bool = True) -> Projection:
    """Project the feature rows ``features[rows]`` to 2D with ``method`` (``pca``, or ``umap`` if installed)."""
    if method not in METHODS:
        raise LSMError(f"unknown projection method {method!r}; expected one of {', '.join(METHODS)}", field="method")
    if method not in available_methods():
        raise LSMError("the umap method needs the optional package umap-learn (pip install umap-learn); "
                       "pca works without it", field="method")
    t0 = time.perf_counter()
    x = np.asarray(features[rows], np.float32)
    unit = unit_rows(x)
    if normalise:
        x = unit
    t1 = time.perf_counter()
    fit = None
    if method == "pca":
        fit = pca(x, components=2)
        xy = fit.transform(x)
    else:  # pragma: no cover - only with the optional extra
        import umap

        xy = umap.UMAP(n_components=2, random_state=int(seed), metric="cosine" if not normalise else "euclidean"
                       ).fit_transform(x).astype(np.float32)
    t2 = time.perf_counter()
    return Projection(method, int(seed), np.asarray(rows, np.int64), np.ascontiguousarray(xy, np.float32),
                      int(n_total if n_total is not None else len(features)), normalise, fit, unit,
                      {"gather_ms": (t1 - t0) * 1e3, "fit_ms": (t2 - t1) * 1e3})


def inside_polygon(xy: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(N,) bool: which points ``xy`` (N, 2) lie inside ``polygon`` (V, 2) (even-odd rule, edges in any order)."""
    p = np.asarray(polygon, np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3 or not np.isfinite(p).all():
        raise LSMError("a selection region needs at least 3 finite (x, y) vertices", field="polygon")
    xy = np.asarray(xy, np.float64)
    lo, hi = p.min(axis=0), p.max(axis=0)
    cand = np.flatnonzero((xy[:, 0] >= lo[0]) & (xy[:, 0] <= hi[0]) & (xy[:, 1] >= lo[1]) & (xy[:, 1] <= hi[1]))
    x, y = xy[cand, 0], xy[cand, 1]
    inside = np.zeros(len(cand), bool)
    q = np.roll(p, -1, axis=0)
    for (x0, y0), (x1, y1) in zip(p, q):
        crosses = (y0 > y) != (y1 > y)
        if not crosses.any():
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < xc)
    out = np.zeros(len(xy), bool)
    out[cand[inside]] = True
    return out


__all__ = ["DEFAULT_SIZE", "METHODS", "PCA", "Projection", "available_methods", "inside_polygon", "pca", "project",
           "subsample", "unit_rows"]
