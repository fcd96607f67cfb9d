"""Import VLMaps 3D maps (``vlmaps.h5df``, ``vlmaps_cam.h5df`` and the paper's ``vlmaps-lseg*.h5df``).

See docs/inputs.md §1-2. The files do not record the cell size or the encoder; they come in as
arguments. Features are kept exactly as stored (weighted running means, not normalised).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from ...encoders import default_encoder_id
from ...errors import LSMError
from ...labels import mpcat40
from ...latent_map import LatentMap, MapMeta
from ...progress import Progress, tick
from ..safety import native_dtype, regular_file, stored_dataset
from .base import Importer, Param, encoder_param, method_param

__all__ = ["import_vlmaps", "label_role", "DEFAULT_CELL_SIZE", "IMPORTER"]

DEFAULT_CELL_SIZE = 0.05
_BASE_STEMS = {"vlmaps", "vlmaps_cam", "vlmaps-lseg", "vlmaps-openseg"}
_CAMERA = ("pcd_min", "pcd_max", "cs")


# ---------------------------------------------------------------------------------------- naming
def label_role(path: str | Path) -> str:
    """What a file's ``grid_semantic`` holds, judged from its name (docs/inputs.md §2).

    Returns ``"truth"`` for the base files (``vlmaps[-lseg|-openseg].h5df``) and the ``-postprocessed``
    and ``-instances`` files, ``"prediction"`` for ``-predicted*`` and ``-vlmaps-instances`` files, and
    ``"unknown"`` for anything else (e.g. ``-our-instances`` or a renamed file).
    """
    stem = Path(path).name.split(".")[0].lower()
    if "-predicted" in stem or stem.endswith("-vlmaps-instances"):
        return "prediction"
    if stem.endswith("-our-instances"):
        return "unknown"
    if stem in _BASE_STEMS or stem.endswith("-instances") or stem.endswith("-postprocessed"):
        return "truth"
    return "unknown"


def _scene_from_path(path: Path) -> str:
    """``<scene>/vlmap/vlmaps.h5df`` -> ``scene``; otherwise the file's folder name."""
    p = path.resolve()
    if p.parent.name in ("vlmap", "vlmap_cam") and p.parent.parent.name:
        return p.parent.parent.name
    return p.parent.name or p.name.split(".")[0]


# ---------------------------------------------------------------------------------------- reading
def _err(path: Path, name: str, msg: str) -> LSMError:
    return LSMError(msg, path=path, field=f"dataset '{name}'")


@contextlib.contextmanager
def _open(path: Path) -> Iterator[h5py.File]:
    """Open an HDF5 file read-only; damaged files and read errors become LSMError."""
    regular_file(path)  # before opening: a FIFO would block
    try:
        h = h5py.File(path, "r")
    except OSError as e:
        raise LSMError(f"not a readable HDF5 file, truncated or corrupt ({e}); expected a VLMaps .h5df map",
                       path=path) from None
    try:
        with h:
            yield h
    except (OSError, KeyError, RuntimeError) as e:
        raise LSMError(f"file is truncated or corrupt ({e.__class__.__name__}: {e})", path=path) from None


def _read(h: h5py.File, path: Path, name: str, *, kind: str, shape: tuple, expect: str,
          required: bool = True, factor: float = 1.0) -> np.ndarray | None:
    """Read dataset ``name`` after checking its dtype kind and shape.

    ``kind`` is "float", "int" or "number"; ``shape`` holds ints or None (any size); a trailing
    column of 1 is accepted and dropped for 1-D expectations (VLMaps stores (N, 1) columns).
    The dataset must be stored in the file and its declared size affordable (``factor``: bytes the
    caller derives per byte read); see :mod:`backend.io.safety`. Big-endian data is converted.
    """
    ds = stored_dataset(h, path, name, field=f"dataset '{name}'", factor=factor)
    if ds is None:
        if required:
            raise _err(path, name, f"missing; expected {expect} (is this a VLMaps map file?)")
        return None
    if not isinstance(ds, h5py.Dataset):
        raise _err(path, name, f"is a group, expected a dataset {expect}")
    dt = ds.dtype
    ok = {"float": np.issubdtype(dt, np.floating),
          "int": np.issubdtype(dt, np.integer),
          "number": np.issubdtype(dt, np.floating) or np.issubdtype(dt, np.integer)}[kind]
    got = f"got {dt} {tuple(ds.shape)}"
    if not ok:
        raise _err(path, name, f"expected {expect}, {got}")
    dims = tuple(ds.shape)
    if len(shape) == 1 and len(dims) == 2 and dims[1] == 1:
        dims = dims[:1]
    if len(dims) != len(shape) or any(s is not None and s != d for s, d in zip(shape, dims)):
        raise _err(path, name, f"expected {expect}, {got}")
    a = ds[()]
    if a.dtype != native_dtype(a.dtype):
        a = a.astype(native_dtype(a.dtype))
    return a.reshape(dims) if a.shape != dims else a


