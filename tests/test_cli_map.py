"""`ftjax map-rays` and `ftjax map` end to end through `ftjax.cli.main`, on small generated files."""
from __future__ import annotations

import numpy as np
import pytest

from ftjax.cli import main
from ftjax.io.ply import write_ply
from ftjax.io.rays_txt import write_rays_txt
from ftjax.mapping.rays import RayBatch

COLUMNS = ("gx,gy,gz,occ,mean_coord,mean_count,mx,my,mz,traversal,c0,c1,c2,c3,c4,c5,int_mean,int_cov,hit,miss,"
           "sec_m2,sec_range_mean_q,sec_count").split(",")


def read_csv(path) -> dict:
    """Voxels CSV -> {(gx, gy, gz): row array of the other columns}, checking the header is the golden one."""
    with open(path) as f:
        header = f.readline().strip().split(",")
    assert header == COLUMNS
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {tuple(int(v) for v in r[:3]): r[3:] for r in data}


# All mapping runs of the default tests use one parameter set (ohmpop defaults + exclude-origin) and the exact
# ordering, so that they share the mapper's compiled functions (each MapParams value compiles anew).
EXACT = ["--exclude-origin", "--ordering", "exact", "--no-progress"]


def test_map_rays_one_ray_known_values(tmp_path, capsys):
    rays = tmp_path / "r.txt"
    rays.write_text("0.05 0.05 0.05 0.55 0.05 0.05 10 0\n")
    out = tmp_path / "v.csv"
    assert main(["map-rays", str(rays), "--out", str(out)] + EXACT) == 0
    assert "1 integrated" in capsys.readouterr().out
    vox = read_csv(out)
    occ = {k: v[0] for k, v in vox.items()}
    miss, hit = np.float32(-0.200670779), np.float32(2.19722438)  # spec/mapping.md §2.2 (OHM Map.Miss/Hit)
    assert set(occ) == {(i, 0, 0) for i in range(1, 6)}  # exclude-origin: the start voxel is never touched
    for i in range(1, 5):
        assert np.float32(occ[(i, 0, 0)]) == miss, i
    assert np.float32(occ[(5, 0, 0)]) == hit
    assert vox[(5, 0, 0)][2] == 1  # mean_count
    assert vox[(5, 0, 0)][13] == np.float32(10)  # int_mean


def test_map_options_reach_the_map_params():
    from ftjax.cli import build_parser
    from ftjax.commands.map_rays import map_params

    a = build_parser().parse_args(["map-rays", "r.txt", "--out", "v.csv"])
    p = map_params(a)
    assert (p.resolution, p.hit_prob, p.miss_prob, p.clamp_min, p.clamp_max) == (0.1, 0.9, 0.45, -2.0, 3.511)
    assert (p.ndt, p.ndt_tm, p.traversal, p.secondary, p.exclude_origin, p.ray_length_max) == \
        (True, True, True, True, False, 0.0)
    assert a.ordering == "batched"
    a = build_parser().parse_args(["map", "c.ply", "t.txt", "--out", "m", "--resolution", "0.2", "--hit-prob", "0.7",
                                   "--miss-prob", "0.4", "--clamp", "-3", "10", "--ray-length-max", "5",
                                   "--exclude-origin", "--ordering", "exact"])
    p = map_params(a)
    assert (p.resolution, p.hit_prob, p.miss_prob, p.clamp_min, p.clamp_max, p.ray_length_max, p.exclude_origin) \
        == (0.2, 0.7, 0.4, -3.0, 10.0, 5.0, True)
    assert a.ordering == "exact" and a.traj_txt == "t.txt"


