"""`FeatureCloud`: one row per voxel, coordinates plus named float32 features."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import jax
import numpy as np


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class FeatureCloud:
    """A voxel cloud with named features (host numpy arrays; a pytree, so it can also hold device arrays).

    coords: [V, 3] float64, m — the decoded voxel mean positions (ForestTrav's x, y, z), not voxel centres.
    keys: [V, 3] int32 — global voxel indices (floor(p / voxel_size) for map origin 0).
    features: [V, F] float32 — column j is the feature `names[j]`.
    names: tuple of F column names (static).
    """

    coords: np.ndarray
    keys: np.ndarray
    features: np.ndarray
    names: tuple[str, ...] = field(metadata=dict(static=True))

    def __post_init__(self):
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"duplicate feature names in {self.names}")
        v = self.coords.shape[0]
        if self.coords.shape != (v, 3) or self.keys.shape != (v, 3) or self.features.shape != (v, len(self.names)):
            raise ValueError(f"inconsistent shapes: coords {self.coords.shape}, keys {self.keys.shape}, "
                             f"features {self.features.shape} for {len(self.names)} names")

    def __len__(self) -> int:
        return self.coords.shape[0]

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"feature {name!r} is not in this cloud; it has {list(self.names)}") from None

    def column(self, name: str) -> np.ndarray:
        """[V] float32 view of one feature."""
        return self.features[:, self.index(name)]

    def select(self, names) -> "FeatureCloud":
        """The same voxels with only `names`, in that order (e.g. a feature set from `feature_set(key)`)."""
        names = tuple(names)
        idx = [self.index(n) for n in names]
        return dataclasses.replace(self, features=self.features[:, idx], names=names)

    def take(self, rows) -> "FeatureCloud":
        """A subset of voxels (boolean mask or index array)."""
        return dataclasses.replace(self, coords=self.coords[rows], keys=self.keys[rows],
                                   features=self.features[rows])

    def with_columns(self, columns: dict[str, np.ndarray]) -> "FeatureCloud":
        """Append (or replace) named [V] columns, cast to float32."""
        names = list(self.names)
        feats = [self.features[:, i] for i in range(len(names))]
        for n, col in columns.items():
            col = np.asarray(col, dtype=np.float32).reshape(len(self))
            if n in names:
                feats[names.index(n)] = col
            else:
                names.append(n)
                feats.append(col)
        f = np.stack(feats, axis=1) if feats else np.zeros((len(self), 0), np.float32)
        return dataclasses.replace(self, features=f, names=tuple(names))
