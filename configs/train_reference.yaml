# The reference code's values where they differ from the paper (spec/learning.md §5.2, §4, §10): c = 16, the
# shipped augmentation, and its early stopping expressed in epochs. Differences that remain: the reference keeps
# the last weights when it stops (ftjax keeps each member's best), and validates only every 5th epoch.
model:                       # ftjax.models.unet.UNetConfig fields (in_features follows feature_set)
  levels: 5                  # UNet5LMCD
  channels: 16               # c = 16, the reference's model directories (3,674,256 parameters)
  skip: s3                   # skip key s3
  conv_form: auto            # sparse-conv form; results equal up to float32 summation order
feature_set: ohm_mr          # the paper model's 13 features
voxel_size: 0.1              # m
members: 10                  # one model per CV fold, max_cv = 10
n_splits: 10                 # KFold(n_splits=10)
cv_seed: 23111989            # KFold random_state
lr: 1.0e-4                   # odap default_config.yaml (scnn_tm's: 5e-4)
weight_decay: 9.0e-4         # torch Adam weight_decay (coupled L2, all parameters)
batch_size: 64               # train and validation batch size
max_epochs: 250              # the paper's limit (odap default_config.yaml: 60)
patience: 25                 # es_patience 5 validation checks x check_val_every_n_epoch 5 = 25 epochs
min_cube_count: 150          # min_patch_sample_nbr
cube_rule: reference         # generate_evenly_spaced_patches
augmentation:                # the shipped configs' DataPatchAugmenter settings (ftjax.data.augment.REFERENCE_AUGMENT)
  prune_chance: 0.05         # sample_pruning_chance
  rotation_chance: 0.5       # rotation_chance ...
  rotation_turns: [0, 3, 2]  # ... randint(0, 3) quarter turns applied as coords @ R: 0, -90, -180 degrees
  mirror_chance: 0.25        # mirror_chance, per axis
  translation_chance: 0.25   # translation_chance ...
  translation_voxels: [-5, -4, -3, -2, -1, 1, 2, 3, 4]   # ... range(-n, n) without 0, n = batch_nvoxel_displacement 5
  center: origin             # turns and mirrors about the world origin
class_weights: [1.0, 1.0]    # ce_label_weights of the odap config
seed: 0                      # the reference seeds nothing but the folds; any seed
