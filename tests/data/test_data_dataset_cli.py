"""`ftjax dataset` end to end. The default test swaps the lidar + mapping stages for a cheap stand-in (terrain
points voxelised directly) so that the rest of the pipeline (drive, LfE events, simulated hand labels, fusion,
released-format files, manifest, CLI) runs in seconds; the heavy test runs the real simulator and mapper."""
from __future__ import annotations

import json

import numpy as np
import pytest

import ftjax.data.synthetic as syn
from ftjax.cli import main
from ftjax.io.foresttrav_csv import read_scene_csv, scene_files


def fake_simulate_scene(world, path, config, seed):
    from ftjax.mapping.rays import RayBatch
    from ftjax.sim import drive

    drv = drive(world, path, config.duration)
    g = np.arange(-2.0, 2.0, 0.05)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    centre = drv.positions[::50, :2]
    xy = np.unique(np.round((centre[:, None, None, :] + np.stack([gx, gy], -1)[None]).reshape(-1, 2), 3), axis=0)
    z = world.terrain_height(xy) + 0.01
    samples = np.column_stack([xy, z])
    origins = np.repeat(drv.positions[:1] + [0, 0, 0.7], len(samples), 0)
    n = len(samples)
    return drv, RayBatch(origins, samples, np.full(n, 50, np.float32), np.zeros(n, np.uint8), np.zeros(n))


def fake_map_rays(rays, resolution=0.1):
    keys = np.floor(rays.samples / resolution).astype(np.int32)
    u, inv, count = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    mean = np.stack([np.bincount(inv, rays.samples[:, a]) / count for a in range(3)], 1)
    v = len(u)
    z = np.zeros(v, np.float32)
    return {"key": u, "mean_pos": mean, "occ": np.full(v, 1.0, np.float32), "count": count.astype(np.uint32),
            "cov": np.zeros((v, 6), np.float32), "imean": np.full(v, 50.0, np.float32), "icov": z,
            "hit": count.astype(np.uint32), "miss": np.zeros(v, np.uint32), "trav": z, "sec_m2": z,
            "sec_range_q": np.zeros(v, np.uint32), "sec_count": np.zeros(v, np.uint32)}


@pytest.fixture
def cheap_pipeline(monkeypatch):
    monkeypatch.setattr(syn, "simulate_scene", fake_simulate_scene)
    monkeypatch.setattr(syn, "map_rays", fake_map_rays)


ARGS = ["--duration", "3", "--size", "12", "12", "-q"]


def test_dataset_command_writes_released_format(tmp_path, cheap_pipeline, capsys):
    out = tmp_path / "ds"
    assert main(["dataset", "--scenes", "2", "--seed", "1", "--out", str(out)] + ARGS) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["scenes"] == 2 and summary["test_scenes"] == [2]
    files = scene_files(out / "lfe_hl_v0.1")
    assert [f[0] for f in files] == [1, 2]
    man = json.loads((out / "dataset.json").read_text())
    assert man["train_scenes"] == [1] and man["test_scenes"] == [2] and man["seed"] == 1
    for (sid, ts, p), s in zip(files, man["scenes"]):
        assert s["file"] == p.name and p.name == f"{sid}_{ts}.csv"
        sc = read_scene_csv(p)
        header = p.read_text().splitlines()[0].split(",")
        assert header[:5] == ["x", "y", "z", "label", "label_prob"] and header[-1] == "label_obs"
        assert len(header) == 34
        assert np.all(np.isin(sc.label, (0, 1)))  # labelled voxels only, as the released lfe_hl files
        np.testing.assert_array_equal(sc.label, (sc.label_prob >= 0.5).astype(int))
        assert sc.label_obs.sum() > 0  # the drive touched the ground under the robot
        assert s["labelled"] == len(sc.label) and s["lfe_touched"] == int(sc.label_obs.sum())
        # LfE-touched ground voxels under free poses are traversable; hand-label-only voxels sit at the priors
        hl_only = sc.label_obs == 0
        p = sc.label_prob[hl_only].astype(np.float64)
        assert np.all(np.isclose(p, 0.3, atol=1e-6) | np.isclose(p, 0.7, atol=1e-6))
    # an existing dataset folder is not overwritten silently
    assert main(["dataset", "--scenes", "1", "--out", str(out)] + ARGS) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_dataset_is_deterministic(tmp_path, cheap_pipeline):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["dataset", "--scenes", "1", "--seed", "3", "--out", str(a)] + ARGS) == 0
    assert main(["dataset", "--scenes", "1", "--seed", "3", "--out", str(b)] + ARGS) == 0
    (fa,), (fb,) = scene_files(a / "lfe_hl_v0.1"), scene_files(b / "lfe_hl_v0.1")
    assert fa[2].name == fb[2].name and fa[2].read_bytes() == fb[2].read_bytes()


def test_hand_label_error_rate_reaches_the_files(tmp_path, cheap_pipeline):
    out = tmp_path / "err"
    assert main(["dataset", "--scenes", "1", "--seed", "2", "--out", str(out), "--hl-error-rate", "1.0",
                 "--hl-fraction", "1.0"] + ARGS) == 0
    (f,) = scene_files(out / "lfe_hl_v0.1")
    sc = read_scene_csv(f[2])
    hl_only = sc.label_obs == 0
    # the stand-in scene is bare terrain seen from above (all traversable): every hand label is flipped to NTE
    assert hl_only.any() and np.all(sc.label[hl_only] == 0)


@pytest.mark.heavy
def test_dataset_command_real_pipeline(tmp_path):
    """The real simulator and mapper on one tiny scene (one revolution, every 16th ray): minutes on a busy CPU."""
    out = tmp_path / "real"
    assert main(["dataset", "--scenes", "1", "--seed", "0", "--out", str(out), "--duration", "0.5",
                 "--size", "8", "8", "--ray-stride", "16", "-q"]) == 0
    (f,) = scene_files(out / "lfe_hl_v0.1")
    sc = read_scene_csv(f[2])
    assert len(sc.label) > 100 and sc.label_obs.sum() > 0
    assert np.all(sc.cloud.column("mean_count") >= 3)
