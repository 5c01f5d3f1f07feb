"""The vmapped ensemble step: members are independent (E = 2 equals two single-member runs), inactive members
stay unchanged, geometry overflow grows and redoes, early stopping keeps the best weights, training learns."""
from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from ftjax.data.batching import iterate_batches
from ftjax.train.config import TrainConfig
from ftjax.train.data import load_training_data
from ftjax.train.loop import Trainer, fit, init_train_state, shuffle_seed, stack_batches, take_members


@pytest.fixture(scope="module")
def setup(tiny_data, small_config_path):
    cfg = TrainConfig.from_yaml(small_config_path)
    return cfg, load_training_data(tiny_data, cfg)


def _batch(cfg, fold, member, epoch):
    return next(iter(iterate_batches(fold.train, cfg.batch_size, seed=shuffle_seed(cfg.seed, member, epoch))))


def _spec(cfg, trainer, batches):
    """The GeometrySpec these member batches need."""
    return trainer.needed_spec(stack_batches(batches, cfg.batch_size, cfg.model.in_features)[0])


def _assert_trees_close(a, b, rtol=1e-5, atol=1e-7):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64), rtol=rtol, atol=atol)


@pytest.mark.parametrize("axis", ["vmap", "map"])
def test_vmapped_members_equal_separate_trainings(setup, axis, monkeypatch):
    monkeypatch.setenv("FTJAX_MEMBER_AXIS", axis)
    cfg, data = setup
    # the paper's lr: Adam's first steps are about lr * sign(gradient) per weight, so float32 summation-order noise
    # on a near-zero gradient moves a weight by up to ~1e-4 lr; at lr 1e-4 that is far inside rtol 1e-5, while
    # any mixing of members would move every weight by ~lr
    cfg = cfg.replace(lr=1e-4)
    f0, f1 = data.folds
    # the geometry spec of a step is shared by its members (the largest any of them needs); every run here gets
    # the one the joint first step picks, so that the lone runs have the joint run's shapes
    spec = _spec(cfg, Trainer(cfg), [_batch(cfg, f0, 0, 0), _batch(cfg, f1, 1, 0)])
    # two members together: step 1 both, step 2 member 0 only (member 1 has no batch: it must not change)
    both = Trainer(cfg, fixed_spec=spec)
    ts = init_train_state(cfg, [0, 1])
    ts, loss1, _ = both.train_step(ts, [_batch(cfg, f0, 0, 0), _batch(cfg, f1, 1, 0)])
    after1 = take_members(ts, slice(1, 2))
    ts, loss2, w2 = both.train_step(ts, [_batch(cfg, f0, 0, 1), None])
    assert w2[1] == 0 and np.all(np.isfinite(loss1))
    _assert_trees_close(take_members(ts, slice(1, 2)), after1, rtol=0, atol=0)   # bit-identical

    # the same members trained alone, with the same seeds
    alone0, alone1 = Trainer(cfg, fixed_spec=spec), Trainer(cfg, fixed_spec=spec)
    s0 = init_train_state(cfg, [0])
    s0, _, _ = alone0.train_step(s0, [_batch(cfg, f0, 0, 0)])
    s0, _, _ = alone0.train_step(s0, [_batch(cfg, f0, 0, 1)])
    s1 = init_train_state(cfg, [1])
    s1, _, _ = alone1.train_step(s1, [_batch(cfg, f1, 1, 0)])
    for i, s in ((0, s0), (1, s1)):
        mine = take_members(ts, slice(i, i + 1))
        for field in ("params", "stats", "opt_state"):
            _assert_trees_close(getattr(mine, field), getattr(s, field))
        np.testing.assert_array_equal(np.asarray(mine.keys), np.asarray(s.keys))
    # and the members did move
    fresh = init_train_state(cfg, [0, 1])
    moved = [not np.allclose(a, b) for a, b in zip(jax.tree.leaves(ts.params), jax.tree.leaves(fresh.params))]
    assert any(moved)


