"""The feature-set registry reproduces ForestTrav's generate_feature_set_from_key lists (spec/learning.md §2)."""
import pytest

from ftjax.features import (ADJ_SOURCE_COLUMNS, FEATURE_COLUMNS, FEATURE_SETS, RELEASED_COLUMNS, feature_set,
                            resolve_feature_key)

# Written out from spec/learning.md §2 (independently of the registry's construction).
EXPECTED = {
    "ohm_mr": ["secondary_sample_count", "hit_count", "miss_count", "mean_count", "occupancy_log_probability",
               "intensity_mean", "intensity_covariance", "covariance_xx_sqrt", "covariance_xy_sqrt",
               "covariance_xz_sqrt", "covariance_yy_sqrt", "covariance_yz_sqrt", "covariance_zz_sqrt"],
    "occ": ["mean_count", "occupancy_log_probability"],
    "occ_rgb": ["mean_count", "occupancy_log_probability", "red", "green", "blue"],
    "ndt": ["intensity_mean", "intensity_covariance", "permeability", "ndt_rho", "theta"],
    "ftm": ["mean_count", "occupancy_prob", "intensity_mean", "intensity_covariance", "permeability",
            "secondary_sample_count", "secondary_sample_range_mean", "secondary_sample_range_std_dev",
            "red", "green", "blue", "ndt_rho", "theta", "ev_lin", "ev_plan", "ev_sph"],
    "occ_perm_int": ["mean_count", "occupancy_log_probability", "intensity_mean", "intensity_covariance",
                     "permeability"],
    "occ_int_hm_mr": ["mean_count", "occupancy_log_probability", "intensity_mean", "intensity_covariance",
                      "secondary_sample_count", "hit_count", "miss_count"],
}


@pytest.mark.parametrize("key", sorted(EXPECTED))
def test_registered_lists_match_spec(key):
    assert list(FEATURE_SETS[key]) == EXPECTED[key]


def test_sizes_of_other_sets():
    sizes = {"ohm": 12, "ohm_sr": 15, "rhm": 12, "occ_perm_int_ev_sr": 11, "occ_int_mr_hm": 7, "occ_ev_hm_mr": 8}
    for k, n in sizes.items():
        assert len(FEATURE_SETS[k]) == n, k
    assert list(FEATURE_SETS["ohm"]) == EXPECTED["ohm_mr"][1:]
    assert list(FEATURE_SETS["ohm_sr"][3:]) == EXPECTED["ohm_mr"][1:]
    rhm = list(FEATURE_SETS["rhm"])
    assert rhm.index("covariance_yy_sqrt") < rhm.index("covariance_xz_sqrt")


@pytest.mark.parametrize("key", list(FEATURE_SETS))
def test_substring_resolver_reproduces_every_registered_set(key):
    assert resolve_feature_key(key) == FEATURE_SETS[key]


def test_substring_quirks():
    assert resolve_feature_key("rgbo") == ("red", "green", "blue")  # no "occ" in it
    assert resolve_feature_key("ohm_mr")[:3] == ("secondary_sample_count", "hit_count", "miss_count")
    assert feature_set("occ_int") == ("mean_count", "occupancy_log_probability", "intensity_mean",
                                      "intensity_covariance")
    with pytest.raises(KeyError, match="known sets"):
        feature_set("xyz")


def test_schema_columns():
    assert len(RELEASED_COLUMNS) == 34 and len(set(RELEASED_COLUMNS)) == 34
    for cols in FEATURE_SETS.values():
        assert set(cols) <= set(FEATURE_COLUMNS)
    assert set(ADJ_SOURCE_COLUMNS) <= set(FEATURE_COLUMNS)


def test_released_columns_match_sample_header(shared):
    p = shared("data", "foresttrav_samples", "lfe_hl_subsample.csv")
    assert tuple(open(p).readline().strip().split(",")) == RELEASED_COLUMNS
