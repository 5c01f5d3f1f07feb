"""Features of a map built from ../shared/data/ohm_golden/rays.txt (parameter set A) vs OHM's own layers.

Parameter set A: ohmpop defaults (hit 0.9, miss 0.45, clamp [-2, 3.511]), res 0.1, rays clipped to 5 m,
exclude-origin on every ray. The map comes from the sequential OHM reading ../shared/reference/ohm_ref.py (the
oracle, bit-exact with OHM) and, once the mapping core is in the tree, from ftjax.mapping itself.
"""
from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest

from ftjax.features import FEATURE_SETS, extract_features

# ohm_mr column -> golden_A_defaults.csv column (OHM layer)
OHM_MR_TO_GOLDEN = {
    "secondary_sample_count": "sec_count", "hit_count": "hit", "miss_count": "miss", "mean_count": "mean_count",
    "occupancy_log_probability": "occ", "intensity_mean": "int_mean", "intensity_covariance": "int_cov",
    "covariance_xx_sqrt": "c0", "covariance_xy_sqrt": "c1", "covariance_xz_sqrt": "c3",
    "covariance_yy_sqrt": "c2", "covariance_yz_sqrt": "c4", "covariance_zz_sqrt": "c5",
}


def _load_ref(shared):
    path = shared("reference", "ohm_ref.py")
    spec = importlib.util.spec_from_file_location("ohm_ref_for_features", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _golden(shared):
    path = shared("data", "ohm_golden", "golden_A_defaults.csv")
    names = open(path).readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.float64)
    return {n: data[:, j] for j, n in enumerate(names)}


def _oracle_table(ref, vox, P):
    keys = np.array(list(vox), dtype=np.int32)
    vs = list(vox.values())
    mean_pos = np.array([ref.voxel_centre(k, P) + ref.sub_voxel_decode(v["coord"], P.res) for k, v in vox.items()])
    return {
        "key": keys, "mean_pos": mean_pos,
        "occ": np.array([v["occ"] for v in vs], np.float32),
        "mean_coord": np.array([v["coord"] for v in vs], np.uint32),
        "count": np.array([v["count"] for v in vs], np.uint32),
        "cov": np.array([v["S"] for v in vs], np.float32),
        "imean": np.array([v["imean"] for v in vs], np.float32),
        "icov": np.array([v["icov"] for v in vs], np.float32),
        "hit": np.array([v["hit"] for v in vs], np.uint32),
        "miss": np.array([v["miss"] for v in vs], np.uint32),
        "trav": np.array([v["trav"] for v in vs], np.float32),
        "sec_m2": np.array([v["m2"] for v in vs], np.float32),
        "sec_range_q": np.array([v["rq"] for v in vs], np.uint32),
        "sec_count": np.array([v["scount"] for v in vs], np.uint32),
    }


@pytest.fixture(scope="module")
def oracle_table(shared):
    ref = _load_ref(shared)
    r = np.loadtxt(shared("data", "ohm_golden", "rays.txt"))
    rays = np.empty((2 * len(r), 3))
    rays[0::2], rays[1::2] = r[:, :3], r[:, 3:6]
    P = ref.Params(ray_length_max=5.0, exclude_origin=True)
    vox = ref.integrate_rays(rays, r[:, 6].astype(np.float32), r[:, 7].astype(int), P)
    return _oracle_table(ref, vox, P)


def _check_against_golden(table, golden, min_count):
    cloud = extract_features(table, min_count=min_count)
    gkeys = np.stack([golden["gx"], golden["gy"], golden["gz"]], 1).astype(np.int64)
    gsel = golden["mean_count"] >= min_count
    ours = {tuple(k): i for i, k in enumerate(cloud.keys.astype(np.int64))}
    theirs = {tuple(k): i for i, k in enumerate(gkeys[gsel])}
    # OHM's iterator skips two voxels touched only by secondary returns (spec/mapping.md §7.2); they have
    # mean count 0, so for min_count >= 1 the voxel sets must agree exactly.
    extra = set(ours) - set(theirs)
    assert set(theirs) <= set(ours)
    if min_count >= 1:
        assert not extra
    else:
        assert len(extra) <= 2
        for k in extra:
            assert cloud.column("mean_count")[ours[k]] == 0
    idx = np.array([ours[k] for k in theirs])
    g = {n: c[gsel] for n, c in golden.items()}
    x = cloud.take(idx).select(FEATURE_SETS["ohm_mr"])
    for name, gcol in OHM_MR_TO_GOLDEN.items():
        # golden values are %.9g prints of float32 layers, so float32 equality is exact equality
        np.testing.assert_array_equal(x.column(name), g[gcol].astype(np.float32), err_msg=name)
    np.testing.assert_allclose(cloud.take(idx).coords, np.stack([g["mx"], g["my"], g["mz"]], 1), rtol=0,
                               atol=1e-7)
    return len(idx)


@pytest.mark.parametrize("min_count", [3, 0])
def test_ohm_mr_equals_golden_layers_oracle_map(oracle_table, shared, min_count):
    n = _check_against_golden(oracle_table, _golden(shared), min_count)
    assert n > (200 if min_count == 3 else 30000)


@pytest.mark.heavy  # ordering="exact" over 5243 rays: ~85 s on a 2-core CPU
def test_ohm_mr_equals_golden_layers_ftjax_map(shared):
    try:
        from ftjax.io.rays_txt import read_rays_txt
        from ftjax.mapping import MapParams, integrate, new_map, voxel_table
    except ImportError as e:
        pytest.skip(f"ftjax.mapping's integrate/voxel_table API is not in this tree yet ({e})")
    rays = read_rays_txt(shared("data", "ohm_golden", "rays.txt")).rays
    # parameter set A = MapParams defaults (ohmpop's) + 5 m clipping + exclude-origin
    m = integrate(new_map(MapParams(ray_length_max=5.0, exclude_origin=True)), rays, ordering="exact")
    _check_against_golden(voxel_table(m), _golden(shared), 3)
