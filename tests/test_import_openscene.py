"""OpenScene importer on tiny files built here (docs/inputs.md §3, §4), the safe torch loader, and
`lsm import openscene`."""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from app.cli import main
from backend.errors import LSMError
from backend.io import read_map
from backend.io.importers.openscene import NYU40_TO_MPCAT40, convert_labels, import_openscene
from backend.io.torchsafe import safe_torch_load
from backend.labels import mpcat40

try:
    from tests import _files as F
except ImportError:  # tests/ on sys.path instead of the repo root
    import _files as F

D = 16
ORIGIN = F.BASE_CELL * F.CS
# Voxels of one region, in the importer's (sorted) order: A = points 0, 1; C = points 3, 4; B = point 2.
A, C, B = (0, 0, 0), (0, 1, 3), (2, 0, 0)


def feats(n: int = 5, seed: int = 1) -> np.ndarray:
    """(n, D) float16 per-point features with norms of a few units (unnormalised)."""
    return (F.unit_rows(n, D, seed) * np.linspace(1, 3, n)[:, None]).astype(np.float16)


def mean16(rows: np.ndarray) -> np.ndarray:
    return rows.astype(np.float32).mean(axis=0).astype(np.float16)


@pytest.fixture
def region(tmp_path):
    """One region: points.pth, an ensemble .npy (5, D) float16 and a fused .pt with mask [T, T, F, T, F]."""
    f = feats()
    pth = F.write_pth(tmp_path / "scanA_0.pth")
    npy = tmp_path / "scanA_0_openscene_feat_ensemble.npy"
    np.save(npy, f)
    pt = F.write_fused(tmp_path / "scanA_0_0.pt", f[F.MASK_FULL])
    return pth, npy, pt, f


def rgb_mean(*rows) -> np.ndarray:
    return np.rint(F.RGB[list(rows)].mean(axis=0))


# ---------------------------------------------------------------------------------------- good files
def test_fused_voxelises_means_majority_and_drops_featureless_voxels(region):
    pth, _, pt, f = region
    m = import_openscene([pth], fused=[pt])
    assert m.n == 2 and m.dim == D and m.features.dtype == np.float16
    np.testing.assert_array_equal(m.indices, [A, C])
    np.testing.assert_allclose(m.origin, ORIGIN, atol=1e-12)
    np.testing.assert_allclose(m.positions, ORIGIN + (np.array([A, C]) + 0.5) * F.CS, atol=1e-12)
    np.testing.assert_array_equal(m.features[0], mean16(f[[0, 1]]))
    np.testing.assert_array_equal(m.features[1], f[3])  # point 4 has no feature
    # mpcat40-1: [0, 0, 5, 255, 3] -> [1, 1, 6, 0, 4]; C is a tie between void 0 and 4 -> lowest id
    np.testing.assert_array_equal(m.labels, [1, 0])
    np.testing.assert_array_equal(m.rgb, [rgb_mean(0, 1), rgb_mean(3, 4)])  # colour of all points
    np.testing.assert_array_equal(m.weights, [2, 1])
    assert m.meta.extra["dropped_voxels_without_feature"] == 1
    assert m.meta.extra["n_points"] == 5 and m.meta.extra["n_points_with_feature"] == 3
    assert m.cell_size == F.CS and m.meta.scene == "scanA" and m.meta.method == "openscene"
    assert m.meta.encoder == "unknown"  # D = 16 is no known CLIP; 768 below


def test_npy_features_every_point(region):
    pth, npy, _, f = region
    m = import_openscene([pth], features=[npy], encoder="clip:ViT-L-14-336", scene="s1")
    np.testing.assert_array_equal(m.indices, [A, C, B])
    np.testing.assert_array_equal(m.features, np.stack([mean16(f[[0, 1]]), mean16(f[[3, 4]]), f[2]]))
    np.testing.assert_array_equal(m.labels, [1, 0, 6])
    np.testing.assert_array_equal(m.weights, [2, 2, 1])
    assert m.meta.extra["dropped_voxels_without_feature"] == 0 and m.meta.scene == "s1"


def test_float32_features_stay_float32_and_zero_rows_have_no_feature(tmp_path, region):
    pth, _, _, f = region
    f32 = f.astype(np.float32)
    f32[[2, 4]] = 0  # fusion rows of unseen points
    npy = tmp_path / "fusion.npy"
    np.save(npy, f32)
    m = import_openscene([pth], features=[npy])
    assert m.features.dtype == np.float32
    np.testing.assert_array_equal(m.indices, [A, C])
    np.testing.assert_allclose(m.features, [f32[[0, 1]].mean(0), f32[3]], rtol=1e-6)
    assert m.meta.extra["dropped_voxels_without_feature"] == 1


