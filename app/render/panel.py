"""One 3D panel of a figure: a map's voxels, matches orange and non-matches blue (app/viewer/colours.py),
shaded by geometry (app/render/voxels.py), rasterised headless (app/render/raster.py).

    >>> view = MapView.of(m, camera_of("oblique"), height_cut="auto")
    >>> frame = frame_for([view], width=420, height=300)
    >>> pixels = view.render(mask, frame)                    # (300, 420, 3) uint8, white background

A :class:`MapView` computes the visible faces once per map and camera; each query only recolours
them. :func:`frame_for` fits every view of a grid into one frame, so all panels share one scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.viewer import colours
from app.viewer.geometry import GeometryCache
from backend.errors import LSMError
from backend.latent_map import LatentMap

from .raster import Frame, rasterise_splat
from .voxels import Camera, Faces, edge_darkening, visible_faces

_GEOMETRY = GeometryCache()
MARGIN = 0.03  # of the panel, on every side


def cut_height(m: LatentMap, height_cut) -> float | None:
    """The world height above which voxels are hidden: ``"auto"`` the ceiling (from the GT labels,
    as the dashboard does; nothing without labels), ``"none"`` / None nothing, else metres."""
    if height_cut is None or height_cut == "none":
        return None
    if height_cut == "auto":
        return _GEOMETRY(m).ceiling_z
    return float(height_cut)


@dataclass
class MapView:
    """The visible faces of a map (above the height cut removed) under ``camera``; it keeps what its
    pictures need (cell size, the kept voxels' brightness), not the map and its features."""

    cell_size: float
    brightness: np.ndarray | None  # (len(rows),) RGB luminance in [0, 1] of the kept voxels, None without RGB
    camera: Camera
    rows: np.ndarray  # the map rows kept by the height cut
    faces: Faces  # face.rows index into ``rows``
    bounds: np.ndarray  # (2, 2) min/max picture-plane coordinates (metres) of the faces

    @classmethod
    def of(cls, m: LatentMap, camera: Camera, *, height_cut="auto") -> "MapView":
        centres = m.positions
        z = cut_height(m, height_cut)
        rows = np.arange(m.n) if z is None else np.flatnonzero(centres[:, 2] <= z)
        if len(rows) == 0:
            raise LSMError(f"no voxel is at or below the height cut {z:g} m", path=m.path, field="--height-cut")
        faces = visible_faces(m.indices[rows], centres[rows], m.cell_size, camera)
        q = faces.corners.reshape(-1, 3) @ camera.basis[:2].T
        lum = None if m.rgb is None else (np.asarray(m.rgb, float)[rows] @ [0.299, 0.587, 0.114]) / 255.0
        return cls(float(m.cell_size), lum, camera, rows, faces, np.stack([q.min(axis=0), q.max(axis=0)]))

    def colours(self, mask: np.ndarray, *, rgb_tint: bool = False) -> np.ndarray:
        """(F, 3) float face colours: orange matches, blue non-matches (``rgb_tint``: blue scaled by
        the voxel's RGB brightness), times the face's light."""
        mask = np.asarray(mask, bool)[self.rows]
        base = np.where(mask[:, None], np.array(colours.MATCH, float), np.array(colours.NON_MATCH, float)) / 255.0
        if rgb_tint and self.brightness is not None:
            base = np.where(mask[:, None], base, base * (0.45 + 0.75 * self.brightness)[:, None])
        return np.clip(base[self.faces.rows] * self.faces.shade[:, None], 0.0, 1.0)

    def render(self, mask: np.ndarray, frame: Frame, *, rgb_tint: bool = False) -> np.ndarray:
        """(H, W, 3) uint8 picture of this map with ``mask`` (N,) as matches, white background."""
        rgb, depth = rasterise_splat(self.faces, self.colours(mask, rgb_tint=rgb_tint), frame)
        # outlines at full strength from 4 px per cell; weaker below, where every voxel step would be one
        px_per_cell = self.cell_size / frame.metres_per_px
        dark = edge_darkening(depth, scale=self.cell_size, strength=1.6 * min(1.0, max(0.2, px_per_cell / 4)))
        empty = ~np.isfinite(depth)
        out = np.where(empty[..., None], 1.0, rgb * dark[..., None])
        return np.round(np.clip(out, 0.0, 1.0) * 255.0).astype(np.uint8)


def frame_for(views: list[MapView], *, width: int, height: int) -> Frame:
    """A frame of ``width`` x ``height`` pixels showing every view whole, centred, one scale."""
    lo = np.min([v.bounds[0] for v in views], axis=0)
    hi = np.max([v.bounds[1] for v in views], axis=0)
    span = np.maximum(hi - lo, 1e-6)
    inner = np.array([width, height]) * (1 - 2 * MARGIN)
    mpp = float(np.max(span / inner))
    centre = (lo + hi) / 2
    corner2d = centre - np.array([width, height]) * mpp / 2
    basis = views[0].camera.basis
    origin = corner2d[0] * basis[0] + corner2d[1] * basis[1]
    return Frame(basis, origin, mpp, int(width), int(height))


def aspect_of(views: list[MapView]) -> float:
    """Height / width of the union of the views' extents (a panel shape that wastes no space)."""
    lo = np.min([v.bounds[0] for v in views], axis=0)
    hi = np.max([v.bounds[1] for v in views], axis=0)
    span = np.maximum(hi - lo, 1e-6)
    return float(span[1] / span[0])
