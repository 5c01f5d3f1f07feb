"""Training configuration: the `TrainConfig` schema, its YAML form and its checks (`spec/learning.md` §5).

A YAML file sets any subset of the fields; the rest keep their defaults (the paper's values, `configs/
train_default.yaml`). Nested mappings: `model` (the `UNetConfig` fields; `in_features` follows the feature set
when left out) and `augmentation` (the `AugmentConfig` fields). An unknown key, a value of the wrong kind or an
out-of-range value raises InputError naming the file and the key.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from ftjax.data.augment import PAPER_AUGMENT, AugmentConfig
from ftjax.data.cubes import MIN_CUBE_COUNT
from ftjax.data.folds import CV_SEED, CV_SPLITS
from ftjax.errors import InputError


def _default_model():
    from ftjax.models.unet import UNetConfig

    return UNetConfig()


def _check_fields(data, cls, source: str, prefix: str = ""):
    """data (None = empty) as a dict of `cls`'s fields, or InputError naming `source`, the key and the valid keys.
    prefix: the section's name in messages ("model." ...)."""
    if data is None:
        data = {}
    what = f"{prefix.rstrip('.')}: " if prefix else ""
    if not isinstance(data, dict):
        raise InputError(f"{source}: {what}expected a mapping of {cls.__name__} fields, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(map(str, set(data) - names))
    if unknown:
        raise InputError(f"{source}: unknown key(s) {', '.join(prefix + u for u in unknown)}; valid "
                         f"{prefix.rstrip('.') + ' ' if prefix else ''}keys: {', '.join(sorted(names))}")
    return dict(data)


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run.

    model:          UNetConfig (levels, channels c, skip key, in_features = len(feature set), classes 2).
    feature_set:    feature-set key (`ftjax.features.feature_set`), the model's input columns in order.
    voxel_size:     m, voxel edge of the data (keys = floor(xyz / voxel_size)).
    members:        ensemble size E; member e trains on CV fold e.
    n_splits:       CV folds; the run uses max(members, n_splits).
    cv_seed:        seed of the K-fold shuffle over the pooled cubes (the reference's 23111989).
    lr:             Adam learning rate.
    weight_decay:   coupled L2 added to the gradient of every parameter (torch Adam's weight_decay).
    batch_size:     cubes per step, per member (train and validation).
    max_epochs:     upper bound on epochs.
    patience:       epochs without a validation-loss improvement before a member stops.
    min_cube_count: a cube is kept when it holds more than this many voxels.
    cube_rule:      "reference" (scene-corner origin, by voxel mean) or "aligned" (on the voxel grid).
    augmentation:   AugmentConfig of the training cubes.
    class_weights:  (w_NTE, w_TR) of the cross-entropy (weighted mean, as torch's CrossEntropyLoss).
    seed:           seed of initialisation, augmentation and batch order (per member: derived from (seed, e)).
    """

    model: object = field(default_factory=_default_model)
    feature_set: str = "ohm_mr"
    voxel_size: float = 0.1
    members: int = 10
    n_splits: int = CV_SPLITS
    cv_seed: int = CV_SEED
    lr: float = 1e-4
    weight_decay: float = 9e-4
    batch_size: int = 64
    max_epochs: int = 250
    patience: int = 5
    min_cube_count: int = MIN_CUBE_COUNT
    cube_rule: str = "reference"
    augmentation: AugmentConfig = PAPER_AUGMENT
    class_weights: tuple = (1.0, 1.0)
    seed: int = 0

    def __post_init__(self):
        object.__setattr__(self, "class_weights", tuple(float(w) for w in self.class_weights))
        self.validate()

    # ------------------------------------------------------------------------------------------------------------
    def validate(self, source: str = "config") -> None:
        """Raise InputError (naming `source` and the field) for an inconsistent value."""
        from ftjax.features.sets import feature_set

        def bad(key, msg):
            raise InputError(f"{source}: {key}: {msg}")

        for key in ("members", "n_splits", "batch_size", "max_epochs", "patience"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                bad(key, f"must be a positive integer, got {v!r}")
        if self.n_splits < 2:
            bad("n_splits", f"must be at least 2, got {self.n_splits}")
        for key in ("min_cube_count", "seed", "cv_seed"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                bad(key, f"must be a non-negative integer, got {v!r}")
        for key in ("lr", "voxel_size"):
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not (math.isfinite(v) and v > 0):
                bad(key, f"must be a positive number, got {v!r}")
        v = self.weight_decay
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not (math.isfinite(v) and v >= 0):
            bad("weight_decay", f"must be a non-negative number, got {v!r}")
        if self.cube_rule not in ("reference", "aligned"):
            bad("cube_rule", f"must be 'reference' or 'aligned', got {self.cube_rule!r}")
        if len(self.class_weights) != 2 or not all(math.isfinite(w) and w >= 0 for w in self.class_weights) \
                or sum(self.class_weights) <= 0:
            bad("class_weights", f"must be two non-negative numbers (NTE, TR), not both 0; got "
                                 f"{list(self.class_weights)}")
        try:
            names = feature_set(self.feature_set)
        except KeyError as e:
            bad("feature_set", str(e.args[0]))
        if not isinstance(self.augmentation, AugmentConfig):
            bad("augmentation", "must be an AugmentConfig")
        if getattr(self.model, "in_features", len(names)) != len(names):
            bad("model.in_features", f"{self.model.in_features} does not match feature set {self.feature_set!r} "
                                     f"({len(names)} features); leave it out to follow the feature set")
        if getattr(self.model, "classes", 2) != 2:
            bad("model.classes", f"must be 2 (NTE, TR), got {self.model.classes}")

    @property
    def feature_names(self) -> tuple[str, ...]:
        from ftjax.features.sets import feature_set

        return tuple(feature_set(self.feature_set))

    @property
    def folds(self) -> int:
        """The number of CV folds of the run: max(members, n_splits)."""
        return max(self.members, self.n_splits)

    def replace(self, **kw) -> "TrainConfig":
        return dataclasses.replace(self, **kw)

    # ------------------------------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain YAML/JSON types (lists, not tuples); `from_dict(to_dict())` gives an equal config."""
        d = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "model":
                v = _model_dict(v)
            elif f.name == "augmentation":
                v = {k: list(x) if isinstance(x, tuple) else x for k, x in dataclasses.asdict(v).items()}
            elif isinstance(v, tuple):
                v = list(v)
            d[f.name] = v
        return d

    @staticmethod
    def from_dict(data, source: str = "config") -> "TrainConfig":
        """A TrainConfig from a mapping of (a subset of) its fields; InputError naming `source` and the key."""
        kw = _check_fields(data, TrainConfig, source)
        feats = kw.get("feature_set", TrainConfig.feature_set)
        if "model" in kw or "feature_set" in kw:
            kw["model"] = _model_from(kw.get("model"), feats, source)
        if "augmentation" in kw:
            kw["augmentation"] = _augment_from(kw["augmentation"], source)
        for k, v in kw.items():
            if k in ("lr", "weight_decay", "voxel_size") and isinstance(v, int) and not isinstance(v, bool):
                kw[k] = float(v)
            if k == "class_weights" and not isinstance(v, (list, tuple)):
                raise InputError(f"{source}: class_weights: must be a list of two numbers, got {v!r}")
            if k == "class_weights" and not all(isinstance(w, (int, float)) and not isinstance(w, bool) for w in v):
                raise InputError(f"{source}: class_weights: must be numbers, got {v!r}")
            if k in ("feature_set", "cube_rule") and not isinstance(v, str):
                raise InputError(f"{source}: {k}: must be a string, got {v!r}")
        try:
            cfg = TrainConfig(**kw)
        except InputError as e:
            msg = str(e)
            raise InputError(msg.replace("config: ", f"{source}: ", 1) if msg.startswith("config: ") else
                             f"{source}: {msg}") from None
        except (TypeError, ValueError) as e:
            raise InputError(f"{source}: {e}") from None
        return cfg

    @staticmethod
    def from_yaml(path) -> "TrainConfig":
        """Read a YAML training config (any subset of the fields)."""
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as e:
            raise InputError(f"{path}: cannot read the training configuration ({e})") from None
        return TrainConfig.from_dict(data, source=str(path))

    def dump_yaml(self, path) -> None:
        """Write every field (the resolved configuration of a run), atomically."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))
        tmp.replace(path)


def _model_dict(m) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in m.to_dict().items()}


def _model_from(data, feats, source):
    from ftjax.features.sets import feature_set
    from ftjax.models.unet import UNetConfig

    d = _check_fields(data, UNetConfig, source, "model.")
    if "in_features" not in d and isinstance(feats, str):
        try:
            d["in_features"] = len(feature_set(feats))
        except KeyError:
            pass  # reported by TrainConfig.validate with the key's name
    try:
        return UNetConfig.from_dict(d)
    except (TypeError, ValueError) as e:
        raise InputError(f"{source}: model: {e}") from None


def _augment_from(data, source):
    d = _check_fields(data, AugmentConfig, source, "augmentation.")
    for k in ("rotation_turns", "translation_voxels"):
        if k in d and not isinstance(d[k], (list, tuple)):
            raise InputError(f"{source}: augmentation.{k}: must be a list of integers, got {d[k]!r}")
    try:
        return AugmentConfig(**d)
    except InputError as e:
        raise InputError(f"{source}: {e}") from None
    except (TypeError, ValueError) as e:
        raise InputError(f"{source}: augmentation: {e}") from None


#: configuration fields a resumed run may change (the rest must equal the checkpoint's)
RESUMABLE_FIELDS = ("max_epochs",)


def config_differences(a: TrainConfig, b: TrainConfig, ignore=RESUMABLE_FIELDS) -> list[str]:
    """Dotted names of the fields where a and b differ (beyond `ignore`)."""
    da, db = a.to_dict(), b.to_dict()
    out = []
    for k in da:
        if k in ignore:
            continue
        if isinstance(da[k], dict):
            out += [f"{k}.{j}" for j in sorted(set(da[k]) | set(db.get(k, {})))
                    if da[k].get(j) != db.get(k, {}).get(j)]
        elif da[k] != db.get(k):
            out.append(k)
    return out
