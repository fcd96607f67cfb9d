"""Import OpenScene outputs (Matterport regions: ``.pth`` point clouds + per-point features).

See docs/inputs.md §3. Points are voxelised at run time: per voxel the mean feature of the points that
have one, the majority label and the mean colour of all its points. Regions of one house share a
frame and are merged into one map.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ...encoders import default_encoder_id
from ...errors import LSMError
from ...labels import mpcat40
from ...latent_map import LatentMap, MapMeta
from ...progress import Progress, tick
from ...voxels import BLOCK_ROWS, GroupSums, bin_points, majority, mean_rgb
from ..safety import regular_file
from ..torchsafe import safe_torch_load
from .base import Importer, Param, encoder_param, method_param

__all__ = ["import_openscene", "convert_labels", "LABEL_CONVENTIONS", "NYU40_TO_MPCAT40", "DEFAULT_CELL_SIZE",
           "IMPORTER"]

DEFAULT_CELL_SIZE = 0.02
LABEL_CONVENTIONS = ("mpcat40-1", "mpcat40", "nyu40")
VOID_LABEL = 255

# NYUv2 40-class id -> mpcat40 name. From the nyu40 column of Matterport3D's mpcat40.tsv, which
# lists for each mpcat40 class the nyu40 classes it contains; nyu40 "bookshelf" is not in that column
# and goes to "shelving", whose WordNet synsets include bookshelf.n.01. 0 (unannotated) is void.
_NYU40_NAMES = {
    1: "wall", 2: "floor", 3: "cabinet", 4: "bed", 5: "chair", 6: "sofa", 7: "table", 8: "door",
    9: "window", 10: "shelving", 11: "picture", 12: "counter", 13: "blinds", 14: "table", 15: "shelving",
    16: "curtain", 17: "chest_of_drawers", 18: "cushion", 19: "mirror", 20: "floor", 21: "clothes",
    22: "ceiling", 23: "objects", 24: "appliances", 25: "tv_monitor", 26: "objects", 27: "towel",
    28: "curtain", 29: "objects", 30: "board_panel", 31: "misc", 32: "chest_of_drawers", 33: "toilet",
    34: "sink", 35: "lighting", 36: "bathtub", 37: "objects", 38: "misc", 39: "furniture", 40: "objects",
}
NYU40_TO_MPCAT40 = np.array([0] + [mpcat40().id_of(_NYU40_NAMES[i]) for i in range(1, 41)], dtype=np.int16)


# ---------------------------------------------------------------------------------------- labels
def convert_labels(raw: np.ndarray, convention: str, *, path: str | Path | None = None) -> np.ndarray:
    """Convert per-point labels to mpcat40 ids (int16).

    - ``mpcat40-1``: the paper's 40-class files, label = mpcat40 id - 1 (wall 0 ... unlabeled 40),
      255 = void: ``mpcat40 = label + 1``, 255 -> 0.
    - ``mpcat40``: mpcat40 ids 0..41 as they are.
    - ``nyu40``: NYUv2 40-class ids 1..40 (0 and 255 = void) through :data:`NYU40_TO_MPCAT40`.

    Raises:
        LSMError: unknown convention or values outside it (the message lists a few).
    """
    if convention not in LABEL_CONVENTIONS:
        raise LSMError(f"unknown label convention {convention!r}; expected one of {', '.join(LABEL_CONVENTIONS)}",
                       field="labels")
    raw = np.asarray(raw).astype(np.int64, copy=False)
    if convention == "mpcat40-1":
        valid = ((raw >= 0) & (raw <= 40)) | (raw == VOID_LABEL)
        expect = "0..40 (mpcat40 id - 1) or 255 (void)"
    elif convention == "mpcat40":
        valid = (raw >= 0) & (raw < len(mpcat40()))
        expect = f"mpcat40 ids 0..{len(mpcat40()) - 1}"
    else:
        valid = ((raw >= 0) & (raw <= 40)) | (raw == VOID_LABEL)
        expect = "NYUv2 ids 0..40 or 255 (void)"
    if not np.all(valid):
        bad = np.unique(raw[~valid])[:5].tolist()
        raise LSMError(f"values {bad} are not valid {convention!r} labels; expected {expect}",
                       path=path, field="labels")
    if convention == "mpcat40-1":
        return np.where(raw == VOID_LABEL, 0, raw + 1).astype(np.int16)
    if convention == "mpcat40":
        return raw.astype(np.int16)
    return NYU40_TO_MPCAT40[np.where(raw == VOID_LABEL, 0, raw)]


# ---------------------------------------------------------------------------------------- reading
def _as_numpy(v) -> np.ndarray | None:
    if isinstance(v, torch.Tensor):
        return (v.float() if v.dtype == torch.bfloat16 else v).numpy()
    return v if isinstance(v, np.ndarray) else None


@dataclass
class _Region:
    """One region: its points and where its feature rows go."""

    points_path: Path
    coords: np.ndarray  # (n, 3) float64 metres
    rgb: np.ndarray  # (n, 3) float32 0..255
    labels: np.ndarray | None  # (n,) int16 mpcat40
    feat_path: Path | None = None
    feat: np.ndarray | None = None  # (M, D) float16/32, possibly memory-mapped
    pick: np.ndarray | None = None  # rows of feat to use, None = all
    point_of: np.ndarray | None = None  # point index of each used row, None = row i is point i

    @property
    def n(self) -> int:
        return int(self.coords.shape[0])


def _load_points(path: Path, convention: str) -> _Region:
    """``<scan>_<region>.pth``: (coords (n, 3), colors (n, 3) in [-1, 1][, labels (n,)])."""
    obj = safe_torch_load(path)
    if not isinstance(obj, (tuple, list)) or len(obj) not in (2, 3):
        raise LSMError(f"expected a tuple (coords, colors, labels) of arrays, got {type(obj).__name__}"
                       + (f" of length {len(obj)}" if isinstance(obj, (tuple, list)) else ""), path=path)
    arrays = [_as_numpy(v) for v in obj]
    for name, v, a in zip(("coords", "colors", "labels"), obj, arrays):
        if a is None:
            raise LSMError(f"expected a numpy array or tensor, got {type(v).__name__}", path=path, field=name)
    coords, colors = arrays[0], arrays[1]
    if coords.ndim != 2 or coords.shape[1] != 3 or not np.issubdtype(coords.dtype, np.floating):
        raise LSMError(f"expected float64 (N, 3) metres, got {coords.dtype} {coords.shape}",
                       path=path, field="coords")
    n = coords.shape[0]
    if n == 0:
        raise LSMError("the point cloud is empty (N = 0)", path=path, field="coords")
    if not np.all(np.isfinite(coords)):
        raise LSMError("contains NaN or Inf", path=path, field="coords")
    if colors.shape != (n, 3) or not np.issubdtype(colors.dtype, np.number):
        raise LSMError(f"expected float64 (N={n}, 3) in [-1, 1], got {colors.dtype} {colors.shape}",
                       path=path, field="colors")
    colors = colors.astype(np.float64, copy=False)
    if not np.all(np.isfinite(colors)) or colors.min() < -1.001 or colors.max() > 1.001:
        raise LSMError(f"values must be finite and in [-1, 1] (rgb = (c + 1) * 127.5), got "
                       f"{np.nanmin(colors):g}..{np.nanmax(colors):g}", path=path, field="colors")
    rgb = ((np.clip(colors, -1, 1) + 1.0) * 127.5).astype(np.float32)
    labels = None
    if len(arrays) == 3:
        raw = arrays[2]
        if raw.ndim == 2 and raw.shape[1] == 1:
            raw = raw[:, 0]
        if raw.shape != (n,):
            raise LSMError(f"expected int64 (N={n},), got {raw.dtype} {raw.shape}", path=path, field="labels")
        if not np.issubdtype(raw.dtype, np.integer):
            integral = np.issubdtype(raw.dtype, np.floating) and np.all(np.isfinite(raw)) \
                and np.all(raw == np.rint(raw))
            if not integral:
                raise LSMError(f"expected integer labels, got {raw.dtype}", path=path, field="labels")
        labels = convert_labels(raw, convention, path=path)
    return _Region(path, coords.astype(np.float64, copy=False), rgb, labels)


def _check_feat(feat: np.ndarray | None, path: Path, field: str, expect: str) -> np.ndarray:
    if feat is None or feat.ndim != 2 or not np.issubdtype(feat.dtype, np.floating) or feat.shape[1] == 0:
        got = f"{feat.dtype} {feat.shape}" if feat is not None else "no array"
        raise LSMError(f"expected {expect}, got {got}", path=path, field=field)
    return feat


def _load_npy(region: _Region, path: Path) -> None:
    """Per-point features ``..._openscene_feat_<type>.npy``: (n, D) float16/float32, pickles refused."""
    regular_file(path)  # before opening: a FIFO would block
    try:
        feat = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        if "Python objects" in str(e) or "allow_pickle" in str(e):
            raise LSMError("holds pickled Python objects, which are never loaded (allow_pickle=False); expected "
                           "a float16/float32 (N, D) array", path=path, field="features") from None
        raise LSMError(f"not a readable .npy array, truncated or corrupt ({e.__class__.__name__}: {e})",
                       path=path) from None
    if not isinstance(feat, np.ndarray):
        raise LSMError("expected a .npy array (N, D), got an .npz archive", path=path)
    _check_feat(feat, path, "features", f"float16/float32 (N={region.n}, D)")
    if feat.shape[0] != region.n:
        raise LSMError(f"has {feat.shape[0]} rows but {region.points_path.name} has {region.n} points; expected "
                       f"one row per point, in the same order", path=path, field="features")
    region.feat_path, region.feat = path, feat


def _load_fused(region: _Region, path: Path) -> None:
    """Fused 2D features ``..._<n>.pt``: {feat (M, D), mask_full bool (n,)}, M = mask_full.sum();
    or the legacy layout with feat (n, D) (+ mask) + mask_full."""
    obj = safe_torch_load(path)
    if not isinstance(obj, dict) or "feat" not in obj or "mask_full" not in obj:
        keys = sorted(map(str, obj)) if isinstance(obj, dict) else type(obj).__name__
        raise LSMError(f"expected a dict with 'feat' and 'mask_full', got {keys}", path=path)
    feat = _check_feat(_as_numpy(obj["feat"]), path, "feat", "float16 (M, D)")
    mask = _as_numpy(obj["mask_full"])
    if mask is None or mask.ndim != 1 or not (mask.dtype == np.bool_ or np.issubdtype(mask.dtype, np.integer)):
        got = f"{mask.dtype} {mask.shape}" if mask is not None else type(obj["mask_full"]).__name__
        raise LSMError(f"expected bool (N,), got {got}", path=path, field="mask_full")
    if mask.dtype != np.bool_:
        if mask.size and (mask.min() < 0 or mask.max() > 1):
            raise LSMError("expected a boolean mask (0/1 values)", path=path, field="mask_full")
        mask = mask.astype(bool)
    if mask.shape[0] != region.n:
        raise LSMError(f"has {mask.shape[0]} entries but {region.points_path.name} has {region.n} points; "
                       f"expected one per point", path=path, field="mask_full")
    rows = np.flatnonzero(mask)
    if feat.shape[0] == rows.size:
        pick = None  # current layout: feat rows are the True points, in point order
    elif feat.shape[0] == region.n:
        pick = rows  # legacy layout: one feat row per point, mask_full says which are valid
    else:
        raise LSMError(f"has {feat.shape[0]} rows but mask_full marks {rows.size} of {region.n} points; expected "
                       f"one row per marked point (or per point, legacy layout)", path=path, field="feat")
    region.feat_path, region.feat, region.pick, region.point_of = path, feat, pick, rows


# ---------------------------------------------------------------------------------------- voxelising
def _accumulate(regions: list[_Region], inv: np.ndarray, n_vox: int, dim: int,
                progress: Progress) -> tuple[GroupSums, np.ndarray]:
    """Per-voxel float32 feature sums and the counts of points with a (nonzero, finite) feature."""
    sums = GroupSums(n_vox, dim)
    featured = np.zeros(inv.shape[0], dtype=bool)
    total = sum(int(r.pick.size if r.pick is not None else r.feat.shape[0]) for r in regions)
    done, offset = 0, 0
    for r in regions:
        m = int(r.pick.size if r.pick is not None else r.feat.shape[0])
        for s in range(0, m, BLOCK_ROWS):
            e = min(m, s + BLOCK_ROWS)
            block = r.feat[r.pick[s:e]] if r.pick is not None else np.array(r.feat[s:e])  # memmap -> memory
            if block.dtype != block.dtype.newbyteorder("="):
                block = block.astype(block.dtype.newbyteorder("="))  # big-endian .npy: converted (torch needs native)
            chunk = torch.from_numpy(block).float()  # torch converts float16 faster than numpy
            norms = torch.linalg.vector_norm(chunk, dim=1)
            bad = ~torch.isfinite(norms)
            if bool(bad.any()):
                row = s + int(torch.nonzero(bad)[0, 0])
                row = int(r.pick[row]) if r.pick is not None else row
                raise LSMError(f"row {row} contains NaN or Inf", path=r.feat_path,
                               field="feat" if r.point_of is not None else "features")
            points = (r.point_of[s:e] if r.point_of is not None else np.arange(s, e)) + offset
            sums.add(inv[points], chunk)  # zero rows add nothing
            featured[points[(norms > 0).numpy()]] = True
            done += e - s
            tick(progress, 0.35 + 0.55 * done / max(1, total), "averaging features")
        offset += r.n
    return sums, np.bincount(inv[featured], minlength=n_vox)


def _scene_from_points(paths: Sequence[Path]) -> str:
    """``<scan>_<region>.pth`` -> ``scan``."""
    stem = paths[0].name.split(".")[0]
    return stem.rsplit("_", 1)[0] if "_" in stem else stem


# ---------------------------------------------------------------------------------------- public
def import_openscene(points: Sequence[str | Path], *, features: Sequence[str | Path] | None = None,
                     fused: Sequence[str | Path] | None = None, cell_size: float = DEFAULT_CELL_SIZE,
                     labels: str = "mpcat40-1", encoder: str | None = None, method: str = "openscene",
                     scene: str | None = None, progress: Progress = None) -> LatentMap:
    """Voxelise OpenScene regions into one LatentMap.

    Each region is a ``.pth`` point cloud plus one feature file, given in the same order: either
    per-point ``.npy`` features (``features``) or fused ``.pt`` files (``fused``), exactly one kind.
    Points are binned at ``cell_size`` (:func:`backend.voxels.bin_points`): voxel index
    ``floor(p / cell_size) - min over all points``, origin ``min * cell_size`` (cell boundaries on
    multiples of the cell size). Per voxel:

    - feature: mean of the features of its points that have one (masked-out points and all-zero rows
      have none), accumulated in float32, stored float16 if every input was float16, else float32;
    - weights: the number of those points; voxels without any are dropped (``meta.extra``
      ``dropped_voxels_without_feature`` counts them);
    - labels: the majority mpcat40 label of all its points (ties: lowest id), converted from the
      ``labels`` convention (see :func:`convert_labels`); RGB: the mean of ``(c + 1) * 127.5``.

    Args:
        encoder: id recorded in the map; default by feature dimension
            (:func:`backend.encoders.default_encoder_id`: 512 ``clip:ViT-B-32``, 768
            ``clip:ViT-L-14-336``, otherwise ``unknown``).
        progress: optional ``progress(fraction, message)``; returning False cancels.

    Raises:
        LSMError: naming the file and field for unreadable, truncated or unsafe files, wrong dtypes or
            shapes, point/feature count mismatches, NaN/Inf features, labels out of range, or no
            point with a feature at all.
    """
    points = [Path(p) for p in points]
    if not points:
        raise LSMError("no point cloud (.pth) given", field="points")
    if (features is None) == (fused is None):
        raise LSMError("give exactly one kind of feature file: per-point .npy features or fused .pt files",
                       field="features")
    feat_paths = [Path(p) for p in (features if features is not None else fused)]
    if len(feat_paths) != len(points):
        raise LSMError(f"{len(points)} point clouds but {len(feat_paths)} feature files; expected one feature "
                       f"file per region, in the same order", field="features")
    if not (np.isfinite(cell_size) and cell_size > 0):
        raise LSMError(f"expected a positive cell size in metres, got {cell_size}", field="cell_size")
    if labels not in LABEL_CONVENTIONS:
        raise LSMError(f"unknown label convention {labels!r}; expected one of {', '.join(LABEL_CONVENTIONS)}",
                       field="labels")
    regions: list[_Region] = []
    for k, (pp, fp) in enumerate(zip(points, feat_paths)):
        tick(progress, 0.3 * k / len(points), f"reading {pp.name}")
        r = _load_points(pp, labels)
        (_load_npy if features is not None else _load_fused)(r, fp)
        regions.append(r)
    dims = {int(r.feat.shape[1]) for r in regions}
    if len(dims) > 1:
        raise LSMError(f"feature files have different dimensions {sorted(dims)}; expected one encoder",
                       path=feat_paths[0], field="features")
    dim = dims.pop()
    with_labels = [r.labels is not None for r in regions]
    if any(with_labels) and not all(with_labels):
        missing = regions[with_labels.index(False)].points_path
        raise LSMError("has no labels but other regions do; expected all regions labelled or none",
                       path=missing, field="labels")
    limit = float(np.iinfo(np.int32).max) * 0.5 * cell_size  # cell indices are int32
    for r in regions:
        far = float(np.abs(r.coords).max())
        if far > limit:
            raise LSMError(f"coordinates reach {far:.3g} m, too far for int32 cell indices at {cell_size:g} m "
                           f"(limit {limit:.3g} m); expected metres", path=r.points_path, field="coords")
    tick(progress, 0.3, "voxelising")
    coords = np.concatenate([r.coords for r in regions])
    bins = bin_points(coords, cell_size)
    inv, n_vox = bins.inverse, bins.n
    base = bins.cells.min(axis=0)
    idx, origin = bins.cells - base, base * cell_size  # indices from 0, origin on the cell grid
    sums, counts = _accumulate(regions, inv, n_vox, dim, progress)
    keep = np.flatnonzero(counts > 0)
    if keep.size == 0:
        raise LSMError("no point has a feature (every row is zero or masked out); nothing can be queried",
                       path=feat_paths[0], field="feat" if fused is not None else "features")
    dtype = np.float16 if all(r.feat.dtype == np.float16 for r in regions) else np.float32
    feats = sums.means(counts, keep, dtype)
    del sums
    rgb = mean_rgb(inv, np.concatenate([r.rgb for r in regions]), n_vox)[keep]
    lab = None
    if all(with_labels):
        lab = majority(inv, np.concatenate([r.labels for r in regions]), n_vox)[keep].astype(np.int16)
    if encoder is None:
        encoder = default_encoder_id(dim)
    meta = MapMeta(method=method, encoder=encoder, label_set="mpcat40", scene=scene or _scene_from_points(points),
                   sources=tuple(str(p) for pair in zip(points, feat_paths) for p in pair),
                   extra={"importer": "openscene", "feature_files": "npy" if features is not None else "fused",
                          "label_convention": labels, "regions": [p.name for p in points],
                          "n_points": int(coords.shape[0]), "n_points_with_feature": int(counts.sum()),
                          "dropped_voxels_without_feature": int(n_vox - keep.size)})
    tick(progress, 0.95, "validating")
    m = LatentMap(idx[keep], feats, cell_size, origin, lab, None, rgb, counts[keep].astype(np.float32), meta)
    tick(progress, 1.0, "done")
    return m


IMPORTER = Importer(
    name="openscene", title="OpenScene", function=import_openscene,
    help="OpenScene .pth point clouds with .npy or fused .pt features",
    description="Import OpenScene regions: one .pth point cloud and one feature file per region, in the same "
                "order; regions are merged and voxelised.",
    params=(
        Param("points", "paths", "region point clouds (coords, colors, labels)", metavar="POINTS.pth"),
        Param("features", "paths", "per-point features, one file per region", flags=("--features",),
              metavar="F.npy", group="features"),
        Param("fused", "paths", "fused 2D features, one file per region", flags=("--fused",), metavar="F.pt",
              group="features"),
        Param("cell_size", "float", f"voxel size in metres (default {DEFAULT_CELL_SIZE})", flags=("--cell-size",),
              default=DEFAULT_CELL_SIZE, metavar="M"),
        Param("labels", "choice", "label convention of the .pth files (default mpcat40-1: mpcat40 id - 1, "
                                  "255 = void)", flags=("--labels",), default="mpcat40-1", choices=LABEL_CONVENTIONS),
        encoder_param(),
        method_param("openscene"),
        Param("scene", "str", "scene name (default: the scan id of the first .pth)", flags=("--scene",)),
    ),
)
