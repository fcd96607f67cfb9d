"""`lsm import vlmaps|openscene ...`: convert mapping-system outputs to native .lsm.h5 maps."""

from __future__ import annotations

import argparse
from pathlib import Path

from backend.errors import LSMError
from backend.io.native import SUFFIX, write_map
from backend.io.openscene import DEFAULT_CELL_SIZE as OPENSCENE_CELL, LABEL_CONVENTIONS, import_openscene
from backend.io.vlmaps import DEFAULT_CELL_SIZE as VLMAPS_CELL, import_vlmaps

from ..progress import progress_bar


def register(sub) -> None:
    """Add ``import`` with its ``vlmaps`` and ``openscene`` sub-commands."""
    p = sub.add_parser("import", help="convert a VLMaps or OpenScene map to a native .lsm.h5 map",
                       description="Convert a VLMaps or OpenScene map to a native .lsm.h5 map. "
                                   "The files record neither the cell size nor the encoder: give them if "
                                   "the defaults are wrong.")
    formats = p.add_subparsers(dest="format", metavar="FORMAT")
    formats.required = True

    v = formats.add_parser("vlmaps", help="VLMaps .h5df (upstream, camera variant, the paper's modified files)",
                           description="Import a VLMaps 3D map. Ground truth comes from --gt (a base, "
                                       "-postprocessed or -instances file with the same voxels) or from the "
                                       "feature file itself when its name marks it as ground truth.")
    v.add_argument("features", metavar="FEATURES.h5df", help="file with grid_feat")
    v.add_argument("--gt", metavar="GT.h5df", help="ground-truth file, e.g. vlmaps-lseg-instances.h5df")
    v.add_argument("--cell-size", type=float, default=None, metavar="M",
                   help=f"cell size in metres (default {VLMAPS_CELL}, or the file's cs for the camera variant)")
    v.add_argument("--encoder", default=None, metavar="ID",
                   help="encoder id to record (default: clip:ViT-B-32 for 512-d, clip:ViT-L-14-336 for 768-d)")
    v.add_argument("--method", default="vlmaps", help="mapping method to record (default vlmaps)")
    v.add_argument("--scene", default=None, help="scene name (default: the folder above vlmap/)")
    v.add_argument("-o", "--out", required=True, metavar=f"OUT{SUFFIX}", help="native map to write")
    v.set_defaults(func=run_vlmaps)

    o = formats.add_parser("openscene", help="OpenScene .pth point clouds with .npy or fused .pt features",
                           description="Import OpenScene regions: one .pth point cloud and one feature file per "
                                       "region, in the same order; regions are merged and voxelised.")
    o.add_argument("points", nargs="+", metavar="POINTS.pth", help="region point clouds (coords, colors, labels)")
    kind = o.add_mutually_exclusive_group(required=True)
    kind.add_argument("--features", nargs="+", metavar="F.npy", help="per-point features, one file per region")
    kind.add_argument("--fused", nargs="+", metavar="F.pt", help="fused 2D features, one file per region")
    o.add_argument("--cell-size", type=float, default=OPENSCENE_CELL, metavar="M",
                   help=f"voxel size in metres (default {OPENSCENE_CELL})")
    o.add_argument("--labels", choices=LABEL_CONVENTIONS, default="mpcat40-1",
                   help="label convention of the .pth files (default mpcat40-1: mpcat40 id - 1, 255 = void)")
    o.add_argument("--encoder", default=None, metavar="ID",
                   help="encoder id to record (default: clip:ViT-L-14-336 for 768-d, clip:ViT-B-32 for 512-d)")
    o.add_argument("--method", default="openscene", help="mapping method to record (default openscene)")
    o.add_argument("--scene", default=None, help="scene name (default: the scan id of the first .pth)")
    o.add_argument("-o", "--out", required=True, metavar=f"OUT{SUFFIX}", help="native map to write")
    o.set_defaults(func=run_openscene)


def _check_out(out: str) -> Path:
    path = Path(out)
    if not path.name.endswith(SUFFIX):
        raise LSMError(f"expected an output file name ending in {SUFFIX}", path=path, field="-o")
    return path


def _finish(m, out: Path) -> int:
    """Write the map atomically and print a one-line summary."""
    with progress_bar(f"writing {out.name}") as bar:
        write_map(m, out, progress=bar)
    counts = m.label_counts()
    if counts:
        top = sorted(counts.items(), key=lambda kv: -kv[1])[:5]
        labels = f"labels: {len(counts)} classes (" + ", ".join(f"{k} {v}" for k, v in top) \
            + (", ..." if len(counts) > 5 else "") + ")"
    else:
        labels = "labels: none"
    print(f"wrote {out}: {m.n} voxels, D={m.dim} {m.features.dtype}, {m.cell_size:g} m, "
          f"encoder {m.meta.encoder}, {labels}")
    return 0


def run_vlmaps(args: argparse.Namespace) -> int:
    out = _check_out(args.out)
    with progress_bar("importing VLMaps") as bar:
        m = import_vlmaps(args.features, args.gt, cell_size=args.cell_size, encoder=args.encoder,
                          method=args.method, scene=args.scene, progress=bar)
    return _finish(m, out)


def run_openscene(args: argparse.Namespace) -> int:
    out = _check_out(args.out)
    with progress_bar("importing OpenScene") as bar:
        m = import_openscene(args.points, features=args.features, fused=args.fused, cell_size=args.cell_size,
                             labels=args.labels, encoder=args.encoder, method=args.method, scene=args.scene,
                             progress=bar)
    return _finish(m, out)
