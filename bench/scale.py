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

- ``run`` (or no sub-command): measures every figure of the issue in one run, on the maps of ``--maps DIR``
  (e.g. the shared /tmp/scale) or on maps it generates into a temporary folder and deletes after. Each
  figure is printed as an absolute value, as a ratio to its reference and as a ratio to its limit
  (<= 1 meets it), with the load average. The reference of a time is one read of that map's feature
  matrix from the page cache (a second pass over its mapped bytes, summed as float32 words), measured
  in this process just before. Sections (``--only``):

  - ``info``: `lsm info` in a child process: wall time (limit 1 s) and peak RSS (limit 300 MB);
  - ``query``: `lsm query sofa --mode M` per mode (vlmaps, threshold, segmentation) in a child process:
    wall time (the whole command: start-up, mapping, the norms pass and the query, against the query's
    limit of 1.5x the read: an upper bound) and peak RSS (limit 1.2x the feature bytes);
  - ``fastpath``: in this process, on the mapped map, after one warm-up query (which builds or loads
    the low-rank basis): each mode's query time with post-processing (limit 1.5x the read), the vlmaps
    and threshold masks without post-processing (limit 0.35x) and their recheck fraction
    (``backend.query.fastpath.last_stats``), and the same with ``LSM_FASTPATH=0`` (the full product);
  - ``serve``: a real `lsm serve` (uvicorn over HTTP): time until its map is loaded and the encoder
    ready, peak RSS of the server and of it with its children (the background eval worker) sampled
    every 0.25 s (limit 1.2x the feature bytes), the server's query time per mode (POST /api/query,
    second run; limit 1.5x the read);
  - ``view`` (2.5M maps): the dashboard's 3D view in headless Chromium (``bench/dashboard.py``'s
    ``measure_view``): first picture (limit 10 s), colours reaching the browser after a query (limit
    300 ms after the answer);
  - ``eval``: `lsm eval` of the 600k and 2.5M x 512 maps plus two sample maps (`lsm samples`, one house
    at 0.05 m): time and peak RSS (limit 1.5x the largest map's feature bytes).

  It holds a 7 GB map: run it alone or under the shared lock.

    flock /tmp/lsm-big.lock python bench/scale.py --maps /tmp/scale [--only info,query] [--sizes 600k]
    python bench/scale.py generate --out /tmp/scale [--sizes 600k,2.5M-512,2.5M-768]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import uuid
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


# ====================================================================== measuring
SECTIONS = ("info", "query", "fastpath", "serve", "view", "eval")
MODES = ("vlmaps", "threshold", "segmentation")
QUERY = "sofa"
GB = 1e9


def load() -> str:
    return "load " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def figure(what: str, value: float, unit: str, limit: float, *, ref: str = "") -> dict:
    """Print one figure: its value, its reference ratio (``ref``) and its ratio to the limit."""
    ratio = value / limit if limit else float("nan")
    print(f"  {what:<44} {value:10.3f} {unit:<3} {ref:<22} limit {limit:9.3f} {unit:<3} -> {ratio:6.2f}x of the limit"
          f"{'' if ratio <= 1 else '  (over)'}   [{load()}]", flush=True)
    return {"what": what, "value": value, "unit": unit, "limit": limit, "ratio": ratio}


def note(what: str, value: float, unit: str, ref: str = "") -> None:
    """Print a figure the issue reports without a limit."""
    print(f"  {what:<44} {value:10.3f} {unit:<3} {ref:<22} (no limit)   [{load()}]", flush=True)


def read_once(path: Path) -> float:
    """Seconds of one read of the map's feature matrix from the page cache: the mapped bytes summed
    as float32 words in 64 MB blocks, second pass (the first brings the file into the cache)."""
    from backend.io import read_header
    import h5py

    with h5py.File(path, "r") as h:
        off = h["features"].id.get_offset()
    nbytes = read_header(path).feature_bytes
    words = np.memmap(path, dtype=np.float32, mode="r", offset=off, shape=(nbytes // 4,))
    step = 16 << 20
    global READ_CPU
    best = float("inf")
    for _ in range(2):
        t, c = time.perf_counter(), time.process_time()
        for s in range(0, words.size, step):
            words[s:s + step].sum()
        if time.perf_counter() - t < best:
            best, READ_CPU = time.perf_counter() - t, time.process_time() - c
    del words
    return best


READ_CPU = float("nan")  # CPU seconds of the best read


def _env() -> dict:
    return {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(ROOT)}


def run_cli(args: list[str], maps_dir: Path, *, timeout: float = 1800) -> tuple[float, int, str]:
    """(wall seconds, peak RSS bytes, stdout) of `lsm ARGS` in a child process (GNU time's figures);
    :data:`LAST_CPU` holds its CPU seconds (user + system, with its waited-for children): on a
    shared machine the wall time is mostly waiting for a core, the CPU time is the command's own."""
    global LAST_CPU
    with tempfile.NamedTemporaryFile("r", suffix=".time") as tf:
        cmd = ["/usr/bin/time", "-f", "%e %M %U %S", "-o", tf.name, sys.executable, "-m", "app.cli", *args]
        r = subprocess.run(cmd, cwd=maps_dir, env=_env(), capture_output=True, text=True, timeout=timeout)
        if r.returncode != 0:
            raise RuntimeError(f"lsm {' '.join(args)} failed ({r.returncode}): {r.stderr.strip()[-400:]}")
        wall, kb, user, system = tf.read().split()[-4:]
    LAST_CPU = float(user) + float(system)
    return float(wall), int(kb) * 1024, r.stdout


LAST_CPU = float("nan")


def _pids(pid: int) -> list[int]:
    """``pid`` and all its descendants."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for t in Path(f"/proc/{p}/task").iterdir():
                todo.extend(int(c) for c in (t / "children").read_text().split())
        except (OSError, ValueError):
            pass
    return out


def _field(path: str, name: str) -> int:
    """Bytes of a ``Name:  123 kB`` line of a /proc file (0 if the process is gone)."""
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith(name):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    return 0


def tree_rss(pid: int) -> tuple[int, int]:
    """(resident bytes, proportional set size) of process ``pid`` and its descendants: RSS counts a
    file page mapped by two processes twice, PSS once (what a shared mapping really costs)."""
    pids = _pids(pid)
    return (sum(_field(f"/proc/{p}/status", "VmRSS:") for p in pids),
            sum(_field(f"/proc/{p}/smaps_rollup", "Pss:") for p in pids))


class Sampler(threading.Thread):
    """Peaks of a process's RSS, and of its tree's RSS and PSS, sampled every 0.25 s until stopped."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid, self._halt = pid, threading.Event()
        self.peak_main = self.peak_rss = self.peak_pss = 0
        self.start()

    def run(self) -> None:
        while not self._halt.is_set():
            rss, pss = tree_rss(self.pid)
            self.peak_rss, self.peak_pss = max(self.peak_rss, rss), max(self.peak_pss, pss)
            self.peak_main = max(self.peak_main, _field(f"/proc/{self.pid}/status", "VmRSS:"))
            self._halt.wait(0.25)

    def stop(self) -> None:
        self._halt.set()
        if self.is_alive():
            self.join()


def measure_info(size: Size, path: Path, maps_dir: Path) -> list[dict]:
    run_cli(["info", str(path)], maps_dir)  # warm: the interpreter's files in the page cache
    wall, rss, _ = run_cli(["info", str(path)], maps_dir)
    return [figure(f"{size.name} lsm info: time", wall, "s", 1.0, ref=f"(CPU {LAST_CPU:.2f} s)"),
            figure(f"{size.name} lsm info: peak RSS", rss / 1e6, "MB", 300.0)]


def measure_query(size: Size, path: Path, maps_dir: Path, t_read: float) -> list[dict]:
    out = []
    for mode in MODES:
        wall, rss, _ = run_cli(["query", str(path), QUERY, "--mode", mode], maps_dir)
        out.append(figure(f"{size.name} lsm query {mode}: time", wall, "s", 1.5 * t_read,
                          ref=f"= {wall / t_read:.1f}x (CPU {LAST_CPU:.1f} s)"))
        out.append(figure(f"{size.name} lsm query {mode}: peak RSS", rss / GB, "GB", 1.2 * size.feature_bytes / GB,
                          ref=f"= {rss / size.feature_bytes:.2f}x features"))
    return out


def gemm_peak() -> float:
    """FLOP/s of float32 matrix products on this machine (torch.mm of two 2048 x 2048 matrices on
    every core, the best of five): the arithmetic limit of a product with many columns."""
    import torch

    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    saved = torch.get_num_threads()
    torch.set_num_threads(os.cpu_count() or 1)
    try:
        torch.mm(a, b)
        best = float("inf")
        for _ in range(5):
            t = time.perf_counter()
            torch.mm(a, b)
            best = min(best, time.perf_counter() - t)
    finally:
        torch.set_num_threads(saved)
    return 2.0 * 2048 ** 3 / best


def _timed(fn, repeat: int = 2) -> tuple[float, object]:
    """(best wall seconds of ``repeat`` calls, the last result); :data:`LAST_CPU` = the process's CPU
    seconds (all threads) of that best call."""
    global LAST_CPU
    best, res = float("inf"), None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        res = fn()
        dt = time.perf_counter() - t
        if dt < best:
            best, LAST_CPU = dt, time.process_time() - c
    return best, res


def measure_fastpath(size: Size, path: Path, t_read: float) -> list[dict]:
    from backend.encoders import get_encoder
    from backend.io import read_map
    from backend.query import PostProcess, QueryParams, run

    try:
        from backend.query import fastpath
    except ImportError:
        fastpath = None
    m = read_map(path, mmap=True)
    enc = get_encoder(f"table:{path.parent / size.table}")
    t = time.perf_counter()
    run(m, QueryParams(QUERY, mode="threshold"), enc)  # warm-up: norms, and the basis built or loaded
    print(f"  {size.name}: warm-up query (norms, basis) {time.perf_counter() - t:.1f} s", flush=True)
    out = []
    for mode in MODES:
        if mode == "vlmaps":  # the first one makes the map's post-processing structures (the dashboard: at load)
            t, c = time.perf_counter(), time.process_time()
            run(m, QueryParams(QUERY, mode=mode), enc)
            print(f"  {size.name}: first vlmaps query (makes the post-processing's voxel graph, tiles and occupancy "
                  f"blur) {time.perf_counter() - t:.2f} s (CPU {time.process_time() - c:.2f} s)", flush=True)
        dt, _ = _timed(lambda: run(m, QueryParams(QUERY, mode=mode), enc))
        out.append(figure(f"{size.name} query {mode} (in process)", dt, "s", 1.5 * t_read,
                          ref=f"= {dt / t_read:.2f}x (CPU {LAST_CPU:.2f} s)"))
        if mode == "segmentation":  # every candidate's score: a GEMM, bounded by arithmetic, not by the read
            from backend.query import label_candidates

            k = len(label_candidates(m, "mpcat40")[0])
            flop = 2.0 * m.n * m.dim * k
            peak = gemm_peak()
            floor = flop / peak
            print(f"    segmentation = {k} candidates' scores: {flop / 1e9:.0f} GFLOP; at this machine's float32 "
                  f"GEMM peak ({peak / 1e9:.0f} GFLOP/s, torch.mm of 2048^2 matrices on every core) >= {floor:.2f} s = "
                  f"{floor / t_read:.2f}x the read; measured {dt / floor:.2f}x that floor. The dashboard keeps "
                  f"each map's segmentation: its later queries cost a look-up (the serve section).", flush=True)
    if fastpath is None:
        print("  fast path: not available (backend.query.fastpath is missing)")
        return out
    saved = os.environ.get("LSM_FASTPATH")
    try:
        for mode in ("vlmaps", "threshold"):
            p = QueryParams(QUERY, mode=mode, postprocess=PostProcess(where="none"))
            os.environ["LSM_FASTPATH"] = "1"
            dt, _ = _timed(lambda: run(m, p, enc))
            cpu, st = LAST_CPU, fastpath.last_stats()
            os.environ["LSM_FASTPATH"] = "0"
            full, _ = _timed(lambda: run(m, p, enc))
            out.append(figure(f"{size.name} fast path {mode} mask", dt, "s", 0.35 * t_read,
                              ref=f"= {dt / t_read:.2f}x (CPU {cpu:.2f} s)"))
            print(f"    recheck fraction {st.fraction:.4f} ({st.rechecked:,} of {st.rows:,} rows, rank {st.rank}, "
                  f"basis {st.basis}); full product {full:.2f} s = {full / t_read:.2f}x the read", flush=True)
            out[-1]["recheck_fraction"] = st.fraction
    finally:
        if saved is None:
            os.environ.pop("LSM_FASTPATH", None)
        else:
            os.environ["LSM_FASTPATH"] = saved
        m.release_pages()  # this process need not hold a map it is done with (the next sections run children)
    return out


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure_serve(size: Size, path: Path, maps_dir: Path, t_read: float, work: Path) -> list[dict]:
    import httpx

    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    log = open(work / f"serve-{size.name}.log", "wb")
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", str(path), "--port", str(port),
                             "--export-dir", str(work / "exports")], cwd=maps_dir, env=_env(),
                            stdout=log, stderr=subprocess.STDOUT)
    sampler = Sampler(proc.pid)
    out = []
    try:
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"lsm serve exited with {proc.returncode}; see {log.name}")
            try:
                st = httpx.get(url + "/api/status", timeout=10).json()
                if st.get("ready") and st.get("maps_loaded"):
                    break
            except (httpx.HTTPError, ValueError):
                pass
            if time.perf_counter() - t0 > 900:
                raise RuntimeError("lsm serve: map not loaded within 900 s")
            time.sleep(0.25)
        loaded = time.perf_counter() - t0
        note(f"{size.name} lsm serve: map loaded", loaded, "s", f"= {loaded / t_read:.1f}x the read")
        http = httpx.Client(base_url=url, headers={"X-LSM-Session": uuid.uuid4().hex}, timeout=600)
        for mode in MODES:
            times = []
            for _ in range(2):
                t = time.perf_counter()
                r = http.post("/api/query", json={"text": QUERY, "mode": mode})
                times.append(time.perf_counter() - t)
                r.raise_for_status()
            out.append(figure(f"{size.name} server query {mode} (2nd)", times[1], "s", 1.5 * t_read,
                              ref=f"= {times[1] / t_read:.2f}x (1st {times[0]:.1f} s)"))
        time.sleep(5)  # a background eval worker, if one starts, shows up in the samples
        rss_now, pss_now = tree_rss(proc.pid)
        sampler.stop()
        fb = size.feature_bytes
        out.append(figure(f"{size.name} server peak RSS (server alone)", sampler.peak_main / GB, "GB",
                          1.2 * fb / GB, ref=f"= {sampler.peak_main / fb:.2f}x features"))
        out.append(figure(f"{size.name} server peak PSS (with children)", sampler.peak_pss / GB, "GB",
                          1.2 * fb / GB, ref=f"= {sampler.peak_pss / fb:.2f}x features"))
        print(f"    server and children: peak RSS {sampler.peak_rss / GB:.2f} GB (a page mapped by two counts "
              f"twice); at the end RSS {rss_now / GB:.2f} GB, PSS {pss_now / GB:.2f} GB; "
              f"processes {len(_pids(proc.pid))}", flush=True)
    finally:
        sampler.stop()
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
    return out


