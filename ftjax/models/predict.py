"""Ensemble prediction over voxel clouds of any size: one pass, or xy tiles whose interiors equal one pass.

A voxel's logits depend only on voxels within 2**L voxels of it (L levels: 1 + sum 2^l down, the same up, 1 for
the head), on which coarse sites exist nearby, and on TorchSparse's batch-wide `coords_min` filter. A tile
therefore takes its core plus a halo of `halo` voxels (default 2**(L+1), twice the dependency radius, so the
sites that feed the core are complete) and passes the whole cloud's minimum as `cmin`; its core voxels then get
the values a single pass over the whole cloud gives (tested). Row capacities come from `row_bucket`, so clouds
of similar size reuse one compiled program.
"""
from __future__ import annotations

import numpy as np

from ftjax.errors import InputError
from ftjax.models.ensemble import (Ensemble, combine, ensemble_probs, ensemble_probs_scaled, fold_scalers,
                                   shared_input)
from ftjax.sparse.geometry import build_geometry, pad_rows

#: a cloud with more rows than this is predicted in tiles
MAX_ROWS = 200_000


def member_probs(ens: Ensemble, keys, features, cmin=None) -> np.ndarray:
    """[E, N] float32 probabilities of every member for one cloud in one pass.

    keys: [N, 3] int voxel keys (floor(xyz / voxel_size), unique); features: [N, F] float32 scaled features
    shared by all members, or [E, N, F] (each member's own scaler applied).
    """
    keys = np.asarray(keys)
    feats = np.asarray(features, np.float32)
    n = len(keys)
    if feats.shape[-2] != n:
        raise InputError(f"predict: {n} voxel keys but {feats.shape[-2]} feature rows")
    if feats.shape[-1] != ens.cfg.in_features:
        raise InputError(f"predict: the model takes {ens.cfg.in_features} features, got {feats.shape[-1]}")
    if n == 0:
        return np.zeros((ens.members, 0), np.float32)
    geom, spec, _ = build_geometry(keys, levels=ens.cfg.levels, cmin=cmin)
    cap = spec.capacities[0]
    if feats.ndim == 2:
        (x,), _ = pad_rows(cap, feats)
        p = ensemble_probs(ens, geom, x)
    else:
        if feats.shape[0] != ens.members:
            raise InputError(f"predict: per-member features for {feats.shape[0]} members, the ensemble has "
                             f"{ens.members}")
        x = np.zeros((ens.members, cap, feats.shape[-1]), np.float32)
        x[:, :n] = feats
        p = ensemble_probs_scaled(ens, geom, x)
    return np.asarray(p)[:, :n]


def tile_plan(keys, tile: int, halo: int) -> list:
    """[(core_rows, tile_rows)]: xy tiles of `tile` voxels; tile_rows are the rows within `halo` voxels (xy) of
    the core, core_rows (a subset) the rows whose key lies in the core. Every row is in exactly one core."""
    k = np.asarray(keys, np.int64)
    t = np.floor_divide(k[:, :2] - k[:, :2].min(axis=0), tile)
    lo = k[:, :2].min(axis=0)
    out = []
    for tx, ty in np.unique(t, axis=0):
        core = np.flatnonzero((t[:, 0] == tx) & (t[:, 1] == ty))
        c_lo = lo + np.array([tx, ty]) * tile
        inside = np.all((k[:, :2] >= c_lo - halo) & (k[:, :2] < c_lo + tile + halo), axis=1)
        out.append((core, np.flatnonzero(inside)))
    return out


def all_member_probs(ens: Ensemble, keys, features, tile: int | None = None, halo: int | None = None,
                     max_rows: int = MAX_ROWS, scalers=None) -> np.ndarray:
    """[E, N] float32 probabilities of every member for a voxel cloud of any size.

    keys [N, 3] int (unique voxel keys). features: [N, F] or [E, N, F] scaled (see `member_probs`), or, with
    `scalers` = (mean [E, F], scale [E, F]), the raw [N, F] features: each member's scaler is then folded into
    its first layer (`fold_scalers`) so that all members share one input. Clouds over `max_rows` rows (or any
    cloud when `tile` is given) go in xy tiles of `tile` voxels (default 256) with a halo of `halo` voxels.
    """
    if scalers is not None:
        ens, center = fold_scalers(ens, *scalers)
        features = shared_input(features, center)
    keys = np.asarray(keys)
    if keys.ndim != 2 or keys.shape[1] != 3:
        raise InputError(f"predict: keys must be [N, 3], got {keys.shape}")
    n = len(keys)
    if tile is None and n <= max_rows:
        return member_probs(ens, keys, features)
    tile = 256 if tile is None else int(tile)
    halo = 2 ** (ens.cfg.levels + 1) if halo is None else int(halo)
    feats = np.asarray(features, np.float32)
    cmin = keys.min(axis=0) if n else None
    probs = np.zeros((ens.members, n), np.float32)
    for core, rows in tile_plan(keys, tile, halo):
        p = member_probs(ens, keys[rows], feats[..., rows, :], cmin=cmin)
        probs[:, core] = p[:, np.searchsorted(rows, core)]
    return probs


def predict(ens: Ensemble, keys, features, rule: str = "vote", **kw):
    """Ensemble traversability of a voxel cloud: (prob [N] float32, var [N] float32, numpy). rule: "vote" (the
    paper: mean of the members' p > 0.5) or "mean_prob"; the other arguments are `all_member_probs`'."""
    prob, var = combine(all_member_probs(ens, keys, features, **kw), rule)
    return np.asarray(prob), np.asarray(var)
