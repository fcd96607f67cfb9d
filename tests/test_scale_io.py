"""Real-size maps (issue 9), on small files: header reads never touch the features, the streaming
writer gives the same file as write_map and refuses what a reader would, and mapped and
in-memory reads give the same query results and metrics (`lsm query` and the server map features)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from app.cli import main
from backend.errors import LSMError
from backend.io import read_header, read_label_counts, read_map, write_map
from backend.io.native import write_map_chunks
from backend.latent_map import LatentMap, MapMeta
from backend.metrics.queryability import confusion_metrics
from backend import query
from backend.query import QueryParams
from tests._server import make_room_map


def _rchar() -> int:
    """Bytes this process has read through read()/pread() so far (page cache or not)."""
    for line in open("/proc/self/io"):
        if line.startswith("rchar:"):
            return int(line.split()[1])
    raise RuntimeError("no rchar in /proc/self/io")


def _big_features_map(tmp_path, *, n=10_000, d=1024) -> tuple:
    """A map with 40 MB of float32 features (above the probe child's 16 MB read cap)."""
    rng = np.random.default_rng(0)
    idx = np.stack(np.unravel_index(rng.choice(40 ** 3, n, replace=False), (40,) * 3), 1)
    m = LatentMap(idx, rng.standard_normal((n, d)).astype(np.float32), 0.05, labels=rng.integers(1, 40, n),
                  meta=MapMeta(method="test", encoder="minilm", scene="big"))
    return write_map(m, tmp_path / "big.lsm.h5"), m


def _poison_features(path) -> None:
    """Overwrite every feature byte in place with NaN (0xFF...): any read of a feature value is refused."""
    with h5py.File(path, "r") as h:
        off, nbytes = h["features"].id.get_offset(), h["features"].id.get_storage_size()
    with open(path, "r+b") as f:
        f.seek(off)
        for s in range(0, nbytes, 1 << 20):
            f.write(b"\xff" * min(1 << 20, nbytes - s))


def test_header_reads_never_touch_the_feature_dataset(tmp_path, capsys):
    p, m = _big_features_map(tmp_path)
    feature_bytes = m.features.nbytes
    before = _rchar()
    h, counts = read_header(p), read_label_counts(p)
    header_bytes = _rchar() - before
    assert h.n_voxels == m.n and counts == m.label_counts()
    assert header_bytes < feature_bytes / 50, header_bytes  # attributes and shapes: kilobytes, not 40 MB
    before = _rchar()
    read_map(p)
    assert _rchar() - before >= feature_bytes  # the measure sees a feature read when there is one

    _poison_features(p)  # the features can no longer be read; the header still can
    assert read_header(p) == h and read_label_counts(p) == counts
    before = _rchar()
    assert main(["info", str(p), "--json"]) == 0
    assert _rchar() - before < feature_bytes / 50
    info = json.loads(capsys.readouterr().out)
    assert info["n_voxels"] == m.n and info["dim"] == 1024 and info["labels"] == counts
    for mmap in (False, True):
        with pytest.raises(LSMError) as e:
            read_map(p, mmap=mmap)
        assert e.value.field == "features" and len(str(e.value).splitlines()) == 1 and "NaN" in str(e.value)
    assert main(["query", str(p), "sofa", "--mode", "threshold"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "big.lsm.h5" in err and "features" in err


def test_streaming_writer_gives_the_file_write_map_gives(tmp_path):
    p, m = _big_features_map(tmp_path, n=3000, d=64)
    blocks = (m.features[s:s + 777] for s in range(0, m.n, 777))  # blocks of any size, in row order
    q = write_map_chunks(tmp_path / "chunks.lsm.h5", indices=m.indices, features=blocks, dim=m.dim,
                         dtype=m.features.dtype, cell_size=m.cell_size, origin=m.origin, meta=m.meta, labels=m.labels)
    assert q.read_bytes() == p.read_bytes()

    def bad(features, **kw):
        target = tmp_path / "bad.lsm.h5"
        with pytest.raises(LSMError) as e:
            write_map_chunks(target, indices=m.indices, features=features, dim=m.dim, dtype=np.float32,
                             cell_size=0.05, **kw)
        assert not target.exists() and not list(tmp_path.glob(".bad*"))  # nothing published, no temporary left
        return e.value

    nan = m.features[:1000].copy()
    nan[10, 3] = np.nan
    assert bad([m.features[:1000], nan]).field == "features"
    assert "expected N=3000" in str(bad([m.features[:1000]]))
    assert bad([np.zeros((3000, 64), np.float32)]).field == "features"
    dup = m.indices.copy()
    dup[1] = dup[0]
    with pytest.raises(LSMError) as e:
        write_map_chunks(tmp_path / "dup.lsm.h5", indices=dup, features=[m.features], dim=64, dtype=np.float32,
                         cell_size=0.05)
    assert e.value.field == "indices"
    assert bad([m.features], labels=np.full(3000, 99)).field == "labels"


MODES = [QueryParams("sofa", mode="vlmaps"), QueryParams("sofa", mode="threshold", threshold=0.3),
         QueryParams("sofa", mode="segmentation"), QueryParams("place to sit", mode="vlmaps", negatives="labels")]


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_mapped_and_in_memory_reads_give_the_same_results(tmp_path, minilm, dtype, capsys):
    p = make_room_map(tmp_path / "room.lsm.h5")
    if dtype == np.float32:  # the same room with float32 features
        r = read_map(p)
        p = write_map(LatentMap(r.indices, r.features.astype(np.float32), r.cell_size, r.origin, r.labels,
                                r.instances, r.rgb, None, r.meta), tmp_path / "room32.lsm.h5")
    mem, mapped = read_map(p), read_map(p, mmap=True)
    assert isinstance(mapped.features, np.memmap) and not isinstance(mem.features, np.memmap)
    assert mapped.features.dtype == dtype and np.array_equal(mem.norms, mapped.norms)
    for params in MODES:
        a, b = query.run(mem, params, minilm), query.run(mapped, params, minilm)
        assert np.array_equal(a.mask, b.mask) and np.array_equal(a.scores, b.scores), params.mode
        assert a.n_matches > 0
        truth = query.resolve_truth(mem, a.text, query.TruthParams(mode="labels", labels=("sofa", "chair")))
        ma = confusion_metrics(a.mask, truth.truth, truth.evaluated)
        mb = confusion_metrics(b.mask, truth.truth, truth.evaluated)
        assert ma == mb and (ma["tp"] > 0 or params.text != "sofa")
        # `lsm query` maps the file: its answer is the in-memory one
        assert main(["query", str(p), params.text, "--mode", params.mode, "--json", "--gt", "sofa,chair",
                     *(["--threshold", "0.3"] if params.mode == "threshold" else []),
                     *(["--negatives", "labels"] if params.negatives == "labels" else [])]) == 0
        doc = json.loads(capsys.readouterr().out)
        assert doc["n_matches"] == a.n_matches and doc["metrics"]["tp"] == ma["tp"] and doc["metrics"]["fp"] == ma["fp"]


def test_the_server_maps_the_features(tmp_path):
    from app.services.maps import MapCatalogue

    p = make_room_map(tmp_path / "room.lsm.h5")
    cat = MapCatalogue([p])
    m = cat.get(cat.first_id)
    assert isinstance(m.features, np.memmap) and not m.features.flags.writeable
    assert np.array_equal(np.asarray(m.features), read_map(p).features)


@pytest.mark.parametrize("layout", ["chunked", "big-endian"])
def test_mmap_falls_back_to_a_read_where_the_file_cannot_be_mapped(tmp_path, layout):
    """Features stored chunked or big-endian (files of other writers) cannot be mapped as they are:
    read_map(mmap=True) then reads them into memory, with the same values."""
    p, m = _big_features_map(tmp_path, n=2000, d=32)
    with h5py.File(p, "r+") as h:
        f = h["features"][()]
        del h["features"]
        if layout == "chunked":
            h.create_dataset("features", data=f, chunks=(256, 32))
        else:
            h.create_dataset("features", data=f.astype(">f4"))
    r = read_map(p, mmap=True)
    assert not isinstance(r.features, np.memmap) and r.features.dtype == np.float32
    assert np.array_equal(r.features, m.features) and np.array_equal(r.norms, m.norms)


def test_lsm_info_imports_no_torch(tmp_path):
    """`lsm info` (and header reads) import no torch, query or model code: a 10 GB map is described in
    well under a second, and the product code is imported only where a product is made."""
    import subprocess
    import sys

    p, m = _big_features_map(tmp_path, n=2000, d=64)
    code = ("import sys; from app.cli import main; rc = main(['info', sys.argv[1], '--json']); "
            "bad = sorted(x for x in ('torch', 'backend.products', 'backend.query', 'backend.encoders') if x in sys.modules); "
            "assert rc == 0 and not bad, bad; from backend.io import read_map; read_map(sys.argv[1]).norms; "
            "assert 'backend.products' in sys.modules")
    r = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout.splitlines()[0])["n_voxels"] == m.n


def _rss_file() -> int:
    for line in open("/proc/self/status"):
        if line.startswith("RssFile:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no RssFile in /proc/self/status")


def test_release_pages_drops_the_mapped_features_and_keeps_their_values(tmp_path):
    """LatentMap.release_pages drops the features' pages that a read outside the product passes
    mapped (here every row): the process no longer holds them, the next access reads the same
    values; an in-memory map is left alone."""
    p, m0 = _big_features_map(tmp_path)
    m = read_map(p, mmap=True)
    norms = m.norms.copy()
    before = _rss_file()
    assert float(np.asarray(m.features).sum(dtype=np.float64)) == pytest.approx(float(m0.features.sum(dtype=np.float64)))
    held = _rss_file()
    assert held - before > 0.8 * m.features.nbytes, (before, held)
    assert m.release_pages()
    assert held - _rss_file() > 0.8 * m.features.nbytes, (held, _rss_file())
    assert np.array_equal(np.asarray(m.features), m0.features)
    from backend.products import row_norms

    assert np.array_equal(row_norms(m.features), norms)
    assert not read_map(p).release_pages()


def _peak_rss_file_during(fn) -> tuple[int, int, object]:
    """(peak RssFile sampled every ~0.5 ms while ``fn()`` runs, RssFile after it, its result)."""
    import threading
    import time

    peak, stop = [_rss_file()], threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], _rss_file())
            time.sleep(0.0005)
    t = threading.Thread(target=sample, daemon=True)
    t.start()
    try:
        out = fn()
    finally:
        stop.set()
        t.join()
    return max(peak[0], _rss_file()), _rss_file(), out