def test_legacy_fused_layout(tmp_path, region):
    pth, _, _, f = region
    legacy = F.write_fused(tmp_path / "legacy.pt", f, mask=torch.from_numpy(np.flatnonzero(F.MASK_FULL)))
    m = import_openscene([pth], fused=[legacy])
    np.testing.assert_array_equal(m.features, [mean16(f[[0, 1]]), f[3]])


def test_two_regions_merge(tmp_path, region):
    pth, npy, _, f = region
    g = feats(seed=2)
    pth2 = F.write_pth(tmp_path / "scanA_1.pth", coords=F.region_points((2, 0, 0)))  # its A lands on B
    npy2 = tmp_path / "scanA_1.npy"
    np.save(npy2, g)
    m = import_openscene([pth, pth2], features=[npy, npy2])
    cells = [tuple(c) for c in m.indices.tolist()]
    assert len(cells) == 5 and cells == sorted(cells)
    row = cells.index(B)
    np.testing.assert_array_equal(m.features[row], mean16(np.stack([f[2], g[0], g[1]])))
    assert m.labels[row] == 1  # region 1: label 6 once; region 2: wall twice
    assert m.weights[row] == 3
    np.testing.assert_array_equal(m.rgb[row], np.rint((F.RGB[2] + F.RGB[0] + F.RGB[1]) / 3))
    np.testing.assert_allclose(m.origin, ORIGIN, atol=1e-12)
    assert m.meta.extra["regions"] == ["scanA_0.pth", "scanA_1.pth"] and len(m.meta.sources) == 4


def test_label_conventions(tmp_path, region):
    _, npy, _, _ = region
    ids = mpcat40().id_of
    raw = np.array([1, 2, 10, 255, 0])
    np.testing.assert_array_equal(convert_labels(raw, "nyu40"), [ids("wall"), ids("floor"), ids("shelving"), 0, 0])
    assert NYU40_TO_MPCAT40[25] == ids("tv_monitor") and NYU40_TO_MPCAT40[39] == ids("furniture")
    assert NYU40_TO_MPCAT40[17] == NYU40_TO_MPCAT40[32] == ids("chest_of_drawers")
    np.testing.assert_array_equal(convert_labels(np.array([0, 41, 7]), "mpcat40"), [0, 41, 7])
    np.testing.assert_array_equal(convert_labels(np.array([0, 40, 255]), "mpcat40-1"), [1, 41, 0])
    pth = F.write_pth(tmp_path / "p.pth", labels=np.array([5, 5, 3, 3, 3]))
    m = import_openscene([pth], features=[npy], labels="mpcat40")
    np.testing.assert_array_equal(m.labels, [5, 3, 3])
    m = import_openscene([F.write_pth(tmp_path / "q.pth", labels=None)], features=[npy])
    assert m.labels is None


def test_progress_and_cancel(region):
    pth, npy, _, _ = region
    seen = []
    import_openscene([pth], features=[npy], progress=lambda f, msg: seen.append(f))
    assert seen[0] == 0.0 and seen[-1] == 1.0 and seen == sorted(seen)
    with pytest.raises(LSMError, match="cancelled"):
        import_openscene([pth], features=[npy], progress=lambda f, msg: False)


# ---------------------------------------------------------------------------------------- safe torch load
def test_safe_torch_load_numpy_and_tensors(tmp_path):
    p = tmp_path / "ok.pt"
    torch.save({"a": np.arange(3, dtype=np.int16), "b": torch.ones(2), "c": np.float64(2.5),
                "d": [np.zeros(1, bool)]}, p)
    out = safe_torch_load(p)
    assert out["a"].dtype == np.int16 and out["c"] == 2.5 and torch.equal(out["b"], torch.ones(2))


@pytest.mark.parametrize("payload,name", [
    (F.Evil(), "posix.system" if os.name == "posix" else "nt.system"),
    (F.Custom(), "Custom"),
    (F.MyDict(a=torch.zeros(2)), "_files.MyDict"),
    (np.array([1, "x"], dtype=object), "numpy.dtypes.ObjectDType"),
])
def test_non_allow_listed_globals_are_refused(tmp_path, payload, name):
    p = tmp_path / "bad.pth"
    torch.save((F.region_points(), F.COLORS, payload), p)
    refused = rf"bad.pth: pickle: refused to load: the file needs the pickle global '[\w.]*{name}'"
    with pytest.raises(LSMError, match=refused):
        import_openscene([p], features=[p])


def test_numpy_1x_pickles_load(tmp_path):
    """Files written under numpy 1.x name numpy.core.multiarray._reconstruct; both spellings are allowed."""
    p = tmp_path / "np2.pth"
    torch.save((np.arange(3.0), np.float32(2)), p)
    buf = io.BytesIO()
    with zipfile.ZipFile(p) as zin, zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename.endswith("data.pkl"):
                assert b"numpy._core.multiarray" in data
                data = data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
            zout.writestr(item.filename, data)
    old = tmp_path / "np1.pth"
    old.write_bytes(buf.getvalue())
    arr, scalar = safe_torch_load(old)
    np.testing.assert_array_equal(arr, [0.0, 1.0, 2.0])
    assert scalar == np.float32(2.0) and scalar.dtype == np.float32


