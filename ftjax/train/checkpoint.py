"""Training checkpoints (orbax): the one module of ftjax that reads and writes them.

Layout: `RUN/checkpoint/` is an orbax CheckpointManager folder with one step per finished epoch (the latest
kept; orbax writes a step to a temporary folder and renames it when complete, so a crash never leaves a half
step behind). Each step holds three items:

* `state`: the whole training state (every member's parameters, batch statistics, optimizer state, best
  parameters and statistics, PRNG keys, early-stopping counters), as a flat mapping `leaf_00000 ...` of arrays,
  one per pytree leaf in `jax.tree_util` order; the leaves' key paths are in the metadata, so a restore checks
  that the checkpoint's structure is the one asked for.
* `best`: only the best parameters and statistics (what prediction needs), flattened the same way.
* `meta`: JSON. `format` ("ftjax checkpoint"), `format_version`, `config` (the resolved TrainConfig),
  `feature_names` (model-input order), `voxel_size` (m), `coordinates` (how voxel keys are made: floor(xyz /
  voxel_size), absolute, no origin shift), `scalers` (per member `mean_` / `scale_` lists, float64 exact), and
  whatever run bookkeeping the trainer adds (epoch, metrics history, geometry specs, ...).

Every restore is given an abstract target (shapes and dtypes, `jax.ShapeDtypeStruct`), built from the
configuration with `jax.eval_shape`, never from the files alone. Anything that is not such a checkpoint (a
missing folder, a foreign orbax checkpoint, truncated files) raises InputError "... is not an ftjax checkpoint".
"""
from __future__ import annotations

import logging
from pathlib import Path

import jax
import numpy as np

from ftjax.errors import InputError

FORMAT = "ftjax checkpoint"
FORMAT_VERSION = 1
COORDINATES = "floor(xyz/voxel_size), absolute"
ITEMS = ("state", "best", "meta")


def _ocp():
    import orbax.checkpoint as ocp

    # orbax reports every save/restore through absl at INFO/WARNING; a CLI run wants one line per epoch at most
    logging.getLogger("absl").setLevel(logging.ERROR)
    return ocp


def checkpoint_dir(run_dir) -> Path:
    """RUN/checkpoint; a path that already ends in the checkpoint folder is returned as is."""
    p = Path(run_dir)
    return p if p.name == "checkpoint" else p / "checkpoint"


def _manager(directory: Path, create: bool):
    ocp = _ocp()
    opts = ocp.CheckpointManagerOptions(max_to_keep=1, enable_async_checkpointing=False, create=create)
    return ocp.CheckpointManager(directory, options=opts, item_names=ITEMS)


