"""Ensemble training: every member advances in one jitted step over the member axis E (vmapped, or
`lax.map`ped on the CPU: `ftjax.models.ensemble.member_axis`).

A step takes, per member, its own batch of cubes ([B, C] padded, `ftjax.data.CubeBatch`), PRNG key, parameters,
BatchNorm statistics and optax state, and does: augment (`augment_cube_batch`) -> flatten to [B*C] rows ->
`compact_rows` (valid rows first, capacity = the geometry spec's level-0 rows) -> `build_geometry_core` (static
`GeometrySpec`) -> forward(train=True) -> cross-entropy over labelled valid voxels (label >= 0; torch's weighted
mean, `sum(w_y * ce) / sum(w_y)`) -> gradients -> optax update (`chain(add_decayed_weights(wd), adam(lr))`:
torch Adam's coupled L2 on every parameter). A member that has stopped early, or has no batch left in this
epoch, gets an empty batch and an `active` flag of False: its parameters, statistics, optimizer state and key
stay unchanged (`jnp.where`), so each member's trajectory is the one it would have trained alone.

The geometry's sticky error bits come back to the host with the losses (the step's one transfer). Non-zero
bits: the host grows the spec (`grow_spec`) and redoes the step from the unchanged state; nothing is dropped.
Shapes (the GeometrySpec and the cube capacity C) only grow during a run (`Trainer`), so they settle after the
first steps and compiles stay few; they are saved in the checkpoint, so a resumed run uses the shapes an
uninterrupted one would. `Trainer.compiles` counts the (kind, C, spec) signatures run.

Validation runs in eval mode (running BatchNorm statistics), unaugmented, and accumulates per member the
loss sum, label weight and confusion counts on the device; val loss is the weighted mean over all labelled
voxels of the member's validation cubes. Early stopping: `patience` epochs without a strictly lower val loss
stop a member; each member's best parameters and statistics are kept.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from ftjax.errors import CapacityError, InputError

#: redo a step at most this many times with a grown spec before giving up
MAX_GROWS = 16


# ----------------------------------------------------------------------------------------------------------------
# Seeds
# ----------------------------------------------------------------------------------------------------------------
def member_seed(seed: int, member: int, stream: int) -> int:
    """A 31-bit seed for (run seed, member id, stream): stream 1 the augmentation key, 2 + epoch the batch order
    (initialisation uses `ftjax.models.ensemble.member_keys`). Member e of a run with seed s gets the same numbers whatever the ensemble
    size."""
    return int(np.random.SeedSequence([int(seed), int(member), int(stream)]).generate_state(1)[0]) & 0x7FFFFFFF


def shuffle_seed(seed: int, member: int, epoch: int) -> int:
    """Seed of member `member`'s batch order in epoch `epoch` (0-based): a function of these only, so a resumed
    run draws the same batches as an uninterrupted one without storing a numpy RNG state."""
    return member_seed(seed, member, 2 + int(epoch))


# ----------------------------------------------------------------------------------------------------------------
# State
# ----------------------------------------------------------------------------------------------------------------
@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class TrainState:
    """Device state of E members (every leaf has a leading axis E).

    params, stats: the Ensemble's parameters and BatchNorm statistics (`ftjax.models.ensemble`).
    opt_state: optax state. best_params, best_stats: the weights of each member's lowest val loss so far.
    keys: [E, 2] uint32 PRNG keys (augmentation), advanced only by a member's active steps.
    model: static UNetConfig.
    """

    params: object
    stats: object
    opt_state: object
    best_params: object
    best_stats: object
    keys: jax.Array
    model: object = field(metadata=dict(static=True))


@dataclass
class Progress:
    """Host bookkeeping of E members (numpy). epoch: epochs finished. best_val_loss [E] float64 (inf before the
    first validation), best_epoch [E] int64 (1-based, 0 = none), bad_epochs [E] int64 (epochs since the best),
    stopped [E] bool, best_val_mcc / best_val_f1 [E] float64 (at the best epoch), epochs_trained [E] int64."""

    epoch: int
    best_val_loss: np.ndarray
    best_epoch: np.ndarray
    bad_epochs: np.ndarray
    stopped: np.ndarray
    best_val_mcc: np.ndarray
    best_val_f1: np.ndarray
    epochs_trained: np.ndarray

    @staticmethod
    def new(members: int) -> "Progress":
        z = np.zeros(members, np.int64)
        return Progress(0, np.full(members, np.inf), z.copy(), z.copy(), np.zeros(members, bool),
                        np.zeros(members), np.zeros(members), z.copy())

    def arrays(self) -> dict:
        """As a dict of numpy arrays (for the checkpoint)."""
        d = {k: np.asarray(v) for k, v in dataclasses.asdict(self).items()}
        d["epoch"] = np.asarray(self.epoch, np.int64)
        return d

    @staticmethod
    def from_arrays(d) -> "Progress":
        return Progress(int(np.asarray(d["epoch"])), *(np.array(d[k]) for k in (
            "best_val_loss", "best_epoch", "bad_epochs", "stopped", "best_val_mcc", "best_val_f1",
            "epochs_trained")))


def make_optimizer(lr, weight_decay):
    """torch.optim.Adam(lr, weight_decay) semantics: L2 added to the gradient before Adam (not AdamW).
    lr and weight_decay may be traced scalars (the train step takes them as arguments, so changing them does not
    recompile)."""
    import optax

    return optax.chain(optax.add_decayed_weights(weight_decay), optax.adam(lr))


@functools.lru_cache(maxsize=None)
def _init_fn(model_cfg):
    """Jitted init keys [E] -> (params, stats, opt_state), cached per model, so a process initialises every run
    of one model with one compile."""
    from ftjax.models.ensemble import init_ensemble

    @jax.jit
    def init(keys):
        ens = init_ensemble(model_cfg, keys.shape[0], keys=keys)
        opt = jax.vmap(make_optimizer(1.0, 0.0).init)(ens.params)  # the state's shapes do not depend on lr, wd
        return ens.params, ens.stats, opt

    return init


def init_train_state(cfg, member_ids) -> TrainState:
    """Fresh state for the members `member_ids` (their init and augmentation seeds derive from cfg.seed and the
    id, so member e is the same network whether it trains alone or beside others)."""
    from ftjax.models.ensemble import member_keys

    ids = [int(m) for m in member_ids]
    params, stats, opt = _init_fn(cfg.model)(member_keys(cfg.seed, ids))
    keys = jnp.stack([jax.random.PRNGKey(member_seed(cfg.seed, m, 1)) for m in ids]).astype(jnp.uint32)
    copy = functools.partial(jax.tree.map, lambda a: jnp.array(a, copy=True))
    return TrainState(params, stats, opt, copy(params), copy(stats), keys, cfg.model)


def abstract_train_state(cfg, member_ids) -> TrainState:
    """The ShapeDtypeStructs of `init_train_state` (a restore target), without computing it."""
    return jax.eval_shape(lambda: init_train_state(cfg, member_ids))


def take_members(tree, index):
    """Members `index` (an int slice or index array) of a pytree with a leading member axis."""
    return jax.tree.map(lambda a: a[index], tree)


@jax.jit
def _select(flag, new, old):
    """Per member: new where flag [E] else old (leaves [E, ...])."""
    def sel(a, b):
        f = jnp.reshape(flag, flag.shape + (1,) * (a.ndim - 1))
        return jnp.where(f, a, b)
    return jax.tree.map(sel, new, old)


# ----------------------------------------------------------------------------------------------------------------
# The jitted member steps
# ----------------------------------------------------------------------------------------------------------------
def weighted_ce(logits, labels, mask, class_weights):
    """(loss sum, weight sum) of torch's weighted CE over rows with mask and label >= 0.

    logits [C, 2] float32, labels [C] int32, mask [C] bool, class_weights [2] float32.
    """
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    y = jnp.clip(labels, 0, 1).astype(jnp.int32)
    nll = -jnp.take_along_axis(logp, y[:, None], axis=1)[:, 0]
    w = jnp.where(mask & (labels >= 0), class_weights[y], jnp.float32(0))
    return jnp.sum(w * nll), jnp.sum(w)


#: an error bit of our own beside the geometry's: more valid rows than level 0 holds (the host sizes level 0 from
#: the unpruned row count, so this would be a bug, not a capacity to grow)
ROWS_OVERFLOW = 1 << 30


def _rows(batch, capacity: int):
    """A CubeBatch [B, C] -> compacted rows (coords [R, 3] int32, batch [R] int32, features [R, F] float32,
    labels [R] int32, mask [R] bool, overflow [] bool) with R = capacity, valid rows first."""
    from ftjax.sparse import compact_rows

    b, c = batch.mask.shape
    coords = batch.coords.reshape(b * c, 3).astype(jnp.int32)
    bidx = jnp.broadcast_to(jnp.arange(b, dtype=jnp.int32)[:, None], (b, c)).reshape(-1)
    feats = batch.features.reshape(b * c, -1).astype(jnp.float32)
    labels = batch.labels.reshape(-1).astype(jnp.int32)
    mask = batch.mask.reshape(-1)
    mask, coords, bidx, feats, labels, overflow = compact_rows(mask, capacity, coords, bidx, feats, labels)
    return coords, bidx, feats, labels, mask, overflow


def _error(geom, overflow):
    return geom.error | jnp.where(overflow, jnp.int32(ROWS_OVERFLOW), jnp.int32(0))


@functools.lru_cache(maxsize=None)
def _train_step_fn(model_cfg, augment, class_weights: tuple, axis: str):
    """The jitted E-member train step for one model, augmentation and loss (cached, so every Trainer of a process
    shares the compiled programs). Its `hyper` argument is [2] float32 (lr, weight_decay)."""
    import optax

    from ftjax.data.batching import augment_cube_batch
    from ftjax.models.ensemble import forward, over_members
    from ftjax.sparse import build_geometry_core

    cw = jnp.asarray(class_weights, jnp.float32)

    def member(params, stats, opt_state, key, batch, active, hyper, spec):
        tx = make_optimizer(hyper[0], hyper[1])
        key_next, k_aug = jax.random.split(key)
        aug = augment_cube_batch(k_aug, batch, augment)
        coords, bidx, feats, labels, mask, overflow = _rows(aug, spec.capacities[0])
        geom = build_geometry_core(coords, bidx, mask, spec)

        def loss_fn(p):
            logits, new_stats = forward(model_cfg, p, stats, geom, feats, True)
            s, w = weighted_ce(logits, labels, mask, cw)
            return s / jnp.maximum(w, jnp.float32(1e-12)), (new_stats, w)

        (loss, (new_stats, w)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, new_opt = tx.update(grads, opt_state, params)
        new_params = optax.apply_updates(params, updates)
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(active, a, b), new, old)  # noqa: E731
        return (keep(new_params, params), keep(new_stats, stats), keep(new_opt, opt_state),
                jnp.where(active, key_next, key), loss, w, geom.counts, _error(geom, overflow))

    @functools.partial(jax.jit, static_argnames=("spec",))
    def step(params, stats, opt_state, keys, batch, active, hyper, spec):
        one = functools.partial(member, hyper=hyper, spec=spec)
        return over_members(lambda a: one(*a), (params, stats, opt_state, keys, batch, active), axis)

    return step


@functools.lru_cache(maxsize=None)
def _eval_step_fn(model_cfg, class_weights: tuple, axis: str):
    """The jitted E-member evaluation step: eval mode, no augmentation. Returns per member the confusion counts
    [4] int64 (tp, fp, tn, fn), the loss sum and label weight (float32), the geometry's site counts [L] and its
    error."""
    from ftjax.models.ensemble import forward, over_members
    from ftjax.sparse import build_geometry_core

    cw = jnp.asarray(class_weights, jnp.float32)

    def member(params, stats, batch, spec):
        coords, bidx, feats, labels, mask, overflow = _rows(batch, spec.capacities[0])
        geom = build_geometry_core(coords, bidx, mask, spec)
        logits, _ = forward(model_cfg, params, stats, geom, feats, False)
        s, w = weighted_ce(logits, labels, mask, cw)
        pred = jnp.argmax(logits, axis=-1) == 1
        lab = mask & (labels >= 0)
        y = labels == 1
        conf = jnp.stack([jnp.sum(lab & pred & y), jnp.sum(lab & pred & ~y), jnp.sum(lab & ~pred & ~y),
                          jnp.sum(lab & ~pred & y)]).astype(jnp.int64)
        return conf, s, w, geom.counts, _error(geom, overflow)

    @functools.partial(jax.jit, static_argnames=("spec",))
    def step(params, stats, batch, spec):
        one = functools.partial(member, spec=spec)
        return over_members(lambda a: one(*a), (params, stats, batch), axis)

    return step


# ----------------------------------------------------------------------------------------------------------------
# Host driver
# ----------------------------------------------------------------------------------------------------------------
def stack_batches(batches, batch_size: int, n_features: int, min_capacity: int = 0):
    """Per-member CubeBatches (None: an empty batch) -> (one CubeBatch [E, B, C], active [E] bool), C = the
    largest capacity (at least min_capacity); rows beyond a member's own capacity are padding (mask False,
    label -1)."""
    from ftjax.data.batching import CubeBatch, pad_batch

    filled = [pad_batch([], batch_size, n_features=n_features) if b is None else b for b in batches]
    cap = max([b.capacity for b in filled] + [int(min_capacity)])

    def pad(a, fill):
        a = np.asarray(a)
        if a.shape[1] == cap:
            return a
        width = [(0, 0), (0, cap - a.shape[1])] + [(0, 0)] * (a.ndim - 2)
        return np.pad(a, width, constant_values=fill)

    out = {}
    for f in dataclasses.fields(CubeBatch):
        vals = [np.asarray(getattr(b, f.name)) for b in filled]
        if f.name in ("coords", "features", "labels", "label_obs", "mask"):
            fill = {"labels": -1, "mask": False}.get(f.name, 0)
            vals = [pad(v, fill) for v in vals]
        out[f.name] = np.stack(vals)
    return CubeBatch(**out), np.array([b is not None for b in batches])


def spec_key(spec) -> dict:
    """A GeometrySpec as JSON (for the checkpoint)."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(spec).items()}


