# ftjax's default training run: the paper's settings (spec/learning.md §5, "ftjax defaults"). These are the
# TrainConfig defaults; load with ftjax.train.TrainConfig.from_yaml or `ftjax train --config`.
model:                       # ftjax.models.unet.UNetConfig fields (in_features follows feature_set)
  levels: 5                  # UNet5LMCD: five levels, strides 2
  channels: 12               # channels after the first layer, c: 2,068,812 parameters (the paper's ~2 M)
  skip: s3                   # skip-connection key: concatenate the three finest encoder levels
  conv_form: auto            # sparse-conv form; results equal up to float32 summation order
feature_set: ohm_mr          # ForestTrav's 13 ray-statistics features, in model-input order
voxel_size: 0.1              # m; voxel keys are floor(xyz / voxel_size), absolute
members: 10                  # ensemble members; member e trains on CV fold e
n_splits: 10                 # CV folds over the pooled training cubes (a run uses max(members, n_splits))
cv_seed: 23111989            # K-fold shuffle seed (the reference's random_seed)
lr: 1.0e-4                   # Adam learning rate
weight_decay: 9.0e-4         # coupled L2 added to every parameter's gradient (torch Adam weight_decay, not AdamW)
batch_size: 64               # cubes per step and member (train and validation)
max_epochs: 250              # epoch limit
patience: 5                  # epochs without a lower validation loss before a member stops (best weights kept)
min_cube_count: 150          # keep cubes with more than this many voxels
cube_rule: reference         # 3.2 m cubes from the scene's minimum corner, voxels by mean position
augmentation:                # the paper's augmentation (ftjax.data.augment.PAPER_AUGMENT)
  prune_chance: 0.05         # per-voxel drop probability
  rotation_chance: 1.0       # always draw a turn ...
  rotation_turns: [0, 1, 2, 3]   # ... uniformly among 0, 90, 180, 270 degrees about +z
  mirror_chance: 0.5         # independent chance of flipping x, and of flipping y
  translation_chance: 0.5    # chance of an xy translation ...
  translation_voxels: [-10, -9, -8, -7, -6, -5, -4, -3, -2, -1, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]   # ... of 1-10 voxels per axis
  center: cube               # turn and mirror about the cube's centre
class_weights: [1.0, 1.0]    # cross-entropy weights (NTE, TR): unweighted
seed: 0                      # initialisation, augmentation and batch-order seed (per member derived from it)
