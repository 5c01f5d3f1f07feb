"""Synthetic ForestTrav datasets: simulate forest scenes, map them, label them, write the released format.

Per scene (`build_scene`): a forest world (`ftjax.sim.make_world`), a drive through it with collisions
(`ftjax.sim.robot`), the lidar scans of that drive as rays, an NDT-TM map of those rays (`ftjax.mapping`), its
feature cloud (`ftjax.features.extract_features`), and labels (`ftjax.labels.fuse_labels`) from

* learning from experience: the drive's robot poses as events (`drive_events`): free states at the drive's pose
  rate, thinned to one per `min_update_interval` s, and collision states at the drive's collision-state
  messages (also thinned by `min_update_interval`, separately, so a collision is never hidden by a nearby free
  pose);
* simulated hand labels (`simulate_hand_labels`): the ground-truth class of the voxel (`World.traversable` at its
  mean position) on a fraction `hl_fraction` of the voxels, flipped with probability `hl_error_rate`.

`build_dataset` writes scenes 1..N as `DIR/lfe_hl_v{res}/{id}_{timestamp}.csv` (the released format, labelled
voxels only, as in the released `lfe_hl` data) and `DIR/dataset.json` (seed, config, per-scene counts, the
held-out test scene = the last id). Timestamps are derived from the seed and id (`scene_timestamp`), so a
(seed, N) pair always gives the same file names.
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ftjax.errors import InputError
from ftjax.labels.fuse import VoxelLabels, fuse_labels
from ftjax.labels.lfe import LfeConfig, RobotEvents

#: LfE for the simulated robot: the paper-default boxes, but the collision box starts 0.1 m above base_link
#: (which the simulator puts on the ground) so that the ground voxel in front of an obstacle is not observed
#: as a collision; the simulator's own collision test starts at 0.08 m for the same reason.
SYNTHETIC_LFE = LfeConfig(collision_bbox=(0.2, -0.35, 0.1, 0.4, 0.35, 0.8))


@dataclass(frozen=True)
class SyntheticConfig:
    """Scene and labelling parameters of a synthetic dataset.

    resolution: voxel size, m. duration: drive length per scene, s. size: world (sx, sy), m. density: object
    density factor. hl_fraction: fraction of voxels that get a simulated hand label. hl_error_rate: probability a
    hand label is flipped. min_count: feature-export threshold (voxel mean count). keep_unlabelled: also write
    voxels with neither hand label nor LfE (label -1), which the released lfe_hl files do not contain.
    ray_stride: map every k-th simulated ray only (1 = all; larger values make quick, sparser test datasets).
    """

    resolution: float = 0.1
    duration: float = 60.0
    size: tuple = (24.0, 24.0)
    density: float = 1.0
    hl_fraction: float = 1.0
    hl_error_rate: float = 0.02
    min_count: int = 3
    keep_unlabelled: bool = False
    ray_stride: int = 1
    lfe: LfeConfig = field(default_factory=lambda: SYNTHETIC_LFE)

    def __post_init__(self):
        for name in ("hl_fraction", "hl_error_rate"):
            v = float(getattr(self, name))
            if not 0.0 <= v <= 1.0:
                raise InputError(f"synthetic dataset: {name} = {v} must be in [0, 1]")
        if int(self.ray_stride) < 1:
            raise InputError(f"synthetic dataset: ray_stride must be >= 1, got {self.ray_stride}")
        if not (self.duration > 0 and self.resolution > 0):
            raise InputError("synthetic dataset: duration and resolution must be positive")

    def replace(self, **kw) -> "SyntheticConfig":
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["size"] = list(self.size)
        d["lfe"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in d["lfe"].items()}
        return d


def scene_timestamp(seed: int, scene_id: int) -> str:
    """A ForestTrav-style scene timestamp (`YYYY_MM_DD_HH_MM_SSZ`), deterministic in (seed, scene_id)."""
    base = _dt.datetime(2030, 1, 1, tzinfo=_dt.timezone.utc)
    t = base + _dt.timedelta(days=int(seed) % 3650, minutes=11 * int(scene_id), seconds=7 * int(scene_id))
    return t.strftime("%Y_%m_%d_%H_%M_%SZ")


def _gate(times: np.ndarray, interval: float) -> np.ndarray:
    keep = np.zeros(len(times), bool)
    last = -np.inf
    for i, t in enumerate(times):
        if t - last >= interval:
            keep[i] = True
            last = t
    return keep


def drive_events(drive, min_update_interval: float = 0.15) -> RobotEvents:
    """LfE events of a simulated drive (`ftjax.sim.robot.Drive`).

    Free events: the drive's poses (its control rate) while the latest collision-state message is free (1),
    thinned to one per `min_update_interval` s. Collision events: the pose at every collision-state message with
    state 0, thinned the same way on their own. Returns RobotEvents sorted by time (collisions first on ties).
    """
    times = np.asarray(drive.times, np.float64)
    pos = np.asarray(drive.positions, np.float64)
    quat = np.asarray(drive.quats, np.float64)
    st_t = np.asarray(drive.state_times, np.float64)
    st = np.asarray(drive.states, np.int8)
    if len(times) == 0:
        return RobotEvents(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0, np.int8))
    # the state in effect at each pose: the last message at or before it (free before the first message)
    j = np.searchsorted(st_t, times + 1e-9, side="right") - 1
    cur = np.where(j >= 0, st[np.clip(j, 0, max(len(st) - 1, 0))] if len(st) else 1, 1)
    free = np.nonzero(cur == 1)[0]
    free = free[_gate(times[free], min_update_interval)]
    col_t = st_t[st == 0]
    col_t = col_t[_gate(col_t, min_update_interval)]
    col = np.clip(np.searchsorted(times, col_t - 1e-9, side="left"), 0, len(times) - 1)
    idx = np.concatenate([col, free])
    state = np.concatenate([np.zeros(len(col), np.int8), np.ones(len(free), np.int8)])
    t_ev = np.concatenate([col_t, times[free]])
    order = np.lexsort((state, t_ev))
    return RobotEvents(t_ev[order], pos[idx[order]], quat[idx[order]], state[order])


def simulate_hand_labels(world, coords: np.ndarray, rng: np.random.Generator, hl_fraction: float = 1.0,
                         hl_error_rate: float = 0.02) -> np.ndarray:
    """Simulated expert labels per voxel: [V] int8, 1 TR / 0 NTE / -1 not labelled.

    coords: [V, 3] float64 voxel mean positions (m). The truth is `world.traversable(coords)`; a voxel is
    labelled with probability hl_fraction, and its label flipped with probability hl_error_rate.
    """
    coords = np.asarray(coords, np.float64).reshape(-1, 3)
    truth = np.asarray(world.traversable(coords), bool).astype(np.int8)
    labelled = rng.random(len(coords)) < hl_fraction
    flip = rng.random(len(coords)) < hl_error_rate
    lab = np.where(flip, 1 - truth, truth).astype(np.int8)
    return np.where(labelled, lab, np.int8(-1)).astype(np.int8)


def label_cloud(cloud, world, drive, config: SyntheticConfig, rng: np.random.Generator) -> VoxelLabels:
    """Labels for a feature cloud of a simulated scene: LfE from the drive + simulated hand labels."""
    hand = simulate_hand_labels(world, cloud.coords, rng, config.hl_fraction, config.hl_error_rate)
    events = drive_events(drive, config.lfe.min_update_interval)
    return fuse_labels(cloud.keys, config.resolution, config.lfe, events=events, hand_state=hand,
                       apply_min_interval=False)


def simulate_scene(world, path, config: SyntheticConfig, seed: int):
    """Drive `path` and scan the world (`ftjax.sim.simulate`): returns (Drive, RayBatch of the scans, every
    `config.ray_stride`-th ray)."""
    from ftjax.sim import recording_rays, simulate

    rec = simulate(world, path, config.duration, seed=seed)
    rays = recording_rays(rec)
    if config.ray_stride > 1:
        from ftjax.mapping.rays import RayBatch

        k = int(config.ray_stride)
        rays = RayBatch(rays.origins[::k], rays.samples[::k], rays.intensity[::k], rays.return_number[::k],
                        None if rays.time is None else rays.time[::k])
    return rec.drive, rays


#: rays integrated per call (bounds memory, as `ftjax map --chunk`)
RAY_CHUNK = 65536


def map_rays(rays, resolution: float = 0.1, chunk: int = RAY_CHUNK):
    """The NDT-TM map (`ftjax.mapping`, default OHM parameters at `resolution`) of a RayBatch, chunk by chunk."""
    from ftjax import mapping

    m = mapping.new_map(mapping.MapParams(resolution=resolution))
    for s in range(0, len(rays), chunk):
        m = mapping.integrate(m, rays.slice(s, min(s + chunk, len(rays))))
    return m


@dataclass(frozen=True)
class SceneResult:
    """One built scene: its id, timestamp, feature cloud, labels (aligned with the cloud), and timings (s)."""

    scene_id: int
    timestamp: str
    cloud: object
    labels: VoxelLabels
    n_events: tuple
    n_collisions: int
    seconds: dict


def build_scene(scene_id: int, seed: int, config: SyntheticConfig = SyntheticConfig()) -> SceneResult:
    """Simulate, map, extract and label one scene (deterministic in (seed, scene_id))."""
    from ftjax.features import extract_features
    from ftjax.sim import make_world, plan_path

    sub = int(np.random.SeedSequence([int(seed), int(scene_id)]).generate_state(1)[0])
    tm = {}
    t0 = time.perf_counter()
    world = make_world(seed=sub, density=config.density, size=config.size)
    path = plan_path(world, seed=sub, duration=config.duration)
    drv, rays = simulate_scene(world, path, config, sub)
    tm["simulate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    m = map_rays(rays, config.resolution)
    tm["map"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cloud = extract_features(m, min_count=config.min_count)
    tm["features"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    labels = label_cloud(cloud, world, drv, config, np.random.default_rng(sub))
    tm["labels"] = time.perf_counter() - t0
    ev = drive_events(drv, config.lfe.min_update_interval)
    return SceneResult(int(scene_id), scene_timestamp(seed, scene_id), cloud, labels,
                       (int((ev.states == 1).sum()), int((ev.states == 0).sum())), len(drv.collisions), tm)


def dataset_dir(out_dir, resolution: float = 0.1) -> Path:
    """`out_dir/lfe_hl_v{resolution:g}` (lfe_hl_v0.1 at 0.1 m, as the released folders)."""
    return Path(out_dir) / f"lfe_hl_v{resolution:g}"


def write_scene(out_dir, scene: SceneResult, config: SyntheticConfig) -> Path:
    """Write one scene as `lfe_hl_v{res}/{id}_{timestamp}.csv` (released columns, labelled voxels only unless
    config.keep_unlabelled)."""
    from ftjax.io.foresttrav_csv import write_cloud_csv

    lab = scene.labels
    rows = np.ones(len(lab.label), bool) if config.keep_unlabelled else lab.labelled
    cloud = scene.cloud.take(rows)
    cols = lab.as_columns(rows)
    path = dataset_dir(out_dir, config.resolution) / f"{scene.scene_id}_{scene.timestamp}.csv"
    return write_cloud_csv(path, cloud, labels=cols)


def scene_summary(scene: SceneResult, path: Path | None = None) -> dict:
    lab = scene.labels
    l = lab.label
    return {
        "id": scene.scene_id, "timestamp": scene.timestamp, "file": None if path is None else path.name,
        "voxels": int(len(l)), "labelled": int((l >= 0).sum()), "tr": int((l == 1).sum()), "nte": int((l == 0).sum()),
        "lfe_touched": int(lab.label_obs.sum()), "free_events": scene.n_events[0],
        "collision_events": scene.n_events[1], "collisions": scene.n_collisions,
        "seconds": {k: round(v, 3) for k, v in scene.seconds.items()},
    }


def build_dataset(out_dir, n_scenes: int, seed: int = 0, config: SyntheticConfig = SyntheticConfig(),
                  progress=None) -> dict:
    """Build scenes 1..n_scenes into `out_dir` (see the module docstring). Returns the manifest (also written as
    `out_dir/dataset.json`). progress: optional callable(scene_id) for a progress display."""
    if n_scenes < 1:
        raise InputError(f"synthetic dataset: --scenes must be at least 1, got {n_scenes}")
    out_dir = Path(out_dir)
    scenes = []
    t0 = time.perf_counter()
    for sid in range(1, n_scenes + 1):
        if progress is not None:
            progress(sid)
        sc = build_scene(sid, seed, config)
        p = write_scene(out_dir, sc, config)
        scenes.append(scene_summary(sc, p))
    manifest = {
        "format": "ftjax synthetic ForestTrav dataset v1",
        "seed": int(seed), "n_scenes": int(n_scenes),
        "folder": dataset_dir(out_dir, config.resolution).name,
        "train_scenes": list(range(1, n_scenes)) if n_scenes > 1 else [1],
        "test_scenes": [n_scenes],
        "config": config.to_dict(), "scenes": scenes,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    tmp = out_dir / "dataset.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    tmp.replace(out_dir / "dataset.json")
    return manifest


def time_dataset_build(n_scenes: int = 1, seed: int = 0, duration: float = 20.0, size=(16.0, 16.0),
                       out_dir=None, ray_stride: int = 1) -> dict:
    """Benchmark hook: build a small dataset and return timings (s) per stage and scene, plus voxel counts.
    Writes to a temporary folder unless out_dir is given."""
    import tempfile

    cfg = SyntheticConfig(duration=duration, size=tuple(size), ray_stride=ray_stride)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        man = build_dataset(out_dir or tmp, n_scenes, seed, cfg)
        total = time.perf_counter() - t0
    return {"n_scenes": n_scenes, "duration_s": duration, "size_m": list(size), "ray_stride": ray_stride,
            "total_s": round(total, 3),
            "scenes": [{k: s[k] for k in ("id", "voxels", "labelled", "tr", "nte", "lfe_touched", "seconds")}
                       for s in man["scenes"]]}


def random_scene_arrays(scene: int, n_voxels: int, seed: int = 0, n_features: int = 13, extent: float = 20.0):
    """A random labelled scene for tests and benchmarks (no simulation): ~n_voxels unique voxels on a bumpy
    2.5D surface with a few voxels of vegetation above it, over extent x extent m. Returns folds.SceneArrays."""
    from ftjax.data.folds import SceneArrays

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(scene), 0xDA7A]))
    n_xy = int(extent / 0.1)
    xy = rng.integers(0, n_xy, (int(n_voxels * 1.3), 2))
    z = (3 * np.sin(xy[:, 0] / 37.0) + 2 * np.cos(xy[:, 1] / 23.0)).astype(np.int64) + rng.geometric(0.5, len(xy))
    keys = np.unique(np.column_stack([xy, z]), axis=0)
    keys = keys[rng.permutation(len(keys))[:n_voxels]].astype(np.int32)
    coords = (keys + rng.uniform(0.0, 1.0, keys.shape)) * 0.1
    feats = rng.normal(0.0, 1.0, (len(keys), n_features)).astype(np.float32)
    labels = (rng.random(len(keys)) < 0.8).astype(np.int32)
    return SceneArrays(int(scene), coords, keys, feats, labels, np.zeros(len(keys), np.int8))


def time_data_pipeline(n_scenes: int = 3, n_voxels: int = 60000, batch_size: int = 16, seed: int = 0) -> dict:
    """Benchmark hook for the training-data path on random scenes: cubes, folds, fold data (scaler), one epoch
    of padded batches, and augmentation of a batch (compile excluded, measured separately). Returns seconds."""
    import jax

    from ftjax.data.batching import augment_cube_batch, iterate_batches
    from ftjax.data.folds import cut_scenes, cv_splits, fold_data

    out = {"n_scenes": n_scenes, "n_voxels": n_voxels, "batch_size": batch_size}
    scenes = [random_scene_arrays(i + 1, n_voxels, seed) for i in range(n_scenes)]
    t0 = time.perf_counter()
    cubes = cut_scenes(scenes)
    out["cubes_s"] = time.perf_counter() - t0
    out["n_cubes"] = len(cubes)
    test = (n_scenes,) if n_scenes > 1 else ()
    t0 = time.perf_counter()
    splits = cv_splits([c.scene for c in cubes], test_scenes=test, n_splits=min(10, max(2, len(cubes) // 2)))
    fd = fold_data(scenes, cubes, splits[0]) if test else None
    out["folds_and_scaler_s"] = time.perf_counter() - t0
    data = fd.train if fd is not None else []
    t0 = time.perf_counter()
    batches = list(iterate_batches(data, batch_size, seed=seed))
    out["batches_epoch_s"] = time.perf_counter() - t0
    out["n_batches"] = len(batches)
    out["capacities"] = sorted({b.capacity for b in batches})
    if batches:
        key = jax.random.PRNGKey(seed)
        t0 = time.perf_counter()
        jax.block_until_ready(augment_cube_batch(key, batches[0]).coords)
        out["augment_first_call_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for i in range(10):
            jax.block_until_ready(augment_cube_batch(jax.random.fold_in(key, i), batches[0]).coords)
        out["augment_batch_s"] = (time.perf_counter() - t0) / 10
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}
