"""Standard scaler as arrays (scikit-learn `StandardScaler()` semantics, `spec/learning.md` §2 "Normalization").

Fit on the stacked features of the training cubes of one fold only; the same scaler transforms train,
validation and test. mean_ is the per-feature mean, scale_ the population standard deviation (ddof 0), with
scale_ = 1 for (numerically) constant features, as scikit-learn's `_is_constant_feature` decides:
var <= n eps var + (n |mean| eps)^2. Statistics are computed in float64; transformed features are float32.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ftjax.errors import InputError


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Scaler:
    """mean_: [F] float64, scale_: [F] float64 (> 0), var_: [F] float64, n_samples_seen: [] int64."""

    mean_: jax.Array
    scale_: jax.Array
    var_: jax.Array
    n_samples_seen: jax.Array


@jax.jit
def _fit(x, w):
    n = jnp.sum(w)
    nn = jnp.maximum(n, 1.0)
    mean = jnp.sum(x * w[:, None], axis=0) / nn
    var = jnp.sum(((x - mean) ** 2) * w[:, None], axis=0) / nn
    eps = jnp.finfo(jnp.float64).eps
    constant = var <= n * eps * var + (n * mean * eps) ** 2
    scale = jnp.where(constant, 1.0, jnp.sqrt(var))
    return mean, scale, var, n


def fit_scaler(features, mask=None) -> Scaler:
    """features: [N, F] (or [B, C, F] padded) float; mask: matching [N] / [B, C] bool of valid rows, or None."""
    x = jnp.asarray(features, jnp.float64)
    if x.ndim < 2:
        raise InputError(f"scaler: features must be [N, F] or [B, C, F], got shape {x.shape}")
    f = x.shape[-1]
    x = x.reshape(-1, f)
    w = jnp.ones(x.shape[0], jnp.float64) if mask is None else jnp.asarray(mask, jnp.float64).reshape(-1)
    if w.shape[0] != x.shape[0]:
        raise InputError(f"scaler: mask has {w.shape[0]} rows for {x.shape[0]} feature rows")
    if float(jnp.sum(w)) == 0:
        raise InputError("scaler: no valid rows to fit on (empty training fold?)")
    if not bool(jnp.all(jnp.isfinite(jnp.where(w[:, None] > 0, x, 0.0)))):
        raise InputError("scaler: features contain NaN/inf; the feature extraction should write finite values")
    mean, scale, var, n = _fit(x, w)
    return Scaler(mean, scale, var, n.astype(jnp.int64))


@jax.jit
def transform(scaler: Scaler, features):
    """(x - mean_) / scale_ in float64, returned as float32. features: [..., F]."""
    x = jnp.asarray(features, jnp.float64)
    return ((x - scaler.mean_) / scaler.scale_).astype(jnp.float32)


def transform_np(scaler: Scaler, features) -> np.ndarray:
    """Host (numpy) version of `transform`, for many differently sized arrays without a compile per shape."""
    x = np.asarray(features, np.float64)
    return ((x - np.asarray(scaler.mean_)) / np.asarray(scaler.scale_)).astype(np.float32)


@jax.jit
def inverse_transform(scaler: Scaler, scaled):
    """x * scale_ + mean_, float64. scaled: [..., F]."""
    return jnp.asarray(scaled, jnp.float64) * scaler.scale_ + scaler.mean_


def save_scaler(path, scaler: Scaler, feature_names=None) -> None:
    """Write an .npz with mean_, scale_, var_, n_samples_seen and (optionally) feature_names."""
    arrays = {k: np.asarray(getattr(scaler, k)) for k in ("mean_", "scale_", "var_", "n_samples_seen")}
    if feature_names is not None:
        names = [str(n) for n in feature_names]
        if len(names) != arrays["mean_"].shape[0]:
            raise InputError(f"scaler: {len(names)} feature names for {arrays['mean_'].shape[0]} features")
        arrays["feature_names"] = np.array(names)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)  # write then rename: nothing half-written on error
    tmp.replace(path)


def load_scaler(path) -> tuple[Scaler, list[str] | None]:
    """Read `save_scaler`'s file: (Scaler, feature_names or None)."""
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read scaler ({e})") from None
    missing = [k for k in ("mean_", "scale_") if k not in z.files]
    if missing:
        raise InputError(f"{path}: scaler file lacks {missing}; write it with ftjax.data.save_scaler")
    mean = jnp.asarray(z["mean_"], jnp.float64)
    scale = jnp.asarray(z["scale_"], jnp.float64)
    var = jnp.asarray(z["var_"], jnp.float64) if "var_" in z.files else scale ** 2
    n = jnp.asarray(z["n_samples_seen"] if "n_samples_seen" in z.files else 0, jnp.int64)
    names = [str(s) for s in z["feature_names"]] if "feature_names" in z.files else None
    return Scaler(mean, scale, var, n), names
