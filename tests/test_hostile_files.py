"""Hostile files through every reader (issue 12 §1-§3): one LSMError line, never a traceback, a hang
or bytes from outside the file."""

from __future__ import annotations

import os
import shutil
import sys
import threading

import h5py
import numpy as np
import pytest

from app.cli import main
from backend import LatentMap, LSMError, MapMeta
from backend.io import read_header, read_label_counts, read_map, write_map
from backend.io.importers.vlmaps import import_vlmaps
from backend.io.safety import memory_budget, regular_file

try:
    from tests import _files as F
except ImportError:  # tests/ on sys.path instead of the repo root
    import _files as F

TIMEOUT = 30.0


def within(fn, timeout: float = TIMEOUT):
    """Run ``fn()`` in a daemon thread; fail (instead of hanging the run) if it takes longer than ``timeout``.
    Returns ``(result, exception)``."""
    out: dict = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - handed back to the test
            out["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout)
    assert not t.is_alive(), f"still running after {timeout} s (blocked on a FIFO?)"
    return out.get("value"), out.get("error")


def refused(fn, *needles: str) -> LSMError:
    """``fn()`` raises an LSMError whose one-line message contains every needle."""
    _, e = within(fn)
    assert isinstance(e, LSMError), f"expected an LSMError, got {e!r}"
    msg = str(e)
    assert len(msg.splitlines()) == 1, msg
    for needle in needles:
        assert needle in msg, msg
    return e


def cli_refused(path, capsys, *needles: str) -> None:
    code, e = within(lambda: main(["info", str(path)]))
    assert e is None, repr(e)
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, err


def native_map(tmp_path, name="m.lsm.h5", n=20, d=8):
    rng = np.random.default_rng(0)
    idx = np.stack([np.arange(n), np.zeros(n, int), np.zeros(n, int)], 1)
    m = LatentMap(idx, rng.standard_normal((n, d)).astype(np.float32), 0.05, labels=rng.integers(0, 40, n),
                  rgb=rng.integers(0, 256, (n, 3)), weights=np.ones(n), meta=MapMeta(method="t", encoder="e"))
    return write_map(m, tmp_path / name)


def vlmaps_file(tmp_path):
    return F.write_h5(tmp_path / "scene7" / "vlmap" / "vlmaps.h5df", F.vlmaps_arrays())


SECRET = F.Path("/etc/passwd") if os.path.isfile("/etc/passwd") else None


def _target(tmp_path):
    if SECRET is not None:
        return SECRET
    p = tmp_path / "secret.txt"
    p.write_bytes(b"root:x:0:0:secret\n" * 100)
    return p


# ---------------------------------------------------------------------------------------- §1 native
KINDS = {"external": "external storage", "external_link": "external link", "soft_link": "soft link",
         "virtual": "virtual dataset"}


@pytest.mark.parametrize("kind", list(KINDS))
@pytest.mark.parametrize("name", ["rgb", "features", "indices", "labels"])
def test_native_datasets_must_be_stored_in_the_file(tmp_path, capsys, kind, name):
    p = native_map(tmp_path)
    if kind == "external":
        F.hostile_external_storage(p, name, _target(tmp_path))
    else:
        F.HOSTILE[kind](p, name)
    for fn in (lambda: read_map(p), lambda: read_map(p, mmap=True), lambda: read_header(p),
               lambda: read_label_counts(p)):
        refused(fn, str(p), name, KINDS[kind])
    cli_refused(p, capsys, KINDS[kind], name)


def test_external_storage_in_a_fifo_never_blocks(tmp_path, capsys):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    p = F.hostile_external_storage(native_map(tmp_path), "rgb", fifo)
    refused(lambda: read_map(p), "rgb", "external storage")
    refused(lambda: read_header(p), "rgb", "external storage")
    cli_refused(p, capsys, "external storage")


@pytest.mark.parametrize("reader", ["read_map", "read_header", "cli", "vlmaps"])
def test_a_fifo_path_is_never_opened(tmp_path, capsys, reader):
    fifo = tmp_path / ("m.lsm.h5" if reader != "vlmaps" else "vlmaps.h5df")
    os.mkfifo(fifo)
    if reader == "cli":
        cli_refused(fifo, capsys, "FIFO", "expected a regular file")
        return
    fn = {"read_map": read_map, "read_header": read_header, "vlmaps": import_vlmaps}[reader]
    refused(lambda: fn(fifo), str(fifo), "FIFO", "expected a regular file")


def test_directory_and_missing_paths(tmp_path):
    refused(lambda: read_map(tmp_path), "a directory")
    refused(lambda: read_map(tmp_path / "nope.lsm.h5"), "no such file")
    assert regular_file(native_map(tmp_path)).is_file()


def test_a_symlink_to_a_regular_map_is_still_read(tmp_path):
    p = native_map(tmp_path)
    link = tmp_path / "link.lsm.h5"
    link.symlink_to(p)
    assert read_map(link).n == 20


# ---------------------------------------------------------------------------------------- §1 VLMaps
@pytest.mark.parametrize("kind", list(KINDS))
@pytest.mark.parametrize("name", ["grid_rgb", "grid_feat", "occupied_ids", "grid_pos"])
def test_vlmaps_datasets_must_be_stored_in_the_file(tmp_path, kind, name):
    p = vlmaps_file(tmp_path)
    if kind == "external":
        F.hostile_external_storage(p, name, _target(tmp_path))
    else:
        F.HOSTILE[kind](p, name)
    refused(lambda: import_vlmaps(p), str(p), name, KINDS[kind])


def test_vlmaps_ground_truth_file_is_checked_too(tmp_path):
    feat, gt, _ = F.paper_pair(tmp_path)
    F.hostile_external_link(gt, "grid_semantic")
    refused(lambda: import_vlmaps(feat, gt), str(gt), "grid_semantic", "external link")


def test_vlmaps_external_rgb_is_not_copied_by_the_cli(tmp_path, capsys):
    p = F.hostile_external_storage(vlmaps_file(tmp_path), "grid_rgb", _target(tmp_path))
    out = tmp_path / "out.lsm.h5"
    code, e = within(lambda: main(["import", "vlmaps", str(p), "--out", str(out)]))
    err = capsys.readouterr().err.strip()
    assert e is None and code == 2 and "external storage" in err and len(err.splitlines()) == 1, err
    assert not out.exists()


# ---------------------------------------------------------------------------------------- §2 declared sizes
@pytest.mark.parametrize("name,shape", [("features", (10**9, 512)), ("indices", (10**10, 3)), ("rgb", (10**9, 3))])
def test_contiguous_dataset_larger_than_the_file(tmp_path, capsys, name, shape):
    p = F.hostile_huge(native_map(tmp_path), name, shape)
    assert p.stat().st_size < 100_000
    refused(lambda: read_map(p), name, "but the file holds only")
    cli_refused(p, capsys, name, "but the file holds only")


@pytest.mark.parametrize("name,shape", [("features", (10**8, 512)), ("labels", (10**11,))])
def test_compressed_declaration_beyond_the_budget(tmp_path, name, shape):
    p = F.hostile_huge(native_map(tmp_path), name, shape, compressed=True)
    assert p.stat().st_size < 100_000
    refused(lambda: read_map(p), name, "memory budget")
    refused(lambda: read_header(p), name, "memory budget")


def test_budget_comes_from_the_environment(tmp_path, monkeypatch):
    p = native_map(tmp_path)
    monkeypatch.setenv("LSM_MEMORY_BUDGET", "100")
    assert memory_budget() == 100
    refused(lambda: read_map(p), "indices", "memory budget of 100 bytes", "LSM_MEMORY_BUDGET")
    monkeypatch.setenv("LSM_MEMORY_BUDGET", "lots")
    refused(lambda: read_map(p), "LSM_MEMORY_BUDGET")
    monkeypatch.delenv("LSM_MEMORY_BUDGET")
    assert memory_budget() == 8 << 30 and read_map(p).n == 20


def test_legal_compressed_map_is_read(tmp_path):
    p = native_map(tmp_path)
    with h5py.File(p, "a") as h:
        f = h["features"][()]
        del h["features"]
        h.create_dataset("features", data=f, chunks=True, compression="gzip")
    assert np.array_equal(read_map(p).features, f)


@pytest.mark.parametrize("compressed", [False, True])
def test_vlmaps_huge_occupied_ids(tmp_path, compressed):
    p = F.hostile_huge(vlmaps_file(tmp_path), "occupied_ids", (100_000, 100_000, 100), compressed=compressed)
    assert p.stat().st_size < 200_000
    refused(lambda: import_vlmaps(p), "occupied_ids", "memory budget" if compressed else "the file holds only")


def test_vlmaps_occupied_ids_bomb_under_a_small_budget(tmp_path, monkeypatch):
    p = vlmaps_file(tmp_path)
    with h5py.File(p, "a") as h:
        del h["occupied_ids"]
        occ = np.full((400, 400, 40), -1, np.int32)
        occ[tuple(F.CELLS.T)] = np.arange(3)
        h.create_dataset("occupied_ids", data=occ, chunks=True, compression="gzip")
    assert import_vlmaps(p).n == 3  # legal: 25 MB volume, default budget
    monkeypatch.setenv("LSM_MEMORY_BUDGET", str(50 << 20))
    refused(lambda: import_vlmaps(p), "occupied_ids", "memory budget")


# ---------------------------------------------------------------------------------------- §3 one line, no silent wrong result
def raw_map(path, *, indices, features=None, cell_size=0.05, origin=(0.0, 0.0, 0.0), **optional):
    """A native file written with h5py directly (any dtype, byte order or value)."""
    n = len(indices)
    features = np.ones((n, 4), np.float32) if features is None else features
    with h5py.File(path, "w") as h:
        h.attrs.update({"format": "lsm-inspector-map", "format_version": 1, "cell_size": cell_size,
                        "origin": np.asarray(origin, np.float64), "method": "t", "encoder": "e"})
        h.create_dataset("indices", data=indices)
        h.create_dataset("features", data=features)
        for k, v in optional.items():
            h.create_dataset(k, data=v)
    return path


def test_index_extent_overflowing_int32_is_one_line(tmp_path, capsys):
    big = np.iinfo(np.int32)
    p = raw_map(tmp_path / "far.lsm.h5", indices=np.array([[big.max, 0, 0], [big.min, 0, 0]], np.int32))
    _, e = within(lambda: read_map(p))
    assert e is None or isinstance(e, LSMError), repr(e)  # a legal far-apart map, or one clear line
    code, e = within(lambda: main(["info", str(p)]))
    err = capsys.readouterr().err
    assert e is None and code in (0, 2) and "Traceback" not in err


def test_indices_beyond_int32_are_refused(tmp_path):
    p = raw_map(tmp_path / "i64.lsm.h5", indices=np.array([[2**40, 0, 0], [0, 0, 0]], np.int64))
    refused(lambda: read_map(p), str(p), "indices", "int32")


def test_huge_coordinates_are_refused(tmp_path):
    p = raw_map(tmp_path / "huge.lsm.h5", indices=np.array([[0, 0, 0], [1, 0, 0]], np.int32), cell_size=1e300)
    refused(lambda: read_map(p), str(p), "cell_size", "voxel centres reach")
    p = raw_map(tmp_path / "huge2.lsm.h5", indices=np.array([[0, 0, 0], [1, 0, 0]], np.int32), origin=(1e20, 0, 0))
    refused(lambda: read_map(p), "voxel centres reach")


def test_big_endian_arrays_are_converted(tmp_path):
    rng = np.random.default_rng(1)
    idx = np.array([[0, 0, 0], [1, 2, 3], [4, 0, 1]])
    f = rng.standard_normal((3, 6)).astype(np.float32)
    p = raw_map(tmp_path / "be.lsm.h5", indices=idx.astype(">i4"), features=f.astype(">f4"),
                labels=np.array([1, 2, 3], ">i2"), weights=np.array([1, 2, 3], ">f4"),
                instances=np.array([-1, 0, 5], ">i4"))
    for mmap in (False, True):
        m = read_map(p, mmap=mmap)
        assert m.features.dtype == np.float32 and m.features.dtype.isnative
        assert np.array_equal(np.asarray(m.features), f) and np.array_equal(m.indices, idx)
        assert m.labels.tolist() == [1, 2, 3] and m.weights.tolist() == [1, 2, 3] and m.instances.tolist() == [-1, 0, 5]
    assert read_header(p).dim == 6


def test_big_endian_vlmaps_is_converted(tmp_path):
    a = F.vlmaps_arrays()
    p = F.write_h5(tmp_path / "scene7" / "vlmap" / "vlmaps.h5df",
                   {**a, "grid_feat": a["grid_feat"].astype(">f4"), "occupied_ids": a["occupied_ids"].astype(">i4"),
                    "weight": a["weight"].astype(">f4")})
    m = import_vlmaps(p)
    assert np.array_equal(m.features, a["grid_feat"]) and m.weights.dtype.isnative


def test_negative_weights_are_refused(tmp_path):
    p = raw_map(tmp_path / "w.lsm.h5", indices=np.array([[0, 0, 0], [1, 0, 0]], np.int32),
                weights=np.array([1.0, -2.0], np.float32))
    refused(lambda: read_map(p), str(p), "weights", "negative weight -2")
    a = F.vlmaps_arrays()
    v = F.write_h5(tmp_path / "scene7" / "vlmap" / "vlmaps.h5df", {**a, "weight": -a["weight"]})
    refused(lambda: import_vlmaps(v), str(v), "weight", "negative")


def test_truncated_maps_are_one_line(tmp_path):
    good = native_map(tmp_path).read_bytes()
    for keep in (0.1, 0.5, 0.9, 0.99):
        p = tmp_path / "cut.lsm.h5"
        p.write_bytes(good[: int(len(good) * keep)])
        refused(lambda: read_map(p), str(p))
        refused(lambda: read_header(p), str(p))


# ---------------------------------------------------------------------------------------- §3 OpenScene
def test_openscene_huge_coordinates_are_refused(tmp_path):
    from backend.io.importers.openscene import import_openscene

    coords = F.region_points().copy()
    coords[0, 0] = 1e20
    pth = F.write_pth(tmp_path / "scan_0.pth", coords=coords)
    npy = tmp_path / "scan_0_openscene_feat_distill.npy"
    np.save(npy, F.unit_rows(5, 16).astype(np.float16))
    refused(lambda: import_openscene([pth], features=[npy]), str(pth), "coords", "too far")


def test_openscene_big_endian_npy_is_converted(tmp_path):
    from backend.io.importers.openscene import import_openscene

    pth = F.write_pth(tmp_path / "scan_0.pth")
    f = F.unit_rows(5, 16)
    np.save(tmp_path / "le.npy", f)
    np.save(tmp_path / "be.npy", f.astype(">f4"))
    a = import_openscene([pth], features=[tmp_path / "le.npy"])
    b = import_openscene([pth], features=[tmp_path / "be.npy"])
    assert np.array_equal(a.features, b.features) and np.array_equal(a.indices, b.indices)


def test_openscene_fifo_files_are_never_opened(tmp_path):
    from backend.io.importers.openscene import import_openscene

    pth = F.write_pth(tmp_path / "scan_0.pth")
    fifo = tmp_path / "pipe.npy"
    os.mkfifo(fifo)
    refused(lambda: import_openscene([pth], features=[fifo]), str(fifo), "FIFO")
    refused(lambda: import_openscene([fifo], features=[fifo]), str(fifo), "FIFO")


# ---------------------------------------------------------------------------------------- §3 embedding tables
def _table(path, texts, vectors=None):
    vectors = np.eye(len(texts), 8, dtype=np.float32) + 0.1 if vectors is None else vectors
    np.savez(path, texts=np.array(texts), vectors=vectors)
    return path


def test_table_truncated_plain_npy_and_fifo_are_one_line(tmp_path):
    from backend.encoders import get_encoder

    good = _table(tmp_path / "t.npz", ["a", "b", "c"]).read_bytes()
    for keep in (0.3, 0.6, 0.95):
        (tmp_path / f"cut{keep}.npz").write_bytes(good[: int(len(good) * keep)])
        refused(lambda: get_encoder(f"table:{tmp_path / f'cut{keep}.npz'}"), "cut", "not a readable .npz table")
    np.save(tmp_path / "plain.npy", np.ones((3, 8), np.float32))
    refused(lambda: get_encoder(f"table:{tmp_path / 'plain.npy'}"), "plain.npy", "plain .npy")
    os.mkfifo(tmp_path / "pipe.npz")
    refused(lambda: get_encoder(f"table:{tmp_path / 'pipe.npz'}"), "pipe.npz", "not a regular file")
    refused(lambda: get_encoder(f"table:{tmp_path}"), "not a regular file")


def test_table_duplicate_texts_are_refused(tmp_path):
    from backend.encoders import get_encoder

    p = _table(tmp_path / "dup.npz", ["sofa", "chair", "sofa"])
    refused(lambda: get_encoder(f"table:{p}"), "dup.npz", "texts", "'sofa'", "more than once")


def test_tables_with_the_same_name_never_share_a_cache_entry(tmp_path):
    from backend.encoders import embed_texts, get_encoder

    (tmp_path / "x").mkdir()
    (tmp_path / "y").mkdir()
    va, vb = np.eye(2, 8, dtype=np.float32), np.eye(2, 8, k=3, dtype=np.float32)
    a = get_encoder(f"table:{_table(tmp_path / 'x' / 'emb.npz', ['sofa', 'bed'], va)}")
    b = get_encoder(f"table:{_table(tmp_path / 'y' / 'emb.npz', ['sofa', 'bed'], vb)}")
    assert a.id == b.id == "table:emb.npz"  # what maps record stays the file name
    assert np.allclose(embed_texts(a, ["sofa"]), va[:1]) and np.allclose(embed_texts(b, ["sofa"]), vb[:1])
    _table(tmp_path / "x" / "emb.npz", ["sofa", "bed"], vb)  # rewritten in place: new content, new entry
    c = get_encoder(f"table:{tmp_path / 'x' / 'emb.npz'}")
    assert c is not a and np.allclose(embed_texts(c, ["sofa"]), vb[:1])
    assert get_encoder(f"table:{tmp_path / 'x' / 'emb.npz'}") is c


# ---------------------------------------------------------------------------------------- §2 index size follows N
def test_sparse_and_far_apart_maps_are_accepted_at_the_cost_of_n(tmp_path):
    import resource

    rng = np.random.default_rng(3)
    idx = np.stack([rng.choice(1000, 200, replace=False) * 1000, rng.integers(0, 1000, 200) * 1000,
                    rng.integers(0, 1000, 200)], 1)  # 200 voxels spread over 1e12 cells
    p = raw_map(tmp_path / "sparse.lsm.h5", indices=idx.astype(np.int32))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    m = read_map(p)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200_000  # KiB: no dense volume
    assert np.array_equal(m.lookup(idx), np.arange(200)) and m.lookup(idx[:1] + 1)[0] == -1
    big = np.iinfo(np.int32)
    far = read_map(raw_map(tmp_path / "far2.lsm.h5", indices=np.array([[big.max, 0, 0], [big.min, 0, 0]], np.int32),
                           cell_size=1e-4))
    assert far.lookup(np.array([[big.min, 0, 0], [0, 0, 0]])).tolist() == [1, -1]
    dup = raw_map(tmp_path / "dup.lsm.h5", indices=np.array([[5, 5, 5], [9, 0, 0], [5, 5, 5]], np.int32))
    refused(lambda: read_map(dup), "indices", "duplicate voxel")
