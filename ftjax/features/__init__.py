"""Per-voxel features of an NDT-TM map in ForestTrav's schema, and ForestTrav's named feature sets.

    cloud = extract_features(voxel_map)              # FeatureCloud: coords, keys, features [V, F] f32, names
    x = cloud.select(feature_set("ohm_mr")).features # the 13 inputs of the paper model, in its order
"""
from ftjax.features.cloud import FeatureCloud
from ftjax.features.derived import EIGEN_MODES, eigen_features, occupancy_prob, permeability
from ftjax.features.extract import base_features, extract_features
from ftjax.features.sets import (ADJ_SOURCE_COLUMNS, COV_COLUMNS, FEATURE_COLUMNS, FEATURE_SETS, LABEL_COLUMNS,
                                 RELEASED_COLUMNS, feature_set, resolve_feature_key)

__all__ = [
    "FeatureCloud", "extract_features", "base_features", "feature_set", "resolve_feature_key", "FEATURE_SETS",
    "FEATURE_COLUMNS", "RELEASED_COLUMNS", "LABEL_COLUMNS", "ADJ_SOURCE_COLUMNS", "COV_COLUMNS",
    "EIGEN_MODES", "eigen_features", "occupancy_prob", "permeability",
]
