"""The native ``.lsm.h5`` format: one self-describing, versioned HDF5 file per map.

Schema (docs/format.md is the reference):

root attributes: format = "lsm-inspector-map", format_version = 1, cell_size (float64, m),
origin (float64 (3,), m), method, encoder, label_set, scene (str), sources (JSON list of str),
simulated (bool), extra (JSON object), created_by (str).
datasets: indices int32 (N, 3); features float16|float32 (N, D), contiguous (no chunking,
no compression) so it can be read in one pass or memory-mapped; optional labels int16 (N,),
instances int32 (N,), rgb uint8 (N, 3), weights float32 (N,).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import h5py
import numpy as np

from .. import __version__
from ..errors import LSMError
from ..jsonsafe import clean
from ..labels import get_label_set
from ..latent_map import LatentMap, MapMeta, check_frame
from ..progress import Progress, tick
from .atomic import atomic_path
from .safety import native_dtype, regular_file, stored_dataset

FORMAT = "lsm-inspector-map"
FORMAT_VERSION = 1
SUFFIX = ".lsm.h5"
OPTIONAL = {"labels": np.int16, "instances": np.int32, "rgb": np.uint8, "weights": np.float32}
SHAPES = {"labels": (), "instances": (), "rgb": (3,), "weights": ()}  # per-voxel shape of each optional dataset


@dataclass(frozen=True)
class MapHeader:
    """What a map file says about itself without reading its features (attributes, dataset shapes)."""

    path: Path
    scene: str
    method: str
    encoder: str
    label_set: str
    cell_size: float
    origin: tuple[float, float, float]
    n_voxels: int
    dim: int
    dtype: str
    simulated: bool
    has_labels: bool
    has_instances: bool
    has_rgb: bool
    has_weights: bool
    format_version: int

    @property
    def feature_bytes(self) -> int:
        """Bytes of the feature matrix (N x D x item size): what reading or mapping it takes in memory."""
        return self.n_voxels * self.dim * np.dtype(self.dtype).itemsize


def write_map(m: LatentMap, path: str | Path, *, progress: Progress = None) -> Path:
    """Write ``m`` to ``path`` atomically (temporary name, then rename). Returns the path."""
    step = max(1, (64 << 20) // max(1, m.features.shape[1] * m.features.itemsize))
    return write_map_chunks(path, indices=m.indices, features=(m.features[s:s + step] for s in range(0, m.n, step)),
                            dim=m.dim, dtype=m.features.dtype, cell_size=m.cell_size, origin=m.origin, meta=m.meta,
                            labels=m.labels, instances=m.instances, rgb=m.rgb, weights=m.weights, progress=progress)


def write_map_chunks(path: str | Path, *, indices: np.ndarray, features: Iterable[np.ndarray], dim: int, dtype,
                     cell_size: float, origin=(0.0, 0.0, 0.0), meta: MapMeta | None = None,
                     labels: np.ndarray | None = None, instances: np.ndarray | None = None,
                     rgb: np.ndarray | None = None, weights: np.ndarray | None = None,
                     progress: Progress = None) -> Path:
    """Write a map whose features arrive as row blocks, in row order (the generator of a 7 GB map
    never holds its matrix): the same file as :func:`write_map` of the assembled map.

    Each block is checked as it arrives (shape (k, ``dim``), finite; at least one non-zero row in
    all), the per-voxel arrays as the reader checks them (unique indices, label ids in the label
    set, the frame); anything wrong is an :class:`LSMError` and nothing is published.
    """
    path = Path(path)
    meta = meta or MapMeta()
    dtype = np.dtype(dtype)
    if dtype not in (np.float16, np.float32) or int(dim) < 1:
        raise LSMError(f"expected float16/float32 (N, D >= 1), got {dtype} D={dim}", path=path, field="features")
    indices = np.asarray(indices)
    if indices.ndim != 2 or indices.shape[1] != 3 or indices.dtype.kind not in "iu" or len(indices) == 0:
        raise LSMError(f"expected a non-empty integer array (N, 3), got {indices.dtype} {indices.shape}",
                       path=path, field="indices")
    n = len(indices)
    check_frame(origin, cell_size, path=path)
    srt = indices[np.lexsort(indices.T[::-1])]
    if np.any(np.all(srt[1:] == srt[:-1], axis=1)):
        raise LSMError("duplicate voxel indices (every occupied voxel must appear once)", path=path, field="indices")
    arrays = {}
    for name, dt in OPTIONAL.items():
        v = {"labels": labels, "instances": instances, "rgb": rgb, "weights": weights}[name]
        if v is not None:
            v = np.asarray(v)
            if v.shape != (n, *SHAPES[name]):
                raise LSMError(f"expected shape {(n, *SHAPES[name])}, got {v.shape}", path=path, field=name)
            arrays[name] = v.astype(dt, copy=False)
    if "labels" in arrays:
        try:
            get_label_set(meta.label_set).counts(arrays["labels"])  # ids within the label set
        except LSMError as e:
            raise LSMError(e.detail, path=path, field=e.field) from None
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w", libver="latest") as h:
            a = h.attrs
            a["format"] = FORMAT
            a["format_version"] = FORMAT_VERSION
            a["cell_size"] = float(cell_size)
            a["origin"] = np.asarray(origin, dtype=np.float64)
            a["method"] = meta.method
            a["encoder"] = meta.encoder
            a["label_set"] = meta.label_set
            a["scene"] = meta.scene
            a["sources"] = json.dumps(list(meta.sources))
            a["simulated"] = bool(meta.simulated)
            a["extra"] = json.dumps(clean(meta.extra), sort_keys=True)  # numpy values and NaN allowed
            a["created_by"] = f"lsm-inspector {__version__}"
            h.create_dataset("indices", data=indices.astype(np.int32))
            f = h.create_dataset("features", shape=(n, int(dim)), dtype=dtype)
            s, nonzero = 0, False
            for block in features:
                block = np.asarray(block)
                k = len(block)
                if block.ndim != 2 or block.shape[1] != dim or s + k > n:
                    raise LSMError(f"feature block of shape {block.shape} at row {s} does not fit (N={n}, D={dim})",
                                   path=path, field="features")
                if not np.all(np.isfinite(block)):
                    raise LSMError(f"contains NaN or Inf (rows {s}..{s + k - 1})", path=path, field="features")
                nonzero = nonzero or bool(np.any(block))
                f[s:s + k] = block.astype(dtype, copy=False)
                s += k
                tick(progress, s / n, "writing features")
            if s != n:
                raise LSMError(f"feature blocks gave {s} rows, expected N={n}", path=path, field="features")
            if not nonzero:
                raise LSMError("every feature vector is zero; nothing can be queried", path=path, field="features")
            for name, v in arrays.items():
                h.create_dataset(name, data=v)
    return path


def _attr(h, path, name, kind=str, default=None):
    if name not in h.attrs:
        if default is not None:
            return default
        raise LSMError(f"missing attribute {name!r}", path=path, field=name)
    v = h.attrs[name]
    if isinstance(v, bytes):
        v = v.decode()
    try:
        if kind is str:
            return str(v)
        if kind is float:
            return float(v)
        if kind is bool:
            return bool(v)
        if kind == "vec3":
            arr = np.asarray(v, dtype=np.float64).reshape(3)
            return arr
        if kind == "json":
            return json.loads(v)
    except (TypeError, ValueError) as e:
        raise LSMError(f"attribute {name!r} is malformed ({e})", path=path, field=name) from None
    return v


def _open(path: Path) -> h5py.File:
    regular_file(path)  # before opening: a FIFO would block
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise LSMError(f"not a readable HDF5 file ({e.__class__.__name__}: {e}); "
                       f"expected a {SUFFIX} map", path=path) from None


def _check(h: h5py.File, path: Path) -> h5py.Dataset:
    """Check the format attributes and the two required datasets; returns the features dataset."""
    fmt = _attr(h, path, "format", default="?")
    if fmt != FORMAT:
        raise LSMError(f"attribute 'format' is {fmt!r}, expected {FORMAT!r} (is this a VLMaps or "
                       f"OpenScene file? use `lsm import`)", path=path, field="format")
    ver = int(h.attrs.get("format_version", -1))
    if ver != FORMAT_VERSION:
        raise LSMError(f"format_version {ver} is not supported (expected {FORMAT_VERSION})",
                       path=path, field="format_version")
    for name in ("indices", "features", *OPTIONAL):  # every dataset a reader may touch, data or not
        ds = stored_dataset(h, path, name)
        if ds is None and name in ("indices", "features"):
            raise LSMError("missing dataset", path=path, field=name)
        if ds is not None and not isinstance(ds, h5py.Dataset):
            raise LSMError("is a group; expected a dataset", path=path, field=name)
    fd = h["features"]
    if fd.ndim != 2 or native_dtype(fd.dtype) not in (np.float16, np.float32):
        raise LSMError(f"expected float16/float32 (N, D), got {fd.dtype} {fd.shape}", path=path, field="features")
    # shapes from the metadata, so a header read refuses what read_map would (no data is read)
    idx = h["indices"]
    if idx.ndim != 2 or idx.shape[1] != 3 or idx.dtype.kind not in "iu":
        raise LSMError(f"expected an integer array (N, 3), got {idx.dtype} {idx.shape}", path=path, field="indices")
    n = idx.shape[0]
    if n == 0:
        raise LSMError("the map has no voxels (N = 0)", path=path, field="indices")
    if fd.shape[0] != n or fd.shape[1] == 0:
        raise LSMError(f"expected (N={n}, D), got shape {fd.shape}", path=path, field="features")
    for name, tail in SHAPES.items():
        if name in h and h[name].shape != (n, *tail):
            raise LSMError(f"expected shape {(n, *tail)} (one row per voxel), got {h[name].shape}",
                           path=path, field=name)
    return fd


def _meta(h: h5py.File, path: Path) -> MapMeta:
    return MapMeta(
        method=_attr(h, path, "method"),
        encoder=_attr(h, path, "encoder"),
        label_set=_attr(h, path, "label_set", default="mpcat40"),
        scene=_attr(h, path, "scene", default=path.name.removesuffix(SUFFIX)),
        sources=tuple(_attr(h, path, "sources", "json", default="[]")),
        simulated=_attr(h, path, "simulated", bool, default=False),
        extra=_attr(h, path, "extra", "json", default="{}"),
    )


def read_header(path: str | Path) -> MapHeader:
    """The map's attributes and dataset shapes; reads no feature, label or index data."""
    path = Path(path)
    h = _open(path)
    try:
        with h:
            fd = _check(h, path)
            meta = _meta(h, path)
            cell, origin = _attr(h, path, "cell_size", float), _attr(h, path, "origin", "vec3")
            check_frame(origin, cell, path=path)
            return MapHeader(path=path, scene=meta.scene, method=meta.method, encoder=meta.encoder,
                             label_set=meta.label_set, cell_size=cell,
                             origin=tuple(float(x) for x in origin),
                             n_voxels=int(fd.shape[0]), dim=int(fd.shape[1]), dtype=str(fd.dtype),
                             simulated=meta.simulated, has_labels="labels" in h, has_instances="instances" in h,
                             has_rgb="rgb" in h, has_weights="weights" in h,
                             format_version=int(h.attrs.get("format_version", -1)))
    except LSMError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as e:
        raise LSMError(f"file is corrupt or truncated ({e.__class__.__name__}: {e})", path=path) from None


