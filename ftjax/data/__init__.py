"""Training data: cubes, cross-validation folds, the feature scaler, augmentation and padded batches."""
from ftjax.data.augment import (PAPER_AUGMENT, REFERENCE_AUGMENT, AugmentConfig, Transform, apply_transform,
                                augment, augment_batch, cube_center2, draw_transform, mirror, prune,
                                rotate_quarter)
from ftjax.data.batching import (DEFAULT_CAPACITIES, CubeBatch, CubeData, augment_cube_batch, capacity_for,
                                 cube_data, iterate_batches, pad_batch)
from ftjax.data.cubes import (CUBE_EDGE_M, CUBE_NVOXEL, MIN_CUBE_COUNT, Cube, aligned_cubes, pool_cubes,
                              reference_cubes)
from ftjax.data.folds import (CV_SEED, CV_SPLITS, FoldData, FoldSplit, SceneArrays, cut_scenes, cv_splits, fold_data,
                              kfold, train_val_split)
from ftjax.data.scaler import (Scaler, fit_scaler, inverse_transform, load_scaler, save_scaler, transform,
                               transform_np)

__all__ = [
    "PAPER_AUGMENT", "REFERENCE_AUGMENT", "AugmentConfig", "Transform", "apply_transform", "augment",
    "augment_batch", "cube_center2", "draw_transform", "mirror", "prune", "rotate_quarter",
    "DEFAULT_CAPACITIES", "CubeBatch", "CubeData", "augment_cube_batch", "capacity_for", "cube_data",
    "iterate_batches", "pad_batch",
    "CUBE_EDGE_M", "CUBE_NVOXEL", "MIN_CUBE_COUNT", "Cube", "aligned_cubes", "pool_cubes", "reference_cubes",
    "CV_SEED", "CV_SPLITS", "FoldData", "FoldSplit", "SceneArrays", "cut_scenes", "cv_splits", "fold_data", "kfold",
    "train_val_split",
    "Scaler", "fit_scaler", "inverse_transform", "load_scaler", "save_scaler", "transform", "transform_np",
]
