"""An ensemble of E U-Nets as one pytree with a leading member axis, run with `jax.vmap`.

The NNX module is split once into its graph definition (static, rebuilt from the config) and two states:
`params` (nnx.Param) and `stats` (BatchNorm running statistics, nnx.BatchStat); every leaf carries the member
axis E first. A forward pass merges one member's states into the graph, so `jax.vmap(forward)` (or `jax.lax.map`, see
`member_axis`) runs all members over one shared geometry or over per-member batches.

Combining members (`combine`): the paper's rule ("vote", default) is the mean of the members' binary decisions
(p_e > 0.5); "mean_prob" is the reference code's mean softmax probability. Both return the population variance
of the members' probabilities beside it.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import lru_cache, partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ftjax.errors import InputError
from ftjax.models.unet import UNet, UNetConfig

RULES = ("vote", "mean_prob")


@lru_cache(maxsize=32)
def graphdef(cfg: UNetConfig):
    """The static graph definition of a UNet with this config (built abstractly, no weights computed)."""
    abstract = nnx.eval_shape(lambda: UNet(cfg, rngs=nnx.Rngs(0)))
    return nnx.split(abstract, nnx.Param, nnx.BatchStat)[0]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Ensemble:
    """cfg: static UNetConfig; params, stats: nnx.State pytrees whose leaves are [E, ...]."""

    params: nnx.State
    stats: nnx.State
    cfg: UNetConfig = field(metadata=dict(static=True))

    @property
    def members(self) -> int:
        return int(jax.tree.leaves(self.params)[0].shape[0])

    def member(self, i: int) -> "Ensemble":
        """Member i as a one-member ensemble."""
        take = lambda a: a[i:i + 1]
        return Ensemble(jax.tree.map(take, self.params), jax.tree.map(take, self.stats), self.cfg)


def _init_one(cfg: UNetConfig, key):
    model = UNet(cfg, rngs=nnx.Rngs(params=key))
    _, params, stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    return params, stats


def member_keys(seed: int, members):
    """The members' initialisation keys: fold_in(key(seed), e) for every member id e (`members`: a count E, for
    ids 0..E-1, or the ids themselves), so member e's weights do not depend on which members train beside it."""
    ids = range(members) if isinstance(members, int) else members
    base = jax.random.key(int(seed))
    return jnp.stack([jax.random.fold_in(base, int(e)) for e in ids])


@lru_cache(maxsize=32)
def _init_fn(cfg: UNetConfig):
    """The jitted, vmapped initialiser of one config (cached: one compile per config and member count)."""
    return jax.jit(jax.vmap(partial(_init_one, cfg)))


def init_ensemble(cfg: UNetConfig, members: int = 10, seed: int = 0, keys=None) -> Ensemble:
    """E freshly initialised members (TorchSparse init). keys: [E] PRNG keys (default `member_keys(seed, E)`)."""
    if keys is None:
        keys = member_keys(seed, members)
    params, stats = _init_fn(cfg)(keys)
    return Ensemble(params, stats, cfg)


def forward(cfg: UNetConfig, params, stats, geom, x, train: bool = False):
    """One member: (logits [C_0, classes], new stats). Vmap it over members (params/stats leading axis)."""
    model = nnx.merge(graphdef(cfg), params, stats, copy=True)  # fresh Variables: train mode may update them
    logits = model(geom, x, train=train)
    _, _, new_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    return logits, new_stats


def _member_probs(cfg, params, stats, geom, x):
    logits, _ = forward(cfg, params, stats, geom, x, train=False)
    return jax.nn.softmax(logits.astype(jnp.float32), axis=-1)[:, 1]


def member_axis() -> str:
    """How the members of an ensemble run: "vmap" (one batched program; the default off the CPU) or "map"
    (`jax.lax.map`: the members one after another inside one jitted program; the CPU default). Measured on the
    project's 2-core CPU: the 10-member forward pass on a 32k-voxel map took 0.87 s mapped against 1.40 s vmapped,
    and a 4-member training step 4.1 s against 11 s (XLA:CPU's batched gathers and scatters are slow). Both give
    the same numbers (tested). FTJAX_MEMBER_AXIS=vmap|map overrides."""
    env = os.environ.get("FTJAX_MEMBER_AXIS")
    if env in ("vmap", "map"):
        return env
    return "map" if jax.default_backend() == "cpu" else "vmap"


def over_members(fn, args, axis: str | None = None):
    """fn over the leading member axis of the pytree `args` (vmapped or mapped, `member_axis()`), stacked."""
    if (axis or member_axis()) == "map":
        return jax.lax.map(fn, args)
    return jax.vmap(fn)(args)


@partial(jax.jit, static_argnames=("cfg", "axis"))
def _ensemble_probs(cfg, params, stats, geom, x, axis):
    return over_members(lambda a: _member_probs(cfg, a[0], a[1], geom, x), (params, stats), axis)