def test_fused_file_with_code_is_refused(tmp_path, region):
    pth, _, _, _ = region
    pt = tmp_path / "evil.pt"
    torch.save({"feat": torch.zeros(3, D), "mask_full": torch.ones(5, dtype=torch.bool), "x": F.Evil()}, pt)
    with pytest.raises(LSMError, match=r"evil.pt: pickle: refused to load: .*'(posix|nt).system'"):
        import_openscene([pth], fused=[pt])


# ---------------------------------------------------------------------------------------- bad files
def test_truncated_files(tmp_path, region):
    pth, npy, pt, _ = region
    for p in (pth, pt):
        bad = F.truncate(Path(shutil.copy(p, tmp_path / f"cut_{p.name}")), 0.6)
        with pytest.raises(LSMError, match=rf"cut_{p.name}: not a readable torch file, truncated or corrupt"):
            import_openscene([bad], fused=[pt]) if p == pth else import_openscene([pth], fused=[bad])
    bad = F.truncate(Path(shutil.copy(npy, tmp_path / "cut.npy")), 0.6)
    with pytest.raises(LSMError, match=r"cut.npy: not a readable .npy array, truncated or corrupt"):
        import_openscene([pth], features=[bad])


def test_pickled_npy_refused(tmp_path, region):
    pth, _, _, _ = region
    p = tmp_path / "obj.npy"
    np.save(p, np.array([{"a": 1}] * 5, dtype=object), allow_pickle=True)
    with pytest.raises(LSMError, match=r"obj.npy: features: holds pickled Python objects.*allow_pickle=False"):
        import_openscene([pth], features=[p])


POINT_CASES = [
    (dict(coords=F.region_points().astype(np.int64)), r"coords: expected float64 \(N, 3\) metres, got int64"),
    (dict(coords=F.region_points()[:, :2]), r"coords: expected float64 \(N, 3\) metres, got float64 \(5, 2\)"),
    (dict(coords=np.where(np.eye(5, 3) > 0, np.nan, F.region_points())), r"coords: contains NaN or Inf"),
    (dict(colors=F.COLORS[:4]), r"colors: expected float64 \(N=5, 3\) in \[-1, 1\]"),
    (dict(colors=F.RGB), r"colors: values must be finite and in \[-1, 1\]"),
    (dict(labels=np.array([0, 77, 5, 255, -1])), r"labels: values \[-1, 77\] are not valid 'mpcat40-1' labels"),
    (dict(labels=np.array([0, 1, 2])), r"labels: expected int64 \(N=5,\)"),
    (dict(labels=np.array([0.5, 1, 2, 3, 4])), r"labels: expected integer labels, got float64"),
]


@pytest.mark.parametrize("kw,message", POINT_CASES, ids=[f"pth-{i}" for i in range(len(POINT_CASES))])
def test_bad_point_cloud(tmp_path, region, kw, message):
    _, npy, _, _ = region
    p = F.write_pth(tmp_path / "bad.pth", **kw)
    with pytest.raises(LSMError, match=r"bad.pth: " + message):
        import_openscene([p], features=[npy])


def test_point_cloud_not_a_tuple(tmp_path, region):
    _, npy, _, _ = region
    p = tmp_path / "d.pth"
    torch.save({"coords": F.region_points()}, p)
    with pytest.raises(LSMError, match=r"d.pth: expected a tuple \(coords, colors, labels\) of arrays, got dict"):
        import_openscene([p], features=[npy])


def npy_case(tmp_path, arr) -> Path:
    p = tmp_path / "bad.npy"
    np.save(p, arr)
    return p


NPY_CASES = [
    (feats()[:4], r"bad.npy: features: has 4 rows but scanA_0.pth has 5 points"),
    (np.ones((5, D), np.int32), r"bad.npy: features: expected float16/float32 \(N=5, D\), got int32"),
    (np.ones(5, np.float16), r"bad.npy: features: expected float16/float32 \(N=5, D\), got float16 \(5,\)"),
    (np.where(np.arange(5)[:, None] == 2, np.nan, feats()), r"bad.npy: features: row 2 contains NaN or Inf"),
    (np.where(np.arange(5)[:, None] == 3, np.inf, feats()), r"bad.npy: features: row 3 contains NaN or Inf"),
    (np.zeros((5, D), np.float16), r"bad.npy: features: no point has a feature"),
]


