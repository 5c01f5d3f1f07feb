"""Feature names, the released ForestTrav column schema, and the feature-set registry.

The registry reproduces ForestTrav's `scnn_io.generate_feature_set_from_key` (`spec/learning.md` §2): a key
selects blocks of columns by *substring* tests in a fixed block order, inserted into an insertion-ordered dict,
and the resulting order is the model's input-channel order (and the scaler's column order). The lists below are
the *resulting* lists, written out, so that a reader sees exactly what `ohm_mr` means. `resolve_feature_key`
implements the substring rules for arbitrary keys; the tests check that it reproduces every registered list.

Two traps the lists make explicit:
* "ohm" contains "hm", so the hit/miss block (inserted by "hm") lands *before* the `ohm` block's columns:
  `ohm_mr` = secondary_sample_count, hit_count, miss_count, mean_count, ... .
* The `ohm` block lists the covariance factor as xx, xy, xz, yy, yz, zz by *name*; with the corrected names
  (`spec/mapping.md` §6.2: yy = S2 = L11, xz = S3 = L20) that is OHM's S0, S1, S3, S2, S4, S5. `rhm` lists yy
  before xz (its comment says the two names were swapped in some old data).
"""
from __future__ import annotations

from collections import OrderedDict

#: Covariance-factor column name -> index into OHM's `covariance` layer S0..S5 (= L00, L10, L11, L20, L21, L22).
#: Names as corrected by ForestTrav (`spec/mapping.md` §6.2); the diagonals are xx, yy, zz.
COV_COLUMNS = OrderedDict([
    ("covariance_xx_sqrt", 0),
    ("covariance_xy_sqrt", 1),
    ("covariance_yy_sqrt", 2),
    ("covariance_xz_sqrt", 3),
    ("covariance_yz_sqrt", 4),
    ("covariance_zz_sqrt", 5),
])

#: Every per-voxel feature a map yields, in the released dataset's column order (`spec/learning.md` §3.1,
#: without x, y, z and the label columns). This is the column order of an extracted `FeatureCloud`.
FEATURE_COLUMNS = (
    "mean_count", "occupancy_prob", "intensity_mean", "intensity_covariance", "miss_count", "hit_count",
    "permeability",
    "covariance_xx_sqrt", "covariance_xy_sqrt", "covariance_yy_sqrt", "covariance_xz_sqrt",
    "covariance_yz_sqrt", "covariance_zz_sqrt",
    "traversal", "secondary_sample_count", "secondary_sample_range_mean", "secondary_sample_range_std_dev",
    "red", "green", "blue", "colour_count",
    "ndt_rho", "theta", "ev_lin", "ev_plan", "ev_sph",
    "occupancy_log_probability", "occupancy",
)

#: Label columns of the released format: label (0 NTE, 1 TR, -1 unlabelled), label_prob (TR probability of the
#: label-fusion map, -1 unlabelled), label_obs (1 = touched by the robot's LfE, 0 = hand label only).
LABEL_COLUMNS = ("label", "label_prob", "label_obs")

#: The released dataset CSV schema, 34 columns, in the order of ForestTrav's test CSV.
RELEASED_COLUMNS = (
    ("x", "y", "z", "label", "label_prob") + FEATURE_COLUMNS[:-2]
    + ("occupancy_log_probability", "occupancy", "label_obs")
)

#: Columns ForestTrav's C++ FeatureExtractor averages over the 26-neighbourhood, in its header order
#: (`spec/learning.md` §8.2); each is written as "adj_" + name.
ADJ_SOURCE_COLUMNS = (
    "mean_count", "occupancy_prob", "occupancy_log_probability", "intensity_mean", "intensity_covariance",
    "miss_count", "hit_count", "permeability",
    "covariance_xx_sqrt", "covariance_xy_sqrt", "covariance_xz_sqrt", "covariance_yy_sqrt",
    "covariance_yz_sqrt", "covariance_zz_sqrt",
    "traversal", "secondary_sample_count", "secondary_sample_range_mean", "secondary_sample_range_std_dev",
    "red", "green", "blue", "colour_count",
    "ndt_rho", "theta", "ev_lin", "ev_plan", "ev_sph",
)

_OHM_BLOCK = (
    "mean_count", "occupancy_log_probability", "intensity_mean", "intensity_covariance", "hit_count",
    "miss_count",
    "covariance_xx_sqrt", "covariance_xy_sqrt", "covariance_xz_sqrt", "covariance_yy_sqrt",
    "covariance_yz_sqrt", "covariance_zz_sqrt",
)

