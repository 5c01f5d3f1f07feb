# A CI-sized training run (seconds on a laptop CPU): a tiny 3-level U-Net, two members, a few epochs.
# Load with ftjax.train.TrainConfig.from_yaml; `ftjax train --config configs/train_small.yaml` uses it.
model:                       # ftjax.models.unet.UNetConfig fields (in_features follows feature_set)
  levels: 3                  # encoder/decoder levels (the paper's network has 5)
  channels: 4                # channels after the first layer, c (the paper's ~2 M-parameter network: 12)
  skip: s3                   # skip-connection key of the reference code
  conv_form: auto            # sparse-conv form; results equal up to float32 summation order
feature_set: ohm_mr          # model input columns, in order (13 features)
voxel_size: 0.1              # m; voxel keys are floor(xyz / voxel_size)
members: 2                   # ensemble members; member e trains on CV fold e
n_splits: 2                  # CV folds (a run uses max(members, n_splits))
cv_seed: 23111989            # K-fold shuffle seed (the reference's random_seed)
lr: 1.0e-2                   # Adam learning rate (100x the paper's, so that a few tiny steps learn something)
weight_decay: 9.0e-4         # coupled L2, added to every parameter's gradient (torch Adam weight_decay)
batch_size: 2                # cubes per step and member
max_epochs: 20               # epoch limit
patience: 5                  # epochs without a lower validation loss before a member stops
min_cube_count: 50           # keep cubes with more than this many voxels
cube_rule: reference         # cube grid from the scene's minimum corner, voxels by mean position
augmentation:                # ftjax.data.augment.AugmentConfig fields: the paper's values
  prune_chance: 0.05         # per-voxel drop probability
  rotation_chance: 1.0       # probability of a quarter turn about z at all
  rotation_turns: [0, 1, 2, 3]   # counter-clockwise quarter turns drawn uniformly
  mirror_chance: 0.5         # independent chance of flipping x, and of flipping y
  translation_chance: 0.5    # chance of an xy translation
  translation_voxels: [-10, -9, -8, -7, -6, -5, -4, -3, -2, -1, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]   # tx, ty drawn from these
  center: cube               # turn and mirror about the cube's centre (not the world origin)
class_weights: [1.0, 1.0]    # cross-entropy weights (NTE, TR): unweighted
seed: 0                      # initialisation, augmentation and batch-order seed
