"""Native .lsm.h5 format: lossless round trip, atomic writes, clear errors on bad files."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from backend import LatentMap, LSMError, MapMeta
from app.cli import main
from backend.io import find_maps, read_header, read_label_counts, read_map, write_map
from backend.io.atomic import atomic_path


def _map(dtype=np.float32, n=50, d=16, seed=0, **kw):
    rng = np.random.default_rng(seed)
    idx = np.stack(np.unravel_index(rng.choice(100**3, n, replace=False), (100, 100, 100)), 1)
    return LatentMap(idx, rng.standard_normal((n, d)).astype(dtype), 0.05, origin=[1.0, -2.0, 0.5],
                     labels=rng.integers(0, 42, n), instances=rng.integers(-1, 5, n),
                     rgb=rng.integers(0, 256, (n, 3)), weights=rng.uniform(0.1, 3, n),
                     meta=MapMeta(method="vlmaps", encoder="clip:ViT-B-32", scene="scene0",
                                  sources=("a.h5df", "b.h5df"), extra={"k": 1}), **kw)


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
@pytest.mark.parametrize("mmap", [False, True])
def test_round_trip_is_lossless(tmp_path, dtype, mmap):
    m = _map(dtype)
    p = write_map(m, tmp_path / "m.lsm.h5")
    r = read_map(p, mmap=mmap)
    assert r.features.dtype == dtype and np.array_equal(np.asarray(r.features), m.features)
    for name in ("indices", "labels", "instances", "rgb", "weights"):
        a, b = getattr(r, name), getattr(m, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert r.cell_size == m.cell_size and np.array_equal(r.origin, m.origin)
    assert r.meta == m.meta
    assert np.allclose(r.positions, m.positions)


def test_optional_fields_absent(tmp_path):
    m = LatentMap(np.array([[0, 0, 0], [0, 0, 1]]), np.ones((2, 4), np.float32), 0.1)
    r = read_map(write_map(m, tmp_path / "x.lsm.h5"))
    assert r.labels is None and r.instances is None and r.rgb is None and r.weights is None


def test_same_input_gives_identical_bytes(tmp_path):
    a = write_map(_map(), tmp_path / "a.lsm.h5").read_bytes()
    b = write_map(_map(), tmp_path / "b.lsm.h5").read_bytes()
    assert a == b


def test_interrupted_write_leaves_no_file(tmp_path):
    m = _map(n=400)
    target = tmp_path / "m.lsm.h5"
    calls = []

    def boom(frac, msg):
        calls.append(frac)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_map(m, target, progress=boom)
    assert calls and not target.exists()
    assert list(tmp_path.iterdir()) == []  # the temporary file is gone too


def test_interrupted_overwrite_keeps_old_file(tmp_path):
    target = write_map(_map(seed=1), tmp_path / "m.lsm.h5")
    before = target.read_bytes()
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("crash")
    assert target.read_bytes() == before


def test_truncated_file_is_a_clear_error(tmp_path):
    p = write_map(_map(), tmp_path / "m.lsm.h5")
    data = p.read_bytes()
    (tmp_path / "t.lsm.h5").write_bytes(data[: len(data) // 2])
    with pytest.raises(LSMError, match=r"t\.lsm\.h5"):
        read_map(tmp_path / "t.lsm.h5")


def test_not_hdf5_and_wrong_format(tmp_path):
    (tmp_path / "junk.lsm.h5").write_text("hello")
    with pytest.raises(LSMError, match="not a readable HDF5"):
        read_map(tmp_path / "junk.lsm.h5")
    with h5py.File(tmp_path / "other.h5", "w") as h:
        h["grid_feat"] = np.zeros((2, 3), np.float32)
    with pytest.raises(LSMError, match="lsm import"):
        read_map(tmp_path / "other.h5")
    with pytest.raises(LSMError, match="no such file"):
        read_map(tmp_path / "missing.lsm.h5")


def _tamper(path, name, value):
    with h5py.File(path, "r+") as h:
        del h[name]
        h[name] = value


@pytest.mark.parametrize("name,value,msg", [
    ("features", np.zeros((50, 16), np.int64), "features.*float16/float32"),
    ("features", np.full((50, 16), np.nan, np.float32), "features.*NaN"),
    ("features", np.zeros((50, 16), np.float32), "features.*every feature vector is zero"),
    ("features", np.ones((49, 16), np.float32), r"features.*\(N=50, D\)"),
    ("labels", np.full(50, 99, np.int16), "labels.*0..41"),
    ("labels", np.zeros(7, np.int16), r"labels.*shape \(50,\)"),
    ("indices", np.zeros((50, 3), np.int32), "duplicate voxel"),
    ("indices", np.zeros((50, 2), np.int32), r"indices.*\(N, 3\)"),
    ("rgb", np.zeros((50, 4), np.uint8), r"rgb.*\(50, 3\)"),
])
def test_bad_datasets_name_field(tmp_path, name, value, msg):
    p = write_map(_map(), tmp_path / "m.lsm.h5")
    _tamper(p, name, value)
    with pytest.raises(LSMError, match=msg) as e:
        read_map(p)
    assert "m.lsm.h5" in str(e.value)


def test_zero_rows_are_allowed_and_have_zero_similarity():
    f = np.ones((3, 4), np.float32)
    f[1] = 0
    m = LatentMap(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]]), f, 0.05)
    assert m.n_zero_features == 1
    c = m.cosine(np.array([0.5, 0.5, 0.5, 0.5], np.float32))
    assert np.allclose(c, [1, 0, 1]) and np.array_equal(m.inv_norms, [0.5, 0, 0.5])


def test_grid_lookup_and_dense():
    m = _map()
    assert np.array_equal(m.offset, m.indices.min(axis=0))
    assert np.array_equal(m.lookup(m.indices), np.arange(m.n))
    assert m.lookup(np.array([[999, 999, 999]]))[0] == -1
    vals = np.arange(m.n, dtype=np.int32)
    assert np.array_equal(m.from_dense(m.to_dense(vals, fill=-1)), vals)


def test_dot_and_cosine_match_numpy():
    m = _map(np.float16, n=40000, d=32)  # more than one block
    f = m.features.astype(np.float64)
    v = np.random.default_rng(3).standard_normal((32, 3))
    assert np.allclose(m.dot(v), f @ v, rtol=1e-4, atol=1e-3)
    u = f / np.linalg.norm(f, axis=1, keepdims=True)
    assert np.allclose(m.cosine(v / np.linalg.norm(v, axis=0)), u @ (v / np.linalg.norm(v, axis=0)), atol=1e-5)


def test_find_maps(tmp_path):
    write_map(_map(), tmp_path / "b.lsm.h5")
    write_map(_map(), tmp_path / "a.lsm.h5")
    assert [p.name for p in find_maps([tmp_path])] == ["a.lsm.h5", "b.lsm.h5"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(LSMError, match="no .lsm.h5 maps"):
        find_maps([tmp_path / "empty"])
    with pytest.raises(LSMError, match="nothing: no such file"):
        find_maps([tmp_path / "nothing"])


def test_header_and_label_counts_read_no_feature(tmp_path, capsys):
    """read_header, read_label_counts and `lsm info` answer from the attributes and the labels alone:
    a map whose features are damaged (NaN) still describes itself; read_map refuses it."""
    m = _map(np.float16, n=300)
    p = write_map(m, tmp_path / "m.lsm.h5")
    with h5py.File(p, "a") as h:
        h["features"][0, 0] = np.nan
    with pytest.raises(LSMError, match="row 0 contains NaN"):
        read_map(p)
    h = read_header(p)
    assert (h.n_voxels, h.dim, h.dtype, h.cell_size, h.origin) == (300, 16, "float16", 0.05, (1.0, -2.0, 0.5))
    assert h.has_labels and h.has_instances and h.has_rgb and h.has_weights and not h.simulated
    assert read_label_counts(p) == m.label_counts() and sum(read_label_counts(p).values()) == 300
    assert main(["info", str(p), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["labels"] == m.label_counts() and info["origin"] == [1.0, -2.0, 0.5] and info["n_voxels"] == 300
    assert main(["info", str(p)]) == 0
    out = capsys.readouterr().out
    assert "300 at 0.05 m  (0.0 MiB of features)" in out and "(16-d, float16)" in out
    bare = write_map(LatentMap(np.array([[0, 0, 0]]), np.ones((1, 4), np.float32), 0.1), tmp_path / "b.lsm.h5")
    assert read_label_counts(bare) == {} and not read_header(bare).has_labels
    with h5py.File(p, "a") as f:
        f["labels"][3] = 99
    with pytest.raises(LSMError, match=r"m.lsm.h5: labels: ids must be in 0..41 \(mpcat40\), got 0..99"):
        read_label_counts(p)


def test_extra_with_numpy_values_and_nan_is_written_as_json(tmp_path):
    m = LatentMap(np.array([[0, 0, 0]]), np.ones((1, 4), np.float32), 0.1,
                  meta=MapMeta(extra={"k": np.float32(0.5), "n": np.int64(3), "gap": float("nan"),
                                      "rows": np.arange(2)}))
    r = read_map(write_map(m, tmp_path / "x.lsm.h5"))
    assert r.meta.extra == {"k": 0.5, "n": 3, "gap": None, "rows": [0, 1]}
