"""Getting a map out: lossless save/load (npz), a per-voxel table, OHM-golden-format CSV and PLY clouds.

All writers go through a temporary file in the destination folder and an atomic rename, so an error never
leaves a half-written output.
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ftjax.errors import InputError

from .blocks import BlockIndex, rows_to_keys
from .layers import LAYER_SPEC, Layers
from .state import MapStats, VoxelMap

FORMAT_VERSION = 1

#: the exact column order of ../shared/data/ohm_golden/golden_A_defaults.csv
CSV_COLUMNS = ("gx", "gy", "gz", "occ", "mean_coord", "mean_count", "mx", "my", "mz", "traversal",
               "c0", "c1", "c2", "c3", "c4", "c5", "int_mean", "int_cov", "hit", "miss",
               "sec_m2", "sec_range_mean_q", "sec_count")


def _atomic_path(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.with_name(path.name + ".tmp")


# ----------------------------------------------------------------------------------------------------------------
# save / load
# ----------------------------------------------------------------------------------------------------------------
def save_map(m: VoxelMap, path) -> None:
    """Write every layer of the allocated blocks, the params, the block table and the stats to an .npz file.

    Only rows of allocated blocks are stored (the rest are cleared by definition); load_map restores the same
    block capacity, so the round trip is bit-exact for every layer.
    """
    path = Path(path)
    nb = m.num_blocks
    rows = nb * m.block_voxels
    arrays = {f"layer_{name}": np.asarray(getattr(m.layers, name)[:rows]) for name in LAYER_SPEC}
    arrays["block_coords"] = m.index.coords[:nb].copy()
    meta = dict(format_version=FORMAT_VERSION, params=dataclasses.asdict(m.params),
                block_capacity=m.block_capacity, n_blocks=nb, stats=m.stats.as_dict())
    arrays["meta_json"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    tmp = _atomic_path(path)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def load_map(path) -> VoxelMap:
    """Read a map written by save_map."""
    from .params import MapParams

    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: not a readable ftjax map (.npz written by save_map): {e}") from None
    with z:
        if "meta_json" not in z.files:
            raise InputError(f"{path}: no 'meta_json' entry; this npz was not written by ftjax save_map")
        meta = json.loads(bytes(z["meta_json"]).decode())
        if meta.get("format_version") != FORMAT_VERSION:
            raise InputError(f"{path}: map format version {meta.get('format_version')} is not supported "
                             f"(this ftjax reads version {FORMAT_VERSION}); re-create the map")
        p = dict(meta["params"])
        if p.get("clip_box") is not None:
            p["clip_box"] = tuple(p["clip_box"])
        params = MapParams(**p)
        nb, cap = int(meta["n_blocks"]), int(meta["block_capacity"])
        bv = int(params.block_dim) ** 3
        coords = np.zeros((cap, 3), np.int32)
        coords[:nb] = z["block_coords"]
        layers = {}
        for name, (dtype, shape, fill) in LAYER_SPEC.items():
            key = f"layer_{name}"
            if key not in z.files:
                raise InputError(f"{path}: layer '{name}' is missing; the file is truncated or not a map")
            stored = z[key]
            if stored.dtype != dtype or stored.shape != (nb * bv,) + shape:
                raise InputError(f"{path}: layer '{name}' has {stored.dtype}{stored.shape}, expected "
                                 f"{np.dtype(dtype)}{(nb * bv,) + shape}")
            full = np.full((cap * bv,) + shape, fill, dtype)
            full[: nb * bv] = stored
            layers[name] = jnp.asarray(full)
    index = BlockIndex.from_coords(coords, nb)
    stats = MapStats(**meta.get("stats", {}))
    return VoxelMap(Layers(**layers), jnp.asarray(coords), jnp.asarray(nb, jnp.int32), params, index, stats)


# ----------------------------------------------------------------------------------------------------------------
# per-voxel table
# ----------------------------------------------------------------------------------------------------------------
def decode_mean_np(mean_coord: np.ndarray, resolution: float) -> np.ndarray:
    """OHM sub-voxel mean decode (spec §3.3) on the host: [V] uint32 -> [V, 3] float64 local offset, m."""
    mc = np.asarray(mean_coord, np.uint32).astype(np.int64)
    q = np.stack([(mc >> (10 * a)) & 1023 for a in range(3)], axis=-1).astype(np.float64)
    return q * (resolution / 1023.0) - 0.5 * resolution


def row_keys(m: VoxelMap, rows: np.ndarray) -> np.ndarray:
    """Layer rows [V] -> global voxel keys [V, 3] int32."""
    return rows_to_keys(np.asarray(rows), m.index.coords, m.block_dim)


def touched_rows(m: VoxelMap, min_count: int = 0) -> np.ndarray:
    """Rows of voxels that were touched (occupancy observed, or a secondary sample), ascending."""
    rows = m.num_blocks * m.block_voxels
    occ = np.asarray(m.layers.occ[:rows])
    sec = np.asarray(m.layers.sec_count[:rows])
    keep = np.isfinite(occ) | (sec > 0)
    if min_count > 0:
        keep &= np.asarray(m.layers.count[:rows]) >= min_count
    return np.nonzero(keep)[0]


def voxel_table(m: VoxelMap, min_count: int = 0) -> dict:
    """Every touched voxel (occ finite or sec_count > 0) with count >= min_count.

    Returns name -> array, V rows sorted by key lexicographically on (z, y, x) (z slowest, x fastest):
      'key' [V, 3] int32 global voxel index; 'mean_pos' [V, 3] float64 decoded mean position (m: voxel centre +
      decoded sub-voxel mean; the centre - res/2 corner when count == 0, as OHM decodes pattern 0);
      and every LAYER_SPEC layer by name ('cov' is [V, 6]) with its stored dtype.
    """
    from .keys import voxel_centre_np

    rows = touched_rows(m, min_count)
    keys = row_keys(m, rows)
    order = np.lexsort((keys[:, 0], keys[:, 1], keys[:, 2]))
    rows, keys = rows[order], keys[order]
    jrows = jnp.asarray(rows)
    out = {"key": keys}
    for name in LAYER_SPEC:
        out[name] = np.asarray(getattr(m.layers, name)[jrows]) if len(rows) else \
            np.zeros((0,) + LAYER_SPEC[name][1], LAYER_SPEC[name][0])
    out["mean_pos"] = voxel_centre_np(keys, m.params) + decode_mean_np(out["mean_coord"], m.params.resolution)
    return out


# ----------------------------------------------------------------------------------------------------------------
# CSV / PLY
# ----------------------------------------------------------------------------------------------------------------
def _csv_columns(t: dict) -> list:
    cov = t["cov"]
    return [t["key"][:, 0], t["key"][:, 1], t["key"][:, 2], t["occ"], t["mean_coord"], t["count"],
            t["mean_pos"][:, 0], t["mean_pos"][:, 1], t["mean_pos"][:, 2], t["trav"],
            cov[:, 0], cov[:, 1], cov[:, 2], cov[:, 3], cov[:, 4], cov[:, 5], t["imean"], t["icov"],
            t["hit"], t["miss"], t["sec_m2"], t["sec_range_q"], t["sec_count"]]


CSV_CHUNK_ROWS = 1 << 16


def write_voxels_csv(m: VoxelMap, path, min_count: int = 0) -> int:
    """Write the voxel table in the column layout and number format of the OHM golden CSV
    (`golden_A_defaults.csv`: integers as integers, floats with %.9g, 'inf' for unobserved). Returns rows."""
    path = Path(path)
    t = voxel_table(m, min_count)
    cols = _csv_columns(t)
    tmp = _atomic_path(path)
    try:
        with open(tmp, "w") as f:
            f.write(",".join(CSV_COLUMNS) + "\n")
            # formatted in row chunks: numpy string arrays of a multi-million-voxel map at once need tens of GiB
            for r0 in range(0, len(t["key"]), CSV_CHUNK_ROWS):
                text = [c[r0:r0 + CSV_CHUNK_ROWS].astype(np.int64).astype(str) if np.issubdtype(c.dtype, np.integer)
                        else np.char.mod("%.9g", c[r0:r0 + CSV_CHUNK_ROWS].astype(np.float64)) for c in cols]
                lines = text[0]
                for c in text[1:]:
                    lines = np.char.add(np.char.add(lines, ","), c)
                f.write("\n".join(lines.tolist()) + "\n")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return len(t["key"])


def write_voxels_ply(m: VoxelMap, path, min_count: int = 0, binary: bool = True) -> int:
    """Binary PLY, one vertex per touched voxel at its decoded mean position (x, y, z float64) with every layer
    as a property (cov as cov0..cov5, plus the key as gx, gy, gz). Returns the number of vertices."""
    from ftjax.io.ply import write_ply

    t = voxel_table(m, min_count)
    fields = {"x": t["mean_pos"][:, 0], "y": t["mean_pos"][:, 1], "z": t["mean_pos"][:, 2],
              "gx": t["key"][:, 0], "gy": t["key"][:, 1], "gz": t["key"][:, 2]}
    for name in LAYER_SPEC:
        a = t[name]
        if a.ndim == 2:
            for j in range(a.shape[1]):
                fields[f"{name}{j}"] = np.ascontiguousarray(a[:, j])
        else:
            fields[name] = a
    write_ply(str(path), fields, binary=binary)
    return len(t["key"])
