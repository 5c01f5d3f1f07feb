"""ForestTrav dataset CSV I/O: released format, legacy class files, scene folders, errors."""
import numpy as np
import pytest

from ftjax.errors import InputError
from ftjax.features import FEATURE_COLUMNS, RELEASED_COLUMNS, FeatureCloud, feature_set
from ftjax.features import derived
from ftjax.io import foresttrav_csv as fcsv


def _cloud(v=50, seed=0):
    rng = np.random.default_rng(seed)
    coords = rng.uniform(-5, 5, (v, 3))
    feats = rng.normal(size=(v, len(FEATURE_COLUMNS))).astype(np.float32)
    feats[:, 0] = rng.integers(3, 900, v)  # mean_count: integers
    return FeatureCloud(coords=coords, keys=fcsv.voxel_keys(coords, 0.1), features=feats, names=FEATURE_COLUMNS)


def test_sample_read_write_read_is_lossless(shared, tmp_path):
    p = shared("data", "foresttrav_samples", "lfe_hl_subsample.csv")
    a = fcsv.read_columns(p)
    assert tuple(a) == RELEASED_COLUMNS and len(a["x"]) == 426
    fcsv.write_columns(tmp_path / "rt.csv", a)
    b = fcsv.read_columns(tmp_path / "rt.csv")
    assert list(a) == list(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # the text differs only in exponent case (1.0E-05 vs 1.0e-05)
    orig = open(p).read().lower().splitlines()
    new = open(tmp_path / "rt.csv").read().splitlines()
    assert orig == new


def test_sample_as_labelled_scene(shared, tmp_path):
    p = shared("data", "foresttrav_samples", "lfe_hl_subsample.csv")
    s = fcsv.read_scene_csv(p, features=feature_set("ohm_mr"))
    assert s.cloud.names == feature_set("ohm_mr") and s.cloud.features.shape == (426, 13)
    assert np.bincount(s.label).tolist() == [15, 411] and not s.label_obs.any()
    assert set(np.unique(s.label_prob)) == {np.float32(0.3), np.float32(0.6)}
    np.testing.assert_array_equal(s.cloud.keys, np.floor_divide(s.cloud.coords, 0.1).astype(np.int32))
    full = fcsv.read_scene_csv(p)
    assert full.cloud.names == FEATURE_COLUMNS
    c = full.cloud
    # recomputed derived columns match the stored ones
    np.testing.assert_allclose(derived.occupancy_prob(c.column("occupancy_log_probability")),
                               c.column("occupancy_prob"), rtol=3e-7)
    np.testing.assert_allclose(derived.permeability(c.column("hit_count"), c.column("miss_count")),
                               c.column("permeability"), rtol=1e-6)
    np.testing.assert_array_equal(derived.occupancy(c.column("occupancy_prob")), c.column("occupancy"))
    # scene write -> read keeps the float32 features and labels exactly, in the 34-column schema
    out = fcsv.write_scene_csv(tmp_path / "9_scene.csv", full)
    assert tuple(open(out).readline().strip().split(",")) == RELEASED_COLUMNS
    back = fcsv.read_scene_csv(out)
    np.testing.assert_array_equal(back.cloud.features, c.features)
    np.testing.assert_array_equal(back.cloud.coords, c.coords)
    np.testing.assert_array_equal(back.label, full.label)
    np.testing.assert_array_equal(back.label_prob, full.label_prob)


def test_cloud_roundtrip_float32_exact_and_nonfinite(tmp_path):
    c = _cloud()
    f = c.features.copy()
    f[0, 3] = np.nan
    f[1, 4] = np.inf
    c = FeatureCloud(c.coords, c.keys, f, c.names)
    p = fcsv.write_cloud_csv(tmp_path / "c.csv", c)
    s = fcsv.read_scene_csv(p, require_labels=False)
    assert s.cloud.names == FEATURE_COLUMNS
    want = np.where(np.isfinite(f), f, 0)
    np.testing.assert_array_equal(s.cloud.features, want)
    np.testing.assert_array_equal(s.cloud.coords, c.coords)
    assert (s.label == -1).all() and (s.label_prob == -1).all()
    fcsv.write_cloud_csv(tmp_path / "k.csv", c, nonfinite="keep")
    k = fcsv.read_scene_csv(tmp_path / "k.csv", require_labels=False).cloud
    assert np.isnan(k.features[0, 3]) and np.isinf(k.features[1, 4])


def test_write_subset_of_columns(tmp_path):
    c = _cloud()
    names = list(feature_set("ohm_mr"))
    p = fcsv.write_cloud_csv(tmp_path / "s.csv", c, names=names)
    assert open(p).readline().strip().split(",") == ["x", "y", "z"] + names


def test_extra_and_missing_columns(tmp_path):
    p = tmp_path / "e.csv"
    p.write_text("z,y,x,foo,mean_count\n1,2,3,4,5\n6,7,8,9,10\n")
    cols = fcsv.read_columns(p)
    assert list(cols) == ["z", "y", "x", "foo", "mean_count"]
    s = fcsv.read_scene_csv(p, features=["mean_count"], require_labels=False)
    np.testing.assert_array_equal(s.cloud.coords[:, 0], [3, 8])
    assert list(s.extra) == ["foo"]
    with pytest.raises(InputError, match=r"e\.csv.*missing column\(s\) \['hit_count'\]"):
        fcsv.read_scene_csv(p, features=["hit_count"], require_labels=False)
    with pytest.raises(InputError, match="missing label column"):
        fcsv.read_scene_csv(p)


@pytest.mark.parametrize("text,match", [
    ("x,y\n1,2\n", r"missing column\(s\) \['z'\]"),
    ("x,y,z\n1,2,3\n4,5\n", "numeric"),
    ("x,y,z\n1,abc,3\n", "abc"),
    ("x,y,x\n1,2,3\n", "duplicate"),
    ("", "empty header"),
    ("x,y,z,label\n1,2,3,2\n", "TeLabels"),
])
def test_clear_errors(tmp_path, text, match):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as e:
        fcsv.read_scene_csv(p, require_labels=False)
    assert "bad.csv" in str(e.value)


def test_missing_file_and_atomic_write(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        fcsv.read_columns(tmp_path / "nope.csv")
    with pytest.raises(InputError, match="different lengths"):
        fcsv.write_columns(tmp_path / "w.csv", {"x": np.zeros(2), "y": np.zeros(3)})
    assert list(tmp_path.iterdir()) == []


def test_legacy_names_and_dataset_folder(shared, tmp_path):
    g = fcsv.read_columns(shared("data", "foresttrav_samples", "legacy_gt_map_crop.csv"), canonical_names=True)
    for n in ("mean_count", "label_prob", "red", "covariance_xz_sqrt", "adj_covariance_xx_sqrt", "adj_mean_count"):
        assert n in g, n
    assert len(g["x"]) == 2032
    # build a legacy folder from the crop: TeLabel 1 (collision) -> class 1 file, 2/3 by label_prob -> class 2
    names = list(g)
    te = g["label"]
    is_nte = g["label_prob"] < 0.5
    d = tmp_path / "legacy"
    for fname, m in (("semantic_cloud_class_1.csv", is_nte), ("semantic_cloud_class_2.csv", ~is_nte)):
        fcsv.write_columns(d / fname, {n: g[n][m] for n in names})
    s = fcsv.read_legacy_dataset(d, features=["mean_count", "intensity_mean"])
    assert len(s.cloud) == 2032
    assert (s.label == 0).sum() == is_nte.sum()
    np.testing.assert_array_equal(np.sort(s.extra["te_label"]), np.sort(te))
    assert s.label_obs.sum() == np.isin(te, (1, 2)).sum()
    with pytest.raises(InputError, match="semantic_cloud_class_2.csv"):
        (d / "semantic_cloud_class_2.csv").unlink()
        fcsv.read_legacy_dataset(d)


def test_scene_folder_layout(tmp_path):
    root = tmp_path / "lfe_hl_v0.1"
    c = _cloud(10)
    for sid in (9, 1, 12):
        fcsv.write_cloud_csv(fcsv.scene_path(root, sid, None if sid in fcsv.SCENES else "2030_01_01_00_00_00Z"),
                             c)
    (root / "notes.txt").write_text("x")
    found = fcsv.scene_files(root)
    assert [(i, t) for i, t, _ in found] == [(1, "2021_12_14_00_02_12Z"), (9, "2022_02_14_23_47_33Z"),
                                           (12, "2030_01_01_00_00_00Z")]
    assert found[1][2].name == "9_2022_02_14_23_47_33Z.csv"
    with pytest.raises(InputError, match="not a ForestTrav scene"):
        fcsv.scene_path(root, 42)
