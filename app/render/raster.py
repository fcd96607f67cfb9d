"""Rasterisers of shaded voxel faces (app/render/voxels.py) into a picture: colour and depth.

Both take the same :class:`Frame` (camera basis, picture size, metres per pixel) and faces with a
colour each, and return ``(rgb (H, W, 3) float in [0, 1], depth (H, W), inf where empty)``:

- :func:`rasterise_splat`: numpy z-buffer, every face sampled densely (< 0.7 px apart) and the
  nearest sample kept per pixel by one stable sort. Deterministic and dependency-free.
- :func:`rasterise_open3d`: open3d's Filament OffscreenRenderer (Vulkan; headless with Mesa's
  lavapipe: apt libvulkan1 + mesa-vulkan-drivers), unlit so the colours are exactly ours.

docs/figures.md compares them (time for a 5x4 grid, determinism, looks) and says which
``lsm figure queries`` uses and why.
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


_O3D: dict = {}  # one OffscreenRenderer per picture size: open3d 0.20 hangs making a second one


def rasterise_open3d(faces: Faces, colours: np.ndarray, frame: Frame):
    """open3d OffscreenRenderer of ``faces`` (unlit triangles, orthographic camera, no
    post-processing); depth from its depth image (see the module docstring)."""
    import open3d as o3d
    from open3d.visualization import rendering

    H, W = frame.height, frame.width
    r = _O3D.get((W, H))
    if r is None:
        r = _O3D[(W, H)] = rendering.OffscreenRenderer(W, H)
        r.scene.set_background([1.0, 1.0, 1.0, 1.0])
        r.scene.view.set_post_processing(False)
    r.scene.clear_geometry()
    _O3D["n"] = _O3D.get("n", 0) + 1
    n = len(faces.rows)
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(faces.corners.reshape(-1, 3))
    base = (np.arange(n) * 4)[:, None]
    tris = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
    mesh.triangles = o3d.utility.Vector3iVector(tris.astype(np.int32))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.repeat(colours, 4, axis=0))
    mat = rendering.MaterialRecord()
    mat.shader = "defaultUnlit"
    r.scene.add_geometry(f"faces{_O3D['n']}", mesh, mat)
    right, up, d = frame.basis
    w, h = W * frame.metres_per_px, H * frame.metres_per_px
    centre = frame.origin + right * w / 2 + up * h / 2
    extent = float(np.ptp(faces.corners.reshape(-1, 3) @ d)) + 2.0
    eye = centre - d * (extent + 1.0)
    r.scene.camera.look_at(centre, eye, up)
    r.scene.camera.set_projection(rendering.Camera.Projection.Ortho, -w / 2, w / 2, -h / 2, h / 2, 0.5,
                                  2 * extent + 3.0)
    rgb = np.asarray(r.render_to_image())[..., :3].astype(np.float64) / 255.0
    z = np.asarray(r.render_to_depth_image(z_in_view_space=True)).astype(np.float64)
    depth = np.where(np.isfinite(z) & (z < 1e30), np.abs(z) - (extent + 1.0) + float(centre @ d), np.inf)
    return rgb, depth
