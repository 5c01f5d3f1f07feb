"""Fixtures for the training tests: a tiny learnable ForestTrav dataset and a tiny configuration."""
from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest

from ftjax.features.sets import feature_set
from ftjax.io.foresttrav_csv import write_columns

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
#: 13 ohm_mr columns; the label is `secondary_sample_count > 0`, so a network can learn it from one feature
FEATURES = feature_set("ohm_mr")


def scene_columns(scene: int, cubes: int = 2, side: int = 14, seed: int = 0, unlabelled: bool = False):
    """One scene: `cubes` reference cubes side by side in x (40 voxels apart), each a contiguous side x side voxel
    patch of a gently sloped ground surface (a surface keeps the U-Net's coarse levels small, as real ground
    does). Returns the named columns (x, y, z, label, label_prob, label_obs, the 13 features)."""
    rng = np.random.default_rng([seed, scene])
    keys = []
    for c in range(cubes):
        gx, gy = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
        gz = (gx + 2 * gy) // 9
        keys.append(np.stack([gx.ravel() + 40 * c, gy.ravel(), gz.ravel()], 1))
    keys = np.concatenate(keys) + np.array([100 * scene, -7, 3])
    xyz = (keys + 0.5) * 0.1
    n = len(keys)
    feats = rng.normal(0.0, 1.0, (n, len(FEATURES))).astype(np.float32)
    label = (feats[:, 0] > 0).astype(np.int64)
    if unlabelled:
        label[:] = -1
    cols = OrderedDict(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], label=label,
                       label_prob=np.where(label >= 0, label.astype(np.float64), -1.0), label_obs=np.zeros(n, np.int64))
    for j, name in enumerate(FEATURES):
        cols[name] = feats[:, j]
    return cols


def write_dataset(root: Path, scenes: int = 3, **kw) -> Path:
    """root/lfe_hl_v0.1/{id}_2024_01_0{id}.csv for ids 1..scenes (the last is the test scene)."""
    folder = root / "lfe_hl_v0.1"
    for sid in range(1, scenes + 1):
        write_columns(folder / f"{sid}_2024_01_0{sid}T00_00_00Z.csv", scene_columns(sid, **kw))
    return root


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("tiny_data"))


@pytest.fixture(scope="session")
def small_config_path() -> Path:
    return CONFIGS / "train_small.yaml"


@pytest.fixture(scope="session")
def make_dataset():
    """`write_dataset(root, scenes=3, **scene_columns kw)`."""
    return write_dataset


@pytest.fixture(scope="session")
def make_scene():
    """`scene_columns(scene, **kw)`."""
    return scene_columns
