"""Fusion of hand labels and robot experience into per-voxel training labels (released-format columns).

For each voxel of a feature cloud:

* `label_prob` = sigmoid(l) of the collision map (`lfe.lfe_log_odds`): the hand-label prior, refined by every
  LfE observation; -1 where the voxel has neither a hand label nor an observation.
* `label` = 1 (traversable) if label_prob >= 0.5, 0 (non-traversable) if below, -1 where unlabelled. This is the
  class split of the reference offline labeller (`semantic_cloud_class_{1,2}.csv` by p >= 0.5), and matches
  the released data, where hand-label-only voxels sit exactly at the priors.
* `label_obs` = 1 where the robot's experience touched the voxel (n_free + n_col > 0), else 0.
* `state` = the reference TeState (thresholds `te_threshold`/`nte_threshold`), for inspection only; a voxel
  with only a hand label is UNKNOWN, as the reference stores it.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as np

from ftjax.labels.hand import hand_label_voxels, lookup_hand_state
from ftjax.labels.lfe import (LfeConfig, RobotEvents, TeState, count_experience, lfe_log_odds, lfe_state,
                              select_events)


@dataclass(frozen=True)
class VoxelLabels:
    """Per-voxel labels, aligned with the rows of the feature cloud they were computed for.

    label:      [V] int8, 1 TR / 0 NTE / -1 unlabelled.
    label_prob: [V] float64, P(traversable) in [0, 1]; -1 where unlabelled.
    label_obs:  [V] int8, 1 = touched by LfE, 0 = hand label only or unlabelled.
    state:      [V] int8, TeState (0 uninitialised, 1 collision, 2 free, 3 unknown).
    n_free, n_col: [V] int32, LfE observation counts.
    hand_state: [V] int8, 1 TR / 0 NTE / -1 no hand label.
    """

    label: np.ndarray
    label_prob: np.ndarray
    label_obs: np.ndarray
    state: np.ndarray
    n_free: np.ndarray
    n_col: np.ndarray
    hand_state: np.ndarray

    @property
    def labelled(self) -> np.ndarray:
        """[V] bool, rows with a label (0 or 1)."""
        return self.label >= 0

    def as_columns(self, rows=None) -> dict:
        """The released-format label columns {label, label_prob, label_obs} (optionally for `rows`), ready for
        `ftjax.io.foresttrav_csv.write_cloud_csv(..., labels=...)`."""
        sel = slice(None) if rows is None else rows
        return {"label": self.label[sel].astype(np.int32), "label_prob": self.label_prob[sel].astype(np.float64),
                "label_obs": self.label_obs[sel].astype(np.int32)}


def fuse_counts(n_free: np.ndarray, n_col: np.ndarray, hand_state: np.ndarray, config: LfeConfig) -> VoxelLabels:
    """Labels from LfE counts and hand-label states (all [V]); see the module docstring for the rules."""
    n_free = np.asarray(n_free, np.int32).reshape(-1)
    n_col = np.asarray(n_col, np.int32).reshape(-1)
    hand_state = np.asarray(hand_state, np.int8).reshape(-1)
    touched_lfe = (n_free + n_col) > 0
    labelled = touched_lfe | (hand_state >= 0)
    logodds = np.asarray(lfe_log_odds(n_free, n_col, hand_state, config))
    prob = np.asarray(jax.nn.sigmoid(logodds), np.float64)
    label = np.where(labelled, (prob >= 0.5).astype(np.int8), np.int8(-1)).astype(np.int8)
    label_prob = np.where(labelled, prob, -1.0)
    state = np.asarray(lfe_state(prob, touched_lfe, config)).astype(np.int8)
    # hand-label-only voxels keep the reference's stored TeLabel "Unknown", whatever their probability
    state = np.where(~touched_lfe & (hand_state >= 0), np.int8(TeState.UNKNOWN), state).astype(np.int8)
    return VoxelLabels(label, label_prob, touched_lfe.astype(np.int8), state, n_free, n_col, hand_state)


def fuse_labels(keys: np.ndarray, resolution: float, config: LfeConfig = LfeConfig(), *,
                events: RobotEvents | None = None, hand_points: np.ndarray | None = None,
                hand_labels: np.ndarray | None = None, hand_state: np.ndarray | None = None,
                apply_min_interval: bool = True) -> VoxelLabels:
    """Label the voxels `keys` ([V, 3] int32 voxel keys, e.g. a feature cloud's) from experience and hand labels.

    events: recorded robot states (optional); with apply_min_interval they are first thinned by
    `config.min_update_interval` (`lfe.select_events`). hand_points [N, 3] float64 m / hand_labels [N] 0/1
    (optional): a labelled cloud (`hand.read_hand_labels`). hand_state [V] int8 (optional, instead of points):
    per-voxel hand labels already aligned with `keys` (1 TR / 0 NTE / -1 none). Returns VoxelLabels aligned
    with `keys`.
    """
    keys = np.asarray(keys).reshape(-1, 3)
    v = len(keys)
    if hand_state is not None:
        if hand_points is not None:
            raise ValueError("fuse_labels: give hand_points/hand_labels or hand_state, not both")
        hand_state = np.asarray(hand_state, np.int8).reshape(v)
    elif hand_points is not None and len(hand_points):
        hk, hs = hand_label_voxels(hand_points, hand_labels, resolution, config.fixed_map_prior)
        hand_state = lookup_hand_state(keys, hk, hs)
    else:
        hand_state = np.full(v, -1, np.int8)
    if events is not None and len(events):
        ev = select_events(events, config.min_update_interval) if apply_min_interval else events
        n_free, n_col = count_experience(keys, ev, config, resolution)
    else:
        n_free = n_col = np.zeros(v, np.int32)
    return fuse_counts(n_free, n_col, hand_state, config)
