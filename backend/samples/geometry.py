"""Small trimesh helpers for the procedural houses: primitives in a local frame, and frames.

All lengths are metres. Object builders work in a *local frame*: x along the wall the object
stands against (0 .. width), y away from that wall into the room (0 .. depth), z up from the floor.
:class:`Frame` maps a local frame onto the world (a rotation about z by a multiple of 90 degrees
and a translation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh


def box(x0: float, y0: float, z0: float, x1: float, y1: float, z1: float) -> trimesh.Trimesh:
    """Axis-aligned box between two corners."""
    lo = np.array([x0, y0, z0], float)
    hi = np.array([x1, y1, z1], float)
    return trimesh.creation.box(bounds=np.stack([np.minimum(lo, hi), np.maximum(lo, hi)]))


def cyl(cx: float, cy: float, z0: float, z1: float, r: float, sections: int = 16) -> trimesh.Trimesh:
    """Vertical cylinder."""
    m = trimesh.creation.cylinder(radius=r, height=abs(z1 - z0), sections=sections)
    m.apply_translation([cx, cy, (z0 + z1) / 2])
    return m


def cyl_x(x0: float, x1: float, cy: float, cz: float, r: float, sections: int = 12) -> trimesh.Trimesh:
    """Cylinder along x (rods, rails, rollers)."""
    m = trimesh.creation.cylinder(radius=r, height=abs(x1 - x0), sections=sections)
    m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    m.apply_translation([(x0 + x1) / 2, cy, cz])
    return m


def cyl_y(cx: float, y0: float, y1: float, cz: float, r: float, sections: int = 16) -> trimesh.Trimesh:
    """Cylinder along y (round mirrors, wheels, machine doors)."""
    m = trimesh.creation.cylinder(radius=r, height=abs(y1 - y0), sections=sections)
    m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    m.apply_translation([cx, (y0 + y1) / 2, cz])
    return m


def ellipsoid(cx: float, cy: float, cz: float, rx: float, ry: float, rz: float) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    m.apply_transform(np.diag([rx, ry, rz, 1.0]))
    m.apply_translation([cx, cy, cz])
    return m


def cone(cx: float, cy: float, z0: float, height: float, r: float, sections: int = 16) -> trimesh.Trimesh:
    """Cone with its base disc at z0 and its apex above."""
    m = trimesh.creation.cone(radius=r, height=height, sections=sections)
    m.apply_translation([cx, cy, z0])
    return m


def grid_surface(p0, u, v, nu: int, nv: int, offset=None) -> trimesh.Trimesh:
    """A tessellated parallelogram p0 + s u + t v (s, t in [0, 1]) with nu x nv cells.

    ``offset(s, t) -> (n, 3)`` optionally displaces the grid points (used for curtain folds).
    """
    p0, u, v = (np.asarray(a, float) for a in (p0, u, v))
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    s, t = s.ravel(), t.ravel()
    pts = p0 + s[:, None] * u + t[:, None] * v
    if offset is not None:
        pts = pts + offset(s, t)
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = (i * (nv + 1) + j).ravel()
    b = a + (nv + 1)
    faces = np.concatenate([np.stack([a, b, b + 1], 1), np.stack([a, b + 1, a + 1], 1)])
    return trimesh.Trimesh(pts, faces, process=False)


def tiled_rect(p0, u, v, tile: float) -> trimesh.Trimesh:
    """A flat rectangle p0 + s u + t v, tessellated into cells no larger than ``tile``."""
    nu = max(1, int(np.ceil(np.linalg.norm(u) / tile)))
    nv = max(1, int(np.ceil(np.linalg.norm(v) / tile)))
    return grid_surface(p0, u, v, nu, nv)


@dataclass(frozen=True)
class Frame:
    """Local-to-world map: rotate by ``angle`` degrees about z (a multiple of 90), then translate."""

    angle: int
    ox: float
    oy: float
    oz: float = 0.0

    @property
    def rotation(self) -> np.ndarray:
        """Exact 3x3 rotation (entries 0, +-1: axis-aligned planes stay exactly planar)."""
        c, s = {0: (1, 0), 90: (0, 1), 180: (-1, 0), 270: (0, -1)}[self.angle % 360]
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], float)

    @property
    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = [self.ox, self.oy, self.oz]
        return m

    def point(self, u: float, v: float) -> tuple[float, float]:
        c, s = int(round(np.cos(np.deg2rad(self.angle)))), int(round(np.sin(np.deg2rad(self.angle))))
        return self.ox + c * u - s * v, self.oy + s * u + c * v

    def rect(self, u0: float, v0: float, u1: float, v1: float) -> tuple[float, float, float, float]:
        """World axis-aligned footprint (x0, y0, x1, y1) of the local rectangle [u0, u1] x [v0, v1]."""
        pts = np.array([self.point(u, v) for u in (u0, u1) for v in (v0, v1)])
        return float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max())

    def then(self, u: float, v: float, angle: int = 0) -> "Frame":
        """A child frame at local (u, v), rotated by a further ``angle`` degrees."""
        x, y = self.point(u, v)
        return Frame((self.angle + angle) % 360, x, y, self.oz)

    def apply(self, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
        """Move ``mesh`` (a freshly built part) into the world frame, in place; returns it."""
        if self.angle % 360 == 0:
            mesh.vertices = mesh.vertices + [self.ox, self.oy, self.oz]
        else:
            mesh.vertices = mesh.vertices @ self.rotation.T + [self.ox, self.oy, self.oz]
        return mesh


def rects_overlap(a, b, gap: float = 0.0) -> bool:
    """Do two axis-aligned rectangles (x0, y0, x1, y1) overlap (closer than ``gap``)?"""
    return a[0] < b[2] + gap and b[0] < a[2] + gap and a[1] < b[3] + gap and b[1] < a[3] + gap
