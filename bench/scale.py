"""Scale: real-size maps in the CLI, the dashboard and `lsm eval` (issue 9).

Two sub-commands:

- ``generate --out DIR``: writes the issue's three maps, seeded and deterministic, with the project's own
  streaming writer (``backend.io.write_map_chunks``: features are made and written in blocks of 100k rows,
  the matrix is never whole in memory), plus one ``table:`` encoder per feature dimension beside them:

  ============== ============ ========= ======= ==========
  name            voxels       D         dtype   cell
  ============== ============ ========= ======= ==========
  ``600k``        600,000      512       float16 0.05 m (VLMaps)
  ``2.5M-512``    2,500,000    512       float16 0.02 m (OpenScene, LSeg)
  ``2.5M-768``    2,500,000    768       float32 0.02 m (OpenScene, OpenSeg)
  ============== ============ ========= ======= ==========

  Geometry: a thin shell of a 15 x 12 x 3 m house (floor, ceiling, outer and inner walls with doors
  and windows, furniture boxes with small objects on them), ``t`` cells thick, with the voxels an
  observation would miss dropped at random so the count is exactly N (the realistic count: a shell,
  never a filled volume). mpcat40 ground truth (int16), instance ids and rgb.
  Features are clustered as real ones: a per-label centroid (a shared "image" direction plus a
  label direction), a per-instance offset, per-voxel noise mostly in a few dozen shared directions
  (together a 64-dim subspace holding ~95 % of the energy) and a small isotropic part, times a
  per-voxel scale (features are not normalised). The table holds every mpcat40 name, "other", the
  texts the benches query ("couch", "place to sit", ...) and the relevancy negatives, each near its
  label's centroid direction (with a shared "text" direction, so cosines look like CLIP's: about
  0.35 to the own label, 0.15 to others). The two 512-d maps share their centroids and table.

- ``run`` (or no sub-command): measures the issue's figures (see :func:`main`).

    python bench/scale.py generate --out /tmp/scale [--sizes 600k,2.5M-512,2.5M-768]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from backend.io.native import SUFFIX, write_map_chunks  # noqa: E402
from backend.labels import mpcat40  # noqa: E402
from backend.latent_map import MapMeta  # noqa: E402

SEED = 9
HOUSE_M = (15.0, 12.0, 3.0)
BLOCK = 100_000  # rows per feature block
SUBSPACE = 64  # dims of the structured part (centroids + shared noise directions)


@dataclass(frozen=True)
class Size:
    """One of the issue's maps."""

    name: str
    n: int
    dim: int
    dtype: str
    cell: float
    method: str

    @property
    def file(self) -> str:
        return f"scale-{self.name}{SUFFIX}"

    @property
    def table(self) -> str:
        return f"scale-table-{self.dim}.npz"

    @property
    def feature_bytes(self) -> int:
        return self.n * self.dim * np.dtype(self.dtype).itemsize


SIZES = {s.name: s for s in (Size("600k", 600_000, 512, "float16", 0.05, "vlmaps-scale"),
                             Size("2.5M-512", 2_500_000, 512, "float16", 0.02, "openscene-lseg-scale"),
                             Size("2.5M-768", 2_500_000, 768, "float32", 0.02, "openscene-openseg-scale"))}

# what the benches query beyond the label names: text -> the label whose centroid it lies near
# (None: near the shared image direction, as "other" and the relevancy negatives)
EXTRA_TEXTS = {"other": None, "object": None, "things": None, "stuff": None, "texture": None,
               "couch": "sofa", "place to sit": "chair", "something to sleep on": "bed", "a lamp": "lighting",
               "kitchen counter": "counter", "tv": "tv_monitor", "armchair": "chair", "cupboard": "cabinet"}


