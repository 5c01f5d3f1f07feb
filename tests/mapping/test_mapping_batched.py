"""The `batched` ordering against `exact`, and the grow-and-redo paths (results identical to ample capacity).

batched == exact must hold bit for bit where the orderings cannot differ: batches of one ray, rays that share
no voxel, and occupancy-only maps where no voxel is both passed and hit inside one batch. Elsewhere the
difference is reported by scripts/compare_orderings.py; here it is bounded structurally.
"""
import jax.numpy as jnp
import numpy as np
import pytest

from ftjax.mapping import LAYER_SPEC, MapParams, RayBatch, integrate, new_map, voxel_table
from ftjax.mapping import api
from ftjax.mapping.keys import point_to_key_np
from ftjax.mapping.rowwalk import LAST_ROW, rows_per_ray_np

P_NDT = MapParams()
P_OCC = MapParams(ndt=False, ndt_tm=False)


def scene_rays(n, seed=0, spread=1.5, length=(0.4, 1.5)):
    """Rays from a few sensor positions to a ground patch and a small 'bush': shared voxels, repeated hits."""
    rng = np.random.default_rng(seed)
    origins = np.array([[0.03, 0.02, 0.61], [0.43, -0.27, 0.55], [-0.31, 0.36, 0.7]])[rng.integers(0, 3, n)]
    kind = rng.random(n)
    tgt = np.where(kind[:, None] < 0.5,
                   np.stack([rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n),
                             rng.normal(0.0, 0.01, n)], 1),
                   np.array([0.8, 0.2, 0.3]) + rng.normal(0, 0.08, (n, 3)))
    d = tgt - origins
    L = np.linalg.norm(d, axis=1)
    Lc = np.clip(L, *length)
    samples = origins + d / L[:, None] * Lc[:, None]
    ret = (rng.random(n) < 0.1).astype(np.uint8)
    return RayBatch(origins, samples, rng.uniform(0, 50, n).astype(np.float32), ret)


def tables_equal(a, b, skip=()):
    assert np.array_equal(a["key"], b["key"])
    for name in LAYER_SPEC:
        if name in skip:
            continue
        x, y = a[name], b[name]
        same = (x == y) | (np.isnan(x) & np.isnan(y)) if x.dtype.kind == "f" else x == y
        assert same.all(), f"layer {name}: {np.count_nonzero(~same)} voxels differ"


def tables_close(a, b):
    """Equal voxels and integer layers; float layers within float32 rounding of a different summation order
    (the misses of several rays are added in another order when the ops are laid out differently)."""
    assert np.array_equal(a["key"], b["key"])
    for name in LAYER_SPEC:
        x, y = a[name], b[name]
        if x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6, err_msg=name)
        else:
            assert np.array_equal(x, y), name


@pytest.mark.parametrize("p", [P_NDT, MapParams(ndt_tm=False), MapParams(traversal=False, sample_threshold=0)],
                         ids=["ndt_tm", "ndt_om", "no_traversal_threshold_0"])
def test_batched_equals_exact_for_batches_of_one_ray(p):
    rays = scene_rays(240, seed=3)      # enough rays that bush voxels reach 3 samples and are passed again
    a = voxel_table(integrate(new_map(p), rays, "exact", batch_size=64))
    b = voxel_table(integrate(new_map(p), rays, "batched", batch_size=1))
    # every ray walks at least one voxel (length >= 0.4 m, no exclude-origin), so OHM's stale traversal
    # quirk never applies and all layers must agree bit for bit
    tables_equal(a, b)
    if p == P_NDT:   # the scene exercises the NDT miss rule: without it (threshold never reached) occ differs
        c = voxel_table(integrate(new_map(MapParams(sample_threshold=10**6)), rays, "exact", batch_size=64))
        assert np.any(a["occ"] != c["occ"])


