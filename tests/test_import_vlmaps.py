"""VLMaps importer on tiny files built here (docs/inputs.md §1-2, §4), and `lsm import vlmaps`."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from app.cli import main
from backend.errors import LSMError
from backend.io import read_map
from backend.io.importers.vlmaps import import_vlmaps, label_role

try:
    from tests import _files as F
except ImportError:  # tests/ on sys.path instead of the repo root
    import _files as F

CS = 0.05


def upstream(tmp_path, **changes):
    """Write an upstream ``<scene>/vlmap/vlmaps.h5df``; ``changes`` replace (or, with None, drop) datasets."""
    a = F.vlmaps_arrays()
    return F.write_h5(tmp_path / "scene7" / "vlmap" / "vlmaps.h5df", {**a, **changes}), a


def expected_positions(cells: np.ndarray, gs: int = F.GS) -> np.ndarray:
    """docs/inputs.md §1: x = (gs/2 - row + 0.5) cs, y = (gs/2 - col + 0.5) cs, z = (h + 0.5) cs."""
    return np.stack([(gs / 2 - cells[:, 0] + 0.5) * CS, (gs / 2 - cells[:, 1] + 0.5) * CS,
                     (cells[:, 2] + 0.5) * CS], axis=1)


# ---------------------------------------------------------------------------------------- good files
def test_upstream_positions_features_rgb_weights(tmp_path):
    path, a = upstream(tmp_path)
    m = import_vlmaps(path)
    assert m.n == 3 and m.dim == 512
    np.testing.assert_allclose(m.positions, expected_positions(F.CELLS), atol=1e-12)
    np.testing.assert_array_equal(m.features, a["grid_feat"])  # float32, exactly as stored, not normalised
    assert m.features.dtype == np.float32
    np.testing.assert_allclose(m.norms, 14.3 * F.ALPHAS, rtol=1e-5)
    np.testing.assert_array_equal(m.rgb, a["grid_rgb"])
    np.testing.assert_array_equal(m.weights, a["weight"])
    assert m.cell_size == CS and m.labels is None and m.instances is None
    assert m.meta.scene == "scene7" and m.meta.method == "vlmaps" and m.meta.encoder == "clip:ViT-B-32"
    assert m.meta.extra["variant"] == "upstream" and m.meta.extra["grid_pos_shifted"] is False
    assert "mapped_iter_list" in m.meta.extra["ignored_datasets"]


def test_right_handed_axes(tmp_path):
    """Moving +1 row is moving -x, +1 col is -y, +1 h is +z."""
    cells = np.array([[4, 4, 0], [3, 4, 0], [4, 3, 0], [4, 4, 1]], dtype=np.int32)
    a = F.vlmaps_arrays(cells=cells)
    m = import_vlmaps(F.write_h5(tmp_path / "v.h5df", a))
    d = m.positions - m.positions[0]
    np.testing.assert_allclose(d[1:], [[CS, 0, 0], [0, CS, 0], [0, 0, CS]], atol=1e-12)


def test_options_and_without_rgb_and_float_rgb(tmp_path):
    path, _ = upstream(tmp_path, grid_rgb=None)
    m = import_vlmaps(path, cell_size=0.1, encoder="hf-clip:/x", method="vlmaps-lseg", scene="house")
    assert m.rgb is None and m.cell_size == 0.1 and m.meta.encoder == "hf-clip:/x"
    assert (m.meta.method, m.meta.scene) == ("vlmaps-lseg", "house")
    np.testing.assert_allclose(m.positions[:, 2], (F.CELLS[:, 2] + 0.5) * 0.1)
    rgbf = np.array([[0.4, 10.6, 254.9], [0, 1, 2], [3, 4, 5]], dtype=np.float32)
    m = import_vlmaps(F.write_h5(tmp_path / "f.h5df", {**F.vlmaps_arrays(), "grid_rgb": rgbf,
                                                       "weight": np.ones(3, np.float64)}))
    np.testing.assert_array_equal(m.rgb[0], [0, 11, 255])
    assert m.weights.dtype == np.float32


def test_openseg_dimension_gets_the_vit_l_encoder(tmp_path):
    m = import_vlmaps(F.write_h5(tmp_path / "vlmaps-openseg.h5df", F.vlmaps_arrays(d=768)))
    assert m.dim == 768 and m.meta.encoder == "clip:ViT-L-14-336"


def test_camera_variant(tmp_path):
    cells = np.array([[0, 0, 0], [3, 1, 2], [1, 2, 0]], dtype=np.int32)
    a = F.vlmaps_arrays(cells=cells, gs=4, vh=3)
    pmin = np.array([-1.25, 0.5, 2.0])
    a.update(pcd_min=pmin, pcd_max=pmin + 0.3, cs=np.float64(0.1))
    path = F.write_h5(tmp_path / "room" / "vlmap_cam" / "vlmaps_cam.h5df", a)
    m = import_vlmaps(path)
    assert m.cell_size == 0.1 and m.meta.extra["variant"] == "camera" and m.meta.scene == "room"
    np.testing.assert_allclose(m.positions, pmin + cells * 0.1, atol=1e-12)  # centre = pcd_min + index * cs
    assert import_vlmaps(path, cell_size=0.1).cell_size == 0.1
    with pytest.raises(LSMError, match=r"vlmaps_cam.h5df: dataset 'cs': .*0.1 m .*0.05 m"):
        import_vlmaps(path, cell_size=0.05)
    del a["cs"]
    with pytest.raises(LSMError, match=r"dataset 'cs': missing; the camera variant needs"):
        import_vlmaps(F.write_h5(tmp_path / "partial.h5df", a))


def test_paper_pair_gt_from_instances_file(tmp_path):
    f, g, a = F.paper_pair(tmp_path / "house1")
    m = import_vlmaps(f, g)
    np.testing.assert_allclose(m.positions, expected_positions(F.CELLS), atol=1e-12)
    np.testing.assert_array_equal(m.labels, [3, 10, 41])
    np.testing.assert_array_equal(m.instances, [7, -1, 2])
    np.testing.assert_array_equal(m.features, a["grid_feat"])
    assert m.meta.extra["labels_from"] == "vlmaps-lseg-instances.h5df"
    assert m.meta.scene == "house1" and len(m.meta.sources) == 2


def test_base_file_alone_gives_gt_labels_and_ignores_placeholder_instances(tmp_path):
    f, _, _ = F.paper_pair(tmp_path)
    m = import_vlmaps(f)
    np.testing.assert_array_equal(m.labels, [3, 10, 41])
    assert m.instances is None  # the (gs*gs, 1) placeholder is not per voxel
    assert "grid_region" in m.meta.extra["ignored_datasets"]


def test_shifted_instances_file_alone_recovers_positions(tmp_path):
    _, g, _ = F.paper_pair(tmp_path)
    m = import_vlmaps(g)
    assert m.meta.extra["grid_pos_shifted"] is True
    np.testing.assert_allclose(m.positions, expected_positions(F.CELLS), atol=1e-12)
    np.testing.assert_array_equal(m.instances, [7, -1, 2])


def test_gt_rows_in_another_order_are_matched_by_cell(tmp_path):
    a = F.vlmaps_arrays()
    f = F.write_h5(tmp_path / "vlmaps-lseg.h5df", a)
    order = [2, 0, 1]
    cells = F.CELLS[order]
    occ = np.full((F.GS, F.GS, F.VH), -1, np.int32)
    occ[tuple(cells.T)] = np.arange(3)
    gt = {**a, "grid_feat": a["grid_feat"][order], "grid_pos": cells - cells.min(0), "occupied_ids": occ,
          "grid_semantic": np.array([[5], [1], [2]], np.uint8)}  # for rows 2, 0, 1 of the feature file
    m = import_vlmaps(f, F.write_h5(tmp_path / "vlmaps-lseg-postprocessed.h5df", gt))
    np.testing.assert_array_equal(m.labels, [1, 2, 5])


def test_prediction_files_never_give_ground_truth(tmp_path):
    a = F.vlmaps_arrays()
    pred = F.write_h5(tmp_path / "vlmaps-lseg-predicted-postprocessed.h5df",
                      {**a, "grid_semantic": np.ones((3, 1), np.uint8)})
    m = import_vlmaps(pred)
    assert m.labels is None and any("grid_semantic" in n for n in m.meta.extra["notes"])
    base = F.write_h5(tmp_path / "vlmaps-lseg.h5df", a)
    for name in ("vlmaps-lseg-predicted.h5df", "vlmaps-lseg-vlmaps-instances.h5df"):
        gt = F.write_h5(tmp_path / name, {**a, "grid_semantic": np.ones((3, 1), np.uint8)})
        with pytest.raises(LSMError, match=rf"{name}: grid_semantic: holds predictions, not ground truth"):
            import_vlmaps(base, gt)


def test_label_role():
    assert label_role("a/vlmaps-lseg.h5df") == "truth"
    assert label_role("vlmaps-openseg-postprocessed.h5df") == "truth"
    assert label_role("vlmaps-lseg-instances.h5df") == "truth"
    assert label_role("vlmaps-lseg-predicted.h5df") == "prediction"
    assert label_role("vlmaps-lseg-predicted-postprocessed.h5df") == "prediction"
    assert label_role("vlmaps-lseg-vlmaps-instances.h5df") == "prediction"
    assert label_role("vlmaps-lseg-our-instances.h5df") == "unknown"
    assert label_role("whatever.h5df") == "unknown"


def test_a_few_zero_rows_are_accepted(tmp_path):
    feat = F.vlmaps_arrays()["grid_feat"].copy()
    feat[1] = 0
    path, _ = upstream(tmp_path, grid_feat=feat)
    assert import_vlmaps(path).n_zero_features == 1


def test_progress_is_reported_and_can_cancel(tmp_path):
    path, _ = upstream(tmp_path)
    seen = []
    import_vlmaps(path, progress=lambda f, msg: seen.append(f))
    assert seen[0] == 0.0 and seen[-1] == 1.0 and seen == sorted(seen)
    with pytest.raises(LSMError, match="cancelled"):
        import_vlmaps(path, progress=lambda f, msg: False)


# ---------------------------------------------------------------------------------------- bad files
BAD = [
    ("grid_feat", np.ones((3, 512), np.int64), r"dataset 'grid_feat': expected float32 \(N, D\), got int64"),
    ("grid_feat", np.ones(512, np.float32), r"dataset 'grid_feat': expected float32 \(N, D\), got float32 \(512,\)"),
    ("grid_feat", None, r"dataset 'grid_feat': missing"),
    ("grid_pos", F.CELLS[:2], r"dataset 'grid_pos': expected int32 \(N=3, 3\)"),
    ("grid_pos", F.CELLS.astype(np.float32), r"dataset 'grid_pos': expected int32 .* got float32"),
    ("grid_pos", F.CELLS[[1, 0, 2]], r"dataset 'grid_pos': disagrees with occupied_ids: row 0"),
    ("weight", np.ones(4, np.float32), r"dataset 'weight': expected float32 \(N=3,\), got float32 \(4,\)"),
    ("grid_rgb", np.ones((3, 4), np.uint8), r"dataset 'grid_rgb': expected uint8 \(N=3, 3\)"),
    ("occupied_ids", None, r"dataset 'occupied_ids': missing"),
    ("occupied_ids", np.full((10, 10, 4), -1, np.int32), r"dataset 'occupied_ids': 3 of the N = 3 rows have no cell"),
    ("grid_semantic", np.array([[1], [50], [2]], np.uint8),
     r"dataset 'grid_semantic': values must be mpcat40 ids 0..41, found \[50\]"),
    ("grid_semantic", np.ones((2, 1), np.uint8), r"dataset 'grid_semantic': expected uint8 \(N=3, 1\)"),
]


@pytest.mark.parametrize("name,value,message", BAD, ids=[f"{b[0]}-{i}" for i, b in enumerate(BAD)])
def test_bad_dataset(tmp_path, name, value, message):
    path, _ = upstream(tmp_path, **{name: value})
    with pytest.raises(LSMError, match=r"vlmaps.h5df: " + message):
        import_vlmaps(path)


def test_occupied_ids_out_of_range_and_duplicated(tmp_path):
    occ = F.vlmaps_arrays()["occupied_ids"].copy()
    occ[0, 0, 0] = 9
    with pytest.raises(LSMError, match=r"dataset 'occupied_ids': refers to row 9 but grid_feat has N = 3"):
        import_vlmaps(upstream(tmp_path, occupied_ids=occ)[0])
    occ[0, 0, 0] = 1
    with pytest.raises(LSMError, match=r"dataset 'occupied_ids': row 1 appears in 2 cells"):
        import_vlmaps(upstream(tmp_path, occupied_ids=occ)[0])


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_features(tmp_path, value):
    feat = F.vlmaps_arrays()["grid_feat"].copy()
    feat[1, 7] = value
    with pytest.raises(LSMError, match=r"vlmaps.h5df: dataset 'grid_feat': row 1 contains NaN or Inf"):
        import_vlmaps(upstream(tmp_path, grid_feat=feat)[0])


def test_all_zero_features_refused(tmp_path):
    with pytest.raises(LSMError, match=r"vlmaps.h5df: dataset 'grid_feat': every feature vector is zero"):
        import_vlmaps(upstream(tmp_path, grid_feat=np.zeros((3, 512), np.float32))[0])


def test_truncated_and_missing_and_not_hdf5(tmp_path):
    path, _ = upstream(tmp_path)
    F.truncate(path, 0.5)
    with pytest.raises(LSMError, match=r"vlmaps.h5df: .*(truncated or corrupt)"):
        import_vlmaps(path)
    with pytest.raises(LSMError, match=r"nope.h5df: no such file"):
        import_vlmaps(tmp_path / "nope.h5df")
    junk = tmp_path / "junk.h5df"
    junk.write_bytes(b"not hdf5 at all" * 10)
    with pytest.raises(LSMError, match=r"junk.h5df: not a readable HDF5 file"):
        import_vlmaps(junk)


def test_group_instead_of_dataset(tmp_path):
    path, _ = upstream(tmp_path, grid_pos=None)
    with h5py.File(path, "a") as h:
        h.create_group("grid_pos")
    with pytest.raises(LSMError, match=r"dataset 'grid_pos': is a group"):
        import_vlmaps(path)


def test_gt_file_must_match(tmp_path):
    f, g, a = F.paper_pair(tmp_path)
    cells = np.array([[2, 3, 1], [5, 5, 0]], dtype=np.int32)
    small = {**F.vlmaps_arrays(cells=cells), "grid_semantic": np.ones((2, 1), np.uint8)}
    other = F.write_h5(tmp_path / "two" / "vlmaps-lseg-instances.h5df", small)
    with pytest.raises(LSMError, match=r"vlmaps-lseg.h5df and vlmaps-lseg-instances.h5df have different numbers "
                                       r"of voxels \(3 vs 2\)"):
        import_vlmaps(f, other)
    moved = np.array([[2, 3, 1], [5, 5, 0], [7, 2, 3]], dtype=np.int32)
    third = {**F.vlmaps_arrays(cells=moved), "grid_semantic": np.ones((3, 1), np.uint8)}
    other = F.write_h5(tmp_path / "moved" / "vlmaps-lseg-instances.h5df", third)
    with pytest.raises(LSMError, match=r"1 voxels of vlmaps-lseg.h5df are not in vlmaps-lseg-instances.h5df "
                                       r"\(first: cell \[7, 1, 3\]\)"):
        import_vlmaps(f, other)
    nosem = F.write_h5(tmp_path / "n" / "vlmaps-lseg-instances.h5df", a)
    with pytest.raises(LSMError, match=r"vlmaps-lseg-instances.h5df: dataset 'grid_semantic': missing"):
        import_vlmaps(f, nosem)


def test_bad_cell_size(tmp_path):
    with pytest.raises(LSMError, match="cell_size: expected a positive cell size"):
        import_vlmaps(upstream(tmp_path)[0], cell_size=-1)


# ---------------------------------------------------------------------------------------- CLI
def test_cli_import_writes_a_readable_map(tmp_path, capsys):
    f, g, a = F.paper_pair(tmp_path / "h")
    out = tmp_path / "out.lsm.h5"
    assert main(["import", "vlmaps", str(f), "--gt", str(g), "--scene", "h9", "-o", str(out)]) == 0
    line = capsys.readouterr().out.strip()
    assert "3 voxels" in line and "D=512" in line and "labels: 3 classes" in line
    m = read_map(out)
    np.testing.assert_array_equal(m.features, a["grid_feat"])
    np.testing.assert_array_equal(m.labels, [3, 10, 41])
    np.testing.assert_array_equal(m.instances, [7, -1, 2])
    np.testing.assert_allclose(m.positions, expected_positions(F.CELLS), atol=1e-12)
    assert m.meta.scene == "h9" and m.meta.encoder == "clip:ViT-B-32"


def test_cli_errors_are_one_line_exit_2(tmp_path, capsys):
    path, _ = upstream(tmp_path, grid_feat=np.ones((3, 512), np.int64))
    out = tmp_path / "out.lsm.h5"
    assert main(["import", "vlmaps", str(path), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "vlmaps.h5df" in err[0] and "grid_feat" in err[0] and "float32" in err[0]
    assert not out.exists() and not list(tmp_path.glob(".out*"))
    good, _ = upstream(tmp_path / "g")
    assert main(["import", "vlmaps", str(good), "-o", str(tmp_path / "out.h5")]) == 2
    assert "ending in .lsm.h5" in capsys.readouterr().err


def test_cli_help(capsys):
    for argv in (["import", "--help"], ["import", "vlmaps", "--help"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 0
    assert "--gt" in capsys.readouterr().out


def test_import_subcommands_are_generated_from_the_registry(tmp_path, monkeypatch, capsys):
    """A new format is one registered Importer: `lsm import <name>` exists with its parameters as flags."""
    from app.cli import build_parser
    from backend.io.importers import IMPORTERS, Importer, Param
    from backend.latent_map import LatentMap, MapMeta

    for imp in IMPORTERS.values():  # the shipped formats: every parameter arrives under its keyword
        argv = ["import", imp.name] + ["x" for p in imp.params if p.positional]
        groups = {p.group: p for p in imp.params if p.group}  # one alternative of each group
        argv += [a for p in groups.values() for a in (p.flags[0], "y")] + ["-o", "o.lsm.h5"]
        args = build_parser().parse_args(argv)
        assert args.format == imp.name and {p.name for p in imp.params} <= set(vars(args))
        assert all(getattr(args, p.name) == p.default for p in imp.params if not p.positional and not p.group)
    calls = []

    def import_grid(path, *, size: float = 1.0, method: str = "grid", progress=None):
        calls.append((path, size, method))
        progress(0.5, "half")
        idx = np.stack(np.unravel_index(np.arange(8), (2, 2, 2)), 1)
        return LatentMap(idx, np.eye(8, 4, dtype=np.float32) + 1, size, meta=MapMeta(method=method, encoder="x"))

    grid = Importer(name="grid", title="Grid", function=import_grid, help="a test grid", description="Test.",
                    params=(Param("path", "path", "input", metavar="IN"),
                            Param("size", "float", "cell size", flags=("--size",), default=1.0),
                            Param("method", "choice", "method", flags=("--method",), default="grid",
                                  choices=("grid", "other"))))
    monkeypatch.setitem(IMPORTERS, "grid", grid)
    out = tmp_path / "g.lsm.h5"
    assert main(["import", "grid", "in.txt", "--size", "0.25", "--method", "other", "-o", str(out)]) == 0
    assert calls == [("in.txt", 0.25, "other")]
    m = read_map(out)
    assert m.n == 8 and m.cell_size == 0.25 and m.meta.method == "other"
    assert "wrote" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["import", "grid", "in.txt", "--method", "nope", "-o", str(out)])
    assert "invalid choice: 'nope'" in capsys.readouterr().err
