"""Cube augmentation on integer voxel coordinates: pruning, quarter turns, mirroring, translation (jitted, pure).

Every function takes a PRNG key and fixed-shape arrays, `coords [C, 3] int32` voxel keys (absolute), `features
[C, F]`, `labels [C, ...]` and `mask [C] bool` (rows with mask False are padding), and returns arrays of the same
shapes. Rows never move: a transform changes a row's coordinates (and pruning clears its mask) but leaves its
features and labels in the same row, so labels stay attached to their voxels by construction.

Geometry works in doubled coordinates u = 2k + 1 (twice the voxel centre, in voxel units), where a voxel centre
is an odd integer. A quarter turn about z through the point Q/2 maps odd integers to odd integers exactly when
Q_x and Q_y have the same parity (Q on a voxel corner, both even, or on a voxel centre, both odd, in the xy
plane); mirroring through Q/2 keeps odd integers odd for any integer Q. So the grid maps onto itself, distinct
voxels stay distinct, and four quarter turns are the identity, all in exact integer arithmetic.

The rotation centre (`center="cube"`) is the centre of the cube's occupied bounding box, moved by half a voxel in
y when needed to satisfy the parity rule; an aligned 32-voxel cube's centre is its corner-lattice midpoint, so
such a cube maps onto itself. `center="origin"` turns and mirrors about the world origin (a voxel corner), as
the reference code does in metres before flooring.

Order, as in the reference (`T = Trans . Mirror . Rot`): prune, rotate, mirror x / y, translate x / y.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp

from ftjax.errors import InputError


@dataclass(frozen=True)
class AugmentConfig:
    """prune_chance: per-voxel drop probability. rotation_chance: probability of turning at all; the turn is then
    drawn uniformly from `rotation_turns` (counter-clockwise quarter turns about +z). mirror_chance: independent
    probability of flipping x and of flipping y. translation_chance: probability of translating; tx and ty are
    then drawn independently and uniformly from `translation_voxels`. center: "cube" or "origin"."""

    prune_chance: float = 0.05
    rotation_chance: float = 1.0
    rotation_turns: tuple = (0, 1, 2, 3)
    mirror_chance: float = 0.5
    translation_chance: float = 0.5
    translation_voxels: tuple = tuple(range(-10, 0)) + tuple(range(1, 11))
    center: str = "cube"

    def __post_init__(self):
        for name in ("prune_chance", "rotation_chance", "mirror_chance", "translation_chance"):
            v = float(getattr(self, name))
            if not 0.0 <= v <= 1.0:
                raise InputError(f"augmentation: {name} = {v} must be a probability in [0, 1]")
        object.__setattr__(self, "rotation_turns", tuple(int(t) % 4 for t in self.rotation_turns))
        object.__setattr__(self, "translation_voxels", tuple(int(t) for t in self.translation_voxels))
        if not self.rotation_turns or not self.translation_voxels:
            raise InputError("augmentation: rotation_turns and translation_voxels must not be empty")
        if self.center not in ("cube", "origin"):
            raise InputError(f"augmentation: center must be 'cube' or 'origin', got {self.center!r}")

    def replace(self, **kw) -> "AugmentConfig":
        return dataclasses.replace(self, **kw)


#: the paper: 5 % pruning, mirroring, all four quarter turns (uniform) about the cube centre, a translation of
#: 1-10 voxels with 50 % chance. The paper gives no mirror probability: 0.5 is the 2023 reference config (the one
#: whose translation settings match the paper's).
PAPER_AUGMENT = AugmentConfig()
#: the shipped reference configs: 50 % rotation by one of 0, -90, -180 degrees (`coords @ R` with n in {0,1,2})
#: about the world origin, mirror 25 % per axis, translation 25 % from {-5..-1, 1..4} voxels.
REFERENCE_AUGMENT = AugmentConfig(prune_chance=0.05, rotation_chance=0.5, rotation_turns=(0, 3, 2),
                                  mirror_chance=0.25, translation_chance=0.25,
                                  translation_voxels=tuple(range(-5, 0)) + tuple(range(1, 5)), center="origin")


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Transform:
    """One drawn cube transform: turns [] int32 (ccw quarter turns), mirror_x/mirror_y [] bool,
    shift [2] int32 (voxels in x, y)."""

    turns: jax.Array
    mirror_x: jax.Array
    mirror_y: jax.Array
    shift: jax.Array


@partial(jax.jit, static_argnames=("config",))
def draw_transform(key, config: AugmentConfig = PAPER_AUGMENT) -> Transform:
    """Draw the rotation, mirrors and translation of one cube (not pruning)."""
    kr, kt, kmx, kmy, kc, ks = jax.random.split(key, 6)
    turns_set = jnp.asarray(config.rotation_turns, jnp.int32)
    turn = turns_set[jax.random.randint(kt, (), 0, len(config.rotation_turns))]
    turn = jnp.where(jax.random.uniform(kr) < config.rotation_chance, turn, 0)
    mx = jax.random.uniform(kmx) < config.mirror_chance
    my = jax.random.uniform(kmy) < config.mirror_chance
    shifts = jnp.asarray(config.translation_voxels, jnp.int32)
    s = shifts[jax.random.randint(ks, (2,), 0, len(config.translation_voxels))]
    s = jnp.where(jax.random.uniform(kc) < config.translation_chance, s, 0)
    return Transform(turn.astype(jnp.int32), mx, my, s.astype(jnp.int32))


@jax.jit
def cube_center2(coords, mask):
    """Doubled rotation centre Q [3] int32 of the occupied bounding box (kmin + kmax + 1), y moved by one
    half-voxel when Q_x, Q_y have different parity. An empty mask gives Q = 0."""
    big = jnp.iinfo(jnp.int32).max
    c = coords.astype(jnp.int32)
    kmin = jnp.min(jnp.where(mask[:, None], c, big), axis=0)
    kmax = jnp.max(jnp.where(mask[:, None], c, -big), axis=0)
    q = jnp.where(jnp.any(mask), kmin + kmax + 1, 0)
    return fix_parity(q)


def fix_parity(q2):
    """Make Q_y have Q_x's parity (the quarter-turn condition), by adding one to Q_y when needed."""
    q2 = jnp.asarray(q2, jnp.int32)
    return q2.at[1].add(jnp.mod(q2[0] - q2[1], 2))