# ====================================================================== geometry
def _house_parts(cell: float) -> list[tuple[str, int, tuple[float, ...]]]:
    """(label name, priority, box in metres x0, y0, z0, x1, y1, z1) of the house; a box is a solid whose
    shell is kept. Priorities: structure 0, openings 1, furniture 2, things on furniture or walls 3."""
    X, Y, Z = HOUSE_M
    w = 2 * cell  # wall boxes: thin slabs (their shell is the slab)
    parts = [("floor", 0, (0, 0, 0, X, Y, w)), ("ceiling", 0, (0, 0, Z - w, X, Y, Z)),
             ("wall", 0, (0, 0, 0, w, Y, Z)), ("wall", 0, (X - w, 0, 0, X, Y, Z)),
             ("wall", 0, (0, 0, 0, X, w, Z)), ("wall", 0, (0, Y - w, 0, X, Y, Z)),
             # inner walls: a corridor wall along y = 5 m, room walls at x = 6 m and x = 10.5 m
             ("wall", 0, (0, 5.0, 0, X, 5.0 + w, Z)), ("wall", 0, (6.0, 0, 0, 6.0 + w, 5.0, Z)),
             ("wall", 0, (10.5, 5.0, 0, 10.5 + w, Y, Z)),
             ("door", 1, (2.5, 5.0 - w, 0, 3.4, 5.0 + 2 * w, 2.1)), ("door", 1, (8.0, 5.0 - w, 0, 8.9, 5.0 + 2 * w, 2.1)),
             ("door", 1, (12.5, 5.0 - w, 0, 13.4, 5.0 + 2 * w, 2.1)), ("door", 1, (6.0 - w, 2.0, 0, 6.0 + 2 * w, 2.9, 2.1)),
             ("door", 1, (7.0, -w, 0, 8.0, 2 * w, 2.1)),
             ("window", 1, (1.0, -w, 0.9, 3.0, 2 * w, 2.2)), ("window", 1, (10.0, -w, 0.9, 13.0, 2 * w, 2.2)),
             ("window", 1, (2.0, Y - 2 * w, 0.9, 4.5, Y + w, 2.2)), ("window", 1, (12.0, Y - 2 * w, 0.9, 14.0, Y + w, 2.2)),
             ("curtain", 2, (0.9, 0.05, 0.2, 1.2, 0.15, 2.6)), ("curtain", 2, (2.8, 0.05, 0.2, 3.1, 0.15, 2.6)),
             # living room (x 0..6, y 0..5)
             ("sofa", 2, (0.3, 3.8, 0, 2.5, 4.8, 0.85)), ("sofa", 2, (0.2, 1.5, 0, 1.1, 3.3, 0.85)),
             ("cushion", 3, (0.5, 4.2, 0.45, 1.0, 4.6, 0.75)), ("cushion", 3, (1.6, 4.2, 0.45, 2.1, 4.6, 0.75)),
             ("table", 2, (1.5, 2.2, 0, 2.7, 3.0, 0.45)), ("cabinet", 2, (4.0, 4.5, 0, 5.8, 4.95, 0.6)),
             ("tv_monitor", 3, (4.3, 4.75, 0.6, 5.5, 4.85, 1.3)), ("plant", 2, (5.3, 0.3, 0, 5.8, 0.8, 1.2)),
             ("picture", 3, (0.02, 2.0, 1.3, 0.08, 3.0, 2.0)), ("lighting", 3, (2.8, 2.3, 2.6, 3.3, 2.8, 2.94)),
             ("shelving", 2, (3.0, 0.1, 0, 4.5, 0.5, 2.0)), ("stool", 2, (4.0, 2.0, 0, 4.4, 2.4, 0.5)),
             # kitchen (x 6..15, y 0..5)
             ("counter", 2, (6.2, 0.1, 0, 10.0, 0.7, 0.92)), ("cabinet", 2, (6.2, 0.1, 1.5, 10.0, 0.45, 2.3)),
             ("sink", 3, (7.5, 0.2, 0.8, 8.2, 0.6, 0.95)), ("appliances", 2, (10.3, 0.1, 0, 11.1, 0.8, 1.8)),
             ("table", 2, (11.5, 2.0, 0, 13.5, 3.2, 0.75)), ("chair", 2, (11.7, 1.4, 0, 12.2, 1.9, 0.9)),
             ("chair", 2, (12.8, 1.4, 0, 13.3, 1.9, 0.9)), ("chair", 2, (11.7, 3.3, 0, 12.2, 3.8, 0.9)),
             ("chair", 2, (12.8, 3.3, 0, 13.3, 3.8, 0.9)), ("lighting", 3, (12.2, 2.3, 2.6, 12.8, 2.9, 2.94)),
             # bedroom (x 0..6, y 5..12)
             ("bed", 2, (0.2, 8.5, 0, 2.2, 11.8, 0.6)), ("cushion", 3, (0.4, 11.1, 0.6, 2.0, 11.6, 0.8)),
             ("cabinet", 2, (2.3, 11.2, 0, 2.8, 11.8, 0.55)), ("chest_of_drawers", 2, (4.0, 11.3, 0, 5.6, 11.8, 1.1)),
             ("mirror", 3, (4.3, 11.9, 1.3, 5.3, 11.96, 2.1)), ("clothes", 3, (0.3, 5.2, 0.5, 1.5, 5.5, 1.7)),
             ("door", 1, (0, 6.0, 0, 2 * w, 6.9, 2.1)),
             # office (x 6..10.5, y 5..12)
             ("table", 2, (6.5, 10.8, 0, 8.5, 11.6, 0.75)), ("chair", 2, (7.2, 10.0, 0, 7.8, 10.6, 1.0)),
             ("shelving", 2, (9.5, 6.0, 0, 10.3, 9.0, 2.2)), ("objects", 3, (7.0, 11.0, 0.75, 7.6, 11.4, 0.95)),
             ("board_panel", 3, (6.07, 7.0, 1.0, 6.12, 9.0, 2.0)),
             # bathroom (x 10.5..15, y 5..12)
             ("bathtub", 2, (13.2, 9.8, 0, 14.9, 11.9, 0.6)), ("toilet", 2, (11.0, 11.2, 0, 11.5, 11.9, 0.75)),
             ("sink", 2, (12.0, 11.4, 0.7, 12.7, 11.9, 0.9)), ("counter", 2, (11.9, 11.3, 0, 12.8, 11.9, 0.7)),
             ("mirror", 3, (12.0, 11.93, 1.2, 12.7, 11.98, 1.9)), ("towel", 3, (14.9, 7.0, 0.9, 14.97, 7.8, 1.6)),
             ("shower", 2, (13.8, 5.2, 0, 14.9, 6.4, 2.2))]
    return parts