@pytest.fixture(scope="module")
def mapped_200mb(tmp_path_factory):
    """A 200 MB float16 map (100k x 1024) written in blocks, and its features in memory."""
    n, d = 100_000, 1024
    rng = np.random.default_rng(3)
    idx = np.stack(np.unravel_index(rng.choice(100 ** 3, n, replace=False), (100,) * 3), 1)
    blocks = [rng.standard_normal((10_000, d), dtype=np.float32).astype(np.float16) for _ in range(n // 10_000)]
    p = write_map_chunks(tmp_path_factory.mktemp("big200") / "m.lsm.h5", indices=idx, features=iter(blocks),
                         dim=d, dtype=np.float16, cell_size=0.05, meta=MapMeta(method="test", encoder="minilm"))
    return p, np.concatenate(blocks)


@pytest.mark.parametrize("what", ["norms", "dot", "dot K=5", "gemm K=40", "dot_rows", "dot_blocks"])
def test_streamed_passes_keep_one_block_of_a_mapped_matrix_and_its_values(mapped_200mb, monkeypatch, what):
    """The product passes over a read-only mapped matrix drop each block's pages when it is done
    (backend/pages.py): during the pass the process holds far less than the matrix (here < 1/4 of
    200 MB; without the release it holds all of it, which the same measurement shows), after it
    nothing of it, and the values are those of the in-memory matrix, bit for bit."""
    from backend import products

    p, feats = mapped_200mb
    m = read_map(p, mmap=True)
    f = m.features
    assert isinstance(f, np.memmap) and f.nbytes == 200 * 1024 * 100_000 // 100
    rng = np.random.default_rng(0)
    k = {"norms": 0, "dot": 1, "dot K=5": 5, "gemm K=40": 40, "dot_rows": 3, "dot_blocks": 3}[what]
    v = rng.standard_normal((f.shape[1], k) if k > 1 else f.shape[1]).astype(np.float32)
    rows = np.sort(rng.choice(len(f), 30_000, replace=False))

    def run(a):
        if what == "norms":
            return products.row_norms(a)
        if what == "dot_rows":
            return products.dot_rows(a, v, rows)
        if what == "dot_blocks":
            return np.concatenate([b for _, _, b in products.dot_blocks(a, v, 1 << 14)])
        return products.dot(a, v)

    expected = run(feats)
    m.release_pages()
    base = _rss_file()
    peak, after, got = _peak_rss_file_during(lambda: run(f))
    assert np.array_equal(got, expected)
    assert peak - base < f.nbytes / 4, (what, base, peak)
    assert after - base < f.nbytes / 50, (what, base, after)
    # the same pass without the streaming release holds the matrix: the measurement can fail
    monkeypatch.setattr(products, "STREAM_RELEASE", False)
    m.release_pages()
    base = _rss_file()
    _, after, got = _peak_rss_file_during(lambda: run(f))
    assert np.array_equal(got, expected)
    assert after - base > (0.5 if what == "dot_rows" else 0.9) * f.nbytes, (what, base, after)
    m.release_pages()


def test_a_gather_of_scattered_rows_holds_a_span_of_a_mapped_matrix(mapped_200mb):
    """pages.gather (the distinctness sets' samples, the fast path's sample and spot check): the rows of
    a mapped matrix in any order with repeats, equal to fancy indexing, while the process holds a
    span of it at a time; plain fancy indexing of the same 10 % of rows maps most of the matrix."""
    from backend.pages import ReleasingRows, gather

    p, feats = mapped_200mb
    m = read_map(p, mmap=True)
    f = m.features
    rows = np.random.default_rng(1).choice(len(f), len(f) // 10)  # unsorted, with repeats
    m.release_pages()
    base = _rss_file()
    peak, after, got = _peak_rss_file_during(lambda: gather(f, rows))
    assert np.array_equal(got, feats[rows])
    assert peak - base < f.nbytes / 4 and after - base < f.nbytes / 50, (base, peak, after)
    assert np.array_equal(ReleasingRows(f)[rows[:1000]], feats[rows[:1000]])
    assert np.array_equal(ReleasingRows(f)[10:20], feats[10:20])
    assert np.array_equal(gather(feats, rows[:50]), feats[rows[:50]])  # in memory: plain indexing
    with pytest.raises(IndexError):
        gather(f, np.array([len(f)]))
    _, after, got = _peak_rss_file_during(lambda: f[rows])
    assert np.array_equal(got, feats[rows])
    assert after - base > 0.5 * f.nbytes, (base, after)  # the measurement can fail
    m.release_pages()


def test_the_resolution_sweep_revoxelises_a_mapped_map_a_block_at_a_time(mapped_200mb):
    """lsm eval's resolution sweep re-voxelises a mapped map through ReleasingRows: the same coarser
    map as from the features as they are, and the process does not keep the matrix's pages (plain:
    it does, which the same measurement shows)."""
    from backend.evaluation.resolution import _ReleasingMap
    from backend.resolution import revoxelise
    from backend.voxels import BLOCK_ROWS

    p, _ = mapped_200mb
    m = read_map(p, mmap=True)
    revoxelise(LatentMap(m.indices[:2000], np.array(m.features[:2000]), m.cell_size), 0.1)  # code pages of the libraries
    m.release_pages()
    base = _rss_file()
    peak, after, a = _peak_rss_file_during(lambda: revoxelise(_ReleasingMap(m), 0.1))
    block = BLOCK_ROWS * m.features.strides[0]  # revoxelise's blocks: here 64 MB of the 200
    assert peak - base < block + m.features.nbytes / 10 and after - base < m.features.nbytes / 50, (base, peak, after)
    _, after, b = _peak_rss_file_during(lambda: revoxelise(m, 0.1))
    assert after - base > 0.9 * m.features.nbytes, (base, after)
    for name in ("indices", "features", "labels", "weights"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert (a.cell_size, a.meta) == (b.cell_size, b.meta) and a.n < m.n
    m.release_pages()
