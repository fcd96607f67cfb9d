"""`lsm samples`: generate the simulated sample maps (procedural houses, two simulated methods)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from app.progress import progress_bar
from backend.io.atomic import check_target
from backend.samples import METHODS, default_cell_sizes, generate_samples


def _cell(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number; expected metres, e.g. 0.05") from None


def _cells(text: str) -> list[float]:
    return [_cell(t.strip()) for t in text.split(",") if t.strip()]


def register(sub) -> None:
    p = sub.add_parser(
        "samples", help="generate the simulated sample maps",
        description="Write SIMULATED sample maps: seeded procedural houses (living room, kitchen, bedroom, "
                    "bathroom, office) with ground-truth mpcat40 labels, instances and RGB, mapped by two "
                    "simulated methods (vlmaps-sim: image-based fusion; openscene-sim: 3D-aware fusion) with "
                    "features from the bundled minilm encoder, each simulated at every cell size (lsm eval uses "
                    "them in its resolution sweep). One .lsm.h5 per (house, cell size, method) plus "
                    "manifest.json; the same arguments give byte-identical files. See sample_maps/README.md.")
    p.add_argument("--out", default="sample_maps", help="output folder (default: sample_maps/)")
    p.add_argument("--houses", type=int, default=6, help="number of houses (default: 6)")
    sizes = p.add_mutually_exclusive_group()
    sizes.add_argument("--cell-sizes", type=_cells, default=None, metavar="A,B",
                       help="comma-separated voxel sizes in metres, each simulated separately (default: "
                            f"{','.join(f'{c:g}' for c in default_cell_sizes())}, the sizes of lsm eval's "
                            "resolution sweep)")
    sizes.add_argument("--cell-size", type=_cell, default=None, help="one voxel size in metres (alias of "
                                                                       "--cell-sizes with one size)")
    p.add_argument("--seed", type=int, default=0, help="seed of the house set and the simulation (default: 0)")
    p.add_argument("--methods", default=",".join(METHODS),
                   help=f"comma-separated simulated methods (default: {','.join(METHODS)})")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    p.set_defaults(func=run)


def run(args) -> int:
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    check_target(args.out, field="--out", directory=True, make=True, probe=True)
    t0 = time.perf_counter()
    with progress_bar("samples", enabled=False if args.quiet else None) as progress:
        rows = generate_samples(args.out, houses=args.houses, cell_sizes=args.cell_sizes, cell_size=args.cell_size,
                                seed=args.seed, methods=methods, progress=progress)
    if not args.quiet:
        out = Path(args.out)
        total = sum((out / r["file"]).stat().st_size for r in rows)
        for r in rows:
            print(f"{r['file']:40s} {r['n_voxels']:>9,} voxels")
        print(f"{len(rows)} SIMULATED maps, {total / 1e9:.2f} GB, in {out}/ "
              f"({time.perf_counter() - t0:.0f} s); manifest: {out / 'manifest.json'}")
    return 0