def spec_from(d):
    """`spec_key`'s inverse."""
    from ftjax.sparse import GeometrySpec

    return GeometrySpec(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})


def spec_union(a, b):
    """The elementwise larger of two GeometrySpecs (None counts as nothing)."""
    if a is None:
        return b
    if b is None:
        return a
    return dataclasses.replace(a, capacities=tuple(map(max, a.capacities, b.capacities)),
                               grid_cells=tuple(map(max, a.grid_cells, b.grid_cells)))


#: coarse-level site counts of the unaugmented cubes are scaled by this for a step's spec: a turn, mirror or odd
#: shift changes which sites the stride-2 rule makes, and the batch-wide coords_min filter keeps a few more
COUNT_MARGIN = 1.25
KINDS = ("train_step", "eval_step")


class Trainer:
    """Runs train and eval steps for one configuration and owns their static shapes.

    Each step kind keeps one GeometrySpec and one cube capacity C that only grow: a step uses the union of the
    kind's spec and what its batch needs (level 0: the largest member's valid rows; coarser levels: the members'
    summed per-cube site counts (`ftjax.sparse.level_counts`, cached per cube) times COUNT_MARGIN; grids: every
    cube's box and its quarter turn), so after the first steps of a run the shapes settle and nothing compiles
    any more. Overflow (the geometry's error bits) grows the spec (`grow_spec`, to the reported site counts) and
    redoes the step. `state()` / `Trainer(cfg, state=...)` carry the shapes across a resume. fixed_spec: use this
    spec (grown on overflow) for every step instead.
    """

    def __init__(self, cfg, state: dict | None = None, fixed_spec=None):
        self.cfg = cfg
        state = state or {}
        self.specs = {k: (spec_from(state["specs"][k]) if state.get("specs", {}).get(k) else None) for k in KINDS}
        self.cube_caps = {k: int(state.get("cube_caps", {}).get(k, 0)) for k in KINDS}
        self.fixed_spec = fixed_spec
        self.signatures = set()
        self.grows = 0
        self._sizes = {}
        from ftjax.models.ensemble import member_axis

        self._train = _train_step_fn(cfg.model, cfg.augmentation, tuple(cfg.class_weights), member_axis())
        self._hyper = jnp.asarray([cfg.lr, cfg.weight_decay], jnp.float32)
        self._eval = _eval_step_fn(cfg.model, tuple(cfg.class_weights), member_axis())

    def state(self) -> dict:
        """The shapes in use, as JSON (checkpoint metadata)."""
        return {"specs": {k: (spec_key(v) if v is not None else None) for k, v in self.specs.items()},
                "cube_caps": dict(self.cube_caps)}

    @property
    def compiles(self) -> dict:
        """Distinct (step kind, C, spec) signatures run by this Trainer: each is one XLA compile at most."""
        out = {k: 0 for k in KINDS}
        for kind, *_ in self.signatures:
            out[kind] += 1
        return out

    def _cube_size(self, coords):
        """(site counts [L], lo [3], hi [3]) of one cube's voxel keys [n, 3] int32, cached by content."""
        import hashlib

        from ftjax.sparse.geometry import level_counts

        c = np.ascontiguousarray(coords, np.int32)
        key = (len(c), hashlib.blake2b(c.tobytes(), digest_size=16).digest())
        hit = self._sizes.get(key)
        if hit is None:
            hit = (np.asarray(level_counts(c, None, self.cfg.model.levels), np.int64), c.min(axis=0), c.max(axis=0))
            self._sizes[key] = hit
        return hit

    def needed_spec(self, stacked):
        """The GeometrySpec a stacked [E, B, C] batch needs (before the kind's running union)."""
        from ftjax.sparse.geometry import GeometrySpec, grid_cells_for, row_bucket

        levels = self.cfg.model.levels
        e, b = stacked.mask.shape[:2]
        counts = np.zeros((e, levels), np.int64)
        corners, ids = [], []
        for i in range(e):
            for j in range(b):
                n = int(stacked.mask[i, j].sum())
                if n == 0:
                    continue
                cnt, lo, hi = self._cube_size(stacked.coords[i, j, :n])   # pad_batch puts a cube's rows first
                counts[i] += cnt
                span = (hi - lo).astype(np.int64)
                turned = lo + span[[1, 0, 2]]                              # a quarter turn swaps x and y extents
                corners += [lo, hi, lo, turned]
                ids += [len(ids) // 4] * 4
        need = counts.max(axis=0)
        caps = [row_bucket(need[0])] + [row_bucket(int(np.ceil(need[l] * COUNT_MARGIN))) for l in range(1, levels)]
        corners = np.asarray(corners, np.int64).reshape(-1, 3)
        cells = grid_cells_for(corners, np.asarray(ids, np.int64), levels, num_batches=b)
        return GeometrySpec(levels, tuple(caps), tuple(cells), b)

    def _run(self, kind, fn, args, n_host, stacked):
        """fn(*args, spec) until its geometry error (the last output) is 0; the counts are the output before it.
        Returns (outputs, the last n_host outputs on the host)."""
        from ftjax.sparse import grow_spec

        if self.fixed_spec is not None:
            spec = self.fixed_spec
            if spec.capacities[0] < int(stacked.mask.reshape(stacked.mask.shape[0], -1).sum(axis=1).max()):
                raise CapacityError(f"fixed geometry spec {spec} holds fewer level-0 rows than the batch")
        else:
            spec = spec_union(self.specs[kind], self.needed_spec(stacked))
        for _ in range(MAX_GROWS):
            self.signatures.add((kind, int(stacked.coords.shape[2]), spec))
            out = fn(*args, spec=spec)
            host = jax.device_get(out[-n_host:])
            err = int(np.bitwise_or.reduce(np.asarray(host[-1]).reshape(-1).astype(np.int64)))
            if err == 0:
                break
            if err & ROWS_OVERFLOW:
                raise CapacityError(f"{kind}: more valid rows than the spec's level 0 ({spec.capacities[0]})")
            spec = grow_spec(spec, err, counts=np.asarray(host[-2]))
            self.grows += 1
        else:
            raise CapacityError(f"the geometry still overflows (error bits {err:#x}) after {MAX_GROWS} grows; "
                                f"spec {spec}")
        if self.fixed_spec is not None:
            self.fixed_spec = spec
        else:
            self.specs[kind] = spec
        self.cube_caps[kind] = max(self.cube_caps[kind], int(stacked.coords.shape[2]))
        return out, host

    def train_step(self, ts: TrainState, batches) -> tuple:
        """One step of every member. batches: [E] CubeBatch or None (inactive). Returns (new TrainState,
        loss [E] float32, label weight [E] float32)."""
        stacked, active = stack_batches(batches, self.cfg.batch_size, self.cfg.model.in_features,
                                        self.cube_caps["train_step"])
        out, host = self._run("train_step", self._train,
                              (ts.params, ts.stats, ts.opt_state, ts.keys, stacked, jnp.asarray(active),
                               self._hyper), 4, stacked)
        params, stats, opt, keys = out[:4]
        loss, w = np.asarray(host[0]), np.asarray(host[1])
        return dataclasses.replace(ts, params=params, stats=stats, opt_state=opt, keys=keys), loss, w

    def evaluate(self, params, stats, sets) -> list:
        """Eval-mode loss and confusion of E members. sets: [E] list of CubeData or None (skipped).
        Returns [E] of None or dict(loss (weighted mean; nan without labels), weight, confusion (tp, fp, tn, fn))."""
        from ftjax.data.batching import iterate_batches

        e = len(sets)
        nf = self.cfg.model.in_features
        b = self.cfg.batch_size
        iters = [iter(iterate_batches(s, b, shuffle=False)) if s else iter(()) for s in sets]
        n_steps = max([math.ceil(len(s) / b) for s in sets if s] + [0])
        conf = np.zeros((e, 4), np.int64)
        loss = np.zeros(e)
        weight = np.zeros(e)
        for _ in range(n_steps):
            batches = [next(it, None) for it in iters]
            stacked, _ = stack_batches(batches, b, nf, self.cube_caps["eval_step"])
            _, host = self._run("eval_step", self._eval, (params, stats, stacked), 5, stacked)
            c, s, w = (np.asarray(h) for h in host[:3])
            conf += c
            loss += s.astype(np.float64)
            weight += w.astype(np.float64)
        out = []
        for i in range(e):
            if not sets[i]:
                out.append(None)
                continue
            out.append({"loss": loss[i] / weight[i] if weight[i] > 0 else float("nan"), "weight": weight[i],
                        "confusion": conf[i]})
        return out


# ----------------------------------------------------------------------------------------------------------------
# Epochs
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class EpochResult:
    """One finished epoch: rows (one dict per member that trained: epoch, member, train_loss, val_loss, val_mcc,
    val_f1, best) and the time it took (s)."""

    epoch: int
    rows: list
    seconds: float


def spread_members(ts: TrainState) -> TrainState:
    """On several accelerators (GPUs of one or more hosts after `jax.distributed.initialize()`), the members
    split over them (`ftjax.models.ensemble.shard_members`) when they divide evenly; unchanged on the CPU, whose
    extra devices serve the mapper and whose members run mapped (`member_axis`)."""
    from ftjax.models.ensemble import member_axis, shard_members

    n = len(jax.devices())
    e = int(jax.tree.leaves(ts.params)[0].shape[0])
    if n < 2 or member_axis() != "vmap" or jax.default_backend() == "cpu" or e % n:
        return ts
    return shard_members(ts)


def fit(cfg, folds, member_ids, ts: TrainState | None = None, progress: Progress | None = None,
        trainer: Trainer | None = None, on_epoch=None, bar=None):
    """Train the members `member_ids` (ensemble member e uses folds[e], a `folds.FoldData`) until cfg.max_epochs
    or every member stopped. ts/progress/trainer: resume from them (default: fresh). on_epoch(ts, progress,
    result, trainer) runs after every epoch (checkpointing). bar: a tqdm bar (one tick per epoch). Returns
    (ts, progress, trainer).
    """
    from ftjax.data.batching import iterate_batches
    from ftjax.eval.metrics import Confusion, from_confusion

    e = len(member_ids)
    if len(folds) != e:
        raise InputError(f"train: {len(folds)} folds for {e} members")
    ts = init_train_state(cfg, member_ids) if ts is None else ts
    ts = spread_members(ts)
    progress = Progress.new(e) if progress is None else progress
    trainer = Trainer(cfg) if trainer is None else trainer
    b = cfg.batch_size
    while progress.epoch < cfg.max_epochs and not np.all(progress.stopped):
        t0 = time.perf_counter()
        epoch = progress.epoch  # 0-based index of the epoch being run
        active = ~progress.stopped
        iters = [iter(iterate_batches(folds[i].train, b, seed=shuffle_seed(cfg.seed, member_ids[i], epoch)))
                 if active[i] else iter(()) for i in range(e)]
        n_steps = max(math.ceil(len(folds[i].train) / b) for i in range(e) if active[i])
        loss_sum = np.zeros(e)
        w_sum = np.zeros(e)
        for s in range(n_steps):
            batches = [next(it, None) for it in iters]
            ts, loss, w = trainer.train_step(ts, batches)
            for i, bt in enumerate(batches):
                if bt is not None:
                    loss_sum[i] += float(loss[i]) * float(w[i])
                    w_sum[i] += float(w[i])
            if bar is not None:
                bar.set_postfix_str(f"epoch {epoch + 1} step {s + 1}/{n_steps}")
        val = trainer.evaluate(ts.params, ts.stats, [folds[i].val if active[i] else None for i in range(e)])
        improved = np.zeros(e, bool)
        rows = []
        for i in range(e):
            if not active[i]:
                continue
            v = val[i]
            m = from_confusion(Confusion.from_array(v["confusion"]))
            vl = float(v["loss"])
            better = (progress.best_epoch[i] == 0) or (vl < progress.best_val_loss[i])
            if better:
                improved[i] = True
                progress.best_val_loss[i] = vl
                progress.best_epoch[i] = epoch + 1
                progress.bad_epochs[i] = 0
                progress.best_val_mcc[i] = m["mcc"]
                progress.best_val_f1[i] = m["f1"]
            else:
                progress.bad_epochs[i] += 1
                if progress.bad_epochs[i] >= cfg.patience:
                    progress.stopped[i] = True
            progress.epochs_trained[i] += 1
            rows.append({"epoch": epoch + 1, "member": int(member_ids[i]),
                         "train_loss": loss_sum[i] / w_sum[i] if w_sum[i] > 0 else float("nan"),
                         "val_loss": vl, "val_mcc": m["mcc"], "val_f1": m["f1"], "best": int(better)})
        flag = jnp.asarray(improved)
        ts = dataclasses.replace(ts, best_params=_select(flag, ts.params, ts.best_params),
                                 best_stats=_select(flag, ts.stats, ts.best_stats))
        progress.epoch = epoch + 1
        result = EpochResult(epoch + 1, rows, time.perf_counter() - t0)
        if on_epoch is not None:
            on_epoch(ts, progress, result, trainer)
        if bar is not None:
            vals = [r["val_loss"] for r in rows]
            bar.set_postfix_str(f"epoch {epoch + 1} val_loss {np.nanmean(vals):.4f} active "
                                f"{int(np.sum(~progress.stopped))}/{e}", refresh=False)
            bar.update(1)
    return ts, progress, trainer


def best_ensemble(ts: TrainState):
    """The Ensemble of the members' best weights (`ftjax.models.ensemble.Ensemble`)."""
    from ftjax.models.ensemble import Ensemble

    return Ensemble(ts.best_params, ts.best_stats, ts.model)


def member_probs(ens, keys, features_list) -> np.ndarray:
    """[E, N] float64 TR probability of every member on one cloud, eval mode, all members in one vmapped pass
    (large clouds in tiles: `ftjax.models.predict.all_member_probs`), member e's input scaled with its own scaler.

    keys: [N, 3] int32 voxel keys (unique); features_list: [E] of [N, F] float32 (member e's scaling)."""
    from ftjax.models.predict import all_member_probs

    keys = np.asarray(keys, np.int32)
    if not len(features_list):
        return np.zeros((0, len(keys)))
    return np.asarray(all_member_probs(ens, keys, np.stack(features_list).astype(np.float32)), np.float64)


def combine_probs(probs, rule: str) -> tuple[np.ndarray, np.ndarray]:
    """(prob [N], var [N]) of [E, N] member probabilities under `rule` ("vote" | "mean_prob")."""
    from ftjax.models.ensemble import combine

    p, v = combine(jnp.asarray(probs, jnp.float32), rule=rule)
    return np.asarray(p, np.float64), np.asarray(v, np.float64)


def heldout_metrics(ens, folds) -> dict:
    """Metrics of the held-out test scene(s), predicted whole: per member (its own scaler) and the ensemble
    under both rules. A voxel is TR when its probability is > 0.5. Returns {} without test scenes."""
    from ftjax.eval.metrics import classification_metrics

    if not folds or not folds[0].test:
        return {}
    n_test = len(folds[0].test)
    per_member = [[] for _ in folds]
    vote, mean = [], []
    labels = []
    for t in range(n_test):
        keys = folds[0].test[t].coords
        probs = member_probs(ens, keys, [f.test[t].features for f in folds])
        for i in range(len(folds)):
            per_member[i].append(probs[i])
        vote.append(combine_probs(probs, "vote")[0])
        mean.append(combine_probs(probs, "mean_prob")[0])
        labels.append(folds[0].test[t].labels)
    y = np.concatenate(labels)
    out = {"members": [classification_metrics(y, np.concatenate(p) > 0.5) for p in per_member],
           "vote": classification_metrics(y, np.concatenate(vote) > 0.5),
           "mean_prob": classification_metrics(y, np.concatenate(mean) > 0.5)}
    return out