@dataclass
class _Grid:
    """What one file says about where its voxels are."""

    path: Path
    n: int
    cells: np.ndarray  # (N, 3) int64 cell of each row in occupied_ids (original, unshifted positions)
    grid_shape: tuple[int, int, int]
    shifted: bool
    camera: tuple[np.ndarray, float] | None  # (pcd_min, cs) for the camera variant


def _cells_from_occupied(path: Path, occ: np.ndarray, n: int) -> np.ndarray:
    """(N, 3) cell of each row i: the cell where ``occupied_ids == i``; every row exactly once."""
    flat = occ.reshape(-1)
    if flat.size and int(flat.min()) < -1:
        raise _err(path, "occupied_ids", f"values must be -1 (empty) or a row index 0..{n - 1}, "
                                         f"found {int(flat.min())}")
    where = np.flatnonzero(flat >= 0)
    rows = flat[where].astype(np.int64)
    if rows.size and int(rows.max()) >= n:
        raise _err(path, "occupied_ids", f"refers to row {int(rows.max())} but grid_feat has N = {n} rows")
    counts = np.bincount(rows, minlength=n)
    if np.any(counts > 1):
        i = int(np.flatnonzero(counts > 1)[0])
        raise _err(path, "occupied_ids", f"row {i} appears in {int(counts[i])} cells; expected each row once")
    if np.any(counts == 0):
        missing = np.flatnonzero(counts == 0)
        raise _err(path, "occupied_ids", f"{missing.size} of the N = {n} rows have no cell (first: row "
                                         f"{int(missing[0])}); expected every row of grid_feat once")
    cells = np.empty((n, 3), dtype=np.int64)
    cells[rows] = np.stack(np.unravel_index(where, occ.shape), axis=1)
    return cells


def _read_grid(h: h5py.File, path: Path, n: int) -> _Grid:
    """Voxel positions of a file, from occupied_ids, checked against grid_pos (plain or shifted)."""
    pos = _read(h, path, "grid_pos", kind="int", shape=(n, 3), expect=f"int32 (N={n}, 3) cell indices")
    occ = _read(h, path, "occupied_ids", kind="int", shape=(None, None, None),
                expect="int32 (gs, gs, vh) volume of row indices, -1 = empty", factor=4)  # + masks, cell volume
    cells = _cells_from_occupied(path, occ, n)
    pos = pos.astype(np.int64)
    if np.array_equal(pos, cells):
        shifted = False
    elif np.array_equal(pos, cells - cells.min(axis=0)):
        shifted = True  # the paper's -postprocessed / -instances files
    else:
        i = int(np.flatnonzero(np.any(pos != cells, axis=1))[0])
        raise _err(path, "grid_pos", f"disagrees with occupied_ids: row {i} has grid_pos {pos[i].tolist()} "
                                     f"but sits in cell {cells[i].tolist()}; expected equal positions, or "
                                     f"positions shifted so each column's minimum is 0")
    present = [k for k in _CAMERA if h.get(k, getlink=True) is not None]
    camera = None
    if present:
        if len(present) != len(_CAMERA):
            missing = sorted(set(_CAMERA) - set(present))
            raise _err(path, missing[0], f"missing; the camera variant needs {', '.join(_CAMERA)} "
                                         f"(found only {', '.join(present)})")
        pmin = _read(h, path, "pcd_min", kind="number", shape=(3,), expect="float64 (3,) metres")
        cs = _read(h, path, "cs", kind="number", shape=(), expect="a positive scalar (metres)")
        pmin, cs = np.asarray(pmin, dtype=np.float64), float(cs)
        if not np.all(np.isfinite(pmin)):
            raise _err(path, "pcd_min", "contains NaN or Inf; expected 3 finite numbers")
        if not (np.isfinite(cs) and cs > 0):
            raise _err(path, "cs", f"expected a positive cell size in metres, got {cs}")
        camera = (pmin, cs)
    return _Grid(path, n, cells, tuple(int(s) for s in occ.shape), shifted, camera)