def read_label_counts(path: str | Path) -> dict[str, int]:
    """Voxels per ground-truth label name (as :meth:`LatentMap.label_counts`), read from the labels
    dataset alone (no feature is read); {} for a map without labels. The labels are 2 bytes per
    voxel (5 MB, a few milliseconds, for 2.5M voxels), so they are counted, never trusted from a
    stored summary: an id outside the label set is refused as read_map refuses it."""
    path = Path(path)
    h = _open(path)
    try:
        with h:
            _check(h, path)
            if "labels" not in h:
                return {}
            label_set = _attr(h, path, "label_set", default="mpcat40")
            ds = h["labels"]
            if ds.ndim != 1 or not np.issubdtype(ds.dtype, np.integer):
                raise LSMError(f"expected int16 (N,), got {ds.dtype} {ds.shape}", path=path, field="labels")
            ids = ds[()]
    except LSMError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as e:
        raise LSMError(f"file is corrupt or truncated ({e.__class__.__name__}: {e})", path=path) from None
    try:
        return get_label_set(label_set).counts(ids)
    except LSMError as e:  # unknown label set or ids outside it: say which file
        raise LSMError(e.detail, path=path, field=e.field) from None


def read_map(path: str | Path, *, mmap: bool = False) -> LatentMap:
    """Read a ``.lsm.h5`` map.

    Features are read straight into one preallocated array (no intermediate copies), or with
    ``mmap=True`` memory-mapped from the file, so a 1 GB matrix needs about 1 GB of memory.
    """
    path = Path(path)
    h = _open(path)
    try:
        with h:
            fd = _check(h, path)
            native = fd.dtype == native_dtype(fd.dtype)
            if mmap and native and fd.id.get_offset() is not None and fd.chunks is None and fd.compression is None:
                features = np.memmap(path, dtype=fd.dtype, mode="r", offset=fd.id.get_offset(), shape=fd.shape)
            else:
                features = np.empty(fd.shape, dtype=native_dtype(fd.dtype))  # big-endian is converted
                if features.size:
                    fd.read_direct(features)
            arrays = {"indices": h["indices"][()]}
            for name in OPTIONAL:
                if name in h:
                    arrays[name] = h[name][()]
            meta = _meta(h, path)
            cell = _attr(h, path, "cell_size", float)
            origin = _attr(h, path, "origin", "vec3")
        # validated inside the error handling: a damaged file is one line, never a traceback
        return LatentMap(arrays["indices"], features, cell, origin, arrays.get("labels"), arrays.get("instances"),
                         arrays.get("rgb"), arrays.get("weights"), meta, path)
    except LSMError:
        raise
    except (OSError, KeyError, ValueError, TypeError, IndexError, RuntimeError, OverflowError) as e:
        raise LSMError(f"file is corrupt or truncated ({e.__class__.__name__}: {e})", path=path) from None