def test_batched_equals_exact_for_disjoint_rays():
    # parallel rays on distinct voxel lines (0.3 m apart), several per line ending in the same voxel: no voxel
    # is both passed and hit, and lines share nothing
    rng = np.random.default_rng(5)
    gy, gz = np.meshgrid(np.arange(6) * 0.3 + 0.05, np.arange(4) * 0.3 + 0.05)
    lines = np.stack([gy.ravel(), gz.ravel()], 1)
    rep = np.repeat(lines, 3, axis=0)
    o = np.stack([np.full(len(rep), 0.05), rep[:, 0], rep[:, 1]], 1)
    s = np.stack([np.full(len(rep), 2.03) + rng.uniform(0, 0.05, len(rep)), rep[:, 0] + rng.uniform(-0.04, 0.04, len(rep)),
                  rep[:, 1] + rng.uniform(-0.04, 0.04, len(rep))], 1)
    rays = RayBatch(o, s, rng.uniform(0, 50, len(o)).astype(np.float32), np.zeros(len(o), np.uint8))
    a = voxel_table(integrate(new_map(P_NDT), rays, "exact"))
    perm = rng.permutation(len(o))[: len(o) // 3]   # one ray per line -> no voxel shared at all
    one = np.zeros(len(o), bool)
    one[::3] = True
    r1 = rays.slice(0, len(o))
    r1 = RayBatch(r1.origins[one], r1.samples[one], r1.intensity[one], r1.return_number[one])
    tables_equal(voxel_table(integrate(new_map(P_NDT), r1, "exact")),
                 voxel_table(integrate(new_map(P_NDT), r1, "batched")))
    # three samples per sample voxel: every layer but the sub-voxel mean / covariance / intensity statistics
    # (unquantised inside a batch group, as OHM's GPU kernel) agrees exactly
    b = voxel_table(integrate(new_map(P_NDT), rays, "batched"))
    tables_equal(a, b, skip=("mean_coord", "cov", "imean", "icov"))
    assert np.abs(a["mean_pos"] - b["mean_pos"]).max() <= 0.1 / 1023 * 1.01
    assert np.abs(a["cov"] - b["cov"]).max() < 1e-4
    assert np.allclose(a["imean"], b["imean"], rtol=1e-5) and np.allclose(a["icov"], b["icov"], rtol=1e-4)
    del perm


def test_batched_equals_exact_occupancy_only_misses_and_hits_apart():
    # occupancy-only map; rays from the sensor to a wall: free voxels only missed, wall voxels only hit
    rng = np.random.default_rng(7)
    n = 200
    yz = rng.integers(0, 8, (n, 2)) * 0.1 + 0.05
    o = np.stack([np.full(n, 0.05), yz[:, 0], yz[:, 1]], 1)
    s = np.stack([np.full(n, 1.55), yz[:, 0], yz[:, 1]], 1) + rng.uniform(-0.03, 0.03, (n, 3))
    rays = RayBatch(o, s, np.zeros(n, np.float32), np.zeros(n, np.uint8))
    a = voxel_table(integrate(new_map(P_OCC), rays, "exact"))
    b = voxel_table(integrate(new_map(P_OCC), rays, "batched"))
    tables_equal(a, b, skip=("mean_coord",))
    assert np.abs(a["mean_pos"] - b["mean_pos"]).max() <= 0.1 / 1023 * 1.01
    assert np.isclose(a["occ"].max(), 3.511) and a["occ"].min() < -0.5   # both orderings clamp hits at vmax


def test_ndt_misses_clamp_at_vmin_as_exact():
    # NDT-TM map: a line of voxels gets samples from the side (exact ordering for both), then 300 rays along the
    # line miss them (one batch, misses only: their end voxel is hit, never passed) until the NDT rule drives
    # them to the clamp
    rng = np.random.default_rng(11)
    n_hit = 160
    x = rng.uniform(0.2, 1.2, n_hit)
    hit_end = np.stack([x, rng.uniform(0.32, 0.38, n_hit), rng.uniform(0.32, 0.38, n_hit)], 1)
    hit_org = hit_end + np.array([0.0, 0.0, 1.0])
    n = 300
    o = np.stack([np.full(n, 0.05), rng.uniform(0.31, 0.39, n), rng.uniform(0.31, 0.39, n)], 1)
    s = o + np.array([1.5, 0.0, 0.0])
    first = RayBatch(hit_org, hit_end, rng.uniform(0, 50, n_hit).astype(np.float32), np.zeros(n_hit, np.uint8))
    then = RayBatch(o, s, np.zeros(n, np.float32), np.zeros(n, np.uint8))
    tables = [voxel_table(integrate(integrate(new_map(P_NDT), first, "exact"), then, ordering))
              for ordering in ("exact", "batched")]
    # every voxel but the end voxel, whose 300 samples in one batch get the batched hit phase's rounding
    keep = [t["key"][:, 0] != t["key"][:, 0].max() for t in tables]
    tables = [{k: v[m] for k, v in t.items()} for t, m in zip(tables, keep)]
    tables_equal(*tables)
    t = tables[1]
    vmin = np.float32(P_NDT.vmin)
    assert t["occ"].min() >= vmin
    # the NDT rule (voxels with >= sample_threshold samples) drove voxels to the clamp
    assert np.count_nonzero((t["occ"] == vmin) & (t["count"] >= P_NDT.sample_threshold)) >= 3


@pytest.mark.heavy
def test_batched_structure_on_a_shared_scene():
    rays = scene_rays(1500, seed=11)
    a = voxel_table(integrate(new_map(P_NDT), rays, "exact"))
    b = voxel_table(integrate(new_map(P_NDT), rays, "batched", batch_size=512))
    # order-free quantities agree exactly; order-dependent ones stay within their ranges and invariants
    assert np.array_equal(a["key"], b["key"])
    for name in ("count", "sec_count"):
        assert np.array_equal(a[name], b[name])
    for t in (a, b):
        assert np.all(t["hit"] <= t["count"])
        occ = t["occ"][np.isfinite(t["occ"])]
        assert occ.min() >= -2.0 and occ.max() <= np.float32(3.511)
    same_occ = np.mean(a["occ"] == b["occ"])
    assert same_occ > 0.5, same_occ


def _same_maps(m1, m2):
    tables_equal(voxel_table(m1), voxel_table(m2))


def test_block_capacity_growth_gives_identical_maps():
    rays = scene_rays(200, seed=2, spread=2.5)
    ample = integrate(new_map(P_OCC, block_capacity=64), rays, "batched")
    small = integrate(new_map(P_OCC, block_capacity=1), rays, "batched")
    assert small.stats.block_growths >= 1
    assert small.num_blocks == ample.num_blocks
    _same_maps(ample, small)


def test_walks_on_a_second_device_give_the_same_map(monkeypatch):
    # tests/conftest.py gives JAX two CPU devices, as the CLI does: the walks run on the second one and chunk k+1
    # is prepared while chunk k is applied. One device (the path a GPU takes) must give the identical map, across
    # several pipelined chunks and block capacity doublings.
    import jax

    main = jax.devices()[0]
    assert api.helper_device(main) is not None, "tests/conftest.py should have set two CPU devices"
    monkeypatch.setattr(api, "CHUNK_RAYS", 512)
    rays = scene_rays(1500, seed=6, spread=2.5, length=(0.4, 3.0))
    two = integrate(new_map(P_NDT, block_capacity=1), rays, "batched", batch_size=256)
    monkeypatch.setattr(api, "USE_HELPER_DEVICE", False)
    assert api.helper_device(main) is None
    one = integrate(new_map(P_NDT, block_capacity=1), rays, "batched", batch_size=256)
    assert two.stats.block_growths >= 1 and two.stats.batches == one.stats.batches >= 6
    assert two.layers.occ.devices() == {main}
    _same_maps(one, two)
    # a redo inside the pipeline: every chunk's block walk predicts half its blocks, so its ops fail and are redone
    # after the next chunk has been predicted
    monkeypatch.setattr(api, "USE_HELPER_DEVICE", True)
    orig = api._Driver.predict_blocks
    monkeypatch.setattr(api._Driver, "predict_blocks", lambda self, *a: orig(self, *a)[::2])
    redone = integrate(new_map(P_NDT, block_capacity=1), rays, "batched", batch_size=256)
    assert redone.stats.redos >= 3
    _same_maps(one, redone)


def _grouped_plan(self, ch, b0, b1):
    """The batch's misses as one-row-per-ray ops (the fallback layout) instead of segment rows."""
    rows = np.arange(b0, b1)
    vrows = rows[ch.valid[rows]]
    return self.plan_grouped(ch, vrows) + [("hit", rows, 0)]


def test_grouped_layout_equals_segment_rows(monkeypatch):
    # the fallback layout (one unseeded row per ray, other op order) gives the same map up to summation order
    rays = scene_rays(20, seed=4, length=(0.4, 4.0))
    ref = integrate(new_map(P_NDT), rays, "batched")
    monkeypatch.setattr(api._Driver, "plan_batch", _grouped_plan)
    got = integrate(new_map(P_NDT), rays, "batched")
    tables_close(voxel_table(ref), voxel_table(got))


def test_walk_overflow_is_redone(monkeypatch):
    rays = scene_rays(20, seed=4)
    monkeypatch.setattr(api._Driver, "plan_batch", _grouped_plan)
    ref = integrate(new_map(P_NDT), rays, "batched")

    def short_plan(self, ch, b0, b1):       # pretend every ray fits in half its step bucket
        return [op[:2] + (max(api.MIN_STEPS, op[2] // 2),) + op[3:] if op[0] == "miss" else op
                for op in _grouped_plan(self, ch, b0, b1)]

    monkeypatch.setattr(api._Driver, "plan_batch", short_plan)
    got = integrate(new_map(P_NDT), rays, "batched")
    assert got.stats.redos > 0
    _same_maps(ref, got)


def test_rays_outside_the_seed_envelope_take_the_ordered_walk(monkeypatch):
    from ftjax.mapping import rowwalk

    rays = scene_rays(20, seed=4, length=(6.0, 10.0))    # every ray is several segment rows
    ref = integrate(new_map(P_NDT), rays, "batched")
    monkeypatch.setattr(rowwalk, "merge_envelope_ok", lambda t0, *a, **k: jnp.zeros(t0.shape[-1], bool))
    # 4^3 storage blocks (the same voxel values) make a parameter set no other test uses, so the jitted ops are
    # traced again, with the patched envelope
    got = integrate(new_map(MapParams(block_dim=4)), rays, "batched")
    assert got.stats.redos > 0          # the segment op reported NEEDS_ORDERED and was redone unseeded
    tables_close(voxel_table(ref), voxel_table(got))


@pytest.mark.heavy
def test_ndt_visit_overflow_is_redone(monkeypatch):
    rays = scene_rays(800, seed=6)
    ref = integrate(new_map(P_NDT), rays, "batched", batch_size=400)
    assert ref.stats.redos == 0
    monkeypatch.setattr(api, "NDT_FRACTION", 1 << 30)   # room for only MIN_NDT_SLOTS NDT visits per op
    monkeypatch.setattr(api, "_NDT_FRACTION_LEARNT", {})  # nothing learnt from earlier tests
    monkeypatch.setattr(api, "MIN_NDT_SLOTS", 8)
    got = integrate(new_map(P_NDT), rays, "batched", batch_size=400)
    assert got.stats.redos > 0
    _same_maps(ref, got)


def test_ndt_rule_on_a_quarter_of_its_capacity_gives_the_same_map(monkeypatch):
    # miss_op evaluates the NDT rule on capacity / NDT_FEW slots when the op's slots needing it fit there, else on
    # the whole capacity: either branch (and no branch at all) must give the identical map
    from ftjax.mapping import batched as B

    def run():
        B.miss_op.clear_cache()         # the constants are read when miss_op is traced
        return integrate(new_map(P_NDT), scene_rays(800, seed=6), "batched", batch_size=400)

    ref = run()                                        # default: a quarter when it suffices
    monkeypatch.setattr(B, "MIN_NDT_FEW", 1 << 30)      # never: the whole capacity, no conditional
    whole = run()
    monkeypatch.setattr(B, "MIN_NDT_FEW", 1)
    monkeypatch.setattr(B, "NDT_FEW", 256)              # room for capacity / 256 (8 here): most ops take the whole
    few = run()
    monkeypatch.undo()
    B.miss_op.clear_cache()
    assert ref.stats.redos == whole.stats.redos == few.stats.redos == 0
    _same_maps(ref, whole)
    _same_maps(ref, few)


@pytest.mark.parametrize("ordering", ["batched", "exact"])
def test_unpredicted_block_is_allocated_and_redone(monkeypatch, ordering):
    # a ray through a block corner; and the block prediction sabotaged so that the update must detect the
    # missing blocks itself, allocate them and redo
    o = np.array([[1.2, 1.2, 0.85], [1.55, 1.0, 0.85], [1.0, 1.0, 1.0]])
    s = np.array([[2.0, 2.0, 0.85], [1.65, 2.2, 0.85], [1.9, 1.9, 1.9]])   # (1.6, 1.6) is a block corner
    rays = RayBatch(o, s, np.ones(3, np.float32), np.zeros(3, np.uint8))
    ref = integrate(new_map(P_NDT), rays, ordering)
    orig = api._Driver.predict_blocks
    monkeypatch.setattr(api._Driver, "predict_blocks", lambda self, *a: orig(self, *a)[:1])
    got = integrate(new_map(P_NDT), rays, ordering)
    assert got.stats.redos > 0
    assert got.num_blocks == ref.num_blocks
    _same_maps(ref, got)


def test_far_apart_rays_unbounded_and_memory_follows_volume():
    # rays 2 km apart, negative coordinates: one batch, few blocks, keys where the samples are
    o = np.array([[1000.0, -1000.0, 2.0], [-1000.0, 1000.0, -3.0], [-999.5, 1000.2, -3.0]])
    s = o + np.array([[1.0, 0.5, -0.2], [-0.7, 0.4, 0.1], [0.3, -0.6, 0.2]])
    rays = RayBatch(o, s, np.ones(3, np.float32), np.zeros(3, np.uint8))
    m = integrate(new_map(P_NDT), rays, "batched")
    t = voxel_table(m)
    want, _ = point_to_key_np(s, P_NDT)
    hit_keys = t["key"][t["count"] > 0]
    assert {tuple(k) for k in want} == {tuple(k) for k in hit_keys}
    assert m.num_blocks <= 8
    assert t["key"][:, 0].min() < -9000 and t["key"][:, 0].max() > 9000


def test_segment_plan_covers_every_ray_once_and_splits_at_ray_boundaries(monkeypatch):
    monkeypatch.setattr(api, "SEG_MAX_ROWS", 64)          # small ops, so that batches split
    rng = np.random.default_rng(12)
    vrows = np.union1d(rng.choice(500, 400, replace=False), [7])

    class Ch:                                              # the only chunk fields plan_segments reads
        ks = rng.integers(-100, 100, (500, 3)).astype(np.int32)
        ke = (ks + rng.integers(-150, 150, (500, 3))).astype(np.int32)
        ke[7] = ks[7] + 64 * api.SEG_SLOTS * 2             # one ray longer than an op: an op of its own
        n, split, plan = 500, None, None
        valid = np.isin(np.arange(500), vrows)
        start, end = (ks + 0.5) * P_NDT.resolution, (ke + 0.5) * P_NDT.resolution   # voxel centres
        direction = end - start

    for b0, b1 in ((0, 500), (5, 260), (260, 500)):       # a whole chunk, and two batches of it
        ops = api._Driver.plan_segments(None, Ch, b0, b1)
        assert any(len(op[1]) > 64 for op in ops) == (b0 <= 7 < b1) and len(ops) > 5
        seen = []
        for kind, row_ray, width, (axis, kbeg, kend) in ops:
            assert kind == "seg" and width == api.SEG_SLOTS
            assert len(row_ray) <= 64 or len(np.unique(row_ray)) == 1
            assert len(axis) == len(kbeg) == len(kend) == len(row_ray)
            for r in np.unique(row_ray):
                assert r not in seen, "a ray split across two ops"
                seen.append(r)
                rows = np.nonzero(row_ray == r)[0]
                assert np.array_equal(rows, np.arange(rows[0], rows[-1] + 1))  # a ray's rows are consecutive
                assert kbeg[rows[0]] == 0 and np.array_equal(kbeg[rows[1:]], kend[rows[:-1]])
                assert kend[rows[-1]] == LAST_ROW
        assert seen == [r for r in vrows if b0 <= r < b1]  # every valid ray of the batch once, in order


def test_batch_bounds_cover_the_chunk_within_both_limits():
    rng = np.random.default_rng(13)

    class Ch:                                              # the chunk fields batch_bounds reads
        n = 3000
        ks = rng.integers(-50, 50, (n, 3)).astype(np.int32)
        ke = (ks + rng.integers(-80, 80, (n, 3))).astype(np.int32)
        valid = rng.random(n) < 0.9
        valid[5] = True
        split = None
        start, end = (ks + 0.5) * P_NDT.resolution, (ke + 0.5) * P_NDT.resolution
        direction = end - start

    class Drv:
        ordering, bs = "batched", 700

    def check(max_rows):
        rows = np.zeros(Ch.n, np.int64)
        v = Ch.valid
        rows[v] = rows_per_ray_np(Ch.ks[v], Ch.ke[v], api.SEG_SLOTS, (Ch.end - Ch.start)[v])
        b = api._Driver.batch_bounds(Drv, Ch)
        assert b[0][0] == 0 and b[-1][1] == Ch.n and all(x[1] == y[0] for x, y in zip(b, b[1:]))
        sizes = np.array([b1 - b0 for b0, b1 in b])
        seg = np.array([rows[b0:b1].sum() for b0, b1 in b])
        assert sizes.min() > 0 and sizes.max() <= Drv.bs
        assert np.all((seg <= max_rows) | (sizes == 1))
        # greedy: every batch but the last ends where the next ray would break a limit
        nxt = rows[[b1 for _, b1 in b[:-1]]]
        assert np.all((sizes[:-1] == Drv.bs) | (seg[:-1] + nxt > max_rows))
        return b, seg

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(api, "SEG_MAX_ROWS", 2000)
        _, seg = check(2000)
        assert seg[:-1].min() > 1900                       # full miss ops
        Ch.ke[5] = Ch.ks[5] + 100000                       # one ray with more rows than an op: its own batch
        Ch.end[5] = (Ch.ke[5] + 0.5) * P_NDT.resolution
        Ch.split = None                                    # (a chunk's row split is computed once)
        b, _ = check(2000)
        assert (5, 6) in b


def test_batch_boundaries_do_not_depend_on_the_chunking(monkeypatch):
    # a chunk's last, partial batch starts the next chunk, so the batches (and the map) are those of one greedy
    # pass over all the rays, however many chunks the driver cuts them into
    rays = scene_rays(1500, seed=8, spread=2.5, length=(0.4, 7.0))   # one or two segment rows each
    monkeypatch.setattr(api, "SEG_MAX_ROWS", 150)          # batches end at the row limit
    one = integrate(new_map(P_NDT, block_capacity=64), rays, "batched", batch_size=256)
    monkeypatch.setattr(api, "CHUNK_RAYS", 512)
    many = integrate(new_map(P_NDT, block_capacity=64), rays, "batched", batch_size=256)
    assert many.stats.batches == one.stats.batches >= 7
    assert many.stats.rays_integrated == one.stats.rays_integrated == many.stats.rays_in
    _same_maps(one, many)


def test_batched_compiles_a_few_shapes_once():
    # a parameter set no other test uses, so every signature is new to this process
    p = MapParams(block_dim=4, hit_prob=0.91)
    rays = scene_rays(300, seed=9, spread=2.5)
    first = integrate(new_map(p, block_capacity=4096), rays, "batched", batch_size=128)
    # ray geometry, segment walk, miss op, hit prep, hit op, block marks: each in one shape for this scene
    assert 1 <= first.stats.compiles <= 6, first.stats
    again = integrate(new_map(p, block_capacity=4096), rays, "batched", batch_size=128)
    assert again.stats.compiles == 0 and again.stats.batches == first.stats.batches
    tables_equal(voxel_table(first), voxel_table(again))


@pytest.mark.parametrize("density", [0.0, 0.003, 0.05, 0.5, 1.0])
def test_compact_words_matches_flatnonzero(density):
    """The word-packed compaction of the miss op's NDT visits (`pack_mask` then `compact_words`): every True
    index, ascending, padded with S; a count above `size` whenever entries were dropped (then the first `size`
    are still the right ones)."""
    from ftjax.mapping.batched import compact_words, pack_mask

    def compact_sparse(mask, size):
        words = pack_mask(mask)
        return compact_words(words, size), words[3]

    rng = np.random.default_rng(int(density * 1000))
    s = 32 * 97
    mask = rng.random(s) < density
    mask[[0, 31, 32, s - 1]] = density > 0.01          # the low and high bit of a word, the last slot
    want = np.flatnonzero(mask)
    for size in (len(want) + 5, max(len(want) // 3, 1)):
        idx, count = compact_sparse(jnp.asarray(mask), size)
        idx, count = np.asarray(idx), int(count)
        assert count == len(want)
        k = min(size, len(want))
        assert np.array_equal(idx[:k], want[:k])
        assert np.all(idx[k:] == s)


@pytest.mark.parametrize("longest", [1, 5, 8, 9, 40])
def test_segmented_sums_match_the_sequential_sum(longest):
    """The hit op's per-voxel groups (`_segments`) and exclusive prefix sums (`_seg_excl`) against a sequential
    numpy reference: ranks, group ends, and sums over the earlier rows of the group. Groups of at most
    SEG_SHORT rows take the shift path, whose sum is the sequential left-to-right one bit for bit; a longer
    group anywhere switches the batch to running-sum differences (equal to rounding)."""
    import jax
    from ftjax.mapping.batched import SEG_SHORT, _seg_excl, _segments

    rng = np.random.default_rng(longest)
    sizes = list(rng.integers(1, min(longest, SEG_SHORT) + 1, 60)) + [longest]
    rng.shuffle(sizes)
    keys = np.repeat(np.arange(len(sizes)) * 3 + 1, sizes).astype(np.int32)
    n_active = len(keys)
    h = 512
    keys = np.concatenate([keys, np.full(h - n_active, np.iinfo(np.int32).max, np.int32)])   # padding sorts last
    active = np.arange(h) < n_active
    x = rng.normal(size=(h, 3)) * 10.0 ** rng.integers(-3, 4, (h, 1))

    last, seg = jax.jit(_segments)(jnp.asarray(keys), jnp.asarray(active))
    ex = np.asarray(jax.jit(_seg_excl)(jnp.asarray(x), seg))
    k = np.asarray(seg[0])
    assert bool(seg[1]) == (longest <= SEG_SHORT)
    want = np.zeros_like(x)
    for i in range(1, n_active):
        if keys[i] == keys[i - 1]:
            want[i] = want[i - 1] + x[i - 1]            # sequential, in row order
            assert k[i] == k[i - 1] + 1
        else:
            assert k[i] == 0
    assert k[0] == 0
    assert np.array_equal(np.asarray(last)[:n_active], np.r_[keys[1:n_active] != keys[:n_active - 1], True])
    assert not np.asarray(last)[n_active:].any()
    if longest <= SEG_SHORT:
        assert np.array_equal(ex[:n_active], want[:n_active])
    else:
        scale = np.abs(x[:n_active]).max()
        np.testing.assert_allclose(ex[:n_active], want[:n_active], rtol=0, atol=1e-12 * scale)


@pytest.mark.parametrize("variadic", [True, False])
def test_scatter_combine_applies_updates_in_index_order(variadic, monkeypatch):
    """`scatter.scatter_combine` (the miss op's one scatter into occupancy, miss count and traversal) against a
    sequential numpy loop: four layers of two dtypes at the same indices (the combiners of the plain miss, ADD and
    SET), duplicates combined one after another in index order, out-of-range indices dropped. variadic: the
    one-scatter primitive, with a combiner that uses its update non-commutatively (so the order shows); else the
    public per-layer fallback for a JAX without it, with OHM's plain miss, which ignores its update (so only the
    count of applications shows)."""
    from ftjax.mapping import scatter as S

    if not variadic:
        monkeypatch.setattr(S, "_multi_scatter_p", None)
    rng = np.random.default_rng(3)
    occ = rng.normal(size=50).astype(np.float32)
    occ[[3, 7]] = np.inf
    miss = rng.integers(0, 5, 50).astype(np.uint32)
    trav = rng.normal(size=50).astype(np.float32)
    idx = rng.integers(0, 60, 400).astype(np.uint32)           # >= 50: dropped
    idx[:4] = [3, 3, 7, np.uint32(0xFFFFFFFF)]
    upd = rng.normal(size=400).astype(np.float32)
    half, m = np.float32(0.5), np.float32(-0.4)

    def f_occ(v, u):
        v = jnp.where(v == np.inf, np.float32(0), v)
        return v * half + u if variadic else v + m

    order = np.arange(400, dtype=np.uint32)                  # SET: the last update of an index wins
    layers = tuple(jnp.asarray(x) for x in (occ, miss, trav, miss))
    updates = tuple(jnp.asarray(x) for x in (upd, idx, upd, order))
    got = S.scatter_combine(layers, jnp.asarray(idx), updates, (f_occ, lambda v, _: v + np.uint32(1), S.ADD, S.SET))
    want = [occ.copy(), miss.copy(), trav.copy(), miss.copy()]
    for i, u in zip(idx, upd):
        if i < 50:
            v = np.float32(0) if want[0][i] == np.inf else want[0][i]
            want[0][i] = np.float32(v * half + u) if variadic else np.float32(v + m)
            want[1][i] += 1
            want[2][i] = np.float32(want[2][i] + u)
    for k, i in enumerate(idx):
        if i < 50:
            want[3][i] = k
    for g, w in zip(got, want):
        assert g.dtype == w.dtype and np.array_equal(np.asarray(g), w)


def test_a_ray_beyond_the_walk_count_is_a_clear_error():
    """A ray crossing more faces on one axis than a row walk counts (rowwalk.MAX_AXIS_STEPS, 100 km at 0.1 m) is
    rejected before anything is allocated, naming the ray and the fix; the map passed in is unchanged."""
    from ftjax.errors import InputError
    from ftjax.mapping.rowwalk import MAX_AXIS_STEPS

    p = MapParams(ndt=False, ndt_tm=False, ray_length_max=0.0)      # no clipping
    half = 0.5 * (MAX_AXIS_STEPS + 5) * p.resolution      # both ends inside the key range (OHM's +-104 km)
    o = np.array([[0.0, 0.0, 0.0], [-half, 0.0, 0.0], [0.0, 0.0, 0.0]])
    s = np.array([[1.0, 0.5, 0.2], [half, 0.0, 0.0], [0.0, 2.0, 0.1]])
    rays = RayBatch(o, s, np.zeros(3, np.float32), np.zeros(3, np.uint8))
    m = new_map(p, block_capacity=64)
    with pytest.raises(InputError, match=r"ray 1 crosses .* ray_length_max"):
        integrate(m, rays)
    assert m.num_blocks == 0


def test_block_prediction_fallback_gives_the_same_map(monkeypatch):
    # the segment-row block walk asks for a redo (a row over its width or outside the seed envelope): the chunk's
    # blocks then come from the one-row-per-ray block walk, the same set, so the same map
    from ftjax.mapping import batched as B

    rays = scene_rays(1200, seed=5, spread=2.5, length=(0.4, 6.0))
    ref = integrate(new_map(P_NDT, block_capacity=64), rays, "batched")
    orig = B.mark_block_rows
    calls = []

    def redo_always(*a, **k):
        calls.append(1)
        touched, _ = orig(*a, **k)
        return touched, jnp.bool_(True)

    monkeypatch.setattr(B, "mark_block_rows", redo_always)
    fallback = integrate(new_map(P_NDT, block_capacity=64), rays, "batched")
    assert calls and fallback.stats.redos == 0
    assert fallback.num_blocks == ref.num_blocks
    _same_maps(ref, fallback)


def test_sampled_mask_follows_the_count_layer(monkeypatch):
    """The miss op's count >= sample_threshold bit mask: built from the count layer, kept current by every hit op
    (samples that reach the threshold, and re-initialised voxels), padded when the capacity grows mid-call."""
    from ftjax.mapping import batched as B
    rng = np.random.default_rng(4)
    count = rng.integers(0, 6, 4096 + 512).astype(np.uint32)
    count[4096:] = 0                               # rows >= used are empty, as the driver promises
    bits = np.asarray(B.sampled_bits_op(jnp.asarray(count), used=4096, threshold=3))
    want = np.packbits(count >= 3, bitorder="little").view(np.uint32)
    assert bits.shape == (B.sampled_words(len(count)),) and np.array_equal(bits, want)

    seen = []
    hit_op = B.hit_op

    def recording(layers, sampled, *a, **k):
        out = hit_op(layers, sampled, *a, **k)
        # copies: the driver donates both to the next op
        seen.append((np.asarray(out[0].count), np.asarray(out[1]), int(out[2])))
        return out

    monkeypatch.setattr(B, "hit_op", recording)
    rays = scene_rays(3000, seed=5)
    m = integrate(new_map(P_NDT, block_capacity=2), rays, batch_size=256)   # grows 2 -> ... blocks mid-call
    assert m.stats.block_growths > 0 and len(seen) > 5
    for c, sampled, err in seen:
        if err == 0:
            want = np.packbits(c >= P_NDT.sample_threshold, bitorder="little").view(np.uint32)
            assert np.array_equal(sampled, want)
    assert sum(err == 0 for _, _, err in seen) > 5
    assert np.count_nonzero(np.asarray(m.layers.count) >= P_NDT.sample_threshold) > 50


def test_streamed_calls_reuse_the_mask_and_match_a_rebuilt_one(monkeypatch):
    """A map returned by a `batched` integrate carries its count mask to the next call (built once per stream);
    any other new map value, here a bare `replace`, drops it and the next call rebuilds it: same maps."""
    from ftjax.mapping import batched as B
    built = []
    op = B.sampled_bits_op

    def counting(*a, **k):
        built.append(1)
        return op(*a, **k)

    monkeypatch.setattr(B, "sampled_bits_op", counting)
    rays = scene_rays(1500, seed=6)
    parts = [rays.slice(0, 500), rays.slice(500, 1000), rays.slice(1000, 1500)]
    kept = new_map(P_NDT, block_capacity=64)
    for r in parts:
        kept = integrate(kept, r, batch_size=256)
    assert len(built) == 1
    rebuilt = new_map(P_NDT, block_capacity=64)
    for r in parts:
        rebuilt = integrate(rebuilt, r, batch_size=256).replace()
    assert len(built) == 4
    tables_equal(voxel_table(kept), voxel_table(rebuilt))
