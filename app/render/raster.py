"""The rasteriser of shaded voxel faces (app/render/voxels.py): a numpy z-buffer.

:func:`rasterise_splat` takes a :class:`Frame` (camera basis, picture size, metres per pixel) and
faces with a colour each and returns ``(rgb (H, W, 3) float in [0, 1], depth (H, W), inf where
empty)``: every face is sampled densely (< 0.7 px apart) and the nearest sample per pixel is kept
by a sort whose ties go to the lower face number, so the same faces give the same pixels.

Chosen by measurement over open3d's OffscreenRenderer (hangs on the second picture of a process
here) and plotly Mesh3d in headless Chromium (5-10x slower, no depth for edge lines):
docs/figures.md has the table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .voxels import Faces


@dataclass(frozen=True)
class Frame:
    """Where the picture is: ``basis`` rows (right, up, into the scene), ``origin`` the world point
    at the picture's bottom-left corner (projected), ``metres_per_px``, size ``width`` x ``height``."""

    basis: np.ndarray
    origin: np.ndarray
    metres_per_px: float
    width: int
    height: int

    def project(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Picture x, y (pixels, y down) and depth (metres) of world points ``p`` (..., 3)."""
        q = (p - self.origin) @ self.basis.T
        return q[..., 0] / self.metres_per_px, self.height - q[..., 1] / self.metres_per_px, q[..., 2]


def rasterise_splat(faces: Faces, colours: np.ndarray, frame: Frame, *, chunk: int = 4_000_000):
    """Numpy z-buffer of ``faces`` coloured ``colours`` (F, 3) float (see the module docstring)."""
    H, W = frame.height, frame.width
    rgb = np.ones((H, W, 3))
    depth = np.full((H, W), np.inf)
    if len(faces.rows) == 0:
        return rgb, depth
    c = faces.corners
    edge = float(np.linalg.norm(c[0, 1] - c[0, 0]))
    s = int(np.ceil(edge / frame.metres_per_px * 1.5)) + 1  # samples per face edge
    t = (np.arange(s) + 0.5) / s
    a, b = [g.ravel() for g in np.meshgrid(t, t, indexing="ij")]
    best_key = np.zeros(0, np.int64)
    best_val = np.zeros(0, np.int64)
    best_depth = np.zeros(0)
    per = max(1, chunk // (s * s))
    for start in range(0, len(faces.rows), per):
        cc = c[start:start + per]
        p = cc[:, None, 0] + a[None, :, None] * (cc[:, None, 1] - cc[:, None, 0]) \
            + b[None, :, None] * (cc[:, None, 3] - cc[:, None, 0])
        x, y, z = frame.project(p)
        xi, yi = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        ok = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
        face = np.broadcast_to(np.arange(start, start + len(cc))[:, None], ok.shape)
        best_key = np.concatenate([best_key, (yi * W + xi)[ok]])
        best_val = np.concatenate([best_val, face[ok]])
        best_depth = np.concatenate([best_depth, z[ok]])
        order = np.lexsort((best_val, best_depth, best_key))  # per pixel: nearest, then lowest face
        k = best_key[order]
        first = np.ones(len(k), bool)
        first[1:] = k[1:] != k[:-1]
        keep = order[first]
        best_key, best_val, best_depth = best_key[keep], best_val[keep], best_depth[keep]
    rgb.reshape(-1, 3)[best_key] = colours[best_val]
    depth.reshape(-1)[best_key] = best_depth
    return rgb, depth