def flatten(tree) -> tuple[dict, list[str]]:
    """A pytree -> ({"leaf_00000": array, ...}, [key path strings]) in jax.tree_util leaf order."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return ({f"leaf_{i:05d}": v for i, (_, v) in enumerate(leaves)},
            [jax.tree_util.keystr(p) for p, _ in leaves])


def _abstract(tree) -> dict:
    """ShapeDtypeStructs (on the default device) of a pytree of arrays or ShapeDtypeStructs, flattened."""
    flat, _ = flatten(tree)
    dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return {k: jax.ShapeDtypeStruct(np.shape(v), v.dtype, sharding=dev) for k, v in flat.items()}


def _unflatten(template, flat: dict):
    import jax.numpy as jnp

    treedef = jax.tree_util.tree_structure(template)
    # through the host: orbax returns arrays committed to a device, and jit keys its cache on that, so restored
    # state would compile every step anew beside the programs a fresh run has; uncommitted arrays share them
    leaves = [jnp.asarray(np.asarray(flat[f"leaf_{i:05d}"])) for i in range(treedef.num_leaves)]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def has_checkpoint(run_dir) -> bool:
    """True when RUN/checkpoint exists at all (valid or not)."""
    return checkpoint_dir(run_dir).exists()


def save_checkpoint(run_dir, epoch: int, state, best, meta: dict) -> Path:
    """Write step `epoch` (state and best: pytrees of arrays; meta: JSON-able dict) and drop older steps.

    The format keys and the leaf paths are added to meta here. Returns the checkpoint folder.
    """
    ocp = _ocp()
    d = checkpoint_dir(run_dir)
    flat_state, state_paths = flatten(state)
    flat_best, best_paths = flatten(best)
    meta = dict(meta, format=FORMAT, format_version=FORMAT_VERSION, state_paths=state_paths,
                best_paths=best_paths, epoch=int(epoch))
    mngr = _manager(d.absolute(), create=True)
    try:
        mngr.save(int(epoch), args=ocp.args.Composite(state=ocp.args.StandardSave(flat_state),
                                                      best=ocp.args.StandardSave(flat_best),
                                                      meta=ocp.args.JsonSave(meta)), force=True)
        mngr.wait_until_finished()
    finally:
        mngr.close()
    return d


def _not_ours(d: Path, why: str) -> InputError:
    return InputError(f"{d} is not an ftjax checkpoint ({why}); point --model/--out at a run folder written by "
                      f"`ftjax train`, or pass --overwrite to `ftjax train` to start that run afresh")


def _open(run_dir):
    d = checkpoint_dir(run_dir)
    if not d.is_dir():
        raise _not_ours(d, "no such folder")
    try:
        mngr = _manager(d.absolute(), create=False)
        step = mngr.latest_step()
    except Exception as e:  # orbax raises assorted types for foreign folders
        raise _not_ours(d, f"orbax cannot read it: {type(e).__name__}: {e}") from None
    if step is None:
        mngr.close()
        raise _not_ours(d, "it holds no finished step")
    return d, mngr, step


def _restore(d, mngr, step, **items):
    ocp = _ocp()
    try:
        return mngr.restore(step, args=ocp.args.Composite(**items))
    except Exception as e:
        raise _not_ours(d, f"step {step} cannot be restored: {type(e).__name__}: {str(e)[:300]}") from None


def _check_meta(d, meta) -> dict:
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise _not_ours(d, "its metadata lacks format = 'ftjax checkpoint'")
    if meta.get("format_version") != FORMAT_VERSION:
        raise InputError(f"{d}: checkpoint format version {meta.get('format_version')} is not the version this "
                         f"ftjax reads ({FORMAT_VERSION}); retrain, or use the ftjax version that wrote it")
    for k in ("config", "feature_names", "voxel_size", "coordinates", "scalers"):
        if k not in meta:
            raise _not_ours(d, f"its metadata lacks {k!r}")
    return meta


def read_metadata(run_dir) -> dict:
    """The latest step's metadata (checked to be an ftjax checkpoint's)."""
    d, mngr, step = _open(run_dir)
    try:
        out = _restore(d, mngr, step, meta=_ocp().args.JsonRestore())
    finally:
        mngr.close()
    return _check_meta(d, out["meta"])


def _check_paths(d, meta, key, template):
    _, paths = flatten(template)
    saved = meta.get(key)
    if saved != paths:
        extra = sorted(set(saved or []) ^ set(paths))[:4]
        raise _not_ours(d, f"its {key.split('_')[0]} tree differs from this configuration's model "
                           f"(e.g. {extra})")


def restore_checkpoint(run_dir, state_template=None, best_template=None) -> tuple:
    """(state, best, meta) of the latest step. Templates: pytrees (arrays or ShapeDtypeStructs) with the
    structure that was saved; None skips that item (returned as None)."""
    d, mngr, step = _open(run_dir)
    ocp = _ocp()
    try:
        meta = _check_meta(d, _restore(d, mngr, step, meta=ocp.args.JsonRestore())["meta"])
        items = {}
        if state_template is not None:
            _check_paths(d, meta, "state_paths", state_template)
            items["state"] = ocp.args.StandardRestore(_abstract(state_template))
        if best_template is not None:
            _check_paths(d, meta, "best_paths", best_template)
            items["best"] = ocp.args.StandardRestore(_abstract(best_template))
        out = _restore(d, mngr, step, **items) if items else {}
    finally:
        mngr.close()
    state = _unflatten(state_template, out["state"]) if state_template is not None else None
    best = _unflatten(best_template, out["best"]) if best_template is not None else None
    return state, best, meta


def scalers_from_meta(meta: dict) -> list:
    """Per-member `ftjax.data.Scaler`s from the metadata's mean_/scale_ lists."""
    import jax.numpy as jnp

    from ftjax.data.scaler import Scaler

    out = []
    for s in meta["scalers"]:
        mean = jnp.asarray(np.asarray(s["mean_"], np.float64))
        scale = jnp.asarray(np.asarray(s["scale_"], np.float64))
        out.append(Scaler(mean, scale, scale ** 2, jnp.asarray(int(s.get("n_samples_seen", 0)), jnp.int64)))
    return out


def scaler_meta(scaler) -> dict:
    """A Scaler as JSON lists (Python floats round-trip float64 exactly)."""
    return {"mean_": [float(v) for v in np.asarray(scaler.mean_, np.float64)],
            "scale_": [float(v) for v in np.asarray(scaler.scale_, np.float64)],
            "n_samples_seen": int(np.asarray(scaler.n_samples_seen))}


def abstract_ensemble(model_config, members: int):
    """The Ensemble pytree (ShapeDtypeStructs, static graphdef) that `init_ensemble` would build."""
    from ftjax.models.ensemble import init_ensemble

    return jax.eval_shape(lambda: init_ensemble(model_config, members))


def load_ensemble(run_dir):
    """(Ensemble with every member's best weights and statistics, metadata) of a training run folder.

    metadata carries the resolved config (`config`), `feature_names`, `voxel_size`, `coordinates` and the
    per-member `scalers` (`scalers_from_meta` turns them into Scaler objects); member e's features must be
    scaled with scaler e.
    """
    import dataclasses

    from ftjax.train.config import TrainConfig

    meta = read_metadata(run_dir)
    d = checkpoint_dir(run_dir)
    try:
        cfg = TrainConfig.from_dict(meta["config"], source=f"{d} (config)")
    except InputError as e:
        raise _not_ours(d, str(e)) from None
    members = len(meta["scalers"])
    abstract = abstract_ensemble(cfg.model, members)
    _, best, meta = restore_checkpoint(run_dir, None, {"params": abstract.params, "stats": abstract.stats})
    ens = dataclasses.replace(abstract, params=best["params"], stats=best["stats"])
    return ens, meta


__all__ = ["FORMAT", "FORMAT_VERSION", "COORDINATES", "checkpoint_dir", "has_checkpoint", "save_checkpoint",
           "read_metadata", "restore_checkpoint", "load_ensemble", "scalers_from_meta", "scaler_meta",
           "abstract_ensemble", "flatten"]