def _box_shell(box, cell: float, t: int, grid: np.ndarray, *, bottom: bool = True) -> np.ndarray:
    """(k, 3) int64 cells of the ``t``-cell-thick shell of ``box`` (metres), clipped to the house grid;
    ``bottom=False`` leaves out the face underneath (furniture standing on the floor is never seen from below)."""
    lo = np.clip(np.floor(np.asarray(box[:3]) / cell).astype(np.int64), 0, grid)
    hi = np.clip(np.ceil(np.asarray(box[3:]) / cell).astype(np.int64), 0, grid)
    hi = np.maximum(hi, lo + 1)
    axes = [np.arange(a, b) for a, b in zip(lo, hi)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inner = np.all((g >= lo + (t, t, t if bottom else 0)) & (g < hi - t), axis=1)
    return g[~inner]


def house_voxels(size: Size, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(indices (N, 3) int32 sorted by x, y, z; labels (N,) int16; instances (N,) int32) of the shell."""
    ls = mpcat40()
    grid = np.round(np.asarray(HOUSE_M) / size.cell).astype(np.int64)
    parts = _house_parts(size.cell)
    mult = np.array([grid[1] * grid[2], grid[2], 1], np.int64)

    def cells(t):
        keys, lab, inst, pri = [], [], [], []
        for i, (name, p, box) in enumerate(parts):
            if p >= 2 and box[2] == 0:  # furniture stands on the floor slab
                box = (box[0], box[1], 2 * size.cell, *box[3:])
            c = _box_shell(box, size.cell, t, grid, bottom=p < 2)
            c = c[np.all(c < grid, axis=1)]
            keys.append(c @ mult)
            lab.append(np.full(len(c), ls.id_of(name), np.int16))
            inst.append(np.full(len(c), i, np.int32))
            pri.append(np.full(len(c), p, np.int8))
        return [np.concatenate(a) for a in (keys, lab, inst, pri)]

    for t in range(1, 8):  # the thinnest shell with at least N cells
        keys, lab, inst, pri = cells(t)
        order = np.lexsort((-pri, keys))  # by cell, the highest priority first
        keys, lab, inst = keys[order], lab[order], inst[order]
        first = np.ones(len(keys), bool)
        first[1:] = keys[1:] != keys[:-1]
        if first.sum() >= size.n:
            break
    else:
        raise RuntimeError(f"the house shell has fewer than {size.n} cells at {size.cell} m")
    keys, lab, inst = keys[first], lab[first], inst[first]
    keep = np.sort(rng.choice(len(keys), size.n, replace=False))  # unobserved voxels: holes at random
    keys, lab, inst = keys[keep], lab[keep], inst[keep]
    idx = np.stack([keys // mult[0], (keys // mult[1]) % grid[1], keys % grid[2]], 1).astype(np.int32)
    return idx, lab, inst


# ====================================================================== features
@dataclass(frozen=True)
class FeatureModel:
    """The clustered feature distribution of one feature dimension (shared by the maps of that D)."""

    basis: np.ndarray  # (SUBSPACE, D) orthonormal rows
    centroids: np.ndarray  # (L, SUBSPACE) per-label centroid coordinates
    noise_std: np.ndarray  # (SUBSPACE,) per-direction std of the per-voxel structured noise
    iso: float  # per-dimension std of the isotropic part
    text_dir: np.ndarray  # (SUBSPACE,) the shared "text" direction (orthogonal to every feature's mean part)


def feature_model(dim: int) -> FeatureModel:
    """Seeded by ``dim`` alone: the 600k and 2.5M x 512 maps share their centroids and their table."""
    rng = np.random.default_rng([SEED, dim])
    q, _ = np.linalg.qr(rng.standard_normal((dim, SUBSPACE)))
    basis = q.T.astype(np.float32)
    n_labels = len(mpcat40())
    cent = np.zeros((n_labels, SUBSPACE))
    u = rng.standard_normal((n_labels, 47))  # label directions in coordinates 1..47
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    cent[:, 0] = 0.45  # the shared image direction
    cent[:, 1:48] = 0.89 * u
    k = np.arange(SUBSPACE)
    noise_std = np.where(k == 0, 0.05, 0.3 / np.sqrt(1 + k / 16))  # norm ~1.5 over the 63 directions
    noise_std[SUBSPACE - 1] = 0.0  # the last coordinate is the text direction: no image feature has it
    text_dir = np.zeros(SUBSPACE)
    text_dir[SUBSPACE - 1] = 1.0
    iso = 0.22 / np.sqrt(dim)  # isotropic norm ~0.22 (~4 % of the energy)
    return FeatureModel(basis, cent.astype(np.float32), noise_std.astype(np.float32), float(iso), text_dir)


def feature_blocks(fm: FeatureModel, labels: np.ndarray, instances: np.ndarray, seed, *, block: int = BLOCK):
    """Yield (k, D) float32 feature blocks of the voxels in row order (each block seeded on its own)."""
    dim = fm.basis.shape[1]
    rng = np.random.default_rng([SEED, 1, *seed])
    inst_off = (rng.standard_normal((int(instances.max()) + 1, SUBSPACE)) * 0.05 * (fm.noise_std > 0)).astype(np.float32)
    for b, s in enumerate(range(0, len(labels), block)):
        r = np.random.default_rng([SEED, 2, *seed, b])
        lab, ins = labels[s:s + block], instances[s:s + block]
        k = len(lab)
        coords = fm.centroids[lab] + inst_off[ins]
        coords += r.standard_normal((k, SUBSPACE), dtype=np.float32) * fm.noise_std
        f = coords @ fm.basis
        f += r.standard_normal((k, dim), dtype=np.float32) * np.float32(fm.iso)
        f *= r.uniform(0.6, 1.4, (k, 1)).astype(np.float32) * np.float32(3.0)  # raw, unnormalised scale
        yield f


def table_vectors(fm: FeatureModel) -> tuple[np.ndarray, np.ndarray]:
    """(texts, vectors (K, D) float32) of the table: each text 0.45 its label's centroid direction and
    0.89 the shared text direction, plus a little noise (the modality gap of CLIP-like encoders)."""
    ls = mpcat40()
    rng = np.random.default_rng([SEED, 3, fm.basis.shape[1]])
    texts, coords = [], []
    generic = np.zeros(SUBSPACE)
    generic[0] = 1.0
    for t in [*ls.names, *EXTRA_TEXTS]:
        near = EXTRA_TEXTS.get(t, t)
        c = generic if near is None else fm.centroids[ls.id_of(near)].astype(np.float64)
        c = c / np.linalg.norm(c) + (0.0 if t in ls.names or near is None else 0.25) * _unit(rng.standard_normal(SUBSPACE))
        share = 0.45 if near is not None else 0.62  # "other" and the negatives lean more on the image direction
        c = share * _unit(c) + np.sqrt(1 - share ** 2) * fm.text_dir + 0.01 * rng.standard_normal(SUBSPACE)
        texts.append(t)
        coords.append(c)
    vec = np.asarray(coords) @ fm.basis.astype(np.float64)
    vec += 0.003 * rng.standard_normal(vec.shape)
    return np.array(texts), vec.astype(np.float32)


def _unit(v):
    return v / np.linalg.norm(v)


def rgb_of(labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    base = mpcat40().colors_rgb().astype(np.int16)[labels]
    return np.clip(base + rng.integers(-18, 19, base.shape, dtype=np.int16), 0, 255).astype(np.uint8)


def generate(out: Path, sizes: list[str], *, quiet: bool = False) -> dict[str, Path]:
    """Write the maps named in ``sizes`` and their tables into ``out``; returns name -> map path."""
    out.mkdir(parents=True, exist_ok=True)
    done = {}
    for name in sizes:
        size = SIZES[name]
        t0 = time.perf_counter()
        fm = feature_model(size.dim)
        table = out / size.table
        if not table.exists():
            texts, vec = table_vectors(fm)
            tmp = out / f".{size.table}.{os.getpid()}.tmp.npz"
            np.savez(tmp, texts=texts, vectors=vec)
            os.replace(tmp, table)
        rng = np.random.default_rng([SEED, 0, size.n, size.dim])
        idx, lab, inst = house_voxels(size, rng)
        meta = MapMeta(method=size.method, encoder=f"table:{size.table}", scene="scale-house", simulated=True,
                       extra={"generator": "bench/scale.py", "seed": SEED, "size": name, "house_m": list(HOUSE_M)})
        path = write_map_chunks(out / size.file, indices=idx, features=feature_blocks(fm, lab, inst, [size.n, size.dim]),
                                dim=size.dim, dtype=size.dtype, cell_size=size.cell, meta=meta, labels=lab,
                                instances=inst, rgb=rgb_of(lab, rng))
        done[name] = path
        if not quiet:
            print(f"{path}: {size.n:,} x {size.dim} {size.dtype} at {size.cell} m "
                  f"({size.feature_bytes / 2**30:.2f} GiB of features) in {time.perf_counter() - t0:.0f} s", flush=True)
    return done


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd")
    g = sub.add_parser("generate", help="write the real-size maps and their tables")
    g.add_argument("--out", required=True, type=Path)
    g.add_argument("--sizes", default=",".join(SIZES), help=f"comma-separated subset of {', '.join(SIZES)}")
    a = p.parse_args(argv)
    if a.cmd == "generate":
        names = [s.strip() for s in a.sizes.split(",") if s.strip()]
        bad = [s for s in names if s not in SIZES]
        if bad:
            p.error(f"unknown size {bad[0]!r}; expected some of {', '.join(SIZES)}")
        generate(a.out, names)
        return
    p.error("run: not built yet")


if __name__ == "__main__":
    main()
