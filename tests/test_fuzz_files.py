"""The hostile-file corpus (issue 12 §6): malformed inputs of every reader built here, run through the
CLI and through a running dashboard. 0 tracebacks, 0 hangs, 0 silent wrong results; legal but
unusual maps are accepted.

Readers and their CLI entry point:

- native ``.lsm.h5`` maps: ``lsm info`` and ``lsm query``;
- VLMaps ``.h5df`` (features and ``--gt`` file): ``lsm import vlmaps``;
- OpenScene ``.pth`` point clouds and ``.npy`` features: ``lsm import openscene``;
- embedding tables ``.npz``: ``lsm query MAP TEXT --encoder table:FILE``.

Each CLI case runs in its own process (forked from one driver process that has imported the CLI
once, so 100 cases cost seconds, not minutes) under a timeout: exit 0, or exit 2 with one line on
stderr, never "Traceback". Files that can hang HDF5 (a flipped size field of a text attribute) are
refused by ``backend.io.probe`` within ``LSM_PROBE_TIMEOUT``.

Silent wrong results: HDF5 checksums its metadata but not raw data, so a byte flipped inside a
dataset's stored bytes or a string attribute's bytes is legal data. A flipped map that opens must
equal the original in every dataset and attribute, except that the one dataset element or string
whose stored bytes hold the flipped byte may differ (see :func:`assert_flip_explained`).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import httpx
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from backend import LatentMap, LSMError, MapMeta
from backend.io import read_header, read_label_counts, read_map, write_map
from backend.io.probe import probe

try:
    from tests import _files as F
    from tests._server import make_room_map, running_dashboard, session_headers
except ImportError:  # tests/ on sys.path instead of the repo root
    import _files as F
    from _server import make_room_map, running_dashboard, session_headers

ROOT = Path(__file__).resolve().parents[1]
PROBE_S = 2.0  # LSM_PROBE_TIMEOUT of every run here
CASE_S = 60.0  # a CLI case that takes longer has hung
SECRET = Path("/etc/passwd")


# ---------------------------------------------------------------------------------------- the CLI driver
DRIVER = r"""
import json, os, sys, time, traceback
from app.cli import build_parser, main
from backend.encoders import get_encoder
build_parser()  # every forked case inherits the imported commands
get_encoder("minilm")  # and the loaded encoder
print("ready", flush=True)
for line in sys.stdin:
    case = json.loads(line)
    pid = os.fork()
    if pid == 0:
        os.dup2(os.open(case["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600), 2)
        os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
        os.environ.update(case["env"])
        try:
            code = main(case["argv"])
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 1
        except BaseException:
            traceback.print_exc()
            code = 99
        sys.stderr.flush()
        os._exit(code or 0)
    deadline, status = time.monotonic() + case["timeout"], None
    while status is None:
        done, st = os.waitpid(pid, os.WNOHANG)
        if done:
            status = os.waitstatus_to_exitcode(st)
        elif time.monotonic() > deadline:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
            break
        else:
            time.sleep(0.005)
    print(json.dumps({"code": status}), flush=True)
"""


class CLI:
    """One driver process; :meth:`run` forks it into one ``lsm`` process per case."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "LSM_PROBE_TIMEOUT": str(PROBE_S)}
        self.proc = subprocess.Popen([sys.executable, "-c", DRIVER], cwd=ROOT, env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, bufsize=1)
        assert self.proc.stdout.readline().strip() == "ready"
        self.n = 0

    def run(self, argv: list[str], env: dict | None = None) -> tuple[int | None, str, float]:
        """(exit code or None if it hung, stderr, seconds)."""
        self.n += 1
        err = self.tmp / f"stderr{self.n}.txt"
        t0 = time.monotonic()
        self.proc.stdin.write(json.dumps({"argv": [str(a) for a in argv], "env": env or {}, "stderr": str(err),
                                          "timeout": CASE_S}) + "\n")
        code = json.loads(self.proc.stdout.readline())["code"]
        return code, err.read_text(errors="replace"), time.monotonic() - t0

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(30)


@pytest.fixture(scope="module")
def cli(tmp_path_factory):
    c = CLI(tmp_path_factory.mktemp("cli"))
    yield c
    c.close()


def check_run(result, expect: str, needle: str | None, what: str) -> None:
    """``expect``: "ok" (exit 0), "refused" (exit 2, one line) or "either"; never a hang or traceback."""
    code, err, secs = result
    assert code is not None, f"{what}: hung (killed after {CASE_S} s)"
    assert "Traceback" not in err and code in (0, 2), f"{what}: exit {code}\n{err}"
    lines = err.strip().splitlines()
    if code == 2:
        assert len(lines) == 1, f"{what}: {len(lines)} lines on stderr\n{err}"
    if expect == "ok":
        assert code == 0, f"{what}: expected it to be accepted, got {err.strip()}"
    elif expect == "refused":
        assert code == 2, f"{what}: expected a refusal, got exit {code}"
    if needle and code == 2:
        assert needle.lower() in err.lower(), f"{what}: {needle!r} not in {err.strip()}"


# ---------------------------------------------------------------------------------------- native corpus
D_MINILM = 384


def good_native(path: Path, *, n: int = 30, d: int = D_MINILM, encoder: str = "minilm", seed: int = 0) -> Path:
    """A small labelled map queryable with the bundled encoder (features: noise, d dimensions)."""
    rng = np.random.default_rng(seed)
    idx = np.stack([np.arange(n) % 5, np.arange(n) // 5, np.zeros(n, int)], 1)
    m = LatentMap(idx, rng.standard_normal((n, d)).astype(np.float32), 0.05, labels=rng.integers(1, 40, n),
                  instances=np.arange(n), rgb=rng.integers(0, 256, (n, 3)), weights=np.ones(n),
                  meta=MapMeta(method="fuzz-method", encoder=encoder, scene="fuzz-scene"))
    return write_map(m, path)


def raw_native(path: Path, *, indices, features, attrs: dict | None = None, **datasets) -> Path:
    """A native file written with h5py directly (any dtype, shape, layout or value)."""
    with h5py.File(path, "w") as h:
        h.attrs.update({"format": "lsm-inspector-map", "format_version": 1, "cell_size": 0.05,
                        "origin": np.zeros(3), "method": "fuzz", "encoder": "minilm", **(attrs or {})})
        for name, v in (("indices", indices), ("features", features), *datasets.items()):
            if isinstance(v, dict):
                h.create_dataset(name, **v)
            else:
                h.create_dataset(name, data=v)
    return path


def _idx(n):
    return np.stack([np.arange(n), np.zeros(n, int), np.zeros(n, int)], 1).astype(np.int32)


def _feat(n, d=D_MINILM, seed=0):
    return np.random.default_rng(seed).standard_normal((n, d)).astype(np.float32)


def _flip(path: Path, pos: int, xor: int = 0xFF) -> Path:
    b = bytearray(path.read_bytes())
    b[pos] ^= xor
    path.write_bytes(bytes(b))
    return path


def hang_position(path: Path) -> int:
    """The byte of a native map that hung HDF5 on main: the low byte of the size field of the first
    object of the global heap collection that stores the text attributes (``GCOL`` + 16)."""
    return path.read_bytes().index(b"GCOL") + 24


def header_checksum_position(path: Path) -> int:
    """A byte inside the first checksummed object header (``OHDR``): a flip fails its checksum."""
    return path.read_bytes().index(b"OHDR") + 8


# Cases whose damage is in the data, not the header: `lsm info` (header and labels only) may describe
# them, `lsm query` (the whole map) must refuse them.
DATA_ONLY = {"int64_indices", "coords_1e20", "negative_weights", "indices_shape", "labels_length",
             "duplicate_voxels", "nan_features", "zero_features", "dimension_mismatch", "cell_size_nan"}


def native_corpus(tmp: Path) -> dict:
    """name -> (path, expect, needle): ``expect`` of `lsm query` (and of `lsm info` unless the case is
    in :data:`DATA_ONLY`). Each kind of hostile native map named in issue 12."""
    tmp.mkdir(parents=True, exist_ok=True)
    C: dict = {}

    def good(name):
        return good_native(tmp / f"{name}.lsm.h5")

    def add(name, path, expect="refused", needle=None):
        C[name] = (path, expect, needle)

    add("external_storage", F.hostile_external_storage(good("external_storage"), "rgb", SECRET), needle="external storage")
    fifo = tmp / "pipe_target"
    os.mkfifo(fifo)
    add("external_storage_fifo", F.hostile_external_storage(good("external_storage_fifo"), "labels", fifo),
        needle="external storage")
    add("external_link", F.hostile_external_link(good("external_link"), "features"), needle="external link")
    add("soft_link", F.hostile_soft_link(good("soft_link"), "indices"), needle="soft link")
    add("virtual", F.hostile_virtual(good("virtual"), "weights"), needle="virtual")
    os.mkfifo(tmp / "fifo.lsm.h5")
    add("fifo", tmp / "fifo.lsm.h5", needle="FIFO")
    (tmp / "directory.lsm.h5").mkdir()
    add("directory", tmp / "directory.lsm.h5", needle="directory")
    (tmp / "empty.lsm.h5").write_bytes(b"")
    add("empty", tmp / "empty.lsm.h5")
    add("huge_shape", F.hostile_huge(good("huge_shape"), "features", (10**9, 512)), needle="file holds only")
    add("bomb", F.hostile_huge(good("bomb"), "labels", (10**11,), compressed=True), needle="memory budget")
    big = np.iinfo(np.int32)
    add("int32_overflow", raw_native(tmp / "int32_overflow.lsm.h5", indices=np.array([[big.max, 0, 0], [big.min, 0, 0]],
                                                                                       np.int32), features=_feat(2)),
        expect="either")
    add("int64_indices", raw_native(tmp / "int64_indices.lsm.h5", indices=np.array([[2**40, 0, 0], [0, 0, 0]]),
                                    features=_feat(2)), needle="int32")
    add("coords_1e20", raw_native(tmp / "coords_1e20.lsm.h5", indices=_idx(2), features=_feat(2),
                                  attrs={"origin": np.array([1e20, 0, 0])}), needle="voxel centres")
    add("negative_weights", raw_native(tmp / "negative_weights.lsm.h5", indices=_idx(3), features=_feat(3),
                                       weights=np.array([1, -2, 1], np.float32)), needle="negative")
    add("truncated", F.truncate(good("truncated"), 0.6))
    add("checksum", _flip(good("checksum"), header_checksum_position(tmp / "checksum.lsm.h5")))
    add("hang_attribute_size", _flip(good("hang_attribute_size"), hang_position(tmp / "hang_attribute_size.lsm.h5")),
        needle="did not open within")
    add("features_int", raw_native(tmp / "features_int.lsm.h5", indices=_idx(3), features=np.ones((3, 8), np.int64)),
        needle="features")
    add("features_1d", raw_native(tmp / "features_1d.lsm.h5", indices=_idx(3), features=np.ones(3, np.float32)),
        needle="features")
    add("indices_shape", raw_native(tmp / "indices_shape.lsm.h5", indices=np.zeros((3, 2), np.int32),
                                    features=_feat(3)), needle="indices")
    add("labels_length", raw_native(tmp / "labels_length.lsm.h5", indices=_idx(3), features=_feat(3),
                                    labels=np.ones(2, np.int16)), needle="labels")
    add("labels_range", raw_native(tmp / "labels_range.lsm.h5", indices=_idx(3), features=_feat(3),
                                   labels=np.array([1, 2, 900], np.int16)))
    add("duplicate_voxels", raw_native(tmp / "duplicate_voxels.lsm.h5", indices=np.zeros((2, 3), np.int32),
                                       features=_feat(2)), needle="duplicate")
    add("nan_features", raw_native(tmp / "nan_features.lsm.h5", indices=_idx(3),
                                   features=np.full((3, D_MINILM), np.nan, np.float32)), needle="NaN")
    add("zero_features", raw_native(tmp / "zero_features.lsm.h5", indices=_idx(3),
                                    features=np.zeros((3, D_MINILM), np.float32)), needle="zero")
    add("dimension_mismatch", raw_native(tmp / "dimension_mismatch.lsm.h5", indices=_idx(3), features=_feat(3, 8)),
        needle="384-d")  # an 8-d map queried with the 384-d encoder it names
    add("wrong_format", raw_native(tmp / "wrong_format.lsm.h5", indices=_idx(3), features=_feat(3),
                                   attrs={"format": "vlmaps"}), needle="format")
    add("cell_size_nan", raw_native(tmp / "cell_size_nan.lsm.h5", indices=_idx(3), features=_feat(3),
                                    attrs={"cell_size": np.nan}), needle="cell_size")
    with h5py.File(good("not_a_map"), "w") as h:
        h.create_dataset("x", data=np.arange(3))
    add("not_a_map", tmp / "not_a_map.lsm.h5")
    (tmp / "text.lsm.h5").write_text("not an HDF5 file\n" * 10)
    add("text", tmp / "text.lsm.h5", needle="HDF5")
    return C


def legal_corpus(tmp: Path) -> dict:
    """name -> path: legal but unusual maps, every one must be accepted with its content intact."""
    tmp.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(5)
    sparse_idx = np.stack([rng.choice(1000, 50, replace=False) * 10_000, rng.integers(0, 1000, 50) * 1000,
                           rng.integers(0, 100, 50)], 1).astype(np.int32)
    big = np.iinfo(np.int32)
    f = _feat(3)
    C = {
        "sparse": raw_native(tmp / "sparse.lsm.h5", indices=sparse_idx, features=_feat(50)),
        "far_apart": raw_native(tmp / "far_apart.lsm.h5", indices=np.array([[big.max, 0, 0], [big.min, 0, 0]], np.int32),
                                features=_feat(2), attrs={"cell_size": 1e-4}),
        "big_endian": raw_native(tmp / "big_endian.lsm.h5", indices=_idx(3).astype(">i4"), features=f.astype(">f4"),
                                 labels=np.array([1, 2, 3], ">i2"), weights=np.array([1, 2, 3], ">f4")),
        "one_voxel": raw_native(tmp / "one_voxel.lsm.h5", indices=_idx(1), features=_feat(1)),
        "chunked_compressed": raw_native(tmp / "chunked_compressed.lsm.h5", indices=_idx(3),
                                         features={"data": f, "chunks": (1, D_MINILM), "compression": "gzip",
                                                   "shuffle": True, "fletcher32": True},
                                         labels={"data": np.array([1, 2, 3], np.int16), "chunks": True,
                                                 "compression": "lzf"}),
        "float16": raw_native(tmp / "float16.lsm.h5", indices=_idx(3), features=f.astype(np.float16)),
    }
    os.symlink(C["one_voxel"], tmp / "symlink.lsm.h5")
    C["symlink"] = tmp / "symlink.lsm.h5"
    return C


@pytest.fixture(scope="module")
def native(tmp_path_factory):
    return native_corpus(tmp_path_factory.mktemp("native"))


def test_native_corpus_through_the_cli(native, cli):
    """`lsm info` on every case; `lsm query` (which reads the whole map) on the cases whose damage is
    in the data and on the hang (the slow test below queries every case)."""
    assert len(native) >= 15
    for name, (path, expect, needle) in native.items():
        check_run(cli.run(["info", path]), "either" if name in DATA_ONLY else expect, needle, f"lsm info {name}")
        if name in DATA_ONLY or name == "hang_attribute_size":
            check_run(cli.run(["query", path, "sofa", "--json"]), expect, needle, f"lsm query {name}")


@pytest.mark.slow
def test_native_corpus_through_lsm_query(native, cli):
    for name, (path, expect, needle) in native.items():
        check_run(cli.run(["query", path, "sofa", "--json"]), expect, needle, f"lsm query {name}")


def test_the_attribute_size_flip_hung_and_is_now_refused_in_time(native, cli):
    """On main before backend.io.probe, `lsm info` on this file never returned (HDF5 loops holding the GIL)."""
    path = native["hang_attribute_size"][0]
    code, err, secs = cli.run(["info", path])
    assert code == 2 and f"did not open within {PROBE_S:g} s" in err and secs < PROBE_S + 10, (code, err, secs)
    check_run(cli.run(["eval", path, "--out", path.parent / "eval", "--no-figures", "--quiet"]), "refused",
              "did not open within", "lsm eval")
    with pytest.raises(LSMError, match="corrupt HDF5 metadata"):
        probe(path, timeout=1.0)
    t0 = time.monotonic()
    with pytest.raises(LSMError):  # cached: the file is never opened again
        probe(path, timeout=1.0)
    assert time.monotonic() - t0 < 0.5


def test_probe_outlives_its_child_and_sees_rewritten_files(tmp_path):
    """The child killed from outside between probes is replaced; a file rewritten in place is probed again."""
    import backend.io.probe as P

    a = good_native(tmp_path / "a.lsm.h5", n=3, d=4, encoder="e")
    probe(a)
    os.kill(P._PROBER._proc.pid, 9)
    P._PROBER._proc.wait()
    probe(good_native(tmp_path / "b.lsm.h5", n=3, d=4, encoder="e"))
    _flip(a, hang_position(a))
    os.utime(a, ns=(1, 1))  # a new (size, mtime) key even on a coarse clock
    with pytest.raises(LSMError, match="did not open within 1 s"):
        probe(a, timeout=1.0)


def test_legal_unusual_maps_are_accepted(tmp_path, cli):
    legal = legal_corpus(tmp_path)
    for name, path in legal.items():
        check_run(cli.run(["info", path]), "ok", None, f"lsm info {name}")
        m = read_map(probe(path))
        with h5py.File(path, "r") as h:
            assert np.array_equal(m.indices, h["indices"][()]), name
            assert np.array_equal(np.asarray(m.features, np.float32), h["features"][()].astype(np.float32)), name
            if "labels" in h:
                assert np.array_equal(m.labels, h["labels"][()]), name
        if name in ("big_endian", "chunked_compressed", "far_apart"):  # the others: content checked above
            check_run(cli.run(["query", path, "sofa", "--json"]), "ok", None, f"lsm query {name}")


# ---------------------------------------------------------------------------------------- byte flips and truncations
def original_content(path: Path) -> dict:
    """Every dataset (values) and attribute of a native map, read with h5py."""
    with h5py.File(path, "r") as h:
        out = {f"attr:{k}": (v.decode() if isinstance(v, bytes) else v) for k, v in h.attrs.items()}
        out.update({k: h[k][()] for k in h})
    return out


def stored_ranges(path: Path) -> dict[str, tuple[int, int, int]]:
    """dataset name -> (file offset, stored bytes, item size) of the contiguous datasets of ``path``."""
    with h5py.File(path, "r") as h:
        return {k: (h[k].id.get_offset(), h[k].id.get_storage_size(), h[k].dtype.itemsize) for k in h}


def assert_flip_explained(path: Path, pos: int, m: LatentMap, orig: dict, ranges: dict, data: bytes) -> None:
    """A map read from ``path`` (the original with byte ``pos`` flipped) equals the original except
    for the one element of the dataset, or the one string attribute, whose stored bytes hold ``pos``."""
    got = {"indices": m.indices, "features": np.asarray(m.features), "labels": m.labels, "instances": m.instances,
           "rgb": m.rgb, "weights": m.weights}
    for name, (off, size, item) in ranges.items():
        a, b = np.asarray(orig[name]), got[name]
        assert b is not None and a.shape == b.shape, f"flip at {pos}: {name} shape {a.shape} -> {getattr(b, 'shape', b)}"
        diff = np.flatnonzero((a.reshape(len(a), -1) != np.asarray(b, a.dtype).reshape(len(a), -1)).ravel())
        if off <= pos < off + size:
            assert set(diff.tolist()) <= {(pos - off) // item}, f"flip at {pos} in {name}: elements {diff} changed"
        else:
            assert diff.size == 0, f"flip at {pos} (outside {name} at {off}..{off + size}) changed {name}[{diff}]"
    meta = {"attr:method": m.meta.method, "attr:encoder": m.meta.encoder, "attr:scene": m.meta.scene,
            "attr:label_set": m.meta.label_set}
    for key, value in meta.items():
        if key in orig and value != orig[key]:  # the strings are distinct: find() is where each is stored
            start = data.find(orig[key].encode(), 0)
            assert start <= pos < start + len(orig[key]), f"flip at {pos} changed {key}: {orig[key]!r} -> {value!r}"
    assert m.cell_size == orig["attr:cell_size"] and np.array_equal(m.origin, orig["attr:origin"]), pos


def read_flipped(path: Path, timeout: float = PROBE_S):
    """(LatentMap or None, LSMError or None): the readers after the probe, as every entry point runs them.
    Anything but LSMError escapes and fails the test (a traceback)."""
    try:
        probe(path, timeout=timeout)
        read_header(path)
        read_label_counts(path)
        return read_map(path), None
    except LSMError as e:
        assert len(str(e).splitlines()) == 1, str(e)
        return None, e


@pytest.fixture(scope="module")
def flip_base(tmp_path_factory):
    p = good_native(tmp_path_factory.mktemp("flips") / "base.lsm.h5", n=12, d=8, encoder="fuzz-encoder")
    return p, p.read_bytes(), original_content(p), stored_ranges(p)


@pytest.mark.timeout(300)
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_byte_flips_are_one_line_or_explained(flip_base, tmp_path, data):
    base, raw, orig, ranges = flip_base
    pos = data.draw(st.integers(0, len(raw) - 1), label="pos")
    xor = data.draw(st.integers(1, 255), label="xor")
    b = bytearray(raw)
    b[pos] ^= xor
    p = tmp_path / f"flip{pos}_{xor}.lsm.h5"
    p.write_bytes(bytes(b))
    m, e = read_flipped(p)
    if m is not None:
        assert_flip_explained(p, pos, m, orig, ranges, raw)
    p.unlink()


@pytest.mark.timeout(120)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(keep=st.integers(0, 10**6))
def test_truncations_are_one_line(flip_base, tmp_path, keep):
    base, raw, orig, ranges = flip_base
    keep = keep % len(raw)
    p = tmp_path / f"cut{keep}.lsm.h5"
    p.write_bytes(raw[:keep])
    m, e = read_flipped(p)
    if m is not None:  # HDF5 may not need the tail (free space); then the content is intact
        assert_flip_explained(p, -1, m, orig, ranges, raw)
    p.unlink()


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_every_single_byte_flip(flip_base, tmp_path):
    """Every position of the small map flipped (xor 0xff): one line or an explained result; the
    positions that hung HDF5 on main are refused by the probe."""
    base, raw, orig, ranges = flip_base
    refused = hung = changed = 0
    for pos in range(len(raw)):
        b = bytearray(raw)
        b[pos] ^= 0xFF
        p = tmp_path / "flip.lsm.h5"
        p.write_bytes(bytes(b))
        os.utime(p, ns=(pos, pos))  # a new cache key for each content
        m, e = read_flipped(p, timeout=2.0)
        if m is not None:
            assert_flip_explained(p, pos, m, orig, ranges, raw)
            changed += any(not np.array_equal(np.asarray(orig[k]), v) for k, v in
                           (("features", np.asarray(m.features)), ("indices", m.indices), ("labels", m.labels)))
        else:
            refused += 1
            hung += "did not open within" in str(e)
    print(f"{len(raw)} flips: {refused} refused ({hung} by the probe's timeout), {len(raw) - refused} opened "
          f"({changed} with a changed, explained dataset element)")
    assert refused > 0 and hung > 0, (refused, hung)


# ---------------------------------------------------------------------------------------- VLMaps corpus
def vlmaps_corpus(tmp: Path) -> dict:
    """name -> (argv after `lsm import vlmaps`, expect, needle, env)."""
    C: dict = {}
    n = [0]

    def vl(arrays=None, **over):
        n[0] += 1
        a = {**F.vlmaps_arrays(d=16), **(arrays or {})}
        a.update(over)
        return F.write_h5(tmp / f"s{n[0]}" / "vlmap" / "vlmaps.h5df", a)

    def add(name, argv, expect="refused", needle=None, env=None):
        C[name] = ([str(a) for a in (argv if isinstance(argv, list) else [argv])], expect, needle, env)

    add("external_storage", F.hostile_external_storage(vl(), "grid_rgb", SECRET), needle="external storage")
    add("external_link", F.hostile_external_link(vl(), "grid_feat"), needle="external link")
    add("soft_link", F.hostile_soft_link(vl(), "occupied_ids"), needle="soft link")
    add("virtual", F.hostile_virtual(vl(), "grid_pos"), needle="virtual")
    fifo = tmp / "fifo" / "vlmap" / "vlmaps.h5df"
    fifo.parent.mkdir(parents=True)
    os.mkfifo(fifo)
    add("fifo", fifo, needle="FIFO")
    add("huge_occupied_ids", F.hostile_huge(vl(), "occupied_ids", (100_000, 100_000, 100)), needle="file holds only")
    add("bomb_occupied_ids", F.hostile_huge(vl(), "occupied_ids", (10_000, 10_000, 100), compressed=True),
        needle="memory budget", env={"LSM_MEMORY_BUDGET": str(256 << 20)})
    a = F.vlmaps_arrays(d=16)
    add("big_endian", vl(grid_feat=a["grid_feat"].astype(">f4"), occupied_ids=a["occupied_ids"].astype(">i4"),
                         weight=a["weight"].astype(">f4")), expect="ok")
    add("negative_weight", vl(weight=-a["weight"]), needle="negative")
    add("truncated", F.truncate(vl(), 0.5))
    add("grid_feat_int", vl(grid_feat=np.ones((3, 16), np.int64)), needle="grid_feat")
    add("grid_feat_1d", vl(grid_feat=np.ones(3, np.float32)), needle="grid_feat")
    add("grid_feat_rows", vl(grid_feat=np.ones((2, 16), np.float32)), needle="N=2")
    add("grid_pos_overflow", vl(grid_pos=np.full((3, 3), np.iinfo(np.int32).max, np.int32)))
    occ = a["occupied_ids"].copy()
    occ[occ == 2] = 50
    add("occupied_ids_out_of_range", vl(occupied_ids=occ))
    add("nan_features", vl(grid_feat=np.full((3, 16), np.nan, np.float32)), expect="either")
    add("zero_features", vl(grid_feat=np.zeros((3, 16), np.float32)), expect="either")
    add("missing_grid_feat", vl(grid_feat=None), needle="grid_feat")
    add("occupied_ids_2d", vl(occupied_ids=np.zeros((10, 10), np.int32)), needle="occupied_ids")
    hang = vl()
    with h5py.File(hang, "a") as h:  # a text attribute in the global heap, as in native maps
        h.attrs["note"] = "made by the fuzz corpus"
    with h5py.File(hang, "r") as h:
        assert h.attrs["note"]
    add("hang_attribute_size", _flip(hang, hang_position(hang)), needle="did not open within")
    feat, gt, _ = F.paper_pair(tmp / "pair")
    F.hostile_external_link(gt, "grid_semantic")
    add("gt_external_link", [feat, "--gt", gt], needle="external link")
    feat2, gt2, _ = F.paper_pair(tmp / "pair2")
    add("gt_truncated", [feat2, "--gt", F.truncate(gt2, 0.4)])
    return C


def test_vlmaps_corpus_through_the_cli(tmp_path, cli):
    corpus = vlmaps_corpus(tmp_path)
    assert len(corpus) >= 15
    for name, (argv, expect, needle, env) in corpus.items():
        out = tmp_path / f"{name}.lsm.h5"
        check_run(cli.run(["import", "vlmaps", *argv, "-o", out], env=env), expect, needle, f"import vlmaps {name}")
        if out.exists():  # an accepted file is a readable map
            read_map(out)
        assert not list(tmp_path.glob(f"*{name}*.tmp*")), name  # nothing half-written left


# ---------------------------------------------------------------------------------------- OpenScene corpus
def npy_with_header(path: Path, shape: tuple, dtype: str = "<f4", body: bytes = b"") -> Path:
    """An .npy whose header declares ``shape`` followed by ``body`` (a forged size)."""
    header = "{'descr': '%s', 'fortran_order': False, 'shape': %r, }" % (dtype, shape)
    header += " " * (63 - (len(header) + 10) % 64) + "\n"
    path.write_bytes(b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header.encode() + body)
    return path


def openscene_corpus(tmp: Path) -> dict:
    """name -> (argv after `lsm import openscene`, expect, needle)."""
    C: dict = {}
    good_pth = F.write_pth(tmp / "good_0.pth")
    good_npy = tmp / "good_0_feat.npy"
    np.save(good_npy, F.unit_rows(5, 16))

    def pth(name, **kw):
        return F.write_pth(tmp / f"{name}.pth", **kw)

    def npy(name, arr):
        np.save(tmp / f"{name}.npy", arr)
        return tmp / f"{name}.npy"

    def add(name, points, features, expect="refused", needle=None):
        C[name] = ([str(points), "--features", str(features)], expect, needle)

    os.mkfifo(tmp / "fifo.pth")
    add("fifo_pth", tmp / "fifo.pth", good_npy, needle="FIFO")
    os.mkfifo(tmp / "fifo.npy")
    add("fifo_npy", good_pth, tmp / "fifo.npy", needle="FIFO")
    torch.save(F.Evil(), tmp / "evil.pth")
    add("pickle_payload", tmp / "evil.pth", good_npy)
    torch.save(F.Custom(), tmp / "custom.pth")
    add("custom_class", tmp / "custom.pth", good_npy)
    add("truncated_pth", F.truncate(pth("truncated"), 0.5), good_npy)
    add("truncated_npy", good_pth, F.truncate(npy("truncated", F.unit_rows(5, 16)), 0.6))
    add("big_endian_npy", good_pth, npy("big_endian", F.unit_rows(5, 16).astype(">f4")), expect="ok")
    coords = F.region_points().copy()
    coords[0, 0] = 1e20
    add("coords_1e20", pth("coords_1e20", coords=coords), good_npy, needle="coords")
    nan = F.region_points().copy()
    nan[1, 2] = np.nan
    add("coords_nan", pth("coords_nan", coords=nan), good_npy)
    add("coords_shape", pth("coords_shape", coords=F.region_points()[:, :2]), good_npy)
    add("rows_mismatch", good_pth, npy("rows4", F.unit_rows(4, 16)))
    add("object_npy", good_pth, npy("object", np.array([{"a": 1}] * 5, dtype=object)))
    add("features_int", good_pth, npy("features_int", np.ones((5, 16), np.int64)), expect="either")
    add("features_1d", good_pth, npy("features_1d", np.ones(5, np.float32)))
    add("features_nan", good_pth, npy("features_nan", np.full((5, 16), np.nan, np.float32)), expect="either")
    add("features_zero", good_pth, npy("features_zero", np.zeros((5, 16), np.float32)), expect="either")
    add("huge_shape_npy", good_pth, npy_with_header(tmp / "huge.npy", (10**12, 512), body=b"\0" * 64))
    add("labels_out_of_range", pth("labels_range", labels=np.array([0, 0, 5, 300, 3])), good_npy)
    (tmp / "empty.pth").write_bytes(b"")
    add("empty_pth", tmp / "empty.pth", good_npy)
    (tmp / "empty.npy").write_bytes(b"")
    add("empty_npy", good_pth, tmp / "empty.npy")
    return C


def test_openscene_corpus_through_the_cli(tmp_path, cli):
    corpus = openscene_corpus(tmp_path)
    assert len(corpus) >= 15
    for name, (argv, expect, needle) in corpus.items():
        out = tmp_path / f"{name}.lsm.h5"
        check_run(cli.run(["import", "openscene", *argv, "--cell-size", "0.02", "-o", out]), expect, needle,
                  f"import openscene {name}")
        if out.exists():
            read_map(out)


# ---------------------------------------------------------------------------------------- embedding tables
def tables_corpus(tmp: Path) -> dict:
    """name -> (table path, expect, needle); queried with ``sofa`` on an 8-d map."""
    C: dict = {}
    texts = np.array(["sofa", "chair", "bed"])
    vec = np.eye(3, 8, dtype=np.float32) + 0.1

    def npz(name, **arrays):
        np.savez(tmp / f"{name}.npz", **arrays)
        return tmp / f"{name}.npz"

    def add(name, path, expect="refused", needle=None):
        C[name] = (path, expect, needle)

    add("good", npz("good", texts=texts, vectors=vec), expect="ok")
    add("truncated", F.truncate(npz("truncated", texts=texts, vectors=vec), 0.6))
    np.save(tmp / "plain.npy", vec)
    add("plain_npy", tmp / "plain.npy", needle="plain .npy")
    os.mkfifo(tmp / "fifo.npz")
    add("fifo", tmp / "fifo.npz", needle="regular file")
    (tmp / "dir.npz").mkdir()
    add("directory", tmp / "dir.npz", needle="regular file")
    add("duplicate_texts", npz("dup", texts=np.array(["sofa", "chair", "sofa"]), vectors=vec), needle="more than once")
    add("dimension_mismatch", npz("dim16", texts=texts, vectors=np.eye(3, 16, dtype=np.float32)), needle="encoder")
    add("count_mismatch", npz("count", texts=texts, vectors=vec[:2]), needle="vectors")
    add("nan_vectors", npz("nan", texts=texts, vectors=np.full((3, 8), np.nan, np.float32)), needle="NaN")
    add("zero_vectors", npz("zero", texts=texts, vectors=np.zeros((3, 8), np.float32)), needle="zero")
    add("string_vectors", npz("strvec", texts=texts, vectors=np.array([["a"] * 8] * 3)), needle="vectors")
    add("missing_vectors", npz("novec", texts=texts), needle="vectors")
    add("object_texts", npz("objtexts", texts=np.array([{"x": 1}] * 3, dtype=object), vectors=vec))
    add("big_endian", npz("be", texts=texts, vectors=vec.astype(">f4")), expect="ok")
    add("vectors_1d", npz("vec1d", texts=texts, vectors=np.ones(3, np.float32)), needle="vectors")
    (tmp / "empty.npz").write_bytes(b"")
    add("empty", tmp / "empty.npz")
    add("text_missing", npz("nosofa", texts=np.array(["chair", "bed", "lamp"]), vectors=vec), expect="either")
    return C


def forged_table(tmp: Path) -> Path:
    """An .npz whose 'vectors' member declares 1e12 x 512 floats in a 200-byte body."""
    import io
    import zipfile

    texts = io.BytesIO()
    np.save(texts, np.array(["sofa"]))
    with zipfile.ZipFile(tmp / "forged.npz", "w") as z:
        z.writestr("texts.npy", texts.getvalue())
        z.writestr("vectors.npy", npy_with_header(tmp / "h.npy", (10**12, 512), body=b"\0" * 64).read_bytes())
    return tmp / "forged.npz"


def test_tables_corpus_through_the_cli(tmp_path, cli):
    corpus = tables_corpus(tmp_path)
    assert len(corpus) >= 15
    m = good_native(tmp_path / "eight.lsm.h5", n=10, d=8, encoder="table:good.npz")
    for name, (path, expect, needle) in corpus.items():
        check_run(cli.run(["query", m, "sofa", "--mode", "threshold", "--encoder", f"table:{path}",
                           "--force-encoder", "--json"]), expect, needle, f"table {name}")


def test_table_with_a_forged_shape_is_one_line(tmp_path, cli):
    m = good_native(tmp_path / "eight.lsm.h5", n=10, d=8, encoder="table:forged.npz")
    check_run(cli.run(["query", m, "sofa", "--mode", "threshold", "--encoder", f"table:{forged_table(tmp_path)}",
                       "--json"]), "refused", None, "table forged_shape")


# ---------------------------------------------------------------------------------------- the server
def _map_id(path: Path) -> str:
    return path.name.removesuffix(".lsm.h5")


def test_dashboard_over_a_folder_of_hostile_maps(native, tmp_path, monkeypatch):
    """A real dashboard on a folder holding the hostile native corpus next to a good map: it starts in
    bounded time, lists every broken file by name with its reason, serves the good map, and answers
    every request about a hostile map with a 4xx JSON error (never 500, never a hang)."""
    folder = tmp_path / "maps"
    folder.mkdir()
    good = make_room_map(folder / "good.lsm.h5", cell=0.2)
    for name, (path, _, _) in native.items():
        target = folder / f"{name}.lsm.h5"
        if path.is_dir():
            target.mkdir()
        elif not path.is_file():
            os.mkfifo(target)
        else:
            shutil.copy(path, target)
            for extra in path.parent.glob(path.name + ".*"):  # the other file of an external link
                shutil.copy(extra, folder / (target.name + extra.name[len(path.name):]))
    monkeypatch.setenv("LSM_PROBE_TIMEOUT", str(PROBE_S))
    t0 = time.monotonic()
    with running_dashboard([folder]) as dash:
        start = time.monotonic() - t0
        c = httpx.Client(base_url=dash.url, headers=session_headers(), timeout=60)
        deadline = time.time() + 120
        while not (st := c.get("/api/status").json())["ready"] or not st["maps_loaded"]:  # warmed up
            assert time.time() < deadline, st
            time.sleep(0.2)
        listing = c.get("/api/maps").json()
        ids = {m["id"] for m in listing["maps"]}
        errors = listing["errors"]
        assert "good" in ids and start < 60, (ids, start)
        assert not [e for e in errors if str(folder) in e], errors  # file names only
        for name in native:
            mid = _map_id(folder / f"{name}.lsm.h5")
            listed = mid in ids
            named = [e for e in errors if e.startswith(f"{name}.lsm.h5")]
            assert listed or len(named) == 1, f"{name}: neither served nor listed as broken"
            for method, path, body in [("GET", f"/api/maps/{mid}", None), ("POST", "/api/view", {"main_id": mid}),
                                       ("GET", f"/api/voxels/{mid}/0", None)]:
                r = c.request(method, path, json=body)
                assert r.status_code < 500 and r.headers["content-type"].startswith("application/json"), \
                    (name, path, r.status_code, r.text)
                if not listed:
                    assert 400 <= r.status_code < 500, (name, path, r.text)
        r = c.post("/api/view", json={"main_id": "good"})
        assert r.status_code == 200, r.text
        q = c.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.3})
        assert q.status_code == 200, q.text
        detail = c.get("/api/maps/good").json()
        assert detail["n_voxels"] == read_header(good).n_voxels
