"""Simulated sample maps: procedural houses mapped by two simulated mapping methods.

These maps are SIMULATED. No Matterport3D scan or CLIP model is involved: houses are built from
trimesh primitives (``houses``), voxelised at a cell size with ground-truth mpcat40 labels,
instances and RGB (``voxelise``), and given per-voxel features made from the bundled sentence
encoder's embeddings of the objects' captions, corrupted the way image-based fusion
(``vlmaps-sim``) or 3D-aware fusion (``openscene-sim``) would (``features``). Every constant is in
:class:`SimParams`.

    >>> from backend.samples import make_house, simulate
    >>> from backend.encoders import get_encoder
    >>> m = simulate(make_house(0), "vlmaps-sim", 0.05, seed=0, encoder=get_encoder("minilm"))
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from ..encoders import get_encoder
from ..errors import LSMError
from ..evaluation.options import EvalOptions
from ..io import write_map
from ..io.atomic import check_target, write_text_atomic
from ..latent_map import LatentMap, MapMeta
from ..progress import Progress, scaled, tick
from .catalogue import STYLES, all_captions
from .features import caption_embeddings, simulate_features
from .houses import House, SceneObject, make_house
from .params import METHODS, SimParams, params_table
from .voxelise import Voxels, voxelise

__all__ = ["METHODS", "SimParams", "House", "SceneObject", "Voxels", "make_house", "voxelise", "simulate",
           "generate_samples", "default_cell_sizes", "house_seeds", "map_filename", "params_table", "all_captions", "STYLES",
           "MANIFEST", "SIMULATED_NOTE"]

MANIFEST = "manifest.json"
SIMULATED_NOTE = ("SIMULATED map: a procedural house with a simulated mapping method "
                  "(features from sentence-encoder caption embeddings); not a real scan")


def house_seeds(seed: int, houses: int) -> list[int]:
    """Seeds of the houses of a sample set: house k gets a seed drawn from (seed, k)."""
    return [int(np.random.SeedSequence([int(seed), k]).generate_state(1)[0] % 1_000_000_007) for k in range(houses)]


def map_filename(house: str, method: str, cell_size: float) -> str:
    return f"{house}_{method}_{cell_size:g}.lsm.h5"


def simulate(house: House, method: str, cell_size: float, seed: int = 0, encoder=None, *,
             params: SimParams | None = None, progress: Progress = None) -> LatentMap:
    """Map ``house`` with the simulated ``method`` at ``cell_size`` metres; returns a LatentMap.

    ``encoder`` defaults to the bundled ``minilm``. The voxelisation is cached on the house, so
    simulating both methods at one cell size voxelises once.
    """
    if method not in METHODS:
        raise LSMError(f"unknown simulated method {method!r}; expected one of {', '.join(METHODS)}",
                       field="method")
    cs = float(cell_size)
    if not (0.005 <= cs <= 1.0):
        raise LSMError(f"cell size {cell_size} m is out of range; expected 0.005 to 1.0 m", field="cell_size")
    if encoder is None:
        encoder = get_encoder("minilm")
    p = params or SimParams()
    tick(progress, 0.0, f"{house.name}: voxelising at {cs:g} m")
    vox = voxelise(house, cs, params=p, seed=seed)
    feats, weights, info = simulate_features(house, vox, method, encoder, seed=seed, params=p,
                                             progress=scaled(progress, 0.2, 1.0))
    objs = house.objects
    labels = np.array([o.label for o in objs], np.int16)[vox.obj]
    instances = np.array([o.instance for o in objs], np.int32)[vox.obj]
    extra = {
        "note": SIMULATED_NOTE,
        "generator": "backend.samples",
        "seed": int(seed),
        "house": house.summary(),
        "objects": house.object_table(),
        "voxels_hidden": vox.n_hidden,
        "voxels_fragments_dropped": vox.n_fragments,
        "simulation": info,
        "params": p.to_dict(),
    }
    meta = MapMeta(method=method, encoder=encoder.id, label_set="mpcat40", scene=house.name,
                   sources=(f"simulated:{house.name}:seed={house.seed}",), simulated=True, extra=extra)
    return LatentMap(vox.indices, feats, cs, vox.origin, labels, instances, vox.rgb, weights, meta)


def default_cell_sizes() -> tuple[float, ...]:
    """The cell sizes of the default sample set: those of the evaluation's resolution sweep
    (``EvalOptions.resolutions``), so ``lsm eval`` compares maps simulated at each size."""
    return tuple(float(c) for c in EvalOptions().resolutions)


def _cell_sizes(cell_sizes: Sequence[float] | None, cell_size: float | None) -> list[float]:
    if cell_sizes is not None and cell_size is not None:
        raise LSMError("give cell_sizes or cell_size, not both", field="cell_sizes")
    sizes = default_cell_sizes() if cell_sizes is None and cell_size is None else (
        (cell_size,) if cell_size is not None else tuple(cell_sizes))
    out: list[float] = []
    for c in sizes:
        try:
            c = float(c)
        except (TypeError, ValueError):
            raise LSMError(f"cell size {c!r} is not a number; expected metres, e.g. 0.05", field="cell_sizes") from None
        if not (0.005 <= c <= 1.0):
            raise LSMError(f"cell size {c:g} m is out of range; expected 0.005 to 1.0 m", field="cell_sizes")
        if all(abs(c - o) > 1e-9 for o in out):
            out.append(c)
    if not out:
        raise LSMError("no cell size given; expected one or more, e.g. 0.05,0.1,0.2", field="cell_sizes")
    return sorted(out)


def generate_samples(out_dir: str | Path, *, houses: int = 6, cell_sizes: Sequence[float] | None = None,
                     cell_size: float | None = None, seed: int = 0, methods: Sequence[str] = METHODS,
                     params: SimParams | None = None, encoder=None, progress: Progress = None) -> list[dict]:
    """Write one ``.lsm.h5`` per (house, cell size, method) and ``manifest.json`` to ``out_dir``.

    ``cell_sizes`` (default :func:`default_cell_sizes`: 0.05, 0.1 and 0.2 m) are simulated
    separately, each map built at its own size as a real mapping run would be (``lsm eval`` then
    uses them in its resolution sweep instead of re-voxelising the finest); ``cell_size`` is the
    one-size alias. Returns the manifest rows (house, method, encoder, cell_size, seed, n_voxels,
    file, ...). Same arguments give byte-identical files. ``progress(fraction, message)`` may
    return False to cancel (raises :class:`backend.errors.Cancelled`).
    """
    methods = list(dict.fromkeys(methods))
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise LSMError(f"unknown method {', '.join(bad) or '(none)'}; expected one or more of {', '.join(METHODS)}",
                       field="methods")
    if not isinstance(houses, (int, np.integer)) or houses < 1 or houses > 100:
        raise LSMError(f"houses must be 1 to 100, got {houses}", field="houses")
    sizes = _cell_sizes(cell_sizes, cell_size)
    out = check_target(out_dir, field="out", directory=True, make=True)  # one line for every unusable folder
    p = params or SimParams()
    if encoder is None:
        tick(progress, 0.0, "loading the text encoder")
        encoder = get_encoder("minilm")
    caption_embeddings(encoder)
    rows: list[dict] = []
    # work is about proportional to the voxel count, which goes as 1 / cell^2
    cost = [(1.0 / c) ** 2 for c in sizes]
    total = houses * len(methods) * sum(cost)
    done = 0.0
    for k, hs in enumerate(house_seeds(seed, houses)):
        name = f"house{k:02d}"
        tick(progress, done / total, f"{name}: building")
        house = make_house(hs, name=name, params=p)
        for cs, w in zip(sizes, cost):
            for method in methods:
                sub = scaled(progress, done / total, (done + 0.9 * w) / total, prefix=f"{name} ")
                m = simulate(house, method, cs, seed, encoder, params=p, progress=sub)
                fname = map_filename(name, method, cs)
                tick(progress, (done + 0.9 * w) / total, f"{name}: writing {fname}")
                write_map(m, out / fname)
                done += w
                rows.append({"house": name, "method": method, "encoder": encoder.id, "cell_size": float(cs),
                             "seed": int(seed), "n_voxels": m.n, "file": fname, "simulated": True,
                             "house_seed": int(hs), "floor_area_m2": round(house.floor_area, 2),
                             "n_objects": len(house.objects), "n_categories": len(house.categories())})
            house.cache.pop(("voxels", round(float(cs), 9), int(seed)), None)
        house.cache.clear()
    manifest = {
        "format": "lsm-samples-manifest", "version": 2, "simulated": True, "note": SIMULATED_NOTE,
        "args": {"houses": int(houses), "cell_sizes": sizes, "seed": int(seed), "methods": methods},
        "maps": rows,
    }
    write_text_atomic(out / MANIFEST, json.dumps(manifest, indent=2, sort_keys=False) + "\n")
    tick(progress, 1.0, f"{len(rows)} maps written")
    return rows