def measure_view_figures(size: Size, path: Path) -> list[dict]:
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        from dashboard import measure_view
    except ImportError as e:
        print(f"  3D view: not available ({e})")
        return []
    v = measure_view([str(path)], query=QUERY, mode="vlmaps", log=lambda s: print("  " + s, flush=True))
    out = [figure(f"{size.name} 3D view: first picture", v["first_picture_s"], "s", 10.0,
                  ref=f"({v.get('first_bytes', 0) / 1e6:.1f} MB sent)")]
    out.append(figure(f"{size.name} 3D view: colours after the answer", max(0.0, v["colours_after_answer_ms"]) / 1e3,
                      "s", 0.3, ref=f"(raw {v['colours_after_answer_ms']:+.0f} ms)"))
    if v.get("burst_after_answer_ms") is not None:
        note(f"{size.name} 3D view: the query's new points (last frame) after the answer",
             max(0.0, v["burst_after_answer_ms"]) / 1e3, "s", f"(raw {v['burst_after_answer_ms']:+.0f} ms)")
    note(f"{size.name} 3D view: server time of that query", (v.get("query_server_ms") or 0) / 1e3, "s",
         "(first query of the tab)")
    print(f"    orange on screen {v['orange_after_answer_s']:.1f} s after the answer; drawn {v.get('shown')} of "
          f"{v.get('total')}", flush=True)
    return out


