"""Surface voxelisation of a procedural house at a given cell size.

Every triangle of every object's trimesh parts is sampled regularly (:func:`lattice_points`: rows
parallel to its longest edge, samples at most ``sample_spacing_frac x cell`` = half a cell apart);
each sample marks its voxel occupied and carries an equal share of the triangle's area (and
colour). Neighbouring samples, also across a shared edge and across the intersection of two
touching parts, are less than a cell apart, so their voxels touch: every connected surface becomes
a 26-connected shell about one voxel thick.

Only voxels that a camera in the rooms could see are kept (``visible_only``): voxels with one of
their 26 neighbours in the air reachable from the rooms (a 6-connected flood fill of the empty cells
from seeds at mid-height). Hidden faces inside composed primitives (the inside of a sofa, the underside
of a cabinet standing on the floor) are dropped, as they are in a real RGB-D map.

A voxel that several objects pass through goes to the one with the highest priority
(``catalogue.PRIORITY``: walls < doors and windows < furniture < things on furniture), then the
larger area. If that carves an object into pieces, only its largest 26-connected piece is kept
(the rest are dropped), so every instance is connected. The per-voxel area of *every* object is
kept as a sparse composition matrix: the simulated mapping methods mix features with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from ..voxels import cell_of
from .catalogue import PRIORITY
from .houses import House
from .params import SimParams

MARGIN_M = 0.3  # empty border around the house in the voxel grid
STRUCT26 = np.ones((3, 3, 3), bool)


@dataclass
class Voxels:
    """A house voxelised at ``cell_size``; rows are sorted by grid index (x, then y, then z)."""

    cell_size: float
    origin: np.ndarray  # (3,) metric corner of index (0, 0, 0)
    indices: np.ndarray  # (N, 3) int32
    obj: np.ndarray  # (N,) int32 row of house.objects owning the voxel
    area: np.ndarray  # (N,) float32 surface area (m2) of all objects inside the voxel
    comp: sp.csr_matrix  # (N, n_objects) float32 area of each object inside each voxel
    rgb: np.ndarray  # (N, 3) uint8
    n_hidden: int  # voxels dropped as invisible (no neighbour in reachable air)
    n_fragments: int  # voxels dropped to keep every instance connected

    @property
    def n(self) -> int:
        return int(self.indices.shape[0])

    @property
    def positions(self) -> np.ndarray:
        return self.origin + (self.indices + 0.5) * self.cell_size


def voxelise(house: House, cell_size: float, *, params: SimParams | None = None,
             seed: int = 0) -> Voxels:
    """Voxelise ``house`` at ``cell_size`` metres (cached on the house per cell size and seed)."""
    key = ("voxels", round(float(cell_size), 9), int(seed))
    if key in house.cache:
        return house.cache[key]
    p = params or SimParams()
    cs = float(cell_size)
    objs = house.objects
    n_obj = len(objs)
    # the grid: plane coordinates on multiples of 0.1 m sit mid-cell for 0.02/0.05/0.1 m cells
    k = int(np.ceil(MARGIN_M / cs))
    origin = np.full(3, -(k + 0.5) * cs)
    dims = (np.ceil((np.array([house.width, house.depth, house.height]) + 2 * MARGIN_M) / cs) + 2 * k + 2).astype(np.int64)

    verts, faces, fobj, frgb, off = [], [], [], [], 0
    for oi, o in enumerate(objs):
        for m, rgb in o.parts:
            verts.append(np.asarray(m.vertices, np.float64))
            faces.append(np.asarray(m.faces, np.int64) + off)
            fobj.append(np.full(len(m.faces), oi, np.int32))
            frgb.append(np.tile(np.asarray(rgb, np.float32), (len(m.faces), 1)))
            off += len(m.vertices)
    V, F = np.concatenate(verts), np.concatenate(faces)
    pts, pface, pw = lattice_points(V[F], p.sample_spacing_frac * cs)
    cell = cell_of(pts, cs, origin)
    if cell.min() < 0 or np.any(cell.max(axis=0) >= dims):
        raise AssertionError("geometry outside the voxel grid")
    ck = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    del pts, cell
    # one record per lattice point: (voxel, object) with its share of the triangle's area
    co = np.concatenate(fobj)[pface]
    fc = np.concatenate(frgb)[pface]
    pair = ck * n_obj + co
    upair, inv = np.unique(pair, return_inverse=True)
    a = np.bincount(inv, pw)
    crgb = np.stack([np.bincount(inv, pw * fc[:, c]) for c in range(3)], 1)
    del ck, co, fc, pw, pair, inv
    pk, po = upair // n_obj, (upair % n_obj).astype(np.int32)
    ukey, prow = np.unique(pk, return_inverse=True)
    # the owner of each voxel: highest priority, then largest area
    pri = np.array([PRIORITY[o.label_name] for o in objs], np.int32)[po]
    order = np.lexsort((-a, -pri, prow))
    first = order[np.r_[True, prow[order][1:] != prow[order][:-1]]]
    owner = po[first]
    base_rgb = crgb[first] / a[first][:, None]
    idx3 = np.stack(np.unravel_index(ukey, tuple(dims)), 1).astype(np.int32)

    visible = _visible(idx3, house, origin, cs) if p.visible_only else np.ones(len(owner), bool)
    keep = _connected_owners(idx3, owner, n_obj, visible)
    n_hidden, n_fragments = int((~visible).sum()), int((visible & ~keep).sum())
    newrow = np.cumsum(keep) - 1
    sel = keep[prow]
    comp = sp.csr_matrix((a[sel].astype(np.float32), (newrow[prow[sel]], po[sel])), shape=(int(keep.sum()), n_obj))
    comp.sum_duplicates()
    idx3, owner, base_rgb = idx3[keep], owner[keep], base_rgb[keep]
    area = np.asarray(comp.sum(axis=1)).ravel().astype(np.float32)

    pos = origin + (idx3 + 0.5) * cs
    rng = np.random.default_rng([int(house.seed), int(seed), int(round(cs * 1e6)), 7])
    rgb = texture(base_rgb, pos, owner, house, rng, p.rgb_noise)
    out = Voxels(cs, origin, idx3, owner.astype(np.int32), area, comp, rgb, n_hidden, n_fragments)
    house.cache[key] = out
    return out


def lattice_points(tri: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Regular samples of triangles (T, 3, 3): points (P, 3), their triangle (P,), area share (P,).

    Triangle abc, with ab its longest edge, is sampled in rows parallel to ab: row j of
    n = ceil(height / spacing) + 1 rows runs from a + t (c - a) to b + t (c - b), t = j / (n - 1), with
    points at most ``spacing`` apart (the last row is the vertex c). Neighbouring samples are less
    than 1.2 x spacing apart whatever the triangle's shape, so slivers cost no more than their area.
    The samples of a triangle share its area equally. An axis-aligned triangle's samples keep its
    constant coordinate exactly.
    """
    e = np.stack([np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1), np.linalg.norm(tri[:, 2] - tri[:, 1], axis=1),
                  np.linalg.norm(tri[:, 0] - tri[:, 2], axis=1)], 1)
    k = np.argmax(e, axis=1)  # edge k runs from vertex k to vertex k+1
    rows_t = np.arange(len(tri))
    a, b, c = tri[rows_t, k], tri[rows_t, (k + 1) % 3], tri[rows_t, (k + 2) % 3]
    ab = e[rows_t, k]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    height = np.where(ab > 0, 2 * area / np.maximum(ab, 1e-300), 0.0)
    n_rows = np.ceil(height / spacing - 1e-9).astype(np.int64) + 1
    # rows: triangle, fraction t from edge ab (t = 0) to vertex c (t = 1)
    r_tri = np.repeat(rows_t, n_rows)
    first = np.cumsum(n_rows) - n_rows
    j = np.arange(len(r_tri)) - np.repeat(first, n_rows)
    t = np.where(n_rows[r_tri] > 1, j / np.maximum(n_rows[r_tri] - 1, 1), 1.0)
    n_pts = np.ceil((1 - t) * ab[r_tri] / spacing - 1e-9).astype(np.int64) + 1
    # points along each row
    p_row = np.repeat(np.arange(len(r_tri)), n_pts)
    p_first = np.cumsum(n_pts) - n_pts
    i = np.arange(len(p_row)) - np.repeat(p_first, n_pts)
    s = np.where(n_pts[p_row] > 1, i / np.maximum(n_pts[p_row] - 1, 1), 0.0)
    pt = r_tri[p_row]
    tt = t[p_row][:, None]
    start = a[pt] + tt * (c[pt] - a[pt])
    end = b[pt] + tt * (c[pt] - b[pt])
    pts = start + s[:, None] * (end - start)
    count = np.bincount(pt, minlength=len(tri))
    return pts, pt, area[pt] / count[pt]