def ensemble_probs(ens: Ensemble, geom, x):
    """[E, C_0] float32 traversable probabilities (softmax[:, 1]) of every member, eval mode, one shared geometry
    and input x [C_0, F] (the same scaled features for every member)."""
    return _ensemble_probs(ens.cfg, ens.params, ens.stats, geom, jnp.asarray(x, jnp.float32), axis=member_axis())


@partial(jax.jit, static_argnames=("cfg", "axis"))
def _ensemble_probs_per_member(cfg, params, stats, geom, x, axis):
    return over_members(lambda a: _member_probs(cfg, a[0], a[1], geom, a[2]), (params, stats, x), axis)


def ensemble_probs_scaled(ens: Ensemble, geom, x):
    """As `ensemble_probs`, with per-member inputs x [E, C_0, F] (each member's own scaler applied)."""
    return _ensemble_probs_per_member(ens.cfg, ens.params, ens.stats, geom, jnp.asarray(x, jnp.float32),
                                      axis=member_axis())


def fold_scalers(ens: Ensemble, mean, scale):
    """Fold every member's feature scaler into its first convolution, so all members read one shared input.

    mean, scale: [E, F] float (member e's StandardScaler). Returns (ensemble with in_features F + 1, center [F]
    float64): feed it `shared_input(raw, center)`, i.e. [raw - center, 1] on valid rows. Member e's first layer
    then computes sum_k ((x - mean_e) / scale_e)[n_k] W_e[k] exactly up to float32 rounding, because the conv is
    linear: W'_e[k] = [W_e[k] / scale_e ; -((mean_e - center) / scale_e) W_e[k]]. A shared input lets the
    vmapped first layer gather once for all members. center = the members' mean of means keeps x - center small.
    """
    mean = np.asarray(mean, np.float64)
    scale = np.asarray(scale, np.float64)
    e, f = mean.shape
    if scale.shape != (e, f) or e != ens.members or f != ens.cfg.in_features:
        raise InputError(f"fold_scalers: scalers {mean.shape}/{scale.shape} do not match {ens.members} members "
                         f"x {ens.cfg.in_features} features")
    center = mean.mean(axis=0)
    pure = nnx.to_pure_dict(ens.params)
    w = np.asarray(pure["encoder"][0]["conv"]["kernel"], np.float64)                   # [E, 27, F, c]
    shift = (mean - center) / scale                                                     # [E, F]
    w_in = w / scale[:, None, :, None]
    w_one = -np.einsum("ef,ekfc->ekc", shift, w)[:, :, None, :]
    pure["encoder"][0]["conv"]["kernel"] = jnp.asarray(np.concatenate([w_in, w_one], axis=2), jnp.float32)
    cfg = ens.cfg.replace(in_features=f + 1)
    params = jax.eval_shape(lambda: init_ensemble(cfg, e).params)
    nnx.replace_by_pure_dict(params, pure)
    return Ensemble(params, ens.stats, cfg), center


def shared_input(raw, center, capacity: int | None = None) -> np.ndarray:
    """[raw - center, 1] as float32 ([N, F + 1]), zero-padded to `capacity` rows: the input of `fold_scalers`."""
    raw = np.asarray(raw, np.float64)
    n = len(raw)
    out = np.zeros((n if capacity is None else capacity, raw.shape[1] + 1), np.float32)
    out[:n, :-1] = raw - center
    out[:n, -1] = 1.0
    return out


def shard_members(tree, devices=None):
    """Place a pytree whose leaves carry the member axis E first (an Ensemble, a training state) with that axis
    split over `devices` (default all of `jax.devices()`): a `NamedSharding` over a 1-D mesh named "members".
    jitted steps then run each device's members there (with `member_axis()` "vmap": the SPMD partitioner splits
    a vmapped axis, not a mapped loop). E must be a multiple of the device count. Across hosts, call
    `jax.distributed.initialize()` first and pass `jax.devices()` (all hosts' devices)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = list(jax.devices() if devices is None else devices)
    leaves = jax.tree.leaves(tree)
    e = int(leaves[0].shape[0]) if leaves else 0
    if e % len(devices):
        raise InputError(f"shard_members: {e} members do not split evenly over {len(devices)} devices")
    mesh = Mesh(np.asarray(devices), ("members",))

    def put(a):
        spec = PartitionSpec("members", *([None] * (a.ndim - 1)))
        return jax.device_put(a, NamedSharding(mesh, spec))

    return jax.tree.map(put, tree)


def combine(probs, rule: str = "vote"):
    """probs [E, N] -> (prob [N], var [N]): "vote" = mean of (p > 0.5), "mean_prob" = mean p; var = population
    variance of p over members."""
    if rule not in RULES:
        raise InputError(f"ensemble rule must be one of {RULES}, got {rule!r}")
    p = jnp.asarray(probs, jnp.float32)
    var = jnp.var(p, axis=0)
    if rule == "vote":
        return jnp.mean((p > 0.5).astype(jnp.float32), axis=0), var
    return jnp.mean(p, axis=0), var
