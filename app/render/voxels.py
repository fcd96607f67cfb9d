"""Voxel geometry for still pictures: the visible cube faces of a map under an orthographic camera,
shaded by a fixed light, and the screen-space depth darkening that makes edges read.

A voxel is a cube of ``cell_size``; a face is drawn only where the neighbouring cell is empty (or
cut away by the height cut) and it faces the camera. Its colour is the voxel's colour times a
Lambert term of the face normal under one fixed light (so walls, floors and furniture tops differ);
tops also get a height term (higher is lighter), which is all the shading a top view has.
:func:`edge_darkening` then darkens pixels whose neighbours are nearer the camera (eye-dome
lighting, as point-cloud viewers do), so outlines of furniture and rooms show in every colouring.
Everything here is plain numpy and deterministic; the rasteriser lives in app/render/raster.py.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backend.errors import LSMError

# the six face normals (+x, -x, +y, -y, +z, -z)
NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.int64)
LIGHT = np.array([-0.45, -0.6, 0.66])  # from the front left, above (world coordinates, z up)
AMBIENT = 0.42
VIEWS = ("top", "oblique")


@dataclass(frozen=True)
class Camera:
    """An orthographic camera looking along ``direction`` (world, from the camera into the scene),
    with ``up`` the world vector that points up in the picture."""

    name: str
    direction: np.ndarray
    up: np.ndarray

    @property
    def basis(self) -> np.ndarray:
        """(3, 3) rows: picture right, picture up, into the scene (unit vectors)."""
        d = self.direction / np.linalg.norm(self.direction)
        right = np.cross(d, self.up)
        right /= np.linalg.norm(right)
        up = np.cross(right, d)
        return np.stack([right, up, d])

    @classmethod
    def from_angles(cls, azimuth: float, elevation: float, name: str = "camera") -> "Camera":
        """A camera at ``azimuth`` degrees (0 = looking north, +y; 90 = looking east) and
        ``elevation`` degrees above the horizon (90 = straight down)."""
        az, el = math.radians(azimuth), math.radians(elevation)
        d = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), -math.sin(el)])
        up = np.array([0.0, 0.0, 1.0]) if elevation < 89.0 else np.array([math.sin(az), math.cos(az), 0.0])
        return cls(name, d, up)


def camera_of(view: str) -> Camera:
    """``top`` (straight down, north up), ``oblique`` (from the south-west, 62 degrees down) or a
    CAMERA.json file ``{"azimuth": deg, "elevation": deg}``."""
    if view == "top":
        return Camera.from_angles(0.0, 90.0, "top")
    if view == "oblique":
        return Camera.from_angles(35.0, 62.0, "oblique")
    p = Path(view)
    if p.suffix.lower() != ".json":
        raise LSMError(f"unknown view {view!r}; expected top, oblique or a CAMERA.json file", field="--view")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
        az, el = float(doc["azimuth"]), float(doc["elevation"])
    except FileNotFoundError:
        raise LSMError("no such camera file", path=p, field="--view") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise LSMError(f"expected a JSON object with numbers azimuth and elevation (degrees) ({e.__class__.__name__})",
                       path=p, field="--view") from None
    if not (math.isfinite(az) and math.isfinite(el) and 0.0 < el <= 90.0):
        raise LSMError("expected a finite azimuth and an elevation in (0, 90] degrees", path=p, field="--view")
    return Camera.from_angles(az, el, p.stem)


@dataclass(frozen=True)
class Faces:
    """The visible faces of a set of voxels: ``corners`` (F, 4, 3) world metres in drawing order,
    ``rows`` (F,) the voxel row of each face, ``shade`` (F,) its light factor in (0, 1]."""

    corners: np.ndarray
    rows: np.ndarray
    shade: np.ndarray


def _keys(idx: np.ndarray, lo: np.ndarray, shape: np.ndarray) -> np.ndarray:
    loc = idx - lo
    return (loc[:, 0] * shape[1] + loc[:, 1]) * shape[2] + loc[:, 2]


# corner offsets (in half cells) of the face with each normal, counter-clockwise seen from outside
_QUADS = {}
for _k, _n in enumerate(NORMALS):
    _a = int(np.flatnonzero(_n)[0])
    _u, _v = [i for i in range(3) if i != _a]
    _c = []
    for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        o = np.zeros(3)
        o[_a] = _n[_a]
        o[_u], o[_v] = su, sv
        _c.append(o)
    _QUADS[_k] = np.array(_c) * 0.5


def visible_faces(indices: np.ndarray, centres: np.ndarray, cell: float, camera: Camera) -> Faces:
    """The faces of voxels ``indices`` (N, 3) int grid cells (centres (N, 3) metres) that have an
    empty neighbour and face ``camera``, with their Lambert shade (methods: module docstring)."""
    idx = np.asarray(indices, np.int64)
    if len(idx) == 0:
        return Faces(np.zeros((0, 4, 3)), np.zeros(0, np.int64), np.zeros(0))
    lo = idx.min(axis=0) - 1
    shape = idx.max(axis=0) - lo + 2
    keys = np.sort(_keys(idx, lo, shape))
    light = LIGHT / np.linalg.norm(LIGHT)
    z = centres[:, 2]
    zspan = max(float(z.max() - z.min()), 1e-9)
    out_c, out_r, out_s = [], [], []
    for k, n in enumerate(NORMALS):
        if float(n @ camera.direction) >= -1e-9:  # faces away from (or edge-on to) the camera
            continue
        q = _keys(idx + n, lo, shape)
        pos = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
        rows = np.flatnonzero(keys[pos] != q)
        height = (z[rows] - z.min()) / zspan
        if n[2] == 1 and camera.name == "top":  # seen from the top every face is a top: height only
            shade = 0.74 + 0.26 * height
        else:
            lam = AMBIENT + (1 - AMBIENT) * max(float(n @ light), 0.0)
            shade = lam * (0.8 + 0.2 * height) if n[2] == 1 else np.full(len(rows), lam)
        out_c.append(centres[rows][:, None, :] + _QUADS[k][None] * cell)
        out_r.append(rows)
        out_s.append(shade)
    return Faces(np.concatenate(out_c), np.concatenate(out_r), np.concatenate(out_s))


def edge_darkening(depth: np.ndarray, *, scale: float, strength: float = 1.6) -> np.ndarray:
    """(H, W) factor in (0, 1]: eye-dome lighting of a depth image (``inf`` = background). Each pixel
    is darkened by how much nearer the camera its 4-neighbours at 1 and 2 pixels are, in units of
    ``scale`` (metres: the cell size; steps under a quarter cell are ignored), so steps in depth
    become dark outlines."""
    d = np.where(np.isfinite(depth), depth, np.nan)
    far = np.nanmax(d) if np.isfinite(d).any() else 0.0
    d = np.where(np.isnan(d), far + 10 * scale, d)
    acc = np.zeros_like(d)
    for r in (1, 2):
        p = np.pad(d, r, mode="edge")
        for dy, dx in ((0, r), (0, -r), (r, 0), (-r, 0)):
            nb = p[r + dy:r + dy + d.shape[0], r + dx:r + dx + d.shape[1]]
            acc += np.clip((d - nb) / scale - 0.25, 0.0, 4.0) / r  # a surface's own slope: no edge
    return np.exp(-strength * acc / 8.0)
