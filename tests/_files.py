"""Tiny VLMaps and OpenScene files for the importer tests (the recipes of docs/inputs.md §4)."""

from __future__ import annotations

import collections
import os
from pathlib import Path

import h5py
import numpy as np
import torch

GS, VH, D = 10, 4, 512
# (row, col, h) of the three voxels and their feature scale alpha.
CELLS = np.array([[2, 3, 1], [5, 5, 0], [7, 1, 3]], dtype=np.int32)
ALPHAS = np.array([1.0, 0.5, 0.25], dtype=np.float32)


def unit_rows(n: int, d: int, seed: int = 0) -> np.ndarray:
    v = np.random.default_rng(seed).standard_normal((n, d)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def vlmaps_arrays(*, cells: np.ndarray = CELLS, gs: int = GS, vh: int = VH, d: int = D, seed: int = 0) -> dict:
    """The datasets of an upstream VLMaps file: features are LSeg-like, 14.3 * alpha * unit."""
    n = len(cells)
    occ = np.full((gs, gs, vh), -1, dtype=np.int32)
    occ[tuple(cells.T)] = np.arange(n, dtype=np.int32)
    alphas = np.resize(ALPHAS, n)
    return {
        "grid_feat": (unit_rows(n, d, seed) * 14.3 * alphas[:, None]).astype(np.float32),
        "grid_pos": cells.astype(np.int32),
        "weight": alphas.copy(),
        "occupied_ids": occ,
        "grid_rgb": (np.arange(n * 3).reshape(n, 3) * 20 + 5).astype(np.uint8),
        "mapped_iter_list": np.arange(4, dtype=np.int32),
    }


def write_h5(path: Path, arrays: dict) -> Path:
    """Write datasets at the root; a value of None leaves the dataset out."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as h:
        for k, v in arrays.items():
            if v is not None:
                h.create_dataset(k, data=v)
    return path


def paper_pair(folder: Path, *, semantic=(3, 10, 41), instances=(7, -1, 2)) -> tuple[Path, Path, dict]:
    """``vlmaps-lseg.h5df`` (base: GT semantic, (gs*gs, 1) instance placeholder) and
    ``vlmaps-lseg-instances.h5df`` (grid_pos shifted to column minimum 0, per-voxel instances)."""
    a = vlmaps_arrays()
    n = len(CELLS)
    base = dict(a, grid_semantic=np.array(semantic, dtype=np.uint8).reshape(n, 1),
                grid_region=np.array([1, 255, 2], dtype=np.uint8).reshape(n, 1),
                grid_instance=np.zeros((GS * GS, 1), dtype=np.uint16))
    inst = dict(base, grid_pos=(CELLS - CELLS.min(axis=0)).astype(np.int32),
                grid_instance=np.array(instances, dtype=np.int32).reshape(n, 1))
    f = write_h5(folder / "vlmap" / "vlmaps-lseg.h5df", base)
    g = write_h5(folder / "vlmap" / "vlmaps-lseg-instances.h5df", inst)
    return f, g, a


def truncate(path: Path, keep: float = 0.5) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


# ---------------------------------------------------------------------------------------- OpenScene
CS = 0.02
# Five points: 0 and 1 share voxel A, 2 is alone in B, 3 and 4 share C (cell offsets from the shift).
POINT_CELLS = np.array([[0, 0, 0], [0, 0, 0], [2, 0, 0], [0, 1, 3], [0, 1, 3]])
POINT_FRAC = np.array([[0.25, 0.25, 0.25], [0.75, 0.6, 0.1], [0.25, 0.25, 0.25], [0.3, 0.6, 0.2], [0.9, 0.9, 0.9]])
# mpcat40 id - 1 (wall = 0); 255 = void.
RAW_LABELS = np.array([0, 0, 5, 255, 3], dtype=np.int64)
RGB = np.array([[10, 20, 30], [30, 40, 50], [255, 0, 100], [0, 100, 200], [100, 200, 0]], dtype=np.float64)
COLORS = RGB / 127.5 - 1.0  # OpenScene stores colours in [-1, 1]
MASK_FULL = np.array([True, True, False, True, False])
BASE_CELL = np.array([50, -100, 25])  # SHIFT / CS


def region_points(offset_cells=(0, 0, 0)) -> np.ndarray:
    """(5, 3) float64 coordinates: cell ``BASE_CELL + offset + POINT_CELLS`` plus a fraction inside it."""
    return (BASE_CELL + np.asarray(offset_cells) + POINT_CELLS + POINT_FRAC) * CS


def write_pth(path: Path, coords=None, colors=COLORS, labels=RAW_LABELS) -> Path:
    coords = region_points() if coords is None else coords
    items = (coords, colors) if labels is None else (coords, colors, labels)
    torch.save(items, path)
    return path


def write_fused(path: Path, feat: np.ndarray, mask_full: np.ndarray = MASK_FULL, **extra) -> Path:
    torch.save({"feat": torch.from_numpy(np.asarray(feat)), "mask_full": torch.from_numpy(np.asarray(mask_full)),
                **extra}, path)
    return path


class Evil:
    """Unpickling this would run a shell command."""

    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


class Custom:
    """A plain class that is not allow-listed."""

    def __init__(self):
        self.coords = np.zeros((5, 3))


class MyDict(collections.OrderedDict):
    """An OrderedDict subclass: torch allows OrderedDict itself, never subclasses it was not told about."""


# ---------------------------------------------------------------------------------------- hostile files
# Each builder replaces dataset ``name`` of an existing HDF5 file by one whose bytes live outside
# the file (issue 12 §1). ``target`` is the file the hostile dataset points at.
def _replace(path: Path, name: str):
    h = h5py.File(path, "a")
    ref = h[name][()] if name in h else None
    if name in h:
        del h[name]
    return h, ref


def hostile_external_storage(path: Path, name: str, target: Path | str = "/etc/passwd") -> Path:
    """``name`` declared with HDF5 external storage in ``target`` (e.g. /etc/passwd or a FIFO)."""
    h, ref = _replace(path, name)
    with h:
        nbytes = ref.nbytes if ref.size else 1
        h.create_dataset(name, shape=ref.shape, dtype=ref.dtype, external=[(str(target), 0, nbytes)])
    return path


def _beside(path: Path, suffix: str, data: np.ndarray) -> Path:
    """Another HDF5 file next to ``path`` holding ``data`` as dataset ``x`` (what a link points at)."""
    other = path.with_name(path.name + suffix)
    with h5py.File(other, "w") as o:
        o.create_dataset("x", data=data)
    return other


def hostile_external_link(path: Path, name: str) -> Path:
    """``name`` as an external link to a dataset of another file (written next to ``path``)."""
    h, ref = _replace(path, name)
    other = _beside(path, ".other.h5", ref)
    with h:
        h[name] = h5py.ExternalLink(str(other), "/x")
    return path


def hostile_soft_link(path: Path, name: str) -> Path:
    """``name`` as a soft link (to a dataset stored elsewhere in the same file)."""
    h, ref = _replace(path, name)
    with h:
        h.create_dataset("hidden_" + name, data=ref)
        h[name] = h5py.SoftLink("/hidden_" + name)
    return path


def hostile_virtual(path: Path, name: str) -> Path:
    """``name`` as a virtual dataset mapping a dataset of another file."""
    h, ref = _replace(path, name)
    other = _beside(path, ".source.h5", ref)
    layout = h5py.VirtualLayout(shape=ref.shape, dtype=ref.dtype)
    layout[...] = h5py.VirtualSource(str(other), "x", shape=ref.shape)
    with h:
        h.create_virtual_dataset(name, layout)
    return path


def hostile_huge(path: Path, name: str, shape: tuple, *, compressed: bool = False) -> Path:
    """``name`` declaring ``shape`` with no data written: a tiny file that claims a huge array
    (``compressed``: chunked + gzip, i.e. a decompression bomb's declaration)."""
    h, ref = _replace(path, name)
    with h:
        kw = {"chunks": True, "compression": "gzip"} if compressed else {}
        h.create_dataset(name, shape=shape, dtype=ref.dtype, **kw)
    return path


HOSTILE = {"external": hostile_external_storage, "external_link": hostile_external_link,
           "soft_link": hostile_soft_link, "virtual": hostile_virtual}
