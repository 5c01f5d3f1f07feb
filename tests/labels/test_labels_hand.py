"""Hand labels: reading labelled clouds (PLY ascii/binary, CSV), voxel assignment, fusion with the priors."""
from __future__ import annotations

import csv

import numpy as np
import pytest

from ftjax.errors import InputError
from ftjax.labels import (LFE_PRESETS, LfeConfig, fuse_counts, fuse_labels, hand_label_voxels, lookup_hand_state,
                          read_hand_labels, write_hand_labels_ply)

RES = 0.1


@pytest.mark.parametrize("binary", [True, False])
def test_ply_roundtrip(tmp_path, binary):
    pts = np.array([[0.05, 0.05, 0.05], [1.23, -4.56, 0.7], [2.0, 2.0, 2.0]])
    p = tmp_path / "hl.ply"
    write_hand_labels_ply(p, pts, [1, 0, 7], binary=binary)
    hl = read_hand_labels(p)
    np.testing.assert_allclose(hl.points, pts[:2])  # label 7 is neither class: ignored like the reference
    np.testing.assert_array_equal(hl.labels, [1, 0])


def test_ply_cloudcompare_float_scalar_field(tmp_path):
    p = tmp_path / "cc.ply"
    header = ("ply\nformat binary_little_endian 1.0\ncomment exported\nelement vertex 2\nproperty float x\n"
              "property float y\nproperty float z\nproperty uchar red\nproperty float scalar_label\nend_header\n")
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("scalar_label", "<f4")])
    a = np.array([(0.5, 0.5, 0.5, 3, 1.0), (1.5, 0.5, 0.5, 4, 0.0)], dt)
    p.write_bytes(header.encode() + a.tobytes())
    hl = read_hand_labels(p)
    np.testing.assert_array_equal(hl.labels, [1, 0])
    np.testing.assert_allclose(hl.points[1], [1.5, 0.5, 0.5])


def test_csv_and_errors(tmp_path):
    p = tmp_path / "hl.csv"
    with open(p, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["x", "y", "z", "cls"])
        w.writerow([0.05, 0.05, 0.05, 1])
    with pytest.raises(InputError, match="no label field"):
        read_hand_labels(p)
    hl = read_hand_labels(p, label_field="cls")
    np.testing.assert_array_equal(hl.labels, [1])
    with pytest.raises(InputError, match="does not exist"):
        read_hand_labels(tmp_path / "missing.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
                    b"property float z\nproperty int label\nend_header\n" + b"\0" * 8)
    with pytest.raises(InputError, match="truncated"):
        read_hand_labels(bad)


def test_voxel_assignment_last_point_wins():
    pts = np.array([[0.01, 0.01, 0.01], [0.09, 0.09, 0.09], [0.15, 0.0, 0.0], [0.19, 0.0, 0.0], [-0.05, 0, 0]])
    lab = np.array([0, 1, 1, 0, 1])
    keys, state = hand_label_voxels(pts, lab, RES)
    d = dict(zip(map(tuple, keys), state))
    assert d == {(0, 0, 0): 1, (1, 0, 0): 0, (-1, 0, 0): 1}
    # fixed_map_prior: once non-traversable, a voxel stays so (the reference's skip heuristic)
    keys, state = hand_label_voxels(pts, lab, RES, fixed_map_prior=True)
    assert dict(zip(map(tuple, keys), state)) == {(0, 0, 0): 0, (1, 0, 0): 0, (-1, 0, 0): 1}
    q = np.array([[1, 0, 0], [5, 5, 5], [-1, 0, 0]])
    np.testing.assert_array_equal(lookup_hand_state(q, keys, state), [0, -1, 1])


def test_fuse_labels_from_hand_points():
    keys = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]])
    lab = fuse_labels(keys, RES, LfeConfig(), hand_points=np.array([[0.05, 0.05, 0.05], [0.15, 0.05, 0.05]]),
                      hand_labels=np.array([1, 0]))
    np.testing.assert_allclose(lab.label_prob, [0.7, 0.3, -1.0], rtol=1e-12)  # paper priors
    np.testing.assert_array_equal(lab.label, [1, 0, -1])
    np.testing.assert_array_equal(lab.label_obs, [0, 0, 0])


def test_released_sample_hand_label_priors(shared):
    """The real lfe_hl sample is hand-label only (label_obs 0): with the reference code's priors 0.6 / 0.3, the
    fusion of its labels with no experience reproduces its label_prob and label columns exactly."""
    path = shared("data", "foresttrav_samples", "lfe_hl_subsample.csv")
    with open(path) as f:
        rows = list(csv.DictReader(f))
    label = np.array([int(float(r["label"])) for r in rows])
    prob = np.array([float(r["label_prob"]) for r in rows])
    obs = np.array([int(float(r["label_obs"])) for r in rows])
    assert np.all(obs == 0)
    n = len(rows)
    out = fuse_counts(np.zeros(n), np.zeros(n), label, LFE_PRESETS["squash_collision_mapper"])
    np.testing.assert_array_equal(out.label, label)
    np.testing.assert_allclose(out.label_prob, prob, atol=1e-12)
    np.testing.assert_array_equal(out.label_obs, obs)