@jax.jit
def rotate_quarter(coords, turns, center2):
    """Turn voxel keys [C, 3] int32 by `turns` ccw quarter turns about z through center2/2 (doubled, parity-fixed
    by the caller). Exact integers."""
    u = 2 * coords.astype(jnp.int32) + 1
    d = u[:, :2] - center2[:2]
    dx, dy = d[:, 0], d[:, 1]
    t = jnp.mod(turns, 4)
    rx = jnp.select([t == 0, t == 1, t == 2], [dx, -dy, -dx], dy)
    ry = jnp.select([t == 0, t == 1, t == 2], [dy, dx, -dy], -dx)
    xy = (jnp.stack([rx, ry], axis=1) + center2[:2] - 1) // 2
    return jnp.concatenate([xy, coords[:, 2:].astype(jnp.int32)], axis=1)


def mirror(coords, mirror_x, mirror_y, center2):
    """Flip x and/or y of voxel keys [C, 3] through center2/2 (doubled)."""
    u = 2 * coords.astype(jnp.int32) + 1
    fx = jnp.where(mirror_x, 2 * center2[0] - u[:, 0], u[:, 0])
    fy = jnp.where(mirror_y, 2 * center2[1] - u[:, 1], u[:, 1])
    xy = (jnp.stack([fx, fy], axis=1) - 1) // 2
    return jnp.concatenate([xy, coords[:, 2:].astype(jnp.int32)], axis=1)


@jax.jit
def apply_transform(coords, transform: Transform, center2):
    """Rotation, then mirrors, then translation (reference order) of voxel keys [C, 3] -> [C, 3] int32."""
    c = rotate_quarter(coords, transform.turns, center2)
    c = mirror(c, transform.mirror_x, transform.mirror_y, center2)
    return c.at[:, :2].add(transform.shift)


def prune(key, mask, prune_chance: float):
    """Keep voxel i iff U(0,1) > prune_chance (reference rule). mask [C] bool -> [C] bool."""
    return mask & (jax.random.uniform(key, mask.shape) > prune_chance)


@partial(jax.jit, static_argnames=("config",))
def augment(key, coords, features, labels, mask, config: AugmentConfig = PAPER_AUGMENT, center2=None):
    """Augment one cube. coords [C, 3] int32, features [C, F], labels [C, ...], mask [C] bool.

    center2: optional [3] int32 doubled rotation centre (e.g. `2 * cube_lo_key + nvoxel` for an aligned cube);
    by default `cube_center2` of the unpruned mask, or 0 with config.center == "origin".
    Returns (coords [C, 3] int32, features, labels, mask [C] bool).
    """
    k_prune, k_tf = jax.random.split(key)
    if config.center == "origin":
        q = jnp.zeros(3, jnp.int32)
    elif center2 is None:
        q = cube_center2(coords, mask)
    else:
        q = fix_parity(center2)
    tf = draw_transform(k_tf, config)
    out = apply_transform(coords, tf, q)
    new_mask = prune(k_prune, mask, config.prune_chance)
    return out, features, labels, new_mask


@partial(jax.jit, static_argnames=("config",))
def augment_batch(key, coords, features, labels, mask, config: AugmentConfig = PAPER_AUGMENT, center2=None):
    """`augment` over a batch with independent draws: coords [B, C, 3], features [B, C, F], labels [B, C, ...],
    mask [B, C]; center2 optional [B, 3]. Returns the four batch arrays."""
    keys = jax.random.split(key, coords.shape[0])
    if center2 is None:
        return jax.vmap(lambda k, c, f, l, m: augment(k, c, f, l, m, config))(keys, coords, features, labels,
                                                                               mask)
    return jax.vmap(lambda k, c, f, l, m, q: augment(k, c, f, l, m, config, q))(keys, coords, features, labels,
                                                                                 mask, center2)
