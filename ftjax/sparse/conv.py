"""Sparse 3x3x3 convolution over kernel maps (`geometry.py`), BatchNorm over valid rows, and the layer forms.

A kernel map is a table of (output row, slot) entries, each naming an input row (or the padding index N_in, a
zero row) and a kernel offset k. The weights are `W [27, C_in, C_out]`, TorchSparse's layout. Three forms
compute `out[q] = sum over entries (q, in, k) of x[in] @ W[k]`, equal up to float32 summation order:

* `segment_sum` (the neighbour convolution written as messages): H = x @ [W_0 | ... | W_26]
  ([N_in, 27 * C_out]); each entry's message is H[in, k]; messages are summed into their output row with
  `jax.ops.segment_sum` over sorted segment ids.
* `weight_first`: the same messages; since every output row owns exactly S consecutive entries, the segment sum
  is a reshape to [N_out, S, C_out] and a sum over S (a dense reduction; on XLA:CPU it measured the same as
  `segment_sum`, which XLA lowers well for sorted ids).
* `im2col` (gather-first): the rows x[in] of each output row laid side by side ([N_out, K * C_in]) and one GEMM.

Both gathering forms run over chunks of output rows (`lax.map`, ~8 MB of gathered floats a chunk), so the
gathered block is consumed from cache: on one 50k-voxel 32 -> 32 submanifold layer this took im2col's forward
pass from 113 ms to 23-30 ms on the project's 2-core CPU. The cheaper form gathers fewer floats: im2col when
C_in <= C_out, weight_first otherwise (`form="auto"`, the default, chosen by measurement on the CPU;
`scripts/bench_unet.py` times every form). `conv_submanifold` gives im2col on a submanifold map a backward pass
of gathers (the map is symmetric), 64 ms instead of 163 ms forward+backward on that layer. The transposed
stride-2 conv has 8 slots per fine row, of which only the parity-matching ones exist, and its offset varies per
row, so its im2col form first lays the slots out on 27 columns.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

FORMS = ("auto", "im2col", "segment_sum", "weight_first")


def _pad_row(x):
    return jnp.concatenate([x, jnp.zeros((1, x.shape[1]), x.dtype)], axis=0)


#: gathered floats per chunk of output rows (~8 MB): the gathered block stays in cache while its GEMM or sum
#: reads it, instead of a [N_out, 27 * C] matrix making a round trip through memory
CHUNK_FLOATS = 1 << 21


def chunk_rows(n_out: int, width: int) -> int:
    """Output rows per chunk for `width` gathered floats per row: a power of two in [256, 8192], or n_out."""
    c = int(np.clip(1 << int(np.round(np.log2(max(CHUNK_FLOATS / max(width, 1), 1.0)))), 256, 8192))
    return n_out if n_out <= c else c


def _by_chunks(fn, chunk: int, tables, fills, accumulate: bool = False):
    """fn(*table_chunks) over row chunks of the [N_out, ...] int tables (`lax.map`), concatenated back to N_out
    rows (or, with `accumulate`, summed over the chunks); the last chunk is padded with rows of `fills` (one value
    per table), which must contribute nothing, and the padding cut off."""
    n_out = tables[0].shape[0]
    if chunk >= n_out:
        return fn(*tables)
    n_pad = -(-n_out // chunk) * chunk

    def pad(t, fill):
        extra = jnp.full((n_pad - n_out,) + t.shape[1:], fill, t.dtype)
        return jnp.concatenate([t, extra]).reshape((n_pad // chunk, chunk) + t.shape[1:])

    out = jax.lax.map(lambda ts: fn(*ts), tuple(pad(t, f) for t, f in zip(tables, fills)))
    if accumulate:
        return jnp.sum(out, axis=0)
    return out.reshape((n_pad,) + out.shape[2:])[:n_out]


def _message_conv(x, rows, ks, weight, segment_sum: bool):
    """rows, ks: [N_out, S] int32 input rows (N_in = none) and kernel offsets; weight [27, C_in, C_out]."""
    n_out, slots = rows.shape
    n_in, cin = x.shape
    kk, _, cout = weight.shape
    h = _pad_row(x) @ jnp.transpose(weight, (1, 0, 2)).reshape(cin, kk * cout)      # [N_in + 1, 27 * C_out]
    h = h.reshape((n_in + 1) * kk, cout)
    if segment_sum:
        msg = h[(rows * kk + ks).reshape(-1)]                                        # [N_out * S, C_out]
        seg = jnp.repeat(jnp.arange(n_out, dtype=jnp.int32), slots)
        return jax.ops.segment_sum(msg, seg, num_segments=n_out, indices_are_sorted=True)
    return _by_chunks(lambda r, k: jnp.sum(h[r * kk + k], axis=1), chunk_rows(n_out, slots * cout), (rows, ks),
                      (n_in, 0))


def _im2col_conv(x, table, weight):
    """table: [N_out, 27] int32 input rows per offset (N_in = none)."""
    kk, cin, cout = weight.shape
    xp = _pad_row(x)
    w = weight.reshape(kk * cin, cout)
    return _by_chunks(lambda t: xp[t].reshape(t.shape[0], kk * cin) @ w, chunk_rows(table.shape[0], kk * cin),
                      (table,), (x.shape[0],))


def conv_table(x, table, weight, form: str = "auto"):
    """Convolution over a 27-column table (submanifold, strided, flipped head).

    x: [N_in, C_in] float32 (padding rows may hold anything: tables never point at them); table: [N_out, 27]
    int32 with N_in for an absent neighbour; weight: [27, C_in, C_out]. Returns [N_out, C_out].
    """
    if form not in FORMS:
        raise ValueError(f"conv form must be one of {FORMS}, got {form!r}")
    if form == "auto":
        form = "im2col" if weight.shape[1] <= weight.shape[2] else "weight_first"
    if form == "im2col":
        return _im2col_conv(x, table, weight)
    ks = jnp.broadcast_to(jnp.arange(table.shape[1], dtype=jnp.int32), table.shape)
    return _message_conv(x, table, ks, weight, form == "segment_sum")


@jax.custom_vjp
def _subm_im2col(x, table, weight):
    return _im2col_conv(x, table, weight)


def _subm_im2col_fwd(x, table, weight):
    return _im2col_conv(x, table, weight), (x, table, weight)


def _subm_im2col_bwd(res, g):
    x, table, weight = res
    kk, cin, cout = weight.shape
    # a submanifold map is symmetric: the pair (out q, in i, offset k) is the pair (out i, in q, offset 26 - k),
    # so dx is the same convolution of g with the flipped, transposed kernel (gathers only, no scatter-add)
    dx = _im2col_conv(g, table, jnp.transpose(weight[::-1], (0, 2, 1)))
    xp = _pad_row(x)
    gp = _pad_row(g)

    rows = jnp.arange(table.shape[0], dtype=jnp.int32)
    d_w = _by_chunks(lambda t, r: xp[t].reshape(t.shape[0], kk * cin).T @ gp[r], chunk_rows(table.shape[0], kk * cin),
                     (table, rows), (x.shape[0], g.shape[0]), accumulate=True)
    return dx, None, d_w.reshape(kk, cin, cout)


_subm_im2col.defvjp(_subm_im2col_fwd, _subm_im2col_bwd)


def conv_submanifold(x, table, weight, form: str = "auto"):
    """`conv_table` for a submanifold map (out and in sites the same, e.g. `Geometry.subm`), whose symmetry gives
    the im2col form a backward pass of gathers: dx is the convolution of the output gradient with the flipped,
    transposed kernel on the same table, dW is accumulated chunk by chunk. Equal to `conv_table` (tested)."""
    if form == "auto":
        form = "im2col" if weight.shape[1] <= weight.shape[2] else "weight_first"
    if form == "im2col":
        return _subm_im2col(x, table, weight)
    return conv_table(x, table, weight, form)


def conv_pairs(x, rows, ks, weight, form: str = "auto"):
    """Convolution over an (input row, offset) slot list, e.g. the transposed stride-2 map `up_rows`/`up_k`.

    x: [N_in, C_in]; rows, ks: [N_out, S] int32 (rows == N_in: no pair); weight [27, C_in, C_out]. "auto" is
    weight_first; "im2col" lays the slots out on 27 columns first (the same sums).
    """
    if form not in FORMS:
        raise ValueError(f"conv form must be one of {FORMS}, got {form!r}")
    if form != "im2col":
        return _message_conv(x, rows, ks, weight, form == "segment_sum")
    n_in = x.shape[0]
    n_out = rows.shape[0]
    table = jnp.full((n_out, 27), n_in, jnp.int32)
    ridx = jnp.broadcast_to(jnp.arange(n_out, dtype=jnp.int32)[:, None], rows.shape)
    # an absent slot (rows == n_in) writes n_in, which is the "none" value anyway
    table = table.at[ridx, jnp.where(rows < n_in, ks, 0)].min(rows)
    return _im2col_conv(x, table, weight)


def masked_batch_norm(x, mask, scale, bias, mean_r, var_r, train: bool, momentum: float = 0.1,
                      eps: float = 1e-5):
    """BatchNorm1d over the valid rows of x ([N, C], mask [N] bool), PyTorch semantics.

    Training normalises with the valid rows' mean and biased variance and returns running statistics updated by
    `momentum` (PyTorch's 0.1; Flax's decay 0.9) with the unbiased variance; eval uses mean_r/var_r. Returns
    (y [N, C] with padding rows zero, new mean_r, new var_r).
    """
    m = mask.astype(x.dtype)[:, None]
    if train:
        n = jnp.sum(m)
        nn = jnp.maximum(n, 1.0)
        mean = jnp.sum(x * m, axis=0) / nn
        var = jnp.sum(jnp.square((x - mean) * m), axis=0) / nn
        unbiased = var * n / jnp.maximum(n - 1.0, 1.0)
        has = n > 0
        mean_r = jnp.where(has, (1 - momentum) * mean_r + momentum * mean, mean_r)
        var_r = jnp.where(has, (1 - momentum) * var_r + momentum * unbiased, var_r)
    else:
        mean, var = mean_r, var_r
    y = (x - mean) * jax.lax.rsqrt(var + eps) * scale + bias
    return y * m, mean_r, var_r