def test_map_config_sets_every_parameter_and_options_override_it(tmp_path):
    from ftjax.cli import build_parser
    from ftjax.commands.map_rays import map_params
    from ftjax.errors import InputError

    cfg = tmp_path / "m.yaml"
    cfg.write_text("resolution: 0.2\nhit_prob: 0.7\nclamp_max: 10.0\nndt_tm: false\nsample_threshold: 5\n"
                   "exclude_origin: true\n")
    parse = build_parser().parse_args
    p = map_params(parse(["map-rays", "r.txt", "--out", "v.csv", "--config", str(cfg)]))
    assert (p.resolution, p.hit_prob, p.miss_prob, p.clamp_min, p.clamp_max) == (0.2, 0.7, 0.45, -2.0, 10.0)
    assert (p.ndt, p.ndt_tm, p.sample_threshold, p.exclude_origin, p.traversal) == (True, False, 5, True, True)
    p = map_params(parse(["map", "c.ply", "t.txt", "--out", "m", "--config", str(cfg), "--hit-prob", "0.8",
                          "--clamp", "-3", "4", "--resolution", "0.05"]))
    assert (p.resolution, p.hit_prob, p.clamp_min, p.clamp_max, p.ndt_tm, p.sample_threshold) == \
        (0.05, 0.8, -3.0, 4.0, False, 5)
    # a bad value names its source: the option that gave it, else the file
    with pytest.raises(InputError, match="option --hit-prob"):
        map_params(parse(["map-rays", "r.txt", "--out", "v.csv", "--config", str(cfg), "--hit-prob", "1.5"]))
    cfg.write_text("hit_prob: 1.5\n")
    with pytest.raises(InputError, match="m.yaml"):
        map_params(parse(["map-rays", "r.txt", "--out", "v.csv", "--config", str(cfg)]))


def test_map_rays_config_file_gives_the_options_map(tmp_path, capsys):
    # the shared parameter set (ohmpop defaults + exclude-origin) from a file: the same map as from the flag
    rays = tmp_path / "r.txt"
    rays.write_text("0.05 0.05 0.05 0.55 0.05 0.05 10 0\n0.07 0.33 0.05 0.52 0.12 0.15 20 0\n")
    cfg = tmp_path / "ohmpop_exclude.yaml"
    cfg.write_text("exclude_origin: true\n")
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert main(["map-rays", str(rays), "--out", str(a)] + EXACT) == 0
    assert main(["map-rays", str(rays), "--out", str(b), "--config", str(cfg), "--ordering", "exact",
                 "--no-progress"]) == 0
    assert a.read_text() == b.read_text() and len(read_csv(a)) >= 6
    cfg.write_text("exclude_orgin: true\n")
    err = _run_err(["map-rays", str(rays), "--out", str(b), "--config", str(cfg)], capsys)
    assert "ohmpop_exclude.yaml" in err and "exclude_orgin" in err


def _scene(tmp_path, n=120, seed=5):
    """A sensor 0.5 m above a ground patch, driving along x, some dual returns. Rays are kept short (< 16
    voxels walked) so that every default test shares the mapper's smallest step bucket (one compilation)."""
    rng = np.random.default_rng(seed)
    traj = tmp_path / "traj.txt"
    tt = np.array([10.0, 11.0, 12.0, 14.0])
    pos = np.stack([0.2 * (tt - 10), 0.1 * (tt - 10), np.full(4, 0.5)], 1)
    traj.write_text("%time x y z\n" + "".join(f"{t:.17g} {x:.17g} {y:.17g} {z:.17g}\n"
                                              for t, (x, y, z) in zip(tt, pos)))
    t = np.sort(rng.uniform(9.5, 14.0, n))  # some points before the trajectory starts: rejected, counted
    below = np.stack([np.interp(t, tt, pos[:, k]) for k in range(2)], 1)
    xyz = np.stack([below[:, 0] + rng.uniform(-0.35, 0.35, n), below[:, 1] + rng.uniform(-0.25, 0.25, n),
                    rng.uniform(-0.05, 0.05, n)], 1)
    rn = np.zeros(n, np.uint8)
    sec = rng.choice(np.arange(1, n), 10, replace=False)
    rn[sec] = 1
    t[sec] = t[sec - 1]
    xyz[sec] = xyz[sec - 1] + [0.0, 0.0, -0.3]
    inten = rng.uniform(0, 100, n).astype(np.float32)
    ply = tmp_path / "cloud.ply"
    write_ply(ply, {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "time": t, "intensity": inten,
                    "return_number": rn})
    # independent expectation: origin = trajectory position linearly interpolated; secondary -> previous point
    origin = np.stack([np.interp(t, tt, pos[:, k]) for k in range(3)], 1)
    origin[rn > 0] = xyz[np.flatnonzero(rn > 0) - 1]
    keep = (t >= tt[0]) & (t <= tt[-1])
    return ply, traj, RayBatch(origin[keep], xyz[keep], inten[keep], rn[keep]), int((~keep).sum())


