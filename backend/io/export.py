"""Point-cloud export of voxel centres (PLY via open3d), written atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import LSMError
from .atomic import atomic_path


def export_points(path: str | Path, positions: np.ndarray, colors: np.ndarray) -> Path:
    """Write (N, 3) positions with (N, 3) uint8 colours as a binary PLY point cloud."""
    import open3d as o3d

    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise LSMError("expected a .ply file name", path=path)
    pos = np.asarray(positions, dtype=np.float64)
    col = np.asarray(colors)
    if pos.ndim != 2 or pos.shape[1] != 3 or col.shape != pos.shape:
        raise LSMError(f"positions and colours must both be (N, 3), got {pos.shape} and {col.shape}", path=path)
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(pos)
    pc.colors = o3d.utility.Vector3dVector(col.astype(np.float64) / (255.0 if col.dtype == np.uint8 else 1.0))
    with atomic_path(path, suffix=".ply") as tmp:
        if not o3d.io.write_point_cloud(str(tmp), pc, write_ascii=False, compressed=False, print_progress=False):
            raise LSMError("open3d could not write the point cloud", path=path)
    return path


def read_points(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a PLY point cloud: (N, 3) float64 positions, (N, 3) uint8 colours."""
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(path))
    if not pc.has_points():
        raise LSMError("no points in file (missing or not a point cloud)", path=path)
    return np.asarray(pc.points), np.rint(np.asarray(pc.colors) * 255).astype(np.uint8)
