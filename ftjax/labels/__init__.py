"""Labels: learning-from-experience collision map, hand-label priors, and their fusion (`spec/learning.md` §8)."""
from ftjax.labels.fuse import VoxelLabels, fuse_counts, fuse_labels
from ftjax.labels.hand import HandLabels, hand_label_voxels, lookup_hand_state, read_hand_labels, write_hand_labels_ply
from ftjax.labels.lfe import (LFE_PRESETS, CollisionMap, LfeConfig, RobotEvents, TeState, box_points,
                              collision_map, count_experience, event_voxel_keys, lfe_log_odds, lfe_state,
                              read_semantic_trajectory, select_events, write_semantic_trajectory)

__all__ = [
    "LFE_PRESETS", "CollisionMap", "HandLabels", "LfeConfig", "RobotEvents", "TeState", "VoxelLabels",
    "box_points", "collision_map", "count_experience", "event_voxel_keys", "fuse_counts", "fuse_labels",
    "hand_label_voxels", "lfe_log_odds", "lfe_state", "lookup_hand_state", "read_hand_labels",
    "read_semantic_trajectory", "select_events", "write_hand_labels_ply", "write_semantic_trajectory",
]
