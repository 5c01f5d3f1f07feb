"""K-fold cross-validation over pooled cubes, with held-out test scenes (`spec/learning.md` §3.4).

The paper's "cv_test_train": the test scene(s) are kept whole (not cubed, never in a fold); the cubes of all
other scenes are pooled and split by K-fold (n_splits 10, shuffled, seed 23111989). Fold k is the validation
set of ensemble member k, the other folds its training set.

`kfold` follows scikit-learn's `KFold(n_splits, shuffle=True, random_state=seed)` algorithm: the item indices
are shuffled in place by the legacy `numpy.random.RandomState(seed).shuffle`, the first `n % n_splits` folds get
one extra item, fold k is the k-th consecutive slice of the shuffled order, and both index arrays are returned
ascending. scikit-learn is not a dependency and this was not compared against it; treat the exact permutation
as "seeded and stable", not as guaranteed identical to scikit-learn's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ftjax.errors import InputError

#: the reference's seed (`random_seed: 23111989`) and fold count
CV_SEED = 23111989
CV_SPLITS = 10


def kfold(n_items: int, n_splits: int = CV_SPLITS, shuffle: bool = True,
          seed: int = CV_SEED) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(train_idx, val_idx)] for k = 0..n_splits-1; int64 index arrays, ascending, disjoint, covering 0..n-1."""
    if n_splits < 2:
        raise InputError(f"folds: n_splits must be at least 2, got {n_splits}")
    if n_items < n_splits:
        raise InputError(f"folds: cannot split {n_items} cubes into {n_splits} folds; lower n_splits or the "
                         "cube threshold (min_count), or add scenes")
    idx = np.arange(n_items)
    if shuffle:
        np.random.RandomState(seed).shuffle(idx)
    sizes = np.full(n_splits, n_items // n_splits, np.int64)
    sizes[: n_items % n_splits] += 1
    out = []
    start = 0
    for s in sizes:
        test = np.zeros(n_items, bool)
        test[idx[start:start + s]] = True
        out.append((np.nonzero(~test)[0].astype(np.int64), np.nonzero(test)[0].astype(np.int64)))
        start += s
    return out


@dataclass(frozen=True)
class FoldSplit:
    """One cross-validation fold.

    fold:        int, k.
    train:       [n_train] int64, indices into the pooled cube list.
    val:         [n_val] int64, indices into the pooled cube list.
    test_scenes: tuple of scene ids evaluated whole.
    """

    fold: int
    train: np.ndarray
    val: np.ndarray
    test_scenes: tuple


def cv_splits(cube_scenes, test_scenes=(9,), n_splits: int = CV_SPLITS, seed: int = CV_SEED,
              shuffle: bool = True) -> list[FoldSplit]:
    """Folds over the pooled cubes of the training scenes.

    cube_scenes: [C] int, the scene id of each pooled cube (`[c.scene for c in cubes]`). Cubes of `test_scenes`
    are excluded from every fold (the test scenes are evaluated whole, uncut). Returns n_splits FoldSplits whose
    indices refer to the full `cube_scenes` list.
    """
    cs = np.asarray(cube_scenes, np.int64).reshape(-1)
    test_scenes = tuple(int(s) for s in test_scenes)
    pool = np.nonzero(~np.isin(cs, test_scenes))[0]
    return [FoldSplit(k, pool[tr], pool[va], test_scenes)
            for k, (tr, va) in enumerate(kfold(len(pool), n_splits, shuffle, seed))]


def train_val_split(n_items: int, train_size: float = 0.8, seed: int = CV_SEED) -> tuple[np.ndarray, np.ndarray]:
    """The single-model alternative (`use_cv: False`): a seeded shuffled split; returns (train, val) ascending."""
    if not 0.0 < train_size < 1.0:
        raise InputError(f"folds: train_size must be in (0, 1), got {train_size}")
    perm = np.random.default_rng(seed).permutation(n_items)
    n_val = max(1, int(np.ceil(n_items * (1.0 - train_size)))) if n_items > 1 else 0
    return np.sort(perm[n_val:]).astype(np.int64), np.sort(perm[:n_val]).astype(np.int64)


# ----------------------------------------------------------------------------------------------------------------
# From labelled scenes to the data of one fold
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneArrays:
    """One labelled scene as arrays (host numpy).

    scene: int id. coords: [N, 3] float64 m (voxel means). keys: [N, 3] int32 voxel keys. features: [N, F]
    float32 (unscaled, in the model's feature order). labels: [N] int32 (1 TR / 0 NTE / -1). label_obs: [N] int8.
    """

    scene: int
    coords: np.ndarray
    keys: np.ndarray
    features: np.ndarray
    labels: np.ndarray
    label_obs: np.ndarray

    @staticmethod
    def from_labelled_cloud(scene: int, lc, feature_names=None) -> "SceneArrays":
        """From `ftjax.io.foresttrav_csv.LabelledCloud` (optionally selecting `feature_names`, in order)."""
        cloud = lc.cloud if feature_names is None else lc.cloud.select(feature_names)
        return SceneArrays(int(scene), np.asarray(cloud.coords, np.float64), np.asarray(cloud.keys, np.int32),
                           np.asarray(cloud.features, np.float32), np.asarray(lc.label, np.int32),
                           np.asarray(lc.label_obs, np.int8))


@dataclass(frozen=True)
class FoldData:
    """Everything one ensemble member trains on: the fold's scaler (fit on its training cubes only) and the
    scaled cubes. train/val: lists of `batching.CubeData`; test: one CubeData per test scene, whole (uncut)."""

    fold: int
    scaler: object
    train: list
    val: list
    test: list
    train_index: np.ndarray
    val_index: np.ndarray


def cut_scenes(scenes, rule: str = "reference", **kw) -> list:
    """Pooled cubes (`cubes.Cube`) of every scene, by the reference rule (on coords) or the aligned rule (keys)."""
    from ftjax.data.cubes import aligned_cubes, reference_cubes

    out = []
    for s in scenes:
        if rule == "reference":
            out += reference_cubes(s.coords, scene=s.scene, **kw)
        elif rule == "aligned":
            out += aligned_cubes(s.keys, scene=s.scene, **kw)
        else:
            raise InputError(f"folds: unknown cube rule {rule!r}; use 'reference' or 'aligned'")
    return out


def fold_data(scenes, cubes, split: FoldSplit) -> FoldData:
    """Gather and scale the cubes of one fold. scenes: list of SceneArrays (ids unique); cubes: the pooled cube
    list `split` indexes; the scaler is fit on the training cubes' voxels only (as the reference does)."""
    from ftjax.data.batching import CubeData
    from ftjax.data.scaler import fit_scaler, transform_np

    by_id = {s.scene: s for s in scenes}
    if len(by_id) != len(scenes):
        raise InputError("folds: scene ids must be unique")
    missing = [t for t in split.test_scenes if t not in by_id]
    if missing:
        raise InputError(f"folds: test scene(s) {missing} are not among the scenes {sorted(by_id)}")

    def raw(c):
        s = by_id[c.scene]
        i = c.indices
        return s.keys[i], s.features[i], s.labels[i], s.label_obs[i]

    train_raw = [raw(cubes[i]) for i in split.train]
    if not train_raw:
        raise InputError("folds: the training fold has no cubes")
    scaler = fit_scaler(np.concatenate([f for _, f, _, _ in train_raw]))

    def scaled(k, f, l, o):
        return CubeData(k.astype(np.int32), transform_np(scaler, f), l.astype(np.int32), o.astype(np.int8))

    train = [scaled(*r) for r in train_raw]
    val = [scaled(*raw(cubes[i])) for i in split.val]
    test = [scaled(by_id[t].keys, by_id[t].features, by_id[t].labels, by_id[t].label_obs)
            for t in split.test_scenes]
    return FoldData(split.fold, scaler, train, val, test, split.train, split.val)