def _visible(idx3: np.ndarray, house: House, origin: np.ndarray, cs: float) -> np.ndarray:
    """Mask of voxels with one of their 26 neighbours in the air reachable from the rooms."""
    shape = tuple(int(x) + 2 for x in idx3.max(axis=0) + 1)
    occ = np.zeros(shape, bool)
    occ[idx3[:, 0], idx3[:, 1], idx3[:, 2]] = True
    lab, _ = ndimage.label(~occ, structure=ndimage.generate_binary_structure(3, 1))
    seeds = []
    for r in house.rooms:  # a grid of seeds over each room at 1.3 m and 2.0 m
        xs = np.arange(r.x0 + 0.25, r.x1 - 0.2, 0.3)
        ys = np.arange(r.y0 + 0.25, r.y1 - 0.2, 0.3)
        for z in (1.3, 2.0):
            gx, gy = np.meshgrid(xs, ys, indexing="ij")
            pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1)
            seeds.append(cell_of(pts, cs, origin))
    seeds = np.concatenate(seeds)
    ids = np.unique(lab[seeds[:, 0], seeds[:, 1], seeds[:, 2]])
    air = np.isin(lab, ids[ids > 0])
    near = ndimage.binary_dilation(air, structure=STRUCT26)
    return near[idx3[:, 0], idx3[:, 1], idx3[:, 2]]


