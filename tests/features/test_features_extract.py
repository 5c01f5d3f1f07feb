"""extract_features on small voxel tables generated here: field mapping, filtering, adjacency, bounds."""
import numpy as np
import pytest

from ftjax.features import ADJ_SOURCE_COLUMNS, FEATURE_COLUMNS, FeatureCloud, extract_features
from ftjax.features.adjacency import NEIGHBOUR_OFFSETS, neighbour_index, neighbour_mean, pack_keys


def make_table(n=300, box=(8, 8, 6), seed=0):
    rng = np.random.default_rng(seed)
    allk = np.stack(np.meshgrid(*[np.arange(b) for b in box], indexing="ij"), -1).reshape(-1, 3) - 3
    keys = allk[rng.choice(len(allk), size=n, replace=False)].astype(np.int32)
    count = rng.integers(0, 8, n).astype(np.uint32)
    occ = rng.uniform(-2, 3.511, n).astype(np.float32)
    occ[count == 0] = np.where(rng.random((count == 0).sum()) < 0.5, np.inf, -2.0)
    hit = np.minimum(count, rng.integers(0, 8, n)).astype(np.uint32)
    cov = rng.normal(0, 0.02, (n, 6)).astype(np.float32)
    cov[:, [0, 2, 5]] = np.abs(cov[:, [0, 2, 5]])
    sec = rng.integers(0, 3, n).astype(np.uint32)
    return {
        "key": keys, "mean_pos": (keys + rng.uniform(0, 1, (n, 3))) * 0.1,
        "occ": occ, "mean_coord": rng.integers(0, 2**31, n).astype(np.uint32), "count": count,
        "cov": cov, "imean": rng.uniform(0, 100, n).astype(np.float32),
        "icov": rng.uniform(0, 50, n).astype(np.float32), "hit": hit,
        "miss": rng.integers(0, 20, n).astype(np.uint32), "trav": rng.uniform(0, 5, n).astype(np.float32),
        "sec_m2": (rng.uniform(0, 1, n) * (sec > 0)).astype(np.float32),
        "sec_range_q": (rng.integers(1000, 6000, n) * (sec > 0)).astype(np.uint32), "sec_count": sec,
    }


def test_field_mapping_and_min_count():
    t = make_table()
    c = extract_features(t)
    sel = t["count"] >= 3
    assert isinstance(c, FeatureCloud) and c.names == FEATURE_COLUMNS and c.features.dtype == np.float32
    assert len(c) == sel.sum()
    np.testing.assert_array_equal(c.keys, t["key"][sel])
    np.testing.assert_array_equal(c.coords, t["mean_pos"][sel])
    np.testing.assert_array_equal(c.column("occupancy_log_probability"), t["occ"][sel])
    np.testing.assert_array_equal(c.column("covariance_yy_sqrt"), t["cov"][sel, 2])
    np.testing.assert_array_equal(c.column("covariance_xz_sqrt"), t["cov"][sel, 3])
    np.testing.assert_array_equal(c.column("hit_count"), t["hit"][sel].astype(np.float32))
    np.testing.assert_array_equal(c.column("secondary_sample_range_mean"),
                                  (t["sec_range_q"][sel] / 1000.0).astype(np.float32))
    for n in ("red", "green", "blue", "colour_count"):
        assert not c.column(n).any()
    assert np.isfinite(c.features).all()
    assert len(extract_features(t, min_count=0)) == len(t["count"])
    assert len(extract_features(t, min_count=5)) == (t["count"] >= 5).sum()


def test_nonfinite_zeroed_except_log_odds():
    t = make_table()
    c = extract_features(t, min_count=0)
    lo = c.column("occupancy_log_probability")
    assert np.isinf(lo).any()  # unobserved voxels keep +inf
    others = np.delete(c.features, c.index("occupancy_log_probability"), axis=1)
    assert np.isfinite(others).all()
    assert (c.column("occupancy_prob")[np.isinf(lo)] == 0).all()
    k = extract_features(t, min_count=0, nonfinite="keep")
    assert np.isnan(k.column("secondary_sample_range_std_dev")).any()  # 0/0 without secondary returns