#: (substring token, columns it inserts), in the order `generate_feature_set_from_key` tests them.
_KEY_BLOCKS = (
    ("occ", ("mean_count", "occupancy_log_probability")),
    ("int", ("intensity_mean", "intensity_covariance")),
    ("perm", ("permeability",)),
    ("mr", ("secondary_sample_count",)),
    ("sr", ("secondary_sample_count", "secondary_sample_range_mean", "secondary_sample_range_std_dev")),
    ("hm", ("hit_count", "miss_count")),
    ("ev", ("ev_lin", "ev_plan", "ev_sph")),
    ("rgb", ("red", "green", "blue")),
    ("theta", ("theta",)),
    ("lin", ("ev_lin",)),
    ("ndt", ("intensity_mean", "intensity_covariance", "permeability", "ndt_rho", "theta")),
    ("ftm", ("mean_count", "occupancy_prob", "intensity_mean", "intensity_covariance", "permeability",
             "secondary_sample_count", "secondary_sample_range_mean", "secondary_sample_range_std_dev",
             "red", "green", "blue", "ndt_rho", "theta", "ev_lin", "ev_plan", "ev_sph")),
    ("dist_base", ("mean_count", "occupancy_log_probability", "intensity_mean", "intensity_covariance",
                   "hit_count", "miss_count", "secondary_sample_count")),
    ("ohm", _OHM_BLOCK),
    ("rhm", ("mean_count", "occupancy_log_probability", "intensity_mean", "intensity_covariance", "hit_count",
             "miss_count",
             "covariance_xx_sqrt", "covariance_xy_sqrt", "covariance_yy_sqrt", "covariance_xz_sqrt",
             "covariance_yz_sqrt", "covariance_zz_sqrt")),
)

#: Named feature sets: key -> column names in model-input order (the lists `generate_feature_set_from_key`
#: returns for these keys). `ohm_mr` is ForestTrav's 13-feature set (the paper model).
FEATURE_SETS: "OrderedDict[str, tuple[str, ...]]" = OrderedDict([
    ("ohm_mr", ("secondary_sample_count", "hit_count", "miss_count") + _OHM_BLOCK[:4] + _OHM_BLOCK[6:]),
    ("ohm", ("hit_count", "miss_count") + _OHM_BLOCK[:4] + _OHM_BLOCK[6:]),
    ("ohm_sr", ("secondary_sample_count", "secondary_sample_range_mean", "secondary_sample_range_std_dev",
                "hit_count", "miss_count") + _OHM_BLOCK[:4] + _OHM_BLOCK[6:]),
    ("rhm", ("hit_count", "miss_count", "mean_count", "occupancy_log_probability", "intensity_mean",
             "intensity_covariance", "covariance_xx_sqrt", "covariance_xy_sqrt", "covariance_yy_sqrt",
             "covariance_xz_sqrt", "covariance_yz_sqrt", "covariance_zz_sqrt")),
    ("occ", ("mean_count", "occupancy_log_probability")),
    ("occ_rgb", ("mean_count", "occupancy_log_probability", "red", "green", "blue")),
    ("ndt", ("intensity_mean", "intensity_covariance", "permeability", "ndt_rho", "theta")),
    ("ftm", ("mean_count", "occupancy_prob", "intensity_mean", "intensity_covariance", "permeability",
             "secondary_sample_count", "secondary_sample_range_mean", "secondary_sample_range_std_dev",
             "red", "green", "blue", "ndt_rho", "theta", "ev_lin", "ev_plan", "ev_sph")),
    ("occ_perm_int", ("mean_count", "occupancy_log_probability", "intensity_mean", "intensity_covariance",
                      "permeability")),
    ("occ_perm_int_ev_sr", ("mean_count", "occupancy_log_probability", "intensity_mean", "intensity_covariance",
                            "permeability", "secondary_sample_count", "secondary_sample_range_mean",
                            "secondary_sample_range_std_dev", "ev_lin", "ev_plan", "ev_sph")),
    ("occ_int", ("mean_count", "occupancy_log_probability", "intensity_mean", "intensity_covariance")),
    ("occ_int_hm_mr", ("mean_count", "occupancy_log_probability", "intensity_mean", "intensity_covariance",
                       "secondary_sample_count", "hit_count", "miss_count")),
    ("occ_int_mr_hm", ("mean_count", "occupancy_log_probability", "intensity_mean", "intensity_covariance",
                       "secondary_sample_count", "hit_count", "miss_count")),
    ("occ_ev_hm_mr", ("mean_count", "occupancy_log_probability", "secondary_sample_count", "hit_count",
                      "miss_count", "ev_lin", "ev_plan", "ev_sph")),
    ("dist_base", ("mean_count", "occupancy_log_probability", "intensity_mean", "intensity_covariance",
                   "hit_count", "miss_count", "secondary_sample_count")),
])


def resolve_feature_key(key: str) -> tuple[str, ...]:
    """Columns for an arbitrary ForestTrav feature-set key, by the original substring rules.

    Tokens are tested in ForestTrav's block order and columns inserted at their first occurrence only, so e.g.
    `"rgbo"` gives (red, green, blue): it does not contain "occ". Raises KeyError for a key matching no token.
    """
    cols: dict[str, None] = {}
    for token, block in _KEY_BLOCKS:
        if token in key:
            for c in block:
                cols.setdefault(c, None)
    if not cols:
        raise KeyError(f"feature-set key {key!r} matches none of the tokens "
                       f"{[t for t, _ in _KEY_BLOCKS]}; known sets: {list(FEATURE_SETS)}")
    return tuple(cols)


def feature_set(key: str) -> tuple[str, ...]:
    """The column names of a registered feature set (`FEATURE_SETS`), in model-input order.

    Unregistered keys fall back to `resolve_feature_key` (ForestTrav's substring rules) so that any key a
    ForestTrav model directory names can be reproduced.
    """
    if key in FEATURE_SETS:
        return FEATURE_SETS[key]
    return resolve_feature_key(key)
