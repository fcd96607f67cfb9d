"""Geometry of the 3D view without viser: cameras, click rays, screen rectangles, per-map point arrays.

Pure helpers find voxels from the viewer's pointer events: :func:`ray_pick` (a click ray -> the
nearest voxel cube along it) and :func:`rect_select` (a screen rectangle under a camera -> the
voxels whose centres project inside it). :class:`GeometryCache` holds what every scene showing a
map shares, once per loaded map: its voxel centres as float32, its bounds, the height under its
ceiling, the rows below a height cut and each voxel's light (:func:`voxel_shade`).
"""

from __future__ import annotations

import contextlib
import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from viser import transforms as vtf

from backend.latent_map import LatentMap

__all__ = ["CameraPose", "GeometryCache", "MapGeometry", "box_segments", "budget_rows", "camera_looking_at",
           "grid_rows", "pack_points", "project", "ray_pick", "rect_select", "voxel_shade"]


# ---------------------------------------------------------------------------------------------
# cameras

@dataclass(frozen=True)
class CameraPose:
    """A camera as viser reports it: OpenCV convention (x right, y down, z forward)."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float]
    wxyz: tuple[float, float, float, float]
    fov: float  # vertical field of view, radians
    aspect: float  # width / height
    width: int
    height: int
    timestamp: float = 0.0

    def as_dict(self) -> dict:
        return {"position": list(self.position), "look_at": list(self.look_at), "up": list(self.up),
                "fov": self.fov, "aspect": self.aspect, "width": self.width, "height": self.height}


def camera_looking_at(position: Sequence[float], look_at: Sequence[float], up: Sequence[float] = (0, 0, 1), *,
                      fov: float = np.deg2rad(75.0), aspect: float = 1.0, width: int = 0, height: int = 0) -> CameraPose:
    """A :class:`CameraPose` from position, look-at point and up vector (OpenCV axes, as viser's)."""
    p = np.asarray(position, np.float64)
    z = np.asarray(look_at, np.float64) - p
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    if np.linalg.norm(x) < 1e-9:  # looking along the up vector: pick any right direction
        x = np.cross(z, [0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    wxyz = vtf.SO3.from_matrix(np.stack([x, y, z], axis=1)).wxyz  # world_from_camera
    return CameraPose(tuple(float(v) for v in p), tuple(float(v) for v in look_at), tuple(float(v) for v in up),
                      tuple(float(v) for v in wxyz), float(fov), float(aspect), int(width), int(height), 0.0)


def project(positions: np.ndarray, cam: CameraPose) -> tuple[np.ndarray, np.ndarray]:
    """Screen coordinates (N, 2) in [0, 1] (OpenCV image convention) and depth (N,)."""
    R = vtf.SO3(np.asarray(cam.wxyz, np.float64)).normalize().as_matrix()  # world_from_camera
    p = (np.asarray(positions, np.float64) - np.asarray(cam.position)) @ R  # camera coordinates
    z = p[:, 2]
    ty = np.tan(cam.fov / 2.0)
    tx = ty * cam.aspect
    with np.errstate(divide="ignore", invalid="ignore"):
        u = 0.5 + 0.5 * (p[:, 0] / z) / tx
        v = 0.5 + 0.5 * (p[:, 1] / z) / ty
    return np.stack([u, v], axis=1), z


def rect_select(positions: np.ndarray, cam: CameraPose, screen_min: Sequence[float],
                screen_max: Sequence[float]) -> np.ndarray:
    """Boolean (N,) mask of voxels in front of the camera whose centres project into the rectangle."""
    uv, z = project(positions, cam)
    lo = np.minimum(screen_min, screen_max)
    hi = np.maximum(screen_min, screen_max)
    return (z > 0) & (uv[:, 0] >= lo[0]) & (uv[:, 0] <= hi[0]) & (uv[:, 1] >= lo[1]) & (uv[:, 1] <= hi[1])


def ray_pick(positions: np.ndarray, origin: Sequence[float], direction: Sequence[float], *,
             cell_size: float) -> int | None:
    """Row of the first voxel cube (edge ``cell_size``, centred on ``positions``) the ray enters.

    Candidates are the voxels whose centre lies within the cube's circumradius of the ray; the
    exact ray / axis-aligned box (slab) test then picks the nearest entry. None when nothing is hit.
    """
    o = np.asarray(origin, np.float64)
    d = np.asarray(direction, np.float64)
    nd = np.linalg.norm(d)
    if not np.isfinite(nd) or nd == 0 or not np.all(np.isfinite(o)):
        return None
    d = d / nd
    rel = np.asarray(positions, np.float64) - o
    t = rel @ d
    perp2 = np.einsum("ij,ij->i", rel, rel) - t * t
    r = 0.5 * np.sqrt(3.0) * cell_size
    cand = np.flatnonzero((t > -r) & (perp2 <= r * r))
    if cand.size == 0:
        return None
    h = cell_size / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (positions[cand] - h - o) * inv
        t2 = (positions[cand] + h - o) * inv
    t1 = np.where(np.isnan(t1), -np.inf, t1)
    t2 = np.where(np.isnan(t2), np.inf, t2)
    t_in = np.minimum(t1, t2).max(axis=1)
    t_out = np.maximum(t1, t2).min(axis=1)
    hit = (t_in <= t_out) & (t_out > 0)
    if not hit.any():
        return None
    k = np.flatnonzero(hit)
    return int(cand[k[np.argmin(np.maximum(t_in[k], 0.0))]])


def box_segments(boxes: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """(12 * B, 2, 3) float32 edges of axis-aligned boxes given as (min corner, max corner)."""
    segs = []
    for lo, hi in boxes:
        c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        for a in range(8):
            for b in range(a + 1, 8):
                if bin(a ^ b).count("1") == 1:
                    segs.append([c[a], c[b]])
    return np.asarray(segs, np.float32).reshape(-1, 2, 3)


# ---------------------------------------------------------------------------------------------
# per-map arrays shared by every scene

@dataclass
class MapGeometry:
    """What the viewer needs of one map, computed once and shared by every scene that shows it."""

    points: np.ndarray  # (N, 3) float32 voxel centres in map coordinates
    lo: np.ndarray  # (3,) min corner of the centres
    hi: np.ndarray  # (3,) max corner
    ceiling_z: float | None  # height just below the ceiling (GT labels), map coordinates
    indices: np.ndarray | None = None  # (N, 3) integer grid cells (for the shading)
    labels: np.ndarray | None = None  # (N,) GT label ids (the point budget keeps every label visible)
    _shade: np.ndarray | None = None
    _shade_missing: int = 0  # rows of _shade not computed yet (NaN)
    _keys: tuple | None = None  # occupancy_keys(indices), for shading a subset of the rows
    cell_size: float = 0.0  # edge of a voxel (the precision the packed points must keep)
    _below: OrderedDict = field(default_factory=OrderedDict)
    _overviews: OrderedDict = field(default_factory=OrderedDict)
    _packed: OrderedDict = field(default_factory=OrderedDict)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _shade_lock: threading.Lock = field(default_factory=threading.Lock)

    def below(self, z: float | None) -> tuple[np.ndarray | None, np.ndarray]:
        """(rows, points) of the voxels at or below height ``z``; (None, all points) when z is None.

        A few cuts per map are kept: the sessions showing a map mostly share the same cut
        (the ceiling), so they share these arrays too.
        """
        if z is None:
            return None, self.points
        key = round(float(z), 6)

        def make():
            rows = np.flatnonzero(self.points[:, 2] <= key).astype(np.int32)
            return rows, np.ascontiguousarray(self.points[rows])
        return self._cached(self._below, key, make)

    def overview(self, z: float | None, budget: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows, points) of the overview under height ``z`` within ``budget`` points (:func:`budget_rows`
        of the voxels below the cut, labels kept), computed once per (cut, budget) and shared."""
        key = (None if z is None else round(float(z), 6), int(budget))

        def make():
            drawn = budget_rows(self.indices, self.labels, budget, rows=self.below(z)[0])
            return drawn, np.ascontiguousarray(self.points[drawn])
        return self._cached(self._overviews, key, make)

    def packed(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`pack_points` of one of this map's shared point arrays (an overview's, a cut's), made once:
        every scene drawing the same overview hands the clients the same packed array."""
        key = id(pts)
        hit = self._cached(self._packed, key, lambda: (pts, pack_points(pts, self.cell_size)), keep=8)
        if hit[0] is not pts:  # an id reused by a new array after the old one was dropped
            with self._lock:
                self._packed.pop(key, None)
            return self.packed(pts)
        return hit[1]

    def _cached(self, cache: OrderedDict, key, make, keep: int = 4):
        """``cache[key]``, made by ``make()`` outside the lock when missing; the ``keep`` most recently
        used entries stay (the sessions showing a map mostly share a few cuts and budgets)."""
        with self._lock:
            hit = cache.get(key)
            if hit is not None:
                cache.move_to_end(key)
                return hit
        hit = make()
        with self._lock:
            cache[key] = hit
            while len(cache) > keep:
                cache.popitem(last=False)
        return hit

    @property
    def shade(self) -> np.ndarray:
        """(N,) float32 light factor of every voxel (:func:`voxel_shade`), computed once per map."""
        if self._shade is None or self._shade_missing:
            sh = voxel_shade(self.indices, self.points, keys=self._sorted_keys()) if self.indices is not None \
                else np.ones(len(self.points), np.float32)
            with self._lock:
                self._shade, self._shade_missing = sh, 0
        return self._shade

    def shade_of(self, rows: np.ndarray | None, *, background: bool = False) -> np.ndarray:
        """The light factor of map ``rows`` only (None: every voxel): under a point budget the view
        draws a fraction of a large map, and its first picture should not wait for the light of
        the rest. Computed rows are kept (a per-map array, filled as rows are asked for)."""
        if rows is None or self.indices is None:
            return self.shade if rows is None else self.shade[rows]
        with self._lock:
            if self._shade is None:
                self._shade = np.full(len(self.points), np.nan, np.float32)
                self._shade_missing = len(self.points)
            sh = self._shade
            if not self._shade_missing:
                return sh[rows]
        if np.isnan(sh[rows]).any():
            # one computation at a time: a second scene asking for the same rows (the overview made at map
            # load) waits for it rather than computing them twice. Background work (``background``: a lower
            # priority thread) never holds that lock: a request would wait for a thread starved of CPU
            with contextlib.nullcontext() if background else self._shade_lock:
                todo = np.unique(rows[np.isnan(sh[rows])])
                if len(todo):
                    val = voxel_shade(self.indices, self.points, rows=todo, keys=self._sorted_keys())
                    with self._lock:
                        fresh = np.isnan(sh[todo])
                        sh[todo[fresh]] = val[fresh]
                        self._shade_missing -= int(fresh.sum())
        return sh[rows]

    def _sorted_keys(self):
        if self._keys is None:
            self._keys = occupancy_keys(self.indices)
        return self._keys


def pack_points(pts: np.ndarray, cell_size: float) -> tuple[np.ndarray, np.ndarray]:
    """(centre, points - centre) of a node's points, the second as float16 when that keeps every centre
    within an eighth of a voxel (else float32): half the bytes over the websocket and in the browser.

    float16 has 11 significant bits: around a house's centre (coordinates within +-8 m) the rounding is
    at most 2 mm, a tenth of a 0.02 m voxel; farther out, or for finer voxels, the points stay float32.
    The viewer's picking and selections use the map's own float32/float64 centres, never these.
    """
    pts = np.asarray(pts, np.float32)
    if len(pts) == 0:
        return np.zeros(3), pts
    lo, hi = pts.min(axis=0).astype(np.float64), pts.max(axis=0).astype(np.float64)
    centre = np.round((lo + hi) / 2.0, 3)
    r = float(np.max(np.maximum(np.abs(hi - centre), np.abs(lo - centre))))
    half_ulp = 2.0 ** (np.floor(np.log2(r)) - 11) if r > 0 else 0.0  # float16: 10 stored mantissa bits
    if r < 60000 and half_ulp <= cell_size / 8.0:
        return centre, (pts - centre.astype(np.float32)).astype(np.float16)
    return centre, np.ascontiguousarray(pts - centre.astype(np.float32))


# the viewer's fixed light: from the front left, above (world, z up); the least light a side gets
LIGHT = np.array([-0.45, -0.6, 0.66]) / np.linalg.norm([-0.45, -0.6, 0.66])
AMBIENT = 0.5
SIDE_MAX = 0.9  # a side is always darker than a top
CONTACT = 0.13  # darkening of a top per side neighbour one cell up (at the foot of a wall, a sofa)
_FACES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.int64)


def occupancy_keys(indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sorted cell keys, grid min corner - 1, grid shape + 2) of a map's voxels, for :func:`voxel_shade`."""
    idx = np.asarray(indices, np.int64)
    lo = idx.min(axis=0) - 1
    shape = idx.max(axis=0) - lo + 2
    loc = idx - lo
    return np.sort((loc[:, 0] * shape[1] + loc[:, 1]) * shape[2] + loc[:, 2]), lo, shape


def voxel_shade(indices: np.ndarray, points: np.ndarray, *, rows: np.ndarray | None = None,
                keys: tuple | None = None) -> np.ndarray:
    """(N,) float32 in (0, 1]: how lit each voxel is, from the occupancy of its grid neighbours.

    Tops keep their colour exactly (a voxel whose cell above is empty: floors, seats, table tops),
    so what the view shows most is the legend's colour, except where something rises beside them
    (``CONTACT`` per occupied side neighbour one cell up: a dark band at the foot of walls and
    furniture, which outlines them seen from straight above too) or stands a little above them
    (under a table, a shelf). Other voxels are sides: a
    Lambert term of the sum of their exposed faces' normals under one fixed light, at most
    ``SIDE_MAX``. The viewer multiplies the colours of every colouring by it, so a house reads as
    a house in flat match colours too; the colours a scene keeps (and its PLY export) are unshaded.

    ``rows``: the light of those voxels only (their neighbours are looked up among every voxel;
    ``keys``: :func:`occupancy_keys` of ``indices``, when the caller keeps it).
    """
    if len(indices) == 0:
        return np.ones(0, np.float32)
    keys, lo, shape = keys if keys is not None else occupancy_keys(indices)
    idx = np.asarray(indices if rows is None else np.asarray(indices)[rows], np.int64)
    n = len(idx)
    if n == 0:
        return np.ones(0, np.float32)

    def key(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The cell keys of ``a`` and which are inside the grid (a key outside would alias another cell:
        a voxel a few cells below the top looking up, to the floor of the next row)."""
        loc = a - lo
        inside = ((loc >= 0) & (loc < shape)).all(axis=1)
        return np.where(inside, (loc[:, 0] * shape[1] + loc[:, 1]) * shape[2] + loc[:, 2], 0), inside

    def occupied(a: np.ndarray) -> np.ndarray:
        q, inside = key(a)
        pos = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
        return inside & (keys[pos] == q)

    normal = np.zeros((n, 3))
    contact = np.zeros(n)
    top_open = ~occupied(idx + [0, 0, 1])
    for f in _FACES:
        open_face = top_open if f[2] == 1 else ~occupied(idx + f)
        normal += open_face[:, None] * f
        if f[2] == 0:
            contact += occupied(idx + f + [0, 0, 1])
    length = np.linalg.norm(normal, axis=1)
    normal = normal / np.maximum(length, 1e-9)[:, None]
    side = np.minimum(AMBIENT + (1 - AMBIENT) * np.clip(normal @ LIGHT, 0.0, 1.0), SIDE_MAX)
    above = np.zeros(n)
    for dz in (2, 3, 4):  # an open top with occupied cells a little above it
        above += occupied(idx + [0, 0, dz])
    top = (1.0 - CONTACT * contact) * (1.0 - 0.12 * above)
    return np.clip(np.where(top_open, top, side), 0.2, 1.0).astype(np.float32)


def _ceiling_z(m: LatentMap, points: np.ndarray) -> float | None:
    if m.labels is None:
        return None
    lab = m.label_set.find("ceiling")
    if lab is None:
        return None
    z = points[m.labels == lab, 2]
    if z.size < 50:
        return None
    return float(np.percentile(z, 5)) - 0.5 * m.cell_size


def _map_keys(m: LatentMap) -> tuple | None:
    """The map's own sorted cell keys as :func:`voxel_shade` takes them ((keys, corner, shape): its voxel
    lookup, built when it loaded), so the light needs no second sort of every voxel's key; None if absent."""
    try:
        keys, _, off, shape = m._index
    except (AttributeError, ValueError, TypeError):
        return None
    return keys, np.asarray(off, np.int64), np.asarray(shape, np.int64)


class GeometryCache:
    """:class:`MapGeometry` per loaded map, dropped with the map (weak keys): thread-safe."""

    def __init__(self) -> None:
        self._by_map: "weakref.WeakKeyDictionary[LatentMap, MapGeometry]" = weakref.WeakKeyDictionary()
        self._lock = threading.Lock()

    def __call__(self, m: LatentMap) -> MapGeometry:
        with self._lock:
            g = self._by_map.get(m)
        if g is not None:
            return g
        pts = np.ascontiguousarray(m.positions, dtype=np.float32)
        g = MapGeometry(pts, pts.min(axis=0).astype(np.float64), pts.max(axis=0).astype(np.float64),
                        _ceiling_z(m, pts), np.asarray(m.indices),
                        None if m.labels is None else np.asarray(m.labels), cell_size=float(m.cell_size),
                        _keys=_map_keys(m))
        with self._lock:
            return self._by_map.setdefault(m, g)


# ---------------------------------------------------------------------------------------------
# the point budget: which rows a map's cloud draws when it has more voxels than the budget

def grid_rows(indices: np.ndarray, rows: np.ndarray, n_max: int, *, seed: int = 0) -> np.ndarray:
    """At most ``n_max`` of ``rows`` (int64, map rows): one voxel per cell of a coarser grid.

    Voxel-grid downsampling on the integer grid indices: the cells of a grid ``s`` times coarser
    (``s`` a float >= 1, grown until the occupied coarse cells fit ``n_max``), one voxel each (a
    seeded random one of the cell), then topped up to ``n_max`` with seeded random others, so the
    budget is used and the extent of ``rows`` is kept (every coarse cell keeps a voxel).
    Deterministic: the same rows for the same input and seed. Returns sorted rows.

    One voxel per cell without sorting while the coarse grid is small (at most ``_DENSE`` cells: a
    write of every voxel's position into a table of the cells, the last write of a random order
    winning), else ``np.unique`` of the cell keys.
    """
    rows = np.asarray(rows, np.int64)
    if n_max <= 0 or len(rows) == 0:
        return rows[:0]
    if len(rows) <= n_max:
        return np.sort(rows)
    n = len(rows)
    perm = np.random.default_rng(seed).permutation(n)
    idx = np.asarray(indices)[rows].astype(np.float32)
    idx -= idx.min(axis=0)
    s = max(1.0, float(np.sqrt(n / n_max)))  # surfaces (what maps are) thin out with the square
    for _ in range(16):
        c = np.floor(idx * np.float32(1.0 / s)).astype(np.int64)
        dims = c.max(axis=0) + 1
        key = (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]
        n_cells = int(np.prod(dims))
        if n_cells <= _DENSE:
            table = np.full(n_cells, -1, np.int32)
            table[key[perm]] = perm.astype(np.int32)
            occ = table[table >= 0]
        else:
            _, first = np.unique(key[perm], return_index=True)
            occ = perm[first]
        if len(occ) <= n_max:
            break
        s *= max(1.05, float(np.sqrt(len(occ) / n_max)) * 1.01)
    else:  # scattered voxels (each its own cell far up the grid): a seeded random n_max of the cells' voxels
        occ = np.sort(occ)[np.random.default_rng(seed + 1).permutation(len(occ))[:n_max]]
    chosen = np.zeros(n, bool)
    chosen[occ] = True
    rest = perm[~chosen[perm]][: n_max - len(occ)]  # perm is random: the first of the others
    chosen[rest] = True
    return rows[chosen]


_DENSE = 16_000_000


def budget_rows(indices: np.ndarray, labels: np.ndarray | None, budget: int, *, rows: np.ndarray | None = None,
                keep: np.ndarray | None = None, seed: int = 0) -> np.ndarray:
    """The rows a cloud draws under a point budget: a subset of ``rows`` (default every row), sorted.

    - every row of ``keep`` (bool (N,) or row numbers, e.g. a query's matches) that is in ``rows``;
      if those alone exceed ``budget``, a voxel-grid downsample of them (:func:`grid_rows`: their
      extent kept) of ``budget`` rows;
    - every ground-truth label present in ``rows`` keeps at least one voxel, and small labels
      (at most a quarter of the remaining budget shared by the labels) are kept whole, smallest first;
    - the rest of the budget: a voxel-grid downsample of the other rows.

    Never more than ``budget`` rows, except one voxel per label beyond it when the kept rows
    alone fill it. All of ``rows`` when they fit. Deterministic (``seed``).
    """
    n_all = len(indices)
    rows = np.arange(n_all, dtype=np.int64) if rows is None else np.asarray(rows, np.int64)
    budget = int(budget)
    if len(rows) <= budget:
        return rows
    inside = np.zeros(n_all, bool)
    inside[rows] = True
    take = np.zeros(n_all, bool)
    if keep is not None:
        keep = np.asarray(keep)
        k = np.flatnonzero(keep) if keep.dtype == bool else keep.astype(np.int64)
        k = k[inside[k]]
        take[k if len(k) <= budget else grid_rows(indices, k, budget, seed=seed)] = True
    left = budget - int(take.sum())
    if labels is not None:
        lab = np.asarray(labels)[rows].astype(np.int64)
        present, first, counts = np.unique(lab, return_index=True, return_counts=True)
        take[rows[first]] = True  # one voxel of every label
        left = budget - int(take.sum())
        if left > 0:
            cap = left // (4 * len(present))
            small = present[counts <= cap]
            if len(small):
                whole = np.isin(lab, small)
                take[rows[whole]] = True
                left = budget - int(take.sum())
    if left > 0:
        others = rows[~take[rows]]
        take[grid_rows(indices, others, left, seed=seed)] = True
    return np.flatnonzero(take)