def _read_labels(h: h5py.File, path: Path, n: int) -> np.ndarray:
    sem = _read(h, path, "grid_semantic", kind="int", shape=(n,), expect=f"uint8 (N={n}, 1) mpcat40 ids")
    hi = len(mpcat40()) - 1
    bad = (sem < 0) | (sem > hi)
    if np.any(bad):
        vals = np.unique(sem[bad])[:5].tolist()
        raise _err(path, "grid_semantic", f"values must be mpcat40 ids 0..{hi}, found {vals}")
    return sem.astype(np.int16)


def _read_instances(h: h5py.File, path: Path, n: int, notes: list[str]) -> np.ndarray | None:
    """grid_instance (N, 1) int; the base file's (gs*gs, 1) placeholder is ignored."""
    ds = stored_dataset(h, path, "grid_instance", field="dataset 'grid_instance'")
    if ds is None:
        return None
    shape = tuple(getattr(ds, "shape", ()) or ())
    if shape not in ((n, 1), (n,)):
        notes.append(f"{path.name}: grid_instance {shape} is not per voxel (N = {n}); ignored")
        return None
    inst = _read(h, path, "grid_instance", kind="int", shape=(n,), expect=f"int32 (N={n}, 1) instance ids")
    if inst.size and (int(inst.min()) < -1 or int(inst.max()) > np.iinfo(np.int32).max):
        raise _err(path, "grid_instance", f"expected -1 (none) or an int32 instance id, found "
                                          f"{int(inst.min())}..{int(inst.max())}")
    return inst.astype(np.int32)


def _read_rgb(h: h5py.File, path: Path, n: int) -> np.ndarray | None:
    """grid_rgb as uint8; float32 files hold running means of 0..255 values, rounded here."""
    rgb = _read(h, path, "grid_rgb", kind="number", shape=(n, 3), expect=f"uint8 (N={n}, 3)", required=False)
    if rgb is None or rgb.dtype == np.uint8:
        return rgb
    if not np.all(np.isfinite(rgb)):
        raise _err(path, "grid_rgb", "contains NaN or Inf; expected colours 0..255")
    if rgb.size and (rgb.min() < -0.5 or rgb.max() > 255.5):
        raise _err(path, "grid_rgb", f"values {rgb.min()}..{rgb.max()} are outside 0..255")
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def _read_weight(h: h5py.File, path: Path, n: int) -> np.ndarray | None:
    w = _read(h, path, "weight", kind="number", shape=(n,), expect=f"float32 (N={n},)", required=False)
    if w is None:
        return None
    w = w.astype(np.float32)
    if not np.all(np.isfinite(w)):
        raise _err(path, "weight", "contains NaN or Inf")
    return w


# ---------------------------------------------------------------------------------------- matching
def _match_gt(feat: _Grid, gt: _Grid) -> np.ndarray:
    """Row of the ground-truth file for every row of the feature file (same voxels, any order)."""
    both = f"{feat.path.name} and {gt.path.name}"
    if feat.n != gt.n:
        raise LSMError(f"{both} have different numbers of voxels ({feat.n} vs {gt.n}); expected the same map",
                       path=gt.path, field="dataset 'grid_feat'")
    if feat.grid_shape != gt.grid_shape:
        raise LSMError(f"{both} have different grids (occupied_ids {feat.grid_shape} vs {gt.grid_shape})",
                       path=gt.path, field="dataset 'occupied_ids'")
    if (feat.camera is None) != (gt.camera is None):
        raise LSMError(f"only one of {both} is a camera-variant map (pcd_min/pcd_max/cs)", path=gt.path)
    vol = np.full(gt.grid_shape, -1, dtype=np.int64)
    vol[tuple(gt.cells.T)] = np.arange(gt.n)
    perm = vol[tuple(feat.cells.T)]
    if np.any(perm < 0):
        k = int(np.sum(perm < 0))
        i = int(np.flatnonzero(perm < 0)[0])
        raise LSMError(f"{k} voxels of {feat.path.name} are not in {gt.path.name} (first: cell "
                       f"{feat.cells[i].tolist()}); expected the same voxels", path=gt.path,
                       field="dataset 'occupied_ids'")
    return perm


