"""TrainConfig: defaults, YAML round trip, the shipped configs, and bad files naming the file and the key."""
from __future__ import annotations

from pathlib import Path

import pytest

from ftjax.data.augment import PAPER_AUGMENT, REFERENCE_AUGMENT
from ftjax.errors import InputError
from ftjax.train.config import TrainConfig, config_differences

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def test_defaults_are_the_papers():
    c = TrainConfig()
    assert (c.model.levels, c.model.channels, c.model.skip, c.model.in_features) == (5, 12, "s3", 13)
    assert (c.feature_set, c.voxel_size, c.members, c.n_splits) == ("ohm_mr", 0.1, 10, 10)
    assert (c.lr, c.weight_decay, c.batch_size, c.max_epochs, c.patience) == (1e-4, 9e-4, 64, 250, 5)
    assert (c.min_cube_count, c.cube_rule, c.class_weights, c.seed) == (150, "reference", (1.0, 1.0), 0)
    assert c.augmentation == PAPER_AUGMENT
    assert c.folds == 10 and c.replace(members=12).folds == 12


def test_shipped_configs():
    assert TrainConfig.from_yaml(CONFIGS / "train_default.yaml") == TrainConfig()
    ref = TrainConfig.from_yaml(CONFIGS / "train_reference.yaml")
    assert ref.augmentation == REFERENCE_AUGMENT and ref.model.channels == 16 and ref.patience == 25
    small = TrainConfig.from_yaml(CONFIGS / "train_small.yaml")
    assert (small.model.levels, small.model.channels, small.members) == (3, 4, 2)


@pytest.mark.parametrize("name", ["train_default.yaml", "train_reference.yaml", "train_small.yaml"])
def test_every_yaml_line_is_commented(name):
    for i, line in enumerate((CONFIGS / name).read_text().splitlines(), 1):
        assert not line.strip() or "#" in line, f"{name}:{i} has no comment: {line!r}"


def test_yaml_round_trip(tmp_path):
    c = TrainConfig.from_yaml(CONFIGS / "train_reference.yaml").replace(members=3, seed=7, class_weights=(2.0, 0.5))
    c.dump_yaml(tmp_path / "c.yaml")
    assert TrainConfig.from_yaml(tmp_path / "c.yaml") == c
    assert TrainConfig.from_dict(c.to_dict()) == c


def test_feature_set_sets_in_features(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("feature_set: occ\nmodel: {channels: 4, levels: 3}\n")
    c = TrainConfig.from_yaml(p)
    assert c.model.in_features == 2 and c.feature_names == ("mean_count", "occupancy_log_probability")


@pytest.mark.parametrize("text, needle", [
    ("lrr: 0.1\n", "lrr"),
    ("model: {chanels: 4}\n", "model.chanels"),
    ("augmentation: {prune: 0.1}\n", "augmentation.prune"),
    ("members: 0\n", "members"),
    ("members: two\n", "members"),
    ("lr: -1\n", "lr"),
    ("n_splits: 1\n", "n_splits"),
    ("cube_rule: round\n", "cube_rule"),
    ("class_weights: [1, 2, 3]\n", "class_weights"),
    ("feature_set: nosuchthing\n", "feature_set"),
    ("model: {in_features: 5}\n", "in_features"),
    ("augmentation: {prune_chance: 2}\n", "prune_chance"),
    ("model: {levels: 7}\n", "levels"),
    ("- 1\n", "mapping"),
    ("a: [\n", "cannot read"),
])
def test_bad_files_name_file_and_key(tmp_path, text, needle):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(InputError) as e:
        TrainConfig.from_yaml(p)
    assert str(p) in str(e.value) and needle in str(e.value)


def test_config_differences_ignore_max_epochs():
    a = TrainConfig()
    assert config_differences(a, a.replace(max_epochs=3)) == []
    assert config_differences(a, a.replace(seed=1, model=a.model.replace(channels=16))) == ["model.channels", "seed"]
