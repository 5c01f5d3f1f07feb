"""Mapping parameters (OHM map + NDT-TM settings, `spec/mapping.md` §1.1, §3.1, §5.1) and OHM's float32 constants.

Interface changes relative to the task brief (for M2): none in signatures. Additions:
  * `MapParams.region_size` (double, `region_dim * resolution`, OHM's region spatial size),
  * `no_fma(x)` / `fdiv(x, y)`: the barriers every jnp rule uses for OHM-exact float arithmetic (see below),
  * `walk_rays(..., exclude_end, ray_valid=None, region_dim=32)`: an optional [N] bool mask (invalid rays: no
    visits, no overflow) and OHM's region edge (static; the start-voxel centre is computed in OHM's order).
  * `apply_exact(...)` takes `sec_range` ([N] float64, length of the unclipped ray) after `sec_idx`; the full
    argument list is in `ftjax/mapping/exact.py`'s module docstring.

Why the barriers: XLA (CPU and GPU) is not IEEE-faithful to the written expression. (1) It contracts `a*b + c`
into a fused multiply-add, which rounds once instead of twice. (2) Its algebraic simplifier rewrites divisions:
`x / c` (constant or broadcast scalar) becomes `x * (1/c)`, `1 / (x / y)` becomes `y / x`, `(a/b)/c` becomes
`a/(b*c)`. (3) It folds constant chains, `(x + c1) + c2` -> `x + (c1 + c2)`. OHM's CPU code (and numpy)
round every operation as written, so any of these can change the last bit, and near a voxel face or a
quantisation step that bit moves a key or a stored float32. `no_fma(p)` returns p unchanged but through
integer bit operations the compiler cannot see through, so the product (or any intermediate, against (3)) is
rounded on its own; `fdiv(x, y)` is a true IEEE division (the divisor goes through a data-dependent select
that cannot be constant-folded, and the numerator through `no_fma`). Checked by the tests: keys, walk and
rules are bit-identical to the numpy reference (`../shared/reference/ohm_ref.py`) under jit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from jax import lax

f32 = np.float32


def no_fma(x, never=None):
    """x unchanged, but opaque to multiply-add contraction. Use on a product before it enters an add/sub
    whenever bit parity with OHM's separately rounded arithmetic matters.

    x's bits are OR-ed with `never << (bits-2)` as integers. A select would not do: LLVM pushes selects through
    the following add and the backend then fuses the multiply-add. `never` must be a predicate the compiler
    cannot prove false. The default `x != x` (for a NaN x the OR keeps it NaN, so x is returned exactly)
    works while LLVM cannot prove x non-NaN, i.e. when x depends on a float read from memory. For a product of
    integer-derived values and constants (e.g. `float(q) * res`) LLVM *can* prove it and the barrier vanishes:
    pass `never`, a bool array (broadcastable to x) that is False for every real input but depends on loaded
    data, e.g. `key == INT32_MIN`. Where `never` is True the result is garbage.
    """
    x = jnp.asarray(x)
    itype = {8: jnp.uint64, 4: jnp.uint32, 2: jnp.uint16}[x.dtype.itemsize]
    pred = (x != x) if never is None else jnp.broadcast_to(never, x.shape)
    bits = lax.bitcast_convert_type(x, itype)
    bits = bits | (pred.astype(itype) << (8 * x.dtype.itemsize - 2))
    return lax.bitcast_convert_type(bits, x.dtype)


def fdiv(x, y):
    """IEEE x / y exactly as written (no reciprocal multiply, no re-association); broadcasts like `/`.

    The divisor becomes `where(x != x, 1, y)`: identical for non-NaN x, and for NaN x the quotient is NaN
    either way, but XLA can no longer prove the divisor constant or a broadcast scalar.
    """
    x = no_fma(jnp.asarray(x))
    y = no_fma(jnp.asarray(y, x.dtype))
    return x / jnp.where(x != x, jnp.asarray(1, x.dtype), y)


def stack_columns(cols):
    """jnp.stack(cols, axis=-1), with every column computed once (values unchanged, bit for bit).

    XLA fuses a stack (a concatenate) with the expressions of its operands and evaluates each output element
    from its own column's expression, so subexpressions the columns share are recomputed once per column (the
    6 columns of `rules.cov_hit`'s Gram-Schmidt factor: the hit op on 4096 samples took 2.35 ms with the fused
    stack, 2.08 ms with this, one core). The
    results of a conditional are buffers, so the columns pass through one. Both branches return the columns
    (`no_fma` is the identity on values; the branches must differ, or XLA drops the conditional), so the
    predicate, which XLA cannot fold, does not matter."""
    cols = tuple(jnp.asarray(c) for c in cols)
    first = cols[0].reshape(-1)[:1]
    pred = jnp.all(first == first)
    cols = lax.cond(pred, lambda c: c, lambda c: tuple(no_fma(x) for x in c), cols)
    return jnp.stack(cols, axis=-1)


def logit_f32(p: float) -> np.float32:
    """OHM `probabilityToValue` in float: log(p/(1-p)) with the ratio in float32 and a correctly rounded log
    (computed in float64 then cast, because float32 log of numpy/XLA can be 1 ulp off glibc's logf)."""
    p = f32(p)
    return f32(math.log(float(f32(p / (f32(1.0) - p)))))


def sigmoid_f32(v) -> np.float32:
    """OHM `valueToProbability` in float: 1 - 1/(1+e^v)."""
    v = f32(v)
    return f32(f32(1.0) - f32(1.0) / (f32(1.0) + f32(math.exp(float(v)))))


@dataclass(frozen=True)
class MapParams:
    """All mapping settings; hashable, so it is passed to jitted functions as a static argument.

    resolution: voxel edge, m. region_dim: OHM region (chunk) edge in voxels, only used for OHM's key
    quantisation (the ±1e-6 epsilon at region faces); must be even (origin-0 grid = floor(p/res)).
    block_dim: ftjax storage block edge in voxels (memory granularity of the map state).
    hit_prob / miss_prob / threshold_prob / reinit_prob: probabilities in (0, 1), turned into float32 log-odds.
    clamp_min < clamp_max: log-odds clamp [vmin, vmax].
    ndt: NDT-OM rules (mean + covariance); False = plain occupancy mapper (§2.2) + voxel mean.
    ndt_tm: NDT-TM extras (intensity, hit/miss counts); requires ndt.
    sensor_noise: σs, m. sample_threshold: samples before a miss uses the NDT rule.
    adaptation_rate: NDT a in [0, 1]; None = OHM's clamp(2(1 - 2 p_miss), 0, 1) from miss_prob.
    reinit_count / initial_intensity_cov: §3.1. ray_length_max: m, 0 = no clipping (clipRayFilter).
    exclude_origin: kRfExcludeOrigin on every ray. clip_box: (xmin, ymin, zmin, xmax, ymax, zmax) m, or None.
    traversal / secondary: maintain the traversal / secondary-sample layers.
    """

    resolution: float = 0.1
    region_dim: int = 32
    block_dim: int = 8
    hit_prob: float = 0.9
    miss_prob: float = 0.45
    clamp_min: float = -2.0
    clamp_max: float = 3.511
    threshold_prob: float = 0.5
    ndt: bool = True
    ndt_tm: bool = True
    sensor_noise: float = 0.05
    sample_threshold: int = 3
    adaptation_rate: float | None = None
    reinit_prob: float = 0.2
    reinit_count: int = 100
    initial_intensity_cov: float = 1.0
    ray_length_max: float = 0.0
    exclude_origin: bool = False
    clip_box: tuple[float, float, float, float, float, float] | None = None
    traversal: bool = True
    secondary: bool = True

    def __post_init__(self):
        def bad(field, why):
            raise ValueError(f"MapParams.{field}={getattr(self, field)!r}: {why}")

        if not (isinstance(self.resolution, (int, float)) and math.isfinite(self.resolution) and self.resolution > 0):
            bad("resolution", "must be a finite voxel size in metres > 0 (ForestTrav uses 0.1)")
        object.__setattr__(self, "resolution", float(self.resolution))
        if int(self.region_dim) != self.region_dim or not (2 <= self.region_dim <= 256) or self.region_dim % 2:
            bad("region_dim", "must be an even integer in [2, 256] (OHM regions; default 32)")
        if int(self.block_dim) != self.block_dim or self.block_dim < 1:
            bad("block_dim", "must be a positive integer (storage block edge in voxels)")
        for name in ("hit_prob", "miss_prob", "threshold_prob", "reinit_prob"):
            v = getattr(self, name)
            if not (0.0 < float(v) < 1.0):
                bad(name, "must be a probability strictly between 0 and 1")
        if not float(self.hit_prob) > 0.5:
            bad("hit_prob", "must be > 0.5 so that a hit raises the occupancy (OHM default 0.9)")
        if not float(self.miss_prob) < 0.5:
            bad("miss_prob", "must be < 0.5 so that a miss lowers the occupancy (OHM default 0.45)")
        if not (math.isfinite(self.clamp_min) and math.isfinite(self.clamp_max)):
            bad("clamp_min", "clamp_min and clamp_max must be finite log-odds values")
        if not self.clamp_min < self.clamp_max:
            bad("clamp_min", f"must be < clamp_max={self.clamp_max!r}")
        if self.ndt_tm and not self.ndt:
            bad("ndt_tm", "requires ndt=True (NDT-TM extends the NDT-OM rules)")
        if not (math.isfinite(self.sensor_noise) and self.sensor_noise > 0):
            bad("sensor_noise", "must be a positive standard deviation in metres (OHM default 0.05)")
        if int(self.sample_threshold) != self.sample_threshold or self.sample_threshold < 0:
            bad("sample_threshold", "must be a non-negative integer (OHM default 3)")
        if self.adaptation_rate is not None and not (0.0 <= float(self.adaptation_rate) <= 1.0):
            bad("adaptation_rate", "must be in [0, 1], or None to derive it from miss_prob as OHM does")
        if int(self.reinit_count) != self.reinit_count or self.reinit_count < 0:
            bad("reinit_count", "must be a non-negative integer (OHM default 100)")
        if not (math.isfinite(self.initial_intensity_cov) and self.initial_intensity_cov >= 0):
            bad("initial_intensity_cov", "must be a finite value >= 0 (OHM default 1.0)")
        if not (math.isfinite(self.ray_length_max) and self.ray_length_max >= 0):
            bad("ray_length_max", "must be >= 0 metres (0 disables clipping)")
        if self.clip_box is not None:
            box = tuple(float(v) for v in self.clip_box)
            if len(box) != 6 or not all(math.isfinite(v) for v in box):
                bad("clip_box", "must be six finite numbers (xmin, ymin, zmin, xmax, ymax, zmax) in metres")
            if not all(box[i] <= box[i + 3] for i in range(3)):
                bad("clip_box", "needs min <= max on every axis: (xmin, ymin, zmin, xmax, ymax, zmax)")
            object.__setattr__(self, "clip_box", box)

    # ---- derived constants (float32 where OHM stores float; computed in float64 then cast, spec §1.1) ----
    @property
    def region_size(self) -> float:
        """OHM region spatial size in double, `region_dim * resolution` (m)."""
        return self.region_dim * self.resolution

    @property
    def hit_value(self) -> np.float32:
        return logit_f32(self.hit_prob)

    @property
    def miss_value(self) -> np.float32:
        return logit_f32(self.miss_prob)

    @property
    def vmin(self) -> np.float32:
        return f32(self.clamp_min)

    @property
    def vmax(self) -> np.float32:
        return f32(self.clamp_max)

    @property
    def threshold_value(self) -> np.float32:
        return logit_f32(self.threshold_prob)

    @property
    def reinit_value(self) -> np.float32:
        return logit_f32(self.reinit_prob)

    @property
    def adaptation(self) -> np.float32:
        """NDT adaptation rate as float. OHM derives it from the map's miss probability, all in float."""
        if self.adaptation_rate is not None:
            return f32(self.adaptation_rate)
        p_miss = sigmoid_f32(self.miss_value)
        return f32(max(f32(0.0), min(f32(f32(2.0) * f32(f32(1.0) - f32(2.0) * p_miss)), f32(1.0))))

    @property
    def sensor_var(self) -> np.float32:
        """σs² computed in float (0.00250000018 for 0.05)."""
        s = f32(self.sensor_noise)
        return f32(s * s)

    @property
    def cov_seed(self) -> np.float32:
        """Diagonal of the seeded covariance factor S: 0.1f * res in float (0.0100000007 at 0.1 m)."""
        return f32(f32(0.1) * f32(self.resolution))

    @property
    def init_intensity_cov(self) -> np.float32:
        return f32(self.initial_intensity_cov)