def _to_world(grid: _Grid) -> tuple[np.ndarray, np.ndarray, float | None]:
    """(indices int64 (N, 3), origin, cell size recorded in the file or None)."""
    if grid.camera is not None:
        pmin, cs = grid.camera
        # cell centre = pcd_min + index * cs = origin + (index + 0.5) * cs
        return grid.cells, pmin - 0.5 * cs, cs
    half = np.array([grid.grid_shape[0] // 2, grid.grid_shape[1] // 2], dtype=np.int64)
    idx = np.empty_like(grid.cells)
    idx[:, 0] = half[0] - grid.cells[:, 0]
    idx[:, 1] = half[1] - grid.cells[:, 1]
    idx[:, 2] = grid.cells[:, 2]
    return idx, np.zeros(3), None


# ---------------------------------------------------------------------------------------- public
def import_vlmaps(features_path: str | Path, gt_path: str | Path | None = None, *,
                  cell_size: float | None = None, encoder: str | None = None, method: str = "vlmaps",
                  scene: str | None = None, progress: Progress = None) -> LatentMap:
    """Read a VLMaps 3D map (and optionally a separate ground-truth file) as a LatentMap.

    Frames. Upstream files index cells by (row, col, h) with ``row = gs/2 - int(x/cs)``,
    ``col = gs/2 - int(y/cs)``, ``h = int(z/cs)`` in the first robot-base frame (x forward, y left,
    z up; gs from ``occupied_ids.shape``). They become ``indices = (gs//2 - row, gs//2 - col, h)``
    with ``origin = (0, 0, 0)``, so the voxel centre ``origin + (indices + 0.5) * cs`` is
    ``((gs/2 - row + 0.5) cs, (gs/2 - col + 0.5) cs, (h + 0.5) cs)``: right-handed, metric, z up.
    Camera-variant files (``pcd_min``, ``pcd_max``, ``cs``) index world axes directly with centre
    ``pcd_min + index * cs``: ``indices = grid_pos``, ``origin = pcd_min - cs/2``, cell size = ``cs``.

    Positions always come from ``occupied_ids`` (the cell holding row i); ``grid_pos`` must equal
    them or be them shifted so each column's minimum is 0 (the paper's -postprocessed/-instances files).

    Labels. ``grid_semantic`` is ground truth only in files whose name says so (:func:`label_role`).
    With ``gt_path`` labels (and per-voxel ``grid_instance``) come from that file, which must be a
    ground-truth file with the same voxels (rows are matched by cell, any order). Without it they come
    from the feature file when its name marks ground truth, else the map has no labels.
    ``grid_region`` and ``mapped_iter_list`` are ignored.

    Args:
        features_path: the ``.h5df`` file with ``grid_feat``.
        gt_path: optional ground-truth file (e.g. ``vlmaps-lseg-instances.h5df``).
        cell_size: metres; default 0.05, or the file's ``cs`` for the camera variant.
        encoder: encoder id recorded in the map; default by feature dimension
            (:func:`backend.encoders.default_encoder_id`: 512 ``clip:ViT-B-32``, 768
            ``clip:ViT-L-14-336``, otherwise ``unknown``).
        method, scene: recorded in the metadata; scene defaults to the folder above ``vlmap/``.
        progress: optional ``progress(fraction, message)``; returning False cancels.

    Raises:
        LSMError: naming the file and dataset for every missing, mistyped, misshapen or inconsistent
            dataset, NaN/Inf or all-zero features, and ground truth taken from a prediction file.
    """
    fpath = Path(features_path)
    gpath = Path(gt_path) if gt_path is not None else None
    if cell_size is not None and not (np.isfinite(cell_size) and cell_size > 0):
        raise LSMError(f"expected a positive cell size in metres, got {cell_size}", field="cell_size")
    if gpath is not None and label_role(gpath) != "truth":
        what = ("holds predictions, not ground truth" if label_role(gpath) == "prediction"
                else "is not recognisably a ground-truth file")
        raise LSMError(f"{what}: grid_semantic is ground truth only in the base, -postprocessed and "
                       f"-instances files (e.g. vlmaps-lseg-instances.h5df)", path=gpath, field="grid_semantic")
    notes: list[str] = []
    tick(progress, 0.0, "reading features")
    with _open(fpath) as h:
        feats = _read(h, fpath, "grid_feat", kind="float", shape=(None, None), expect="float32 (N, D)")
        n = int(feats.shape[0])
        if n == 0 or feats.shape[1] == 0:
            raise _err(fpath, "grid_feat", f"expected float32 (N, D) with N, D > 0, got shape {feats.shape}")
        if feats.dtype not in (np.float16, np.float32):
            feats = feats.astype(np.float32)
        tick(progress, 0.4, "checking voxels")
        grid = _read_grid(h, fpath, n)
        weights = _read_weight(h, fpath, n)
        rgb = _read_rgb(h, fpath, n)
        labels = instances = None
        label_src = None
        if gpath is None and h.get("grid_semantic", getlink=True) is not None:
            if label_role(fpath) == "truth":
                labels = _read_labels(h, fpath, n)
                instances = _read_instances(h, fpath, n, notes)
                label_src = fpath
            else:
                notes.append(f"{fpath.name}: grid_semantic not used as ground truth "
                             f"(the file name marks it as {label_role(fpath)})")
        ignored = [k for k in ("grid_region", "mapped_iter_list") if k in h]
    if gpath is not None:
        tick(progress, 0.7, "reading ground truth")
        with _open(gpath) as h:
            gn = _read(h, gpath, "grid_semantic", kind="int", shape=(None,),
                       expect="uint8 (N, 1) mpcat40 ids").shape[0]
            ggrid = _read_grid(h, gpath, int(gn))
            perm = _match_gt(grid, ggrid)
            labels = _read_labels(h, gpath, ggrid.n)[perm]
            inst = _read_instances(h, gpath, ggrid.n, notes)
            instances = inst[perm] if inst is not None else None
            label_src = gpath
    idx, origin, file_cs = _to_world(grid)
    if file_cs is not None and cell_size is not None and not np.isclose(cell_size, file_cs, rtol=1e-6):
        raise _err(fpath, "cs", f"the file's cell size is {file_cs:g} m but {cell_size:g} m was given; "
                                f"leave the cell size out to use the file's")
    cs = file_cs if file_cs is not None else (cell_size if cell_size is not None else DEFAULT_CELL_SIZE)
    if encoder is None:
        encoder = default_encoder_id(feats.shape[1])
    meta = MapMeta(method=method, encoder=encoder, label_set="mpcat40",
                   scene=scene or _scene_from_path(fpath),
                   sources=tuple(str(p) for p in (fpath, gpath) if p is not None),
                   extra={"importer": "vlmaps", "variant": "camera" if grid.camera is not None else "upstream",
                          "grid_shape": list(grid.grid_shape), "grid_pos_shifted": grid.shifted,
                          "labels_from": label_src.name if label_src else None,
                          "ignored_datasets": ignored, "notes": notes})
    sources = {"features": (fpath, "grid_feat"), "weights": (fpath, "weight"), "rgb": (fpath, "grid_rgb"),
               "indices": (fpath, "grid_pos"), "labels": (label_src or fpath, "grid_semantic"),
               "instances": (label_src or fpath, "grid_instance")}
    tick(progress, 0.9, "validating")
    try:
        m = LatentMap(idx, feats, cs, origin, labels, instances, rgb, weights, meta)
    except LSMError as e:  # re-attribute the model's complaint to the file and dataset it came from
        if e.field not in sources:
            raise
        path, name = sources[e.field]
        raise _err(path, name, e.detail) from None
    tick(progress, 1.0, "done")
    return m


IMPORTER = Importer(
    name="vlmaps", title="VLMaps", function=import_vlmaps,
    help="VLMaps .h5df (upstream, camera variant, the paper's modified files)",
    description="Import a VLMaps 3D map. Ground truth comes from --gt (a base, -postprocessed or -instances file "
                "with the same voxels) or from the feature file itself when its name marks it as ground truth.",
    params=(
        Param("features_path", "path", "file with grid_feat", metavar="FEATURES.h5df"),
        Param("gt_path", "path", "ground-truth file, e.g. vlmaps-lseg-instances.h5df", flags=("--gt",),
              metavar="GT.h5df"),
        Param("cell_size", "float", f"cell size in metres (default {DEFAULT_CELL_SIZE}, or the file's cs for the "
                                    f"camera variant)", flags=("--cell-size",), metavar="M"),
        encoder_param(),
        method_param("vlmaps"),
        Param("scene", "str", "scene name (default: the folder above vlmap/)", flags=("--scene",)),
    ),
)
