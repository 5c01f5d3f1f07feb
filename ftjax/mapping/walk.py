"""OHM's line walk (`LineWalkCompute.h::walkLineVoxels`, `spec/mapping.md` §5.2), vectorised over rays.

Two implementations with bit-identical output, both in float64 on world coordinates exactly like OHM's CPU
walk: crossing times `t0_a + dt_a*|steps_a|` (no accumulation), ties going to the higher axis, and
key-driven termination (the walk always ends in K1 after |Δ|₁ steps). Products are rounded before they are
added and divisions are true divisions (`params.no_fma` / `fdiv`), so XLA's contraction and reciprocal
rewrites cannot change a bit.

* `walk_rays` (public): the merge walk. Each step event (axis a, k-th crossing on a) is placed independently
  at its rank in the merge of the three per-axis crossing sequences (derivation and error bound above
  `_event_time`), then keys and ranges of all visits follow element-wise. No loop over the visit slots;
  ~2.1-2.4x faster than the scan on CPU (scripts/bench_walk.py). Batches it cannot place exactly (an
  overflowing ray, a ray outside the proven envelope) take a sequential walk inside a `lax.cond`.
* `walk_rays_scan`: a `lax.scan` over the visit slot index, each step advancing every ray's DDA by one voxel
  (the original implementation; the reference for the tests and the benchmark).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ftjax.mapping.keys import _region_local
from ftjax.mapping.params import fdiv, no_fma

_INF = np.inf
_CHUNK = 4096  # rays per step of the merge placement's loop (see merge_table)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Walk:
    """Voxels visited by each ray, in walk order; slot j < n_visits[i] is real (a prefix of the M slots).

    keys: [N, M, 3] int32 global voxel index (0 in padding).
    enter, exit: [N, M] float64, m along the ray from `start` (OHM's enter/exit ranges; padding 0).
    valid: [N, M] bool.  n_visits: [N] int32.
    overflow: [N] bool, True if the ray needed more than M visits; the visits present are then only a prefix
      and the caller must redo the batch with a larger M.
    """

    keys: jax.Array
    enter: jax.Array
    exit: jax.Array
    valid: jax.Array
    n_visits: jax.Array
    overflow: jax.Array


def walk_steps_needed_np(key_start, key_end) -> np.ndarray:
    """[N, 3] int keys -> [N] int64 visit count before exclusions, |Δx|+|Δy|+|Δz|+1 (choose M buckets with it)."""
    d = np.abs(np.asarray(key_end, np.int64) - np.asarray(key_start, np.int64))
    return d.sum(axis=-1) + 1


def reduce3(op, x, ax: int = -1):
    """op folded over the axis `ax` of size 3 (x_0 op x_1 op x_2): elementwise, so XLA CPU fuses it, where a
    reduce over a minor axis of 3 becomes its own, slow kernel."""
    c = (x[0], x[1], x[2]) if ax == 0 else (x[..., 0], x[..., 1], x[..., 2])
    return op(op(c[0], c[1]), c[2])


def _per_ray(v, ax: int):
    """A per-ray [N] value broadcast against per-axis arrays ([N, 3] for ax -1, [3, N] for ax 0)."""
    return v[None, :] if ax == 0 else v[:, None]


def _centre(key, resolution, region_dim):
    # Same arithmetic as keys.voxel_centre, inlined to take the static scalars directly.
    r, q = _region_local(key, region_dim, jnp)
    R = region_dim * resolution
    never = key == np.iinfo(np.int32).min  # data-dependent barrier predicate (params.no_fma)
    c = no_fma(r.astype(jnp.float32).astype(jnp.float64) * R, never) - 0.5 * R
    c = c + no_fma(q.astype(jnp.float64) * resolution, never)
    return c + 0.5 * resolution


def _select(tn):
    """Axis with the smallest next crossing; ties go to the higher axis (OHM's `<` chain). tn: [N, 3]."""
    ax01 = jnp.where(tn[:, 0] < tn[:, 1], 0, 1)
    t01 = jnp.where(ax01 == 0, tn[:, 0], tn[:, 1])
    return jnp.where(t01 < tn[:, 2], ax01, 2).astype(jnp.int32)


def _prepare(start, end, key_start, key_end, exclude_start, exclude_end, ray_valid):
    start = jnp.asarray(start, jnp.float64)
    end = jnp.asarray(end, jnp.float64)
    k0 = jnp.asarray(key_start, jnp.int32)
    k1 = jnp.asarray(key_end, jnp.int32)
    n = start.shape[0]
    exclude_start = jnp.broadcast_to(jnp.asarray(exclude_start, bool), (n,))
    exclude_end = jnp.broadcast_to(jnp.asarray(exclude_end, bool), (n,))
    ray_valid = jnp.ones((n,), bool) if ray_valid is None else jnp.asarray(ray_valid, bool)
    return start, end, k0, k1, exclude_start, exclude_end, ray_valid


def _geometry(start, end, k0, resolution, region_dim, ax: int = -1):
    """OHM's per-ray DDA set-up: (length [N], has_len [N], t0 [N,3], dt [N,3], sd [N,3] int32).

    t0: range of the first face crossing per axis; dt: range between crossings (inf on a still axis);
    sd: step sign. Every operation is rounded as OHM writes it (see the module docstring).
    ax 0: start, end, k0 and the per-axis results are [3, N] instead (structure of arrays: XLA CPU vectorises
    contiguous per-axis rows, not a minor axis of 3)."""
    d = end - start
    dx, dy, dz = (d[0], d[1], d[2]) if ax == 0 else (d[:, 0], d[:, 1], d[:, 2])
    l2 = no_fma(dx * dx) + no_fma(dy * dy)
    l2 = l2 + no_fma(dz * dz)
    has_len = l2 > 1e-6  # OHM's epsilon is on the squared length
    length = jnp.where(has_len, jnp.sqrt(l2), 0.0)
    neg = d < 0.0
    safe_len = jnp.where(has_len, length, 1.0)
    dirn = fdiv(d, _per_ray(safe_len, ax))
    inv = jnp.where(_per_ray(has_len, ax), fdiv(1.0, dirn), 0.0)  # ±inf on a zero component, as OHM

    # Barrier: XLA would otherwise fold the centre's "+ res/2" into the box's "± res/2" (one rounding less).
    c0 = no_fma(_centre(k0, resolution, region_dim), k0 == np.iinfo(np.int32).min)
    half = 0.5 * resolution
    vlo = c0 - half
    vhi = c0 + half
    bound = jnp.where(neg, vlo, vhi)
    shift = jnp.where(neg, -resolution, resolution)
    bound1 = jnp.where(neg, vlo + shift, vhi + shift)
    t0 = no_fma((bound - start) * inv)
    t1 = no_fma((bound1 - start) * inv)
    dt = jnp.where(t1 != _INF, t1 - t0, t1)
    sd = jnp.where(neg, -1, 1).astype(jnp.int32)
    return length, has_len, t0, dt, sd


def _walk_scan(start, end, k0, k1, resolution, max_steps, exclude_start, exclude_end, ray_valid, region_dim):
    length, has_len, t0, dt, sd = _geometry(start, end, k0, resolution, region_dim)

    # OHM tracks `remaining` (= K1 - current), `stepped` (= current - K0) and sticky per-axis "exhausted" bits;
    # all follow from `cur`. The sticky bits differ from "remaining == 0" only after the ExcludeStartVoxel step
    # of a ray with K0 == K1 (OHM steps off K1 and then never loops): `stuck` covers that case.
    stuck = exclude_start & jnp.all(k0 == k1, axis=-1)
    tnext = jnp.where(k1 != k0, t0, _INF)
    axes = jnp.arange(3, dtype=jnp.int32)[None, :]

    def pick(v, axis):
        return jnp.where(axis == 0, v[:, 0], jnp.where(axis == 1, v[:, 1], v[:, 2]))

    def step(cur, tnext, axis, do):
        onehot = (axes == axis[:, None]) & do[:, None]
        cur = cur + jnp.where(onehot, sd, 0)
        k = jnp.abs(cur - k0).astype(jnp.float64)
        tn_new = jnp.where(cur != k1, t0 + no_fma(dt * k), _INF)
        tnext = jnp.where(onehot, tn_new, tnext)
        return cur, tnext, jnp.where(do, _select(tnext), axis)

    axis = _select(tnext)
    # ExcludeStartVoxel: one step without a visit (OHM steps even when K0 == K1).
    do0 = exclude_start & ray_valid
    last = jnp.where(do0, pick(tnext, axis), 0.0)
    cur, tnext, axis = step(k0, tnext, axis, do0)
    walking = ray_valid & ~stuck
    end_pending = ray_valid & ~exclude_end

    def body(carry, _):
        cur, tnext, axis, last, end_pending = carry
        in_loop = walking & jnp.any(cur != k1, axis=-1)
        t_ax = pick(tnext, axis)
        emit_end = ~in_loop & end_pending
        key_out = jnp.where(in_loop[:, None], cur, jnp.where(emit_end[:, None], k1, 0))
        exit_ = jnp.where(in_loop, t_ax, jnp.where(emit_end, length, 0.0))
        valid = in_loop | emit_end
        enter = jnp.where(valid, last, 0.0)
        last = jnp.where(in_loop, t_ax, last)
        cur, tnext, axis = step(cur, tnext, axis, in_loop)
        return (cur, tnext, axis, last, end_pending & ~emit_end), (key_out, enter, exit_, valid)

    # unroll=4: ~25% faster on CPU for ~0.4 s more compile time (8 gains little more and compiles twice as long)
    carry, (keys, enter, exit_, valid) = lax.scan(body, (cur, tnext, axis, last, end_pending), None,
                                                  length=max_steps, unroll=4)
    cur, tnext, axis, last, end_pending = carry
    overflow = (walking & jnp.any(cur != k1, axis=-1)) | end_pending
    valid = jnp.swapaxes(valid, 0, 1)
    return Walk(keys=jnp.swapaxes(keys, 0, 1), enter=jnp.swapaxes(enter, 0, 1), exit=jnp.swapaxes(exit_, 0, 1),
                valid=valid, n_visits=valid.sum(axis=1).astype(jnp.int32), overflow=overflow)


@partial(jax.jit, static_argnames=("resolution", "max_steps", "region_dim"))
def walk_rays_scan(start, end, key_start, key_end, resolution: float, max_steps: int, exclude_start, exclude_end,
                   ray_valid=None, region_dim: int = 32) -> Walk:
    """`walk_rays` as a sequential `lax.scan` over the M visit slots (one DDA step per slot, all rays at once).
    Same contract and bit-identical output; the reference for the merge walk and its fallback."""
    a = _prepare(start, end, key_start, key_end, exclude_start, exclude_end, ray_valid)
    s, e, k0, k1, exs, exe, rv = a
    return _walk_scan(s, e, k0, k1, resolution, max_steps, exs, exe, rv, region_dim)


# ----------------------------------------------------------------------------------------------------------------
# Merge walk: every step event is placed independently
# ----------------------------------------------------------------------------------------------------------------
# Axis b's face crossings happen at T_b(m) = t0_b + dt_b*m for m = 0..D_b-1 (D_b = |K1_b - K0_b|), computed
# exactly as the scan computes them (T_b(0) = t0_b itself; products rounded on their own). These are
# non-decreasing in m (rounding is monotone), so OHM's walk -- always step the axis with the smallest next
# crossing, ties to the higher axis -- is the merge of the three sequences ordered by (T asc, axis desc, m asc),
# and the event (a, k) is step number  k + sum_{b != a} C_b,  C_b = #{m < D_b : T_b(m) < T or (T_b(m) == T and
# b > a)}, T = T_a(k). It enters the voxel K0 + sd * (C with axis a at k+1).
#
# C_b is estimated as e = clip(round((T - t0_b) / dt_b), 0, D_b) and corrected with ONE exact comparison:
# C_b = e + [e < D_b and pred(e)]. Why C_b is e or e + 1: with u = 2^-53 and x = (T - t0_b)/dt_b, the computed
# estimate is within ~2u|T - t0_b|/dt_b of x and each computed T_b(m) within ~2u(|t0_b| + dt_b*m) of
# t0_b + dt_b*m. For m <= e - 1 <= x - 1/2 that gives T_b(m) <= T - dt_b/2 + 6u*Tabs, and for m >= e + 1 >= x + 1/2
# T_b(m) >= T + dt_b/2 - 6u*Tabs, where Tabs bounds |T| over all events of the ray. So pred is True below e and
# False above e (ties included) whenever dt_b > 12u*Tabs; the walk requires dt_b * 2^40 > Tabs (a factor
# > 500 of margin), which every real ray satisfies (dt_b >= ~resolution, Tabs <= ray length + resolution).
# Rays outside that envelope (and any batch with an overflowing ray, whose prefix needs events beyond the
# M + 1 placed here, or a key step against the ray direction) make the whole batch take the scan walk.
# With no length (|d|^2 <= 1e-6) every crossing range is 0: all ties, C_b = D_b if b > a else 0, exactly.


def _event_time(t0, dt, m):
    """Crossing range T(m) [..] float64 exactly as the scan computes it, for int32 m >= 0."""
    return jnp.where(m == 0, t0, t0 + no_fma(dt * m.astype(jnp.float64)))


def latest_crossing(t_x, t_y, t_z):
    """The latest of three crossing ranges, ties to the lower axis: the merge order steps tied axes from the
    higher one down, so this is the last event's value (the same bits when the candidates are -0.0 and +0.0)."""
    e01 = jnp.where(t_y > t_x, t_y, t_x)
    return jnp.where(t_z > e01, t_z, e01)


def merge_envelope_ok(t0, dt, delta, sd, has_len, walks, ax: int = -1):
    """[N] bool: the one-comparison merge placement is provably exact for this ray (see above). t0, dt: [N, 3]
    (`_geometry`); delta: [N, 3] int32 K1 - K0; sd: [N, 3] step signs; has_len, walks: [N] bool (rays that do
    not walk are always fine). ax 0: the per-axis arrays are [3, N]."""
    mov = delta != 0
    t_last = _event_time(t0, dt, jnp.maximum(jnp.abs(delta) - 1, 0))
    tabs = reduce3(jnp.maximum, jnp.where(mov, jnp.maximum(jnp.abs(t0), jnp.abs(t_last)), 0.0), ax)
    env = jnp.where(mov, jnp.isfinite(t_last) & jnp.isfinite(t0) & (dt > 0) & (dt * 2.0 ** 40 > _per_ray(tabs, ax)),
                    True)
    env = reduce3(jnp.logical_and, env | ~_per_ray(has_len, ax), ax)
    same_dir = reduce3(jnp.logical_and, (delta == 0) | ((delta > 0) == (sd > 0)), ax)
    return ~walks | (env & same_dir)


def _merge_counts(tau, a, k, t0, dt, D, has_len, check: bool = False):
    """Per-axis step counts after each event. tau, a, k: [N, P] (event range, axis, index on its axis);
    t0, dt: [N, 3]; D: [N, 3] int32; has_len: [N]. Returns three [N, P] int32 counts (and, with check, a
    [N, P] bool that is True where the one-comparison correction is provably right: pred True at e-1, False
    at e+1). Axes are handled one by one on [N, P] arrays: a minor dimension of 3 vectorises poorly on CPU."""
    cnts, sure = [], None
    hl = has_len[:, None]
    for b in range(3):
        t0b, dtb, Db = t0[:, b:b + 1], dt[:, b:b + 1], D[:, b:b + 1]
        higher = a < b
        x = (tau - t0b) / dtb
        est = jnp.where(hl & (Db > 0), jnp.clip(jnp.round(x), 0.0, Db.astype(jnp.float64)), 0.0)
        est = jnp.where(hl, est.astype(jnp.int32), jnp.where(higher, Db, 0))

        def pred(m):
            tb = _event_time(t0b, dtb, jnp.maximum(m, 0))
            p = (tb < tau) | ((tb == tau) & higher)
            return (m < 0) | ((m < Db) & p)

        c = est + pred(est).astype(jnp.int32)
        cnts.append(jnp.where(a == b, k + 1, c))
        if check:
            ok = (pred(est - 1) & ~pred(est + 1)) | (a == b)
            sure = ok if sure is None else sure & ok
    return (cnts, sure) if check else cnts


def _walk_merge(start, end, k0, k1, resolution, max_steps, exclude_start, exclude_end, ray_valid, region_dim,
                check: bool = False, mode: str = "auto"):
    """Merge walk. Returns (Walk, fast_ok [] bool).

    mode "auto": the merge placement where fast_ok, else the sequential table walk (`_scan_table`), chosen by
    a `lax.cond` on the whole batch. "merge": merge placement only (the Walk is right only where fast_ok).
    "scan": the sequential table walk only (tests of the fallback).
    """
    length, has_len, t0, dt, sd = _geometry(start, end, k0, resolution, region_dim)
    n = start.shape[0]
    M = max_steps
    P = M + 1  # events needed for M visits (ExcludeStartVoxel consumes one)
    delta = k1 - k0
    D = jnp.abs(delta)
    E = D.sum(axis=-1, dtype=jnp.int32)
    stuck = exclude_start & (E == 0)
    s = exclude_start.astype(jnp.int32)
    x = exclude_end.astype(jnp.int32)
    n_need = jnp.where(ray_valid, jnp.where(stuck, 1, E + 1 - s) - x, 0)

    walks = ray_valid & ~stuck & (E > 0)
    fast_ok = jnp.all(merge_envelope_ok(t0, dt, delta, sd, has_len, walks)) & ~jnp.any(n_need > M)

    # Per ray, a table over visits 0..M+1 (W entries), each the packed step counts from K0 per axis, the axis
    # of the step that entered it, and an "is K1, walk done" bit. Keys and ranges follow from it.
    W = M + 2
    bits = max(1, int(P).bit_length())
    pdt = jnp.int32 if 3 * bits + 3 <= 31 else jnp.int64
    mask = (1 << bits) - 1
    end_bit = 3 * bits + 2

    def field(v, i):
        return ((v >> (i * bits)) & mask).astype(jnp.int32)

    def pack(c0, c1, c2, ax, at_end):
        return (c0.astype(pdt) | (c1.astype(pdt) << bits) | (c2.astype(pdt) << (2 * bits))
                | (ax.astype(pdt) << (3 * bits)) | (at_end.astype(pdt) << end_bit))

    def merge_table():
        # The events are placed chunk by chunk in a loop on purpose: XLA CPU would otherwise fuse the count
        # arithmetic into the scatter's flattened index space (scalar code, a div/mod per element, recomputed
        # for each scatter operand: 5x slower than everything else). A loop body's outputs are materialised.
        n_chunks = max(2, -(-n // _CHUNK))
        C = -(-n // n_chunks)
        pad = n_chunks * C - n

        def chunked(v):
            v = jnp.concatenate([v, jnp.zeros((pad,) + v.shape[1:], v.dtype)]) if pad else v
            return v.reshape((n_chunks, C) + v.shape[1:])

        def place(args):
            t0c, dtc, Dc, Ec, hlc, wc = args
            # event e (axis-major numbering: D_0 events of axis 0, then axis 1, then 2) -> (axis a, index k)
            e = jnp.arange(P, dtype=jnp.int32)[None, :]
            c0 = Dc[:, 0:1]
            c01 = c0 + Dc[:, 1:2]
            a = (e >= c0).astype(jnp.int32) + (e >= c01).astype(jnp.int32)
            k = e - jnp.where(a == 0, 0, jnp.where(a == 1, c0, c01))
            real = e < Ec[:, None]

            def pick(v):
                return jnp.where(a == 0, v[:, 0:1], jnp.where(a == 1, v[:, 1:2], v[:, 2:3]))

            tau = _event_time(pick(t0c), pick(dtc), k)
            if check:
                cnt, sure = _merge_counts(tau, a, k, t0c, dtc, Dc, hlc, check=True)
                sure = jnp.all(sure | ~real | ~wc[:, None])
            else:
                cnt, sure = _merge_counts(tau, a, k, t0c, dtc, Dc, hlc), jnp.bool_(True)
            # the counts sum to the event's step rank + 1 = the index of the visit it enters (visit 0 is K0);
            # non-events go to column W (dropped)
            visit = cnt[0] + cnt[1] + cnt[2]
            return jnp.where(real, visit, W), pack(cnt[0], cnt[1], cnt[2], a, visit == Ec[:, None]), sure

        idx, packed, sure = lax.map(place, tuple(chunked(v) for v in (t0, dt, D, E, has_len, walks)))
        idx = idx.reshape(n_chunks * C, P)[:n]
        packed = packed.reshape(n_chunks * C, P)[:n]
        zero = jnp.zeros((n,), jnp.int32)
        base = jnp.zeros((n, W), pdt).at[:, 0].set(pack(zero, zero, zero, zero, E == 0))
        table = jax.vmap(lambda t, i, v: t.at[i].set(v, mode="drop", unique_indices=True))(base, idx, packed)
        return table, n_need, jnp.all(sure)

    def scan_table():
        # The sequential DDA of `_walk_scan` (same selection and key-driven termination), recording the state
        # after every step; used for batches the merge placement does not cover.
        tnext = jnp.where(k1 != k0, t0, _INF)
        axes = jnp.arange(3, dtype=jnp.int32)[None, :]
        moving = ray_valid & ~stuck

        def body(carry, _):
            cur, tnext, last_ax, steps = carry
            at_end = jnp.all(cur == k1, axis=-1)
            cnt = jnp.abs(cur - k0)
            out = pack(cnt[:, 0], cnt[:, 1], cnt[:, 2], last_ax, at_end)
            do = moving & ~at_end
            axis = _select(tnext)
            onehot = (axes == axis[:, None]) & do[:, None]
            cur = cur + jnp.where(onehot, sd, 0)
            kf = jnp.abs(cur - k0).astype(jnp.float64)
            tnext = jnp.where(onehot, jnp.where(cur != k1, t0 + no_fma(dt * kf), _INF), tnext)
            return (cur, tnext, jnp.where(do, axis, last_ax), steps + do.astype(jnp.int32)), out

        zero = jnp.zeros((n,), jnp.int32)
        (cur, _, _, steps), table = lax.scan(body, (k0, tnext, zero, zero), None, length=W)
        done = jnp.all(cur == k1, axis=-1)
        # steps to K1 (when reached within W - 1 steps) give the visit count as in the merge placement
        need = jnp.where(stuck, 1 - x, jnp.where(done, steps + 1 - s - x, M + 1))
        return jnp.swapaxes(table, 0, 1), jnp.where(ray_valid, need, 0), jnp.bool_(True)

    if mode == "merge":
        table, n_need, sure = merge_table()
        fast_ok = fast_ok & sure
    elif mode == "scan":
        table, n_need, _ = scan_table()
    else:
        table, n_need, _ = lax.cond(fast_ok, merge_table, scan_table)

    def entry_range(v):
        """Range of the event that entered the visit whose table entry is v (that event's axis and index)."""
        ax = field(v, 3) & 3
        kk = jnp.maximum(jnp.where(ax == 0, field(v, 0), jnp.where(ax == 1, field(v, 1), field(v, 2))) - 1, 0)
        t0a = jnp.where(ax == 0, t0[:, 0:1], jnp.where(ax == 1, t0[:, 1:2], t0[:, 2:3]))
        dta = jnp.where(ax == 0, dt[:, 0:1], jnp.where(ax == 1, dt[:, 1:2], dt[:, 2:3]))
        return _event_time(t0a, dta, kk)

    # slot j holds visit i = j + s: enter = range of the step entering it (0 for visit 0), exit = range of the
    # step entering visit i + 1, or the ray length once the walk is at K1
    sh = (s == 1)[:, None]
    pk = jnp.where(sh, table[:, 1:M + 1], table[:, 0:M])
    pk_next = jnp.where(sh, table[:, 2:M + 2], table[:, 1:M + 1])
    vis = jnp.arange(M, dtype=jnp.int32)[None, :] + s[:, None]
    enter = jnp.where(vis == 0, 0.0, entry_range(pk))
    exit_ = jnp.where(((pk >> end_bit) & 1) == 1, length[:, None], entry_range(pk_next))
    steps = jnp.stack([field(pk, i) for i in range(3)], axis=-1)
    keys = k0[:, None, :] + sd[:, None, :] * steps
    # OHM's stuck ray (K0 == K1 with ExcludeStartVoxel) stepped off K1 first: its end visit enters at +inf
    stuck1 = stuck[:, None]
    keys = jnp.where(stuck1[..., None], k1[:, None, :], keys)
    enter = jnp.where(stuck1, _INF, enter)
    exit_ = jnp.where(stuck1, length[:, None], exit_)
    nv = jnp.minimum(n_need, M).astype(jnp.int32)
    valid = jnp.arange(M, dtype=jnp.int32)[None, :] < nv[:, None]
    w = Walk(keys=jnp.where(valid[..., None], keys, 0), enter=jnp.where(valid, enter, 0.0),
             exit=jnp.where(valid, exit_, 0.0), valid=valid, n_visits=nv, overflow=n_need > M)
    return w, fast_ok


@partial(jax.jit, static_argnames=("resolution", "max_steps", "region_dim", "check", "mode"))
def walk_rays_merge(start, end, key_start, key_end, resolution: float, max_steps: int, exclude_start,
                    exclude_end, ray_valid=None, region_dim: int = 32, check: bool = False, mode: str = "merge"):
    """The merge walk's parts, for tests and benchmarks: returns (Walk, fast_ok [] bool).

    mode "merge": merge placement only; the Walk equals `walk_rays_scan`'s wherever fast_ok. check=True also
    verifies the one-comparison correction bracket of every event (two more exact comparisons per count) and
    folds it into fast_ok. mode "scan": the fallback alone (always right). mode "auto": what `walk_rays` does.
    """
    a = _prepare(start, end, key_start, key_end, exclude_start, exclude_end, ray_valid)
    s, e, k0, k1, exs, exe, rv = a
    return _walk_merge(s, e, k0, k1, resolution, max_steps, exs, exe, rv, region_dim, check=check, mode=mode)


@partial(jax.jit, static_argnames=("resolution", "max_steps", "region_dim"))
def walk_rays(start, end, key_start, key_end, resolution: float, max_steps: int, exclude_start, exclude_end,
              ray_valid=None, region_dim: int = 32) -> Walk:
    """Walk N rays through the voxel grid.

    start, end: [N, 3] float64, m.  key_start, key_end: [N, 3] int32 (their keys, `keys.point_to_key`).
    resolution: voxel edge, m (static).  max_steps: M visit slots per ray (static).
    exclude_start, exclude_end: [N] bool (OHM ExcludeStartVoxel / ExcludeEndVoxel).
    ray_valid: optional [N] bool; invalid rays get no visits and never overflow (e.g. a null endpoint key).
    region_dim: OHM region edge in voxels (static), only for the start-voxel centre's operation order.
    Returns a `Walk` with [N, M] visit slots.

    Implementation: the loop-free merge walk (each step placed by its rank, see above). A batch with an
    overflowing ray or a ray outside the merge placement's proven envelope takes a sequential walk instead
    (same output bit for bit as `walk_rays_scan`, about as slow).
    """
    a = _prepare(start, end, key_start, key_end, exclude_start, exclude_end, ray_valid)
    s, e, k0, k1, exs, exe, rv = a
    return _walk_merge(s, e, k0, k1, resolution, max_steps, exs, exe, rv, region_dim, mode="auto")[0]