def measure_eval(maps: dict[str, Path], maps_dir: Path, work: Path) -> list[dict]:
    names = [n for n in ("600k", "2.5M-512") if n in maps]
    if not names:
        print("  eval: needs the 600k or 2.5M-512 map")
        return []
    samples = work / "samples"
    t = time.perf_counter()
    run_cli(["samples", "--houses", "1", "--cell-size", "0.05", "--out", str(samples), "--quiet"], maps_dir)
    sample_maps = sorted(samples.glob(f"*{SUFFIX}"))[:2]
    print(f"  eval: sample maps {', '.join(p.name for p in sample_maps)} made in {time.perf_counter() - t:.0f} s")
    largest = max(SIZES[n].feature_bytes for n in names)
    wall, rss, _ = run_cli(["eval", *(str(maps[n]) for n in names), *map(str, sample_maps), "--out",
                            str(work / "eval"), "--no-figures", "--quiet"], maps_dir, timeout=1800)
    note(f"lsm eval {'+'.join(names)}+2 samples: time", wall, "s")
    return [figure(f"lsm eval {'+'.join(names)}+2 samples: peak RSS", rss / GB, "GB", 1.5 * largest / GB,
                   ref=f"= {rss / largest:.2f}x largest features")]


def run_all(maps_dir: Path | None, sizes: list[str], only: list[str], tmp_root: Path | None) -> None:
    made = None
    if maps_dir is None:
        made = Path(tempfile.mkdtemp(prefix="lsm-scale-", dir=tmp_root))
        print(f"generating {', '.join(sizes)} into {made} (deleted after)", flush=True)
        generate(made, sizes)
        maps_dir = made
    work = Path(tempfile.mkdtemp(prefix="lsm-scale-work-", dir=tmp_root)).resolve()
    maps_dir = maps_dir.resolve()
    cwd = os.getcwd()
    os.chdir(maps_dir)  # the maps record `table:<file name>`: the in-process dashboard finds it here
    try:
        maps = {n: maps_dir / SIZES[n].file for n in sizes if (maps_dir / SIZES[n].file).exists()}
        missing = [n for n in sizes if n not in maps]
        if missing:
            print(f"missing maps in {maps_dir}: {', '.join(missing)} (bench/scale.py generate makes them)")
        print(f"bench/scale.py: sections {','.join(only)} on {', '.join(maps)}; {os.cpu_count()} cores; {load()}",
              flush=True)
        results = []
        for name, path in maps.items():
            size = SIZES[name]
            timed = any(x in only for x in ("query", "fastpath", "serve"))
            t_read = read_once(path) if timed else float("nan")  # the reference of the times
            print(f"\n{name}: {size.n:,} x {size.dim} {size.dtype}, {size.feature_bytes / GB:.2f} GB of features; "
                  f"one read from the page cache {t_read:.2f} s ({size.feature_bytes / t_read / GB:.2f} GB/s; CPU {READ_CPU:.2f} s); "
                  f"{load()}",
                  flush=True)
            for section in only:
                try:
                    if section == "info":
                        results += measure_info(size, path, maps_dir)
                    elif section == "query":
                        results += measure_query(size, path, maps_dir, t_read)
                    elif section == "fastpath":
                        results += measure_fastpath(size, path, t_read)
                    elif section == "serve":
                        results += measure_serve(size, path, maps_dir, t_read, work)
                    elif section == "view" and size.n > 1_000_000:  # the view figures are of 2.5M maps
                        results += measure_view_figures(size, path)
                except Exception as e:  # noqa: BLE001 - one failing figure does not stop the others
                    print(f"  {name} {section}: FAILED ({e.__class__.__name__}: {str(e)[:300]})", flush=True)
        if "eval" in only:
            print("", flush=True)
            try:
                results += measure_eval(maps, maps_dir, work)
            except Exception as e:  # noqa: BLE001
                print(f"  eval: FAILED ({e.__class__.__name__}: {str(e)[:300]})", flush=True)
        over = [r["what"] for r in results if r["ratio"] > 1]
        print(f"\n{len(results)} figures, {len(over)} over their limit{': ' + '; '.join(over) if over else ''}; {load()}")
    finally:
        os.chdir(cwd)
        shutil.rmtree(work, ignore_errors=True)
        if made is not None:
            shutil.rmtree(made, ignore_errors=True)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd")
    g = sub.add_parser("generate", help="write the real-size maps and their tables")
    g.add_argument("--out", required=True, type=Path)
    g.add_argument("--sizes", default=",".join(SIZES), help=f"comma-separated subset of {', '.join(SIZES)}")
    r = sub.add_parser("run", help="measure the issue's figures (the default)")
    for q in (p, r):
        q.add_argument("--maps", type=Path, default=None, help="folder with the generated maps (default: generate "
                                                               "them into a temporary folder, deleted after)")
        q.add_argument("--sizes", default=",".join(SIZES), help=f"comma-separated subset of {', '.join(SIZES)}")
        q.add_argument("--only", default=",".join(SECTIONS), help=f"comma-separated subset of {', '.join(SECTIONS)}")
        q.add_argument("--tmp", type=Path, default=None, help="where temporary folders go (default: the system's)")
    a = p.parse_args(argv)
    names = [s.strip() for s in a.sizes.split(",") if s.strip()]
    bad = [s for s in names if s not in SIZES]
    if bad:
        p.error(f"unknown size {bad[0]!r}; expected some of {', '.join(SIZES)}")
    if a.cmd == "generate":
        generate(a.out, names)
        return
    only = [s.strip() for s in a.only.split(",") if s.strip()]
    if any(s not in SECTIONS for s in only):
        p.error(f"unknown section in --only; expected some of {', '.join(SECTIONS)}")
    run_all(a.maps, names, only, a.tmp)


if __name__ == "__main__":
    main()