@pytest.mark.parametrize("arr,message", NPY_CASES, ids=[f"npy-{i}" for i in range(len(NPY_CASES))])
def test_bad_npy(tmp_path, region, arr, message):
    pth, _, _, _ = region
    with pytest.raises(LSMError, match=message):
        import_openscene([pth], features=[npy_case(tmp_path, arr)])


FUSED_CASES = [
    (dict(mask_full=F.MASK_FULL[:4]), r"bad.pt: mask_full: has 4 entries but scanA_0.pth has 5 points"),
    (dict(feat=feats()[:2]), r"bad.pt: feat: has 2 rows but mask_full marks 3 of 5 points"),
    (dict(feat=np.ones((3, D), np.int64)), r"bad.pt: feat: expected float16 \(M, D\), got int64"),
    (dict(mask_full=np.ones((5, 2), bool)), r"bad.pt: mask_full: expected bool \(N,\)"),
    (dict(feat=np.where(np.arange(3)[:, None] == 1, np.nan, feats(3)).astype(np.float16)),
     r"bad.pt: feat: row 1 contains NaN or Inf"),
    (dict(feat=np.zeros((3, D), np.float16)), r"bad.pt: feat: no point has a feature"),
]


@pytest.mark.parametrize("kw,message", FUSED_CASES, ids=[f"pt-{i}" for i in range(len(FUSED_CASES))])
def test_bad_fused(tmp_path, region, kw, message):
    pth, _, _, _ = region
    args = {"feat": feats(3), "mask_full": F.MASK_FULL, **kw}
    p = F.write_fused(tmp_path / "bad.pt", args["feat"], args["mask_full"])
    with pytest.raises(LSMError, match=message):
        import_openscene([pth], fused=[p])


def test_fused_missing_key(tmp_path, region):
    pth, _, _, _ = region
    p = tmp_path / "k.pt"
    torch.save({"feat": torch.zeros(3, D)}, p)
    with pytest.raises(LSMError, match=r"k.pt: expected a dict with 'feat' and 'mask_full', got \['feat'\]"):
        import_openscene([pth], fused=[p])


def test_argument_errors(tmp_path, region):
    pth, npy, pt, _ = region
    with pytest.raises(LSMError, match="exactly one kind of feature file"):
        import_openscene([pth], features=[npy], fused=[pt])
    with pytest.raises(LSMError, match="exactly one kind of feature file"):
        import_openscene([pth])
    with pytest.raises(LSMError, match="2 point clouds but 1 feature files"):
        import_openscene([pth, pth], features=[npy])
    with pytest.raises(LSMError, match="unknown label convention 'nyu'"):
        import_openscene([pth], features=[npy], labels="nyu")
    with pytest.raises(LSMError, match="cell_size: expected a positive cell size"):
        import_openscene([pth], features=[npy], cell_size=0)
    with pytest.raises(LSMError, match=r"missing.pth: no such file"):
        import_openscene([tmp_path / "missing.pth"], features=[npy])
    other = npy_case(tmp_path, np.ones((5, D + 1), np.float16))
    with pytest.raises(LSMError, match=r"different dimensions \[16, 17\]"):
        import_openscene([pth, pth], features=[npy, other])


# ---------------------------------------------------------------------------------------- CLI
def test_cli_subprocess_writes_readable_map(tmp_path, region):
    pth, _, pt, f = region
    out = tmp_path / "os.lsm.h5"
    lsm = Path(sys.executable).with_name("lsm")
    cmd = [str(lsm)] if lsm.exists() else [sys.executable, "-m", "app.cli"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    r = subprocess.run(cmd + ["import", "openscene", str(pth), "--fused", str(pt), "--encoder", "clip:ViT-L-14-336",
                              "-o", str(out)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "2 voxels" in r.stdout and "D=16" in r.stdout and "labels: 2 classes" in r.stdout
    m = read_map(out)
    np.testing.assert_array_equal(m.features, [mean16(f[[0, 1]]), f[3]])
    np.testing.assert_array_equal(m.labels, [1, 0])
    np.testing.assert_allclose(m.positions, ORIGIN + (np.array([A, C]) + 0.5) * F.CS, atol=1e-12)
    assert m.meta.encoder == "clip:ViT-L-14-336" and m.meta.extra["dropped_voxels_without_feature"] == 1


def test_cli_error_one_line(tmp_path, region, capsys):
    pth, npy, _, _ = region
    bad = F.write_pth(tmp_path / "bad.pth", labels=np.array([0, 77, 5, 255, 3]))
    out = tmp_path / "x.lsm.h5"
    assert main(["import", "openscene", str(bad), "--features", str(npy), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.pth" in err[0] and "labels" in err[0] and "77" in err[0]
    assert not out.exists()
    with pytest.raises(SystemExit) as e:
        main(["import", "openscene", "--help"])
    assert e.value.code == 0 and "--fused" in capsys.readouterr().out