def test_map_ply_equals_map_rays_on_the_same_rays(tmp_path, capsys):
    ply, traj, rays, n_out = _scene(tmp_path)
    assert n_out > 0
    out, csv_a = tmp_path / "m.map", tmp_path / "a.csv"
    assert main(["map", str(ply), str(traj), "--out", str(out), "--voxels-csv", str(csv_a), "--chunk", "32",
                 "--ordering", "exact", "--no-progress"]) == 0  # exclude-origin comes from the return numbers
    summary = capsys.readouterr().out
    assert f"120 points, {len(rays)} rays, {n_out} rejected ({n_out} outside the trajectory's time span)" in summary
    assert "exclude-origin on" in summary  # return numbers present -> ohmpop's exclude-origin on every ray
    assert out.exists()
    rays_txt, csv_b = tmp_path / "r.txt", tmp_path / "b.csv"
    write_rays_txt(rays_txt, rays)
    assert main(["map-rays", str(rays_txt), "--out", str(csv_b)] + EXACT) == 0
    a, b = read_csv(csv_a), read_csv(csv_b)
    assert a.keys() == b.keys() and len(a) > 30
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=str(k))
    # the saved map loads back to the same voxels
    from ftjax.mapping import load_map, write_voxels_csv
    csv_c = tmp_path / "c.csv"
    write_voxels_csv(load_map(out), csv_c)
    assert csv_c.read_text() == csv_a.read_text()


@pytest.mark.heavy  # a second parameter set / ordering: compiles the batched mapper (tens of seconds on CPU)
def test_map_batched_ordering_runs_with_small_chunks(tmp_path, capsys):
    ply, traj, rays, _ = _scene(tmp_path, seed=8)
    out = tmp_path / "m.map"
    assert main(["map", str(ply), str(traj), "--out", str(out), "--chunk", "50", "--no-progress"]) == 0
    assert f"{len(rays)} rays" in capsys.readouterr().out


@pytest.mark.heavy  # 5243 rays in exact order: ~2 min on a loaded 2-core CPU
def test_map_rays_golden_exact(shared, tmp_path):
    """The golden OHM scenario (parameter set A: ohmpop defaults, 5 m clip, exclude-origin) through the CLI."""
    rays = shared("data", "ohm_golden", "rays.txt")
    golden = read_csv(shared("data", "ohm_golden", "golden_A_defaults.csv"))
    out = tmp_path / "g.csv"
    assert main(["map-rays", str(rays), "--out", str(out), "--ray-length-max", "5", "--exclude-origin",
                 "--ordering", "exact", "--no-progress"]) == 0
    got = read_csv(out)
    # OHM's iterator skips 2 voxels touched only by the secondary-sample mapper (spec/mapping.md §1.3, §7.2)
    assert set(golden) <= set(got) and len(set(got) - set(golden)) <= 2
    for k, g in golden.items():
        np.testing.assert_array_equal(got[k].astype(np.float32), g.astype(np.float32), err_msg=str(k))


# ---- bad input: one clear message naming the file / line / field, exit status 2, nothing written -------------

def _run_err(argv, capsys):
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    return err


def test_map_rays_bad_inputs(tmp_path, capsys):
    out = tmp_path / "v.csv"
    bad = tmp_path / "bad.txt"
    bad.write_text("0 0 0 1 1 1 5 0\n0 0 0 1 1 1 5\n")
    assert f"{bad}:2: 7 columns" in _run_err(["map-rays", str(bad), "--out", str(out)], capsys)
    bad.write_text("0 0 0 1 1 1 nan 0\n")
    assert f"{bad}:1: intensity" in _run_err(["map-rays", str(bad), "--out", str(out)], capsys)
    assert "cannot read the rays file" in _run_err(["map-rays", str(tmp_path / "none.txt"), "--out", str(out)],
                                                   capsys)
    good = tmp_path / "good.txt"
    good.write_text("0 0 0 1 1 1 5 0\n")
    assert "option --hit-prob" in _run_err(["map-rays", str(good), "--out", str(out), "--hit-prob", "1.5"], capsys)
    assert "option --clamp" in _run_err(["map-rays", str(good), "--out", str(out), "--clamp", "3", "-2"], capsys)
    assert "does not exist" in _run_err(["map-rays", str(good), "--out", str(tmp_path / "no" / "v.csv"),
                                         "--no-progress"], capsys)
    assert not out.exists()


