# NDT-TM map parameters as ohmpop's defaults: the values the released ForestTrav datasets show
# (occupancy log-odds exactly in [-2, 3.511]; spec/mapping.md §6.5). Load with ftjax.config.load_map_params.
resolution: 0.1              # voxel edge, m
hit_prob: 0.9                # occupancy probability of a sample voxel -> log-odds +2.197
miss_prob: 0.45              # probability of a voxel a ray passes -> log-odds -0.201; also sets the NDT adaptation rate (0.2)
clamp_min: -2.0              # log-odds floor (a miss never goes below)
clamp_max: 3.511             # log-odds ceiling (a hit never goes above)
ndt: true                    # NDT-OM: voxel mean + square-root covariance, NDT miss rule
ndt_tm: true                 # NDT-TM: intensity mean/cov, hit/miss counts
sensor_noise: 0.05           # sigma_s, m
sample_threshold: 3          # samples before a miss uses the NDT likelihood instead of the plain miss
reinit_prob: 0.2             # covariance re-initialisation when the voxel's probability drops below this ...
reinit_count: 100            # ... and it has at least this many samples
initial_intensity_cov: 1.0   # intensity "covariance" after a (re)initialisation
ray_length_max: 0.0          # m; 0 = no clipping (a clipped ray's end voxel is free, not a hit)
exclude_origin: false        # skip each ray's start voxel (ohmpop turns it on whenever return numbers are used)
traversal: true              # metres of ray inside each voxel
secondary: true              # secondary-return count / range mean / M2