def test_overflow_grows_and_redoes(setup):
    cfg, data = setup
    ts = init_train_state(cfg, [0, 1])
    sets = [f.val for f in data.folds]
    ref = Trainer(cfg).evaluate(ts.params, ts.stats, sets)

    stacked, _ = stack_batches([next(iter(iterate_batches(s, cfg.batch_size, shuffle=False))) for s in sets],
                               cfg.batch_size, cfg.model.in_features)
    spec = Trainer(cfg).needed_spec(stacked)
    caps = list(spec.capacities)
    caps[1] = 8                        # level 1 cannot hold the coarse sites: error bit, grow, redo
    small = Trainer(cfg, fixed_spec=dataclasses.replace(spec, capacities=tuple(caps)))
    got = small.evaluate(ts.params, ts.stats, sets)
    assert small.grows >= 1 and small.fixed_spec.capacities[1] > 8
    for a, b in zip(ref, got):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-6)
        np.testing.assert_array_equal(a["confusion"], b["confusion"])


def test_early_stopping_keeps_the_best_weights(setup):
    cfg, data = setup
    # a large step makes the val loss wander, so that patience 1 stops the members early, at different epochs
    cfg = cfg.replace(lr=0.03, patience=1, max_epochs=10)
    rows, snaps = [], {}

    def on_epoch(ts, progress, result, trainer):
        rows.extend(result.rows)
        snaps[result.epoch] = jax.device_get((ts.params, ts.stats))

    ts, progress, _ = fit(cfg, data.folds, [0, 1], on_epoch=on_epoch)
    assert progress.stopped.any() and len(rows) < 2 * cfg.max_epochs
    for i in (0, 1):
        mine = [r for r in rows if r["member"] == i]
        flags = [r["best"] for r in mine]
        losses = [r["val_loss"] for r in mine]
        if progress.stopped[i]:   # trains up to the first epoch without improvement, then no more rows
            assert flags[-1] == 0 and all(flags[:-1]) and len(mine) < cfg.max_epochs
        else:
            assert all(flags) and len(mine) == cfg.max_epochs
        best = int(progress.best_epoch[i])
        assert losses[best - 1] == min(losses) == progress.best_val_loss[i]
        want = take_members(snaps[best], slice(i, i + 1))
        got = take_members((ts.best_params, ts.best_stats), slice(i, i + 1))
        _assert_trees_close(got, want, rtol=0, atol=0)


def test_training_learns(setup):
    cfg, data = setup
    ts, progress, trainer = fit(cfg, data.folds, [0, 1])
    assert progress.epoch >= 5
    assert np.all(progress.best_val_mcc > 0.3), progress.best_val_mcc
    assert trainer.compiles["train_step"] <= 2


def test_member_axis_sharded_over_two_devices_equals_one_device(setup, monkeypatch):
    """The training state split over the two forced CPU devices (tests/conftest.py), one member per device: the
    step runs there and gives the one-device numbers."""
    from ftjax.models.ensemble import shard_members

    assert len(jax.devices()) == 2
    monkeypatch.setenv("FTJAX_MEMBER_AXIS", "vmap")   # the SPMD partitioner splits a vmapped axis
    cfg, data = setup
    cfg = cfg.replace(lr=1e-4)   # as above: at lr 1e-2 Adam turns summation-order noise into 1e-4 relative
    f0, f1 = data.folds
    batches = [_batch(cfg, f0, 0, 0), _batch(cfg, f1, 1, 0)]
    spec = _spec(cfg, Trainer(cfg), batches)
    plain, _, _ = Trainer(cfg, fixed_spec=spec).train_step(init_train_state(cfg, [0, 1]), batches)
    sharded = shard_members(init_train_state(cfg, [0, 1]))
    out, _, _ = Trainer(cfg, fixed_spec=spec).train_step(sharded, batches)
    leaf = jax.tree.leaves(out.params)[0]
    assert len(leaf.sharding.device_set) == 2 and leaf.addressable_shards[0].data.shape[0] == 1
    _assert_trees_close(out.params, plain.params)
    _assert_trees_close(out.stats, plain.stats)