def test_map_bad_inputs(tmp_path, capsys):
    ply, traj, _, _ = _scene(tmp_path)
    out = tmp_path / "m.map"
    err = _run_err(["map", str(ply), "--out", str(out)], capsys)
    assert "needs a trajectory" in err
    unsorted = tmp_path / "u.txt"
    unsorted.write_text("0 0 0 0\n2 0 0 0\n1 0 0 0\n")
    assert f"{unsorted}:3: time 1 goes back" in _run_err(["map", str(ply), str(unsorted), "--out", str(out)], capsys)
    short = tmp_path / "s.txt"
    short.write_text("time x y z\n0 0 0 0\n")
    assert "at least 2 poses" in _run_err(["map", str(ply), str(short), "--out", str(out)], capsys)
    nanq = tmp_path / "n.txt"
    nanq.write_text("0 0 0 0\n1 nan 0 0\n")
    assert f"{nanq}:2: NaN" in _run_err(["map", str(ply), str(nanq), "--out", str(out)], capsys)
    far = tmp_path / "far.txt"
    far.write_text("100 0 0 0\n200 0 0 0\n")
    err = _run_err(["map", str(ply), str(far), "--out", str(out), "--no-progress"], capsys)
    assert "none of its 120 points could be used: their times" in err and "share a clock" in err
    notime = tmp_path / "nt.ply"
    write_ply(notime, {"x": np.zeros(3), "y": np.zeros(3), "z": np.zeros(3)})
    assert "no time field" in _run_err(["map", str(notime), str(traj), "--out", str(out)], capsys)
    trunc = tmp_path / "tr.ply"
    trunc.write_bytes(ply.read_bytes()[:-10])
    assert "truncated" in _run_err(["map", str(trunc), str(traj), "--out", str(out)], capsys)
    assert "are for bags" in _run_err(["map", str(ply), str(traj), "--out", str(out), "--topic", "/x"], capsys)
    assert "--block-capacity must be at least 1" in _run_err(["map", str(ply), str(traj), "--out", str(out),
                                                              "--block-capacity", "0"], capsys)
    assert "no such file" in _run_err(["map", str(tmp_path / "nope.ply"), str(traj), "--out", str(out)], capsys)
    assert not out.exists()


def test_map_dispatches_a_bag(tmp_path, capsys):
    from ftjax.io.bag_source import BagSource
    from ftjax.io.bags import BagWriter

    rng = np.random.default_rng(2)
    bag = tmp_path / "drive.bag"
    with BagWriter(bag, fmt="ros1") as w:
        for k in range(5):  # odometry at 0..4 s: the lidar moves 0.5 m/s along x
            w.write_odometry("/odom", k * 10**9, "odom", "lidar", [0.5 * k, 0.0, 1.0], [0, 0, 0, 1])
        for k in range(1, 4):
            n = 40
            pts = {"x": rng.uniform(-0.4, 0.4, n).astype(np.float32),
                   "y": rng.uniform(-0.4, 0.4, n).astype(np.float32),
                   "z": np.full(n, -0.45, np.float32), "intensity": rng.uniform(0, 50, n).astype(np.float32)}
            w.write_pointcloud2("/points", k * 10**9, "lidar", pts)
    out, csv_a = tmp_path / "bag.map", tmp_path / "a.csv"
    ply = tmp_path / "v.ply"
    assert main(["map", str(bag), "--out", str(out), "--voxels-csv", str(csv_a), "--voxels-ply", str(ply),
                 "--odom-topic", "/odom", "--chunk", "50"] + EXACT) == 0
    summary = capsys.readouterr().out
    assert "120 points, 120 rays, 0 rejected" in summary and "exclude-origin on" in summary
    # the same rays, taken from the bag reader directly, through map-rays
    rays = BagSource(bag, odom_topic="/odom").all_rays()
    rays_txt, csv_b = tmp_path / "r.txt", tmp_path / "b.csv"
    write_rays_txt(rays_txt, rays)
    assert main(["map-rays", str(rays_txt), "--out", str(csv_b)] + EXACT) == 0
    assert csv_a.read_text() == csv_b.read_text()
    from ftjax.io.ply import read_ply
    v = read_ply(ply)
    assert len(v) == len(read_csv(csv_a)) and {"x", "y", "z", "gx", "occ"} <= set(v.dtype.names)
    assert "is a bag: pass a trajectory file as --trajectory" in _run_err(
        ["map", str(bag), str(tmp_path / "t.txt"), "--out", str(out)], capsys)
    assert "at most one pose source" in _run_err(
        ["map", str(bag), "--out", str(out), "--odom-topic", "/odom", "--tf-frames", "a", "b"], capsys)
