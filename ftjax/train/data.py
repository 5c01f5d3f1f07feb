"""A training run's data: a ForestTrav dataset folder -> scenes, cubes, CV folds and one scaled fold per member.

Folder layout (released ForestTrav, or `ftjax dataset`): `DIR/lfe_hl_v0.1/{id}_{timestamp}.csv`, and optionally
`DIR/dataset.json` (written by `ftjax dataset`), whose `folder` names the scene folder and whose `test_scenes`
are held out. Without the JSON the released convention applies: scene 9 is the test scene when present,
otherwise the last scene id (none when there is only one scene). A DIR that holds the scene CSVs itself is
accepted too.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ftjax.errors import InputError


@dataclass(frozen=True)
class TrainingData:
    """folder: the scene folder read. scenes: every scene (`folds.SceneArrays`, features in the model's order,
    unscaled). test_scenes: ids held out whole. cubes: the pooled cubes of the training scenes (those with a
    labelled voxel). splits:
    `folds.FoldSplit` per fold (max(members, n_splits) of them). folds: `folds.FoldData` of member e = fold e
    (its own scaler, fit on its training cubes). fingerprint: [[file name, bytes]] per scene file."""

    folder: Path
    scenes: list
    test_scenes: tuple
    cubes: list
    splits: list
    folds: list
    fingerprint: list


def scene_folder(data_dir, voxel_size: float = 0.1) -> tuple[Path, dict | None]:
    """(the folder of scene CSVs, the dataset.json manifest or None)."""
    from ftjax.io.foresttrav_csv import scene_files

    root = Path(data_dir)
    if not root.is_dir():
        raise InputError(f"{root}: not a folder; --data names a dataset folder holding lfe_hl_v0.1/{{id}}_{{ts}}.csv "
                         f"(as `ftjax dataset` writes or the released ForestTrav data set)")
    manifest = None
    mpath = root / "dataset.json"
    if mpath.is_file():
        try:
            manifest = json.loads(mpath.read_text())
        except (OSError, ValueError) as e:
            raise InputError(f"{mpath}: cannot read the dataset manifest ({e}); fix or delete it") from None
        if not isinstance(manifest, dict):
            raise InputError(f"{mpath}: expected a JSON object")
    candidates = []
    if manifest and isinstance(manifest.get("folder"), str):
        candidates.append(root / manifest["folder"])
    candidates += [root / f"lfe_hl_v{voxel_size:g}", root / "lfe_hl_v0.1", root]
    for c in candidates:
        if c.is_dir() and scene_files(c):
            return c, manifest
    raise InputError(f"{root}: no scene CSVs ({{id}}_{{timestamp}}.csv) in {root} or {root / 'lfe_hl_v0.1'}; "
                     f"build a dataset with `ftjax dataset --scenes N --out {root}`")


def pick_test_scenes(ids, manifest) -> tuple:
    """dataset.json's test_scenes, else (9,) when scene 9 exists, else the last id; () for a single scene."""
    ids = list(ids)
    if manifest is not None and "test_scenes" in manifest:
        t = tuple(int(s) for s in manifest["test_scenes"])
        missing = [s for s in t if s not in ids]
        if missing:
            raise InputError(f"dataset.json: test_scenes {missing} have no scene file (scenes: {ids})")
        return t
    if len(ids) < 2:
        return ()
    return (9,) if 9 in ids else (ids[-1],)


def load_training_data(data_dir, cfg) -> TrainingData:
    """Read, cube and split a dataset for `cfg` (a TrainConfig). Cubes without a labelled voxel are left out of
    the pool (they add no loss term, and a validation fold of such cubes would have no validation loss); the
    released lfe_hl scenes hold labelled voxels only, so there this changes nothing. Raises InputError for an
    empty folder, missing feature columns, duplicate voxels, no labelled voxels or too few cubes for the folds."""
    from ftjax.data.folds import SceneArrays, cut_scenes, cv_splits, fold_data
    from ftjax.io.foresttrav_csv import read_scene_csv, scene_files

    folder, manifest = scene_folder(data_dir, cfg.voxel_size)
    files = scene_files(folder)
    ids = [i for i, _, _ in files]
    if len(set(ids)) != len(ids):
        raise InputError(f"{folder}: several files share a scene id ({ids}); keep one file per id")
    test = pick_test_scenes(ids, manifest)
    names = list(cfg.feature_names)
    scenes = []
    for sid, _, path in files:
        lc = read_scene_csv(path, features=names, voxel_size=cfg.voxel_size)
        s = SceneArrays.from_labelled_cloud(sid, lc)
        if len(s.keys):
            u = np.unique(s.keys, axis=0)
            if len(u) != len(s.keys):
                raise InputError(f"{path}: {len(s.keys) - len(u)} rows fall in a voxel another row holds at voxel "
                                 f"size {cfg.voxel_size:g} m; a scene has one row per voxel (wrong voxel size?)")
        if not np.all(np.isfinite(s.features)):
            raise InputError(f"{path}: feature columns hold NaN/inf; write finite values (the exporter writes 0)")
        scenes.append(s)
    train_scenes = [s for s in scenes if s.scene not in test]
    if not train_scenes:
        raise InputError(f"{folder}: every scene {ids} is a test scene; training needs at least one other")
    n_lab = sum(int(np.sum(s.labels >= 0)) for s in train_scenes)
    if n_lab == 0:
        raise InputError(f"{folder}: the training scenes {[s.scene for s in train_scenes]} have no labelled voxels "
                         f"(label 0 or 1); label the data first (ftjax dataset / ftjax.labels)")
    cubes = cut_scenes(train_scenes, rule=cfg.cube_rule, min_count=cfg.min_cube_count)
    by_id = {s.scene: s for s in train_scenes}
    cubes = [c for c in cubes if np.any(by_id[c.scene].labels[c.indices] >= 0)]
    if len(cubes) < cfg.folds:
        raise InputError(f"{folder}: {len(cubes)} cubes with labelled voxels (more than {cfg.min_cube_count} voxels "
                         f"each) cannot make {cfg.folds} folds; lower min_cube_count, members or n_splits, or add "
                         f"scenes")
    splits = cv_splits([c.scene for c in cubes], test_scenes=test, n_splits=cfg.folds, seed=cfg.cv_seed)
    folds = [fold_data(scenes, cubes, splits[e]) for e in range(cfg.members)]
    fp = [[p.name, p.stat().st_size] for _, _, p in files]
    return TrainingData(folder, scenes, tuple(test), cubes, splits, folds, fp)

