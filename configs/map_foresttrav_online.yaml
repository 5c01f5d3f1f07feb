# The map parameters of ForestTrav's online mapping node (squash_ohm_mapping.yaml; spec/mapping.md §6.5).
# The yaml has no NDT parameters, so OHM's defaults apply to those. Use this to match models trained on
# online maps; the released offline datasets match map_ohmpop.yaml instead.
resolution: 0.1
hit_prob: 0.7                # log-odds +0.847
miss_prob: 0.45
clamp_min: -2.0
clamp_max: 10.0
exclude_origin: true         # return numbers are enabled online, so every ray excludes its origin voxel
