"""Save/load (bit-exact), the voxel table, the golden-format CSV and the PLY cloud."""
import csv

import numpy as np
import pytest

from ftjax.errors import InputError
from ftjax.mapping import (CSV_COLUMNS, LAYER_SPEC, MapParams, RayBatch, integrate, load_map, new_map, save_map,
                           voxel_table, write_voxels_csv, write_voxels_ply)

P = MapParams()


def rays(n, seed=0):
    rng = np.random.default_rng(seed)
    o = np.array([-0.4, 0.2, 0.5]) + rng.normal(0, 0.05, (n, 3))
    s = np.stack([rng.uniform(-1.5, 0.5, n), rng.uniform(-0.5, 1.2, n), rng.normal(-0.3, 0.02, n)], 1)
    return RayBatch(o, s, rng.uniform(0, 40, n).astype(np.float32), (rng.random(n) < 0.2).astype(np.uint8))


@pytest.fixture(scope="module")
def mapped():
    return integrate(new_map(P), rays(300))


def test_save_load_round_trip_is_bit_exact(tmp_path, mapped):
    path = tmp_path / "m.npz"
    save_map(mapped, path)
    back = load_map(path)
    assert back.params == mapped.params and back.num_blocks == mapped.num_blocks
    assert back.block_capacity == mapped.block_capacity and back.stats == mapped.stats
    for name in LAYER_SPEC:
        a, b = np.asarray(getattr(mapped.layers, name)), np.asarray(getattr(back.layers, name))
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
    assert np.array_equal(back.index.coords, mapped.index.coords)
    assert not (tmp_path / "m.npz.tmp").exists()


def test_load_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="bad.npz"):
        load_map(bad)
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(InputError, match="save_map"):
        load_map(tmp_path / "other.npz")


def test_voxel_table_contents(mapped):
    t = voxel_table(mapped)
    k = t["key"]
    assert np.all(np.lexsort((k[:, 0], k[:, 1], k[:, 2])) == np.arange(len(k)))      # (z, y, x) order
    assert np.all(np.isfinite(t["occ"]) | (t["sec_count"] > 0))
    assert set(LAYER_SPEC) | {"key", "mean_pos"} == set(t)
    hit = t["count"] > 0
    assert np.all(np.floor(t["mean_pos"][hit] / 0.1 + 1e-9).astype(int) - k[hit] >= -1)
    assert np.all(np.abs(t["mean_pos"] - (k + 0.5) * 0.1) <= 0.05 + 1e-9)
    few = voxel_table(mapped, min_count=3)
    assert len(few["key"]) == np.count_nonzero(t["count"] >= 3)


def test_csv_has_the_golden_columns_and_round_trips(tmp_path, mapped, shared):
    with open(shared("data", "ohm_golden", "golden_A_defaults.csv")) as f:
        golden_header = f.readline().strip().split(",")
    assert list(CSV_COLUMNS) == golden_header
    path = tmp_path / "v.csv"
    n = write_voxels_csv(mapped, path)
    with open(path) as f:
        assert f.readline().strip().split(",") == golden_header
        rows = list(csv.DictReader(open(path)))
    t = voxel_table(mapped)
    assert n == len(rows) == len(t["key"])
    assert np.array_equal([int(r["gx"]) for r in rows], t["key"][:, 0])
    for col, name in (("occ", "occ"), ("traversal", "trav"), ("int_cov", "icov"), ("c3", None)):
        got = np.array([float(r[col]) for r in rows], np.float32)
        want = t["cov"][:, 3] if name is None else t[name]
        assert np.array_equal(got, want), col                     # %.9g round-trips float32 exactly
    assert np.array_equal([int(r["mean_coord"]) for r in rows], t["mean_coord"])
    assert np.allclose([float(r["mx"]) for r in rows], t["mean_pos"][:, 0], rtol=0, atol=1e-8)


def test_csv_columns_without_shared_data(tmp_path, mapped):
    path = tmp_path / "v.csv"
    write_voxels_csv(mapped, path)
    head = open(path).readline().strip()
    assert head == ("gx,gy,gz,occ,mean_coord,mean_count,mx,my,mz,traversal,c0,c1,c2,c3,c4,c5,int_mean,int_cov,"
                    "hit,miss,sec_m2,sec_range_mean_q,sec_count")
    assert "inf" in open(path).read() or np.all(np.isfinite(voxel_table(mapped)["occ"]))


def test_ply_has_every_layer(tmp_path, mapped):
    from ftjax.io.ply import read_ply

    path = tmp_path / "v.ply"
    n = write_voxels_ply(mapped, path)
    v = read_ply(path)
    t = voxel_table(mapped)
    assert n == len(v) == len(t["key"])
    assert np.array_equal(v["x"], t["mean_pos"][:, 0]) and np.array_equal(v["gz"], t["key"][:, 2])
    for name in LAYER_SPEC:
        if name == "cov":
            for j in range(6):
                assert np.array_equal(v[f"cov{j}"], t["cov"][:, j])
        else:
            assert np.array_equal(v[name], t[name]), name
