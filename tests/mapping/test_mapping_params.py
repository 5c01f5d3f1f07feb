"""MapParams: OHM's float32 constants (spec §1.1, §3.1) and validation messages."""
import math

import jax
import numpy as np
import pytest

from ftjax.mapping.params import MapParams, fdiv, logit_f32, no_fma, stack_columns

f32 = np.float32


def test_defaults_match_ohm_constants():
    p = MapParams()
    # Values printed by OHM (%.9g) in the spec; compared as float32 bit patterns.
    assert p.hit_value == f32(2.19722438)
    assert p.miss_value == f32(-0.200670779)
    assert p.threshold_value == f32(0.0)
    assert p.reinit_value == f32(-1.38629436)
    assert p.adaptation == f32(0.200000048)
    assert p.sensor_var == f32(0.00250000018)
    assert p.cov_seed == f32(0.0100000007)
    assert p.vmin == f32(-2.0) and p.vmax == f32(3.511)
    assert p.region_size == 32 * 0.1
    for v in (p.hit_value, p.miss_value, p.adaptation, p.sensor_var, p.cov_seed):
        assert isinstance(v, np.float32)


def test_forest_trav_yaml_hit_value():
    assert MapParams(hit_prob=0.7, clamp_max=10.0).hit_value == f32(0.847297847)


def test_logit_is_correctly_rounded_not_float32_log():
    # numpy's float32 log of 0.45/0.55 is 1 ulp off glibc's logf (spec §1.1); ours goes through float64.
    assert logit_f32(0.45) == f32(-0.200670779)
    ratio = f32(f32(0.45) / (f32(1) - f32(0.45)))
    assert logit_f32(0.45) == f32(math.log(float(ratio)))


def test_explicit_adaptation_rate():
    assert MapParams(adaptation_rate=1.0).adaptation == f32(1.0)
    # miss 0.3 -> clamp(2(1 - 0.6), 0, 1) = 0.8 (float arithmetic)
    assert abs(float(MapParams(miss_prob=0.3).adaptation) - 0.8) < 1e-6


def test_hashable_and_static_for_jit():
    p = MapParams()
    assert hash(p) == hash(MapParams())
    assert MapParams(clip_box=(0, 0, 0, 1, 1, 1)).clip_box == (0.0, 0.0, 0.0, 1.0, 1.0, 1.0)
    f = jax.jit(lambda x, params: x * params.hit_value, static_argnames="params")
    assert float(f(np.float32(1), params=p)) == float(p.hit_value)


@pytest.mark.parametrize("kw, field", [
    (dict(resolution=0.0), "resolution"),
    (dict(resolution=float("nan")), "resolution"),
    (dict(region_dim=31), "region_dim"),
    (dict(block_dim=0), "block_dim"),
    (dict(hit_prob=1.0), "hit_prob"),
    (dict(hit_prob=0.4), "hit_prob"),
    (dict(miss_prob=0.6), "miss_prob"),
    (dict(clamp_min=4.0), "clamp_min"),
    (dict(ndt=False, ndt_tm=True), "ndt_tm"),
    (dict(sensor_noise=0.0), "sensor_noise"),
    (dict(adaptation_rate=1.5), "adaptation_rate"),
    (dict(ray_length_max=-1.0), "ray_length_max"),
    (dict(clip_box=(0, 0, 0, 1, 1)), "clip_box"),
    (dict(clip_box=(0, 0, 2, 1, 1, 1)), "clip_box"),
])
def test_validation_names_the_field(kw, field):
    with pytest.raises(ValueError, match=f"MapParams.{field}"):
        MapParams(**kw)


def test_barriers_keep_ieee_results():
    rng = np.random.default_rng(0)
    x, y, z = rng.normal(size=(3, 4096))
    fma_like = jax.jit(lambda x, y, z: no_fma(x * y) + z)
    assert np.array_equal(np.asarray(fma_like(x, y, z)), x * y + z)
    div = jax.jit(lambda x: fdiv(x, 3.2))
    assert np.array_equal(np.asarray(div(x)), x / 3.2)
    nested = jax.jit(lambda x, y: fdiv(1.0, fdiv(x, y)))
    assert np.array_equal(np.asarray(nested(x, y)), 1.0 / (x / y))
    assert np.isnan(np.asarray(no_fma(np.array([np.nan])))).all()


@pytest.mark.parametrize("first_nan", [False, True])
def test_stack_columns_is_the_stack_bit_for_bit(first_nan):
    # the columns share a chain of products (what the helper keeps XLA from recomputing per column); special
    # values (NaN first, so the conditional's predicate is false, -0, inf) pass through unchanged
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(2, 1000)).astype(np.float32)
    a[:4] = [np.nan if first_nan else 1.5, -0.0, np.inf, -np.inf]

    def cols(a, b):
        s = no_fma(a * b)
        t = no_fma(s * s) + a
        return [s, t, no_fma(t * b) - s, jax.numpy.sqrt(jax.numpy.abs(t))]

    got = np.asarray(jax.jit(lambda a, b: stack_columns(cols(a, b)))(a, b))
    want = np.asarray(jax.jit(lambda a, b: jax.numpy.stack(cols(a, b), axis=-1))(a, b))
    assert got.shape == (1000, 4)
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