def test_select_and_column_errors():
    c = extract_features(make_table())
    s = c.select(["hit_count", "mean_count"])
    assert s.names == ("hit_count", "mean_count")
    np.testing.assert_array_equal(s.features[:, 1], c.column("mean_count"))
    with pytest.raises(KeyError, match="not in this cloud"):
        c.column("nope")


def test_adjacency_equals_brute_force_mean():
    t = make_table(n=200)
    c = extract_features(t, adjacency=True)
    base = c.select(ADJ_SOURCE_COLUMNS).features.astype(np.float64)
    adj = c.select([f"adj_{n}" for n in ADJ_SOURCE_COLUMNS]).features
    where = {tuple(k): i for i, k in enumerate(c.keys)}
    for i, k in enumerate(c.keys):
        nb = [where[tuple(k + d)] for d in NEIGHBOUR_OFFSETS if tuple(k + d) in where]
        want = base[nb].mean(0) if nb else np.zeros(base.shape[1])
        np.testing.assert_allclose(adj[i], want.astype(np.float32), rtol=1e-6, atol=1e-6)


def test_neighbour_index_properties():
    rng = np.random.default_rng(3)
    keys = np.unique(rng.integers(-5, 5, (150, 3)), axis=0)
    nb = neighbour_index(keys)
    for i in range(len(keys)):
        for j, d in enumerate(NEIGHBOUR_OFFSETS):
            hit = np.flatnonzero((keys == keys[i] + d).all(1))
            assert nb[i, j] == (hit[0] if len(hit) else -1)
    with pytest.raises(ValueError, match="not unique"):
        neighbour_index(np.zeros((2, 3), int))
    with pytest.raises(ValueError, match="must lie in"):
        pack_keys(np.array([[2**20, 0, 0]]))
    m, n = neighbour_mean(np.ones((1, 2)), np.zeros((1, 3), int))
    assert n[0] == 0 and not m.any()


def test_bounds_crop_on_mean_position():
    t = make_table()
    b = [0.0, 0.0, -1.0, 0.3, 0.3, 1.0]
    c = extract_features(t, bounds=b)
    full = extract_features(t)
    inside = np.all((full.coords >= b[:3]) & (full.coords <= b[3:]), axis=1)
    assert 0 < len(c) == inside.sum()
    np.testing.assert_array_equal(c.features, full.features[inside])


def test_adjacency_semantics_agree_with_real_legacy_export(shared):
    """ForestTrav's own adj_* export: on interior voxels of the real GT crop, the mean over the file's
    26-neighbours reproduces adj_mean_count/adj_hit_count for 83% of voxels (the rest have neighbours that
    were exported without labels, so they are not in the file). Wrong semantics (self included, /26, 6- or
    18-neighbourhoods) match almost none."""
    from ftjax.io.foresttrav_csv import read_columns
    c = read_columns(shared("data", "foresttrav_samples", "legacy_gt_map_crop.csv"), canonical_names=True)
    k = np.floor_divide(np.stack([c["x"], c["y"], c["z"]], 1), 0.1).astype(np.int64)
    lo, hi = k.min(0), k.max(0)
    interior = np.all((k > lo + 1) & (k < hi - 1), axis=1)
    m, n = neighbour_mean(np.stack([c["mean_count"], c["hit_count"]], 1), k)
    for j, name in enumerate(("adj_mean_count", "adj_hit_count")):
        ok = np.isclose(m[:, j], c[name], rtol=1e-4)
        assert ok[interior].mean() > 0.8, name
    wrong = (m[:, 0] * n + c["mean_count"]) / (n + 1)  # self included
    assert np.isclose(wrong, c["adj_mean_count"], rtol=1e-4)[interior].mean() < 0.1
