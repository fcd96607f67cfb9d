"""`lsm info MAP [--json]`: what a map holds, from its header and labels (its features are never read).

The file is opened in a killable child first (``backend.io.probe``): a corrupt one could hang the
HDF5 library. Nothing here imports model or query code (the CLI imports only this command), so the
answer takes the same fraction of a second for a 1 MB and a 10 GB map.
"""

from __future__ import annotations

import json

from backend.io import read_header, read_label_counts
from backend.io.probe import probe


def register(sub) -> None:
    p = sub.add_parser("info", help="describe a map", description="Describe a .lsm.h5 map: scene, method, "
                       "encoder, feature dimension, voxel count, cell size, origin and label counts.")
    p.add_argument("map", help="a .lsm.h5 map")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args) -> int:
    h = read_header(probe(args.map))
    info = {"path": args.map, "scene": h.scene, "method": h.method, "encoder": h.encoder, "dim": h.dim,
            "n_voxels": h.n_voxels, "cell_size": h.cell_size, "origin": list(h.origin),
            "labels": read_label_counts(args.map)}
    if args.json:
        print(json.dumps(info))
        return 0
    print(f"{args.map}")
    print(f"  scene     {info['scene']}{'  (simulated)' if h.simulated else ''}")
    print(f"  method    {info['method']}")
    print(f"  encoder   {info['encoder']} ({info['dim']}-d, {h.dtype})")
    print(f"  voxels    {info['n_voxels']:,} at {info['cell_size']:g} m"
          f"  ({h.feature_bytes / 2**20:.1f} MiB of features)")
    print(f"  origin    {', '.join(f'{x:.3f}' for x in info['origin'])} m")
    if info["labels"]:
        top = sorted(info["labels"].items(), key=lambda kv: -kv[1])
        print(f"  labels    {len(top)} present: " + ", ".join(f"{k} {v:,}" for k, v in top[:12])
              + (" ..." if len(top) > 12 else ""))
    else:
        print("  labels    none (no ground truth)")
    return 0
