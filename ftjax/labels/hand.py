"""Hand labels: a labelled point cloud (PLY or CSV with a label field) -> per-voxel hand-label state.

The reference (`OfflineVoxelLablerNode::processHandLabelledData` + `ProbTeLabler::addMapPrior`) reads PLY points
with a 0/1 label (0 = non-traversable, 1 = traversable; CloudCompare segmentation), maps each point to its voxel
`floor(p / resolution)` and sets that voxel's prior. Points with any other label are ignored. Within one voxel
the last point wins; with `fixed_map_prior` a voxel that has become non-traversable keeps that state (the
reference's skip heuristic), so there any non-traversable point wins.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ftjax.errors import InputError
from ftjax.io.ply import read_ply, write_ply
from ftjax.labels.lfe import pack_keys, unpack_keys

#: label field names tried in order when none is given (CloudCompare prefixes scalar fields with "scalar_")
LABEL_FIELDS = ("label", "scalar_label", "class", "scalar_class", "classification")

@dataclass(frozen=True)
class HandLabels:
    """points: [N, 3] float64, m (map frame). labels: [N] int8, 0 = non-traversable, 1 = traversable."""

    points: np.ndarray
    labels: np.ndarray


def _read_ply_vertices(path: Path) -> dict[str, np.ndarray]:
    v = read_ply(path, mmap=False)
    return {name: np.asarray(v[name]) for name in v.dtype.names}


def _read_csv_columns(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        sample = f.read(4096)
        f.seek(0)
        delim = "," if "," in sample.splitlines()[0] else None
        if delim is None:
            rows = [line.split() for line in f if line.strip()]
        else:
            rows = [r for r in csv.reader(f) if r]
    if not rows:
        raise InputError(f"{path}: empty CSV")
    header = [h.strip().lstrip("/").strip() for h in rows[0]]
    try:
        a = np.asarray(rows[1:], dtype=np.float64).reshape(len(rows) - 1, len(header))
    except ValueError:
        raise InputError(f"{path}: CSV rows must be numeric with {len(header)} columns like the header") from None
    return {name: a[:, j] for j, name in enumerate(header)}


def read_hand_labels(path, label_field: str | None = None) -> HandLabels:
    """Read a labelled cloud: PLY (ascii/binary) vertices or a CSV with a header; needs x, y, z and a label field.

    label_field: the label column; by default the first of LABEL_FIELDS present. Points whose label is not 0 or 1
    are dropped (the reference ignores them). Returns HandLabels.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: hand-label file does not exist")
    cols = _read_ply_vertices(path) if path.suffix.lower() == ".ply" else _read_csv_columns(path)
    missing = [c for c in ("x", "y", "z") if c not in cols]
    if missing:
        raise InputError(f"{path}: hand-label cloud has no {missing} field(s); fields are {sorted(cols)}")
    if label_field is None:
        label_field = next((c for c in LABEL_FIELDS if c in cols), None)
        if label_field is None:
            raise InputError(f"{path}: no label field (looked for {list(LABEL_FIELDS)}); fields are {sorted(cols)}"
                             "; pass label_field=")
    elif label_field not in cols:
        raise InputError(f"{path}: label field {label_field!r} not found; fields are {sorted(cols)}")
    pts = np.stack([np.asarray(cols[c], np.float64) for c in ("x", "y", "z")], axis=1)
    lab = np.asarray(cols[label_field], np.float64)
    if not np.all(np.isfinite(pts)):
        bad = int(np.nonzero(~np.all(np.isfinite(pts), axis=1))[0][0])
        raise InputError(f"{path}: point {bad} has a non-finite coordinate")
    keep = (lab == 0) | (lab == 1)
    return HandLabels(pts[keep], lab[keep].astype(np.int8))


def write_hand_labels_ply(path, points: np.ndarray, labels: np.ndarray, binary: bool = True) -> None:
    """Write points [N, 3] (float64, m) with an int32 `label` field as a PLY (binary little-endian or ascii)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    write_ply(path, {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2],
                     "label": np.asarray(labels, np.int32).reshape(-1)}, binary=binary)


def hand_label_voxels(points: np.ndarray, labels: np.ndarray, resolution: float,
                      fixed_map_prior: bool = False):
    """Per-voxel hand-label state from labelled points.

    points: [N, 3] float64, m; labels: [N] int (0 NTE / 1 TR; other values ignored). Returns
    (keys [H, 3] int32 sorted, state [H] int8 in {0, 1}). Last point wins, or NTE wins with fixed_map_prior.
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    labels = np.asarray(labels).reshape(-1)
    keep = (labels == 0) | (labels == 1)
    points, labels = points[keep], labels[keep].astype(np.int8)
    keys = np.floor(points / resolution).astype(np.int64)
    codes = pack_keys(keys)
    uniq, inv = np.unique(codes, return_inverse=True)
    state = np.empty(len(uniq), np.int8)
    if fixed_map_prior:
        state[:] = 1
        np.minimum.at(state, inv.reshape(-1), labels)
    else:
        last = np.full(len(uniq), -1, np.int64)
        np.maximum.at(last, inv.reshape(-1), np.arange(len(labels)))
        state[:] = labels[last]
    return unpack_keys(uniq).reshape(-1, 3), state


def lookup_hand_state(query_keys: np.ndarray, hand_keys: np.ndarray, hand_state: np.ndarray) -> np.ndarray:
    """Hand-label state of each query voxel: [V, 3] int keys -> [V] int8 (1 TR, 0 NTE, -1 none)."""
    qc = pack_keys(np.asarray(query_keys, np.int64).reshape(-1, 3))
    hc = pack_keys(np.asarray(hand_keys, np.int64).reshape(-1, 3))
    order = np.argsort(hc, kind="stable")
    hc, hs = hc[order], np.asarray(hand_state, np.int8)[order]
    out = np.full(len(qc), -1, np.int8)
    if len(hc) == 0:
        return out
    idx = np.clip(np.searchsorted(hc, qc), 0, len(hc) - 1)
    match = hc[idx] == qc
    out[match] = hs[idx[match]]
    return out