def _connected_owners(idx3: np.ndarray, owner: np.ndarray, n_obj: int, alive: np.ndarray) -> np.ndarray:
    """Mask of voxels to keep among ``alive``: per object, its largest 26-connected component."""
    keep = alive.copy()
    order = np.argsort(owner, kind="stable")
    bounds = np.searchsorted(owner[order], np.arange(n_obj + 1))
    for o in range(n_obj):
        rows = order[bounds[o]:bounds[o + 1]]
        rows = rows[alive[rows]]
        if len(rows) < 2:
            continue
        loc = idx3[rows]
        lo = loc.min(axis=0)
        vol = np.zeros(tuple(loc.max(axis=0) - lo + 1), bool)
        rel = loc - lo
        vol[rel[:, 0], rel[:, 1], rel[:, 2]] = True
        lab, n = ndimage.label(vol, structure=STRUCT26)
        if n <= 1:
            continue
        comp = lab[rel[:, 0], rel[:, 1], rel[:, 2]]
        sizes = np.bincount(comp)
        sizes[0] = 0
        keep[rows[comp != int(np.argmax(sizes))]] = False
    return keep


def texture(base: np.ndarray, pos: np.ndarray, owner: np.ndarray, house: House, rng: np.random.Generator,
            noise: float) -> np.ndarray:
    """Per-voxel colour: the owner's part colour, its style's surface pattern, small noise."""
    objs = house.objects
    pattern = np.array([objs[o].style.pattern for o in range(len(objs))])[owner]
    second = np.array([objs[o].style.rgb2 for o in range(len(objs))], np.float32)[owner]
    out = base.astype(np.float32).copy()
    x, y, z = pos[:, 0], pos[:, 1], pos[:, 2]
    # the direction along the object's larger horizontal extent (grain, stripes), and the two
    # in-plane axes of flat things (tiles): all but the axis of the smallest extent
    ext = np.array([np.ptp(o.bounds(), axis=0) for o in objs])
    along = np.where(ext[owner, 0] >= ext[owner, 1], x, y)
    nrm = np.argmin(ext, axis=1)[owner]
    rows = np.arange(len(pos))
    pa, pb = pos[rows, (nrm + 1) % 3], pos[rows, (nrm + 2) % 3]

    def mix(mask, t):
        out[mask] = out[mask] * (1 - t[:, None]) + second[mask] * t[:, None]

    m = pattern == "wood"
    out[m] *= (1 + 0.1 * np.sin(2 * np.pi * along[m] / 0.09 + 2.5 * np.sin(2 * np.pi * z[m] / 0.7)))[:, None]
    m = pattern == "tiles"
    grout = (np.mod(pa[m], 0.3) < 0.03) | (np.mod(pb[m], 0.3) < 0.03)
    mix(m, grout.astype(np.float32) * 0.8)
    m = pattern == "checkered"
    mix(m, (np.mod(np.floor(pa[m] / 0.3) + np.floor(pb[m] / 0.3), 2)).astype(np.float32))
    m = pattern == "striped"
    mix(m, (np.mod(np.floor((z[m] + 0.5 * along[m]) / 0.08), 2)).astype(np.float32))
    m = pattern == "brick"
    row = np.floor(z[m] / 0.075)
    mortar = (np.mod(z[m], 0.075) < 0.012) | (np.mod(along[m] + 0.11 * np.mod(row, 2), 0.22) < 0.012)
    mix(m, mortar.astype(np.float32))
    m = pattern == "marble"
    veins = np.abs(np.sin(3.0 * x[m] + 2.0 * np.sin(5.0 * y[m]) + 4.0 * z[m]))
    mix(m, (veins < 0.12).astype(np.float32) * 0.6)
    m = pattern == "floral"
    blob = np.sin(9.0 * x[m]) * np.sin(8.0 * y[m] + 1.3) * np.sin(10.0 * z[m] + 0.7)
    mix(m, (blob > 0.25).astype(np.float32))
    m = np.isin(pattern, ["fabric", "leather"])
    out[m] *= (1 + 0.05 * rng.standard_normal(int(m.sum()))).astype(np.float32)[:, None]
    m = np.isin(pattern, ["metal", "glass"])
    out[m] *= (1 + 0.12 * np.sin(2 * np.pi * (x[m] + y[m] + z[m]) / 0.6))[:, None]
    out += noise * rng.standard_normal(out.shape).astype(np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
