"""ForestTrav's sparse U-Nets (UNet5LMCD and the 4- and 3-level variants), `spec/learning.md` §1.2, in Flax NNX.

Layer rule (channels c = `channels`, L levels, strides 2): encoder block0 is a submanifold conv F -> c, block l
(l >= 1) a stride-2 conv c 2^(l-1) -> c 2^l; decoder block i (i = 0..L-2) a transposed stride-2 conv halving its
input's channels, followed, when skip flag i is set, by a concatenation [decoder output, encoder output of that
level]; the head is a stride-1 transposed conv (a flipped-kernel submanifold conv) to `classes` logits, without
BatchNorm, ReLU or bias. Every other block is conv -> BatchNorm -> ReLU. No conv has a bias. Skip keys: s0..s5
as the reference parses them (flags counted from the bottleneck upwards; a U-Net with L levels takes L-1).
Initialisation is TorchSparse's: U(-s, s) with s = 1/sqrt(27 C_in), or 1/sqrt(27 C_out) for transposed convs;
BatchNorm scale 1, bias 0.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ftjax.errors import InputError
from ftjax.sparse.conv import FORMS, conv_pairs, conv_submanifold, conv_table, masked_batch_norm

SKIP_FLAGS = {
    "s0": (0, 0, 0, 0, 0, 0), "s1": (1, 0, 0, 0, 0, 0), "s2": (1, 1, 0, 0, 0, 0),
    "s3": (1, 1, 1, 0, 0, 0), "s4": (1, 1, 1, 1, 0, 0), "s5": (1, 1, 1, 1, 1, 1),
}
MODEL_NAMES = {5: "UNet5LMCD", 4: "UNet4LMCD", 3: "UNet3LMCD"}


@dataclass(frozen=True)
class UNetConfig:
    """levels: 3, 4 or 5 (UNet{L}LMCD); channels: c, the first layer's output channels (12 default, 16 as in the
    reference code); skip: skip key s0..s5; in_features: input channels; classes: logits per voxel; conv_form:
    "auto", "im2col", "segment_sum" or "weight_first" (`ftjax.sparse.conv`; results equal up to float32 summation
    order)."""

    levels: int = 5
    channels: int = 12
    skip: str = "s3"
    in_features: int = 13
    classes: int = 2
    conv_form: str = "auto"

    def __post_init__(self):
        if self.levels not in MODEL_NAMES:
            raise InputError(f"model: levels must be 3, 4 or 5, got {self.levels}")
        if self.skip not in SKIP_FLAGS:
            raise InputError(f"model: skip must be one of {sorted(SKIP_FLAGS)}, got {self.skip!r}")
        if self.channels < 1 or self.in_features < 1 or self.classes < 2:
            raise InputError("model: channels and in_features must be >= 1 and classes >= 2")
        if self.conv_form not in FORMS:
            raise InputError(f"model: conv_form must be one of {FORMS}, got {self.conv_form!r}")

    @property
    def name(self) -> str:
        return MODEL_NAMES[self.levels]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "UNetConfig":
        known = {f.name for f in dataclasses.fields(UNetConfig)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"model: unknown field(s) {unknown}; known: {sorted(known)}")
        return UNetConfig(**d)

    def replace(self, **kw) -> "UNetConfig":
        return dataclasses.replace(self, **kw)


def layer_channels(cfg: UNetConfig) -> dict:
    """{"encoder": [(C_in, C_out)] per level, "decoder": [(C_in, C_out)] per up block, "concat": [channels
    added after each up block], "head": (C_in, classes)} by the reference's channel rule."""
    L, c = cfg.levels, cfg.channels
    flags = SKIP_FLAGS[cfg.skip][: L - 1]
    enc_out = [c * 2 ** i for i in range(L)]
    enc = [(cfg.in_features, enc_out[0])] + [(enc_out[i - 1], enc_out[i]) for i in range(1, L)]
    dec, cat = [], []
    cin = enc_out[-1]
    for i in range(L - 1):
        cout = cin // 2
        dec.append((cin, cout))
        add = enc_out[L - 2 - i] if flags[i] else 0
        cat.append(add)
        cin = cout + add
    return {"encoder": enc, "decoder": dec, "concat": cat, "head": (cin, cfg.classes)}


def count_params(cfg: UNetConfig) -> int:
    """Trainable parameters: 27 C_in C_out per conv plus 2 C_out per BatchNorm (running statistics excluded)."""
    ch = layer_channels(cfg)
    n = sum(27 * a * b + 2 * b for a, b in ch["encoder"] + ch["decoder"])
    a, b = ch["head"]
    return int(n + 27 * a * b)


class SparseConv(nnx.Module):
    """A 3x3x3 sparse conv's kernel [27, C_in, C_out] (no bias), TorchSparse-initialised."""

    def __init__(self, cin: int, cout: int, transposed: bool, *, rngs: nnx.Rngs):
        s = 1.0 / np.sqrt(27.0 * (cout if transposed else cin))
        self.kernel = nnx.Param(jax.random.uniform(rngs.params(), (27, cin, cout), jnp.float32, -s, s))


class MaskedBatchNorm(nnx.Module):
    """BatchNorm over valid rows (see `ftjax.sparse.conv.masked_batch_norm`)."""

    def __init__(self, c: int):
        self.scale = nnx.Param(jnp.ones((c,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((c,), jnp.float32))
        self.mean = nnx.BatchStat(jnp.zeros((c,), jnp.float32))
        self.var = nnx.BatchStat(jnp.ones((c,), jnp.float32))

    def __call__(self, x, mask, train: bool):
        y, m, v = masked_batch_norm(x, mask, self.scale[...], self.bias[...], self.mean[...], self.var[...], train)
        if train:
            self.mean[...] = m
            self.var[...] = v
        return y


class Block(nnx.Module):
    """conv -> BatchNorm -> ReLU."""

    def __init__(self, cin: int, cout: int, transposed: bool, *, rngs: nnx.Rngs):
        self.conv = SparseConv(cin, cout, transposed, rngs=rngs)
        self.norm = MaskedBatchNorm(cout)


class UNet(nnx.Module):
    """`model(geom, x, train) -> logits [C_0, classes]` for the level-0 rows of `geom` (padding rows give 0).

    geom: `ftjax.sparse.Geometry` with cfg.levels levels; x: [C_0, in_features] float32 (scaled features).
    """

    def __init__(self, cfg: UNetConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        ch = layer_channels(cfg)
        self.encoder = nnx.List([Block(a, b, False, rngs=rngs) for a, b in ch["encoder"]])
        self.decoder = nnx.List([Block(a, b, True, rngs=rngs) for a, b in ch["decoder"]])
        self.head = SparseConv(*ch["head"], True, rngs=rngs)

    def __call__(self, geom, x, train: bool = False):
        cfg = self.cfg
        L = cfg.levels
        if len(geom.levels) != L:
            raise ValueError(f"UNet: geometry has {len(geom.levels)} levels, the model {L}")
        flags = SKIP_FLAGS[cfg.skip][: L - 1]
        form = cfg.conv_form

        def block(b, h, mask, out):
            return jax.nn.relu(b.norm(out, mask, train)) * mask[:, None].astype(out.dtype)

        m0 = geom.levels[0].mask
        h = block(self.encoder[0], x, m0, conv_submanifold(x.astype(jnp.float32), geom.subm,
                                                            self.encoder[0].conv.kernel[...], form))
        skips = [h]
        for l in range(1, L):
            b = self.encoder[l]
            h = block(b, h, geom.levels[l].mask, conv_table(h, geom.down[l - 1], b.conv.kernel[...], form))
            skips.append(h)
        for i in range(L - 1):
            lvl = L - 2 - i
            b = self.decoder[i]
            out = conv_pairs(h, geom.up_rows[lvl], geom.up_k[lvl], b.conv.kernel[...], form)
            h = block(b, h, geom.levels[lvl].mask, out)
            if flags[i]:
                h = jnp.concatenate([h, skips[lvl]], axis=1)
        logits = conv_table(h, geom.subm[:, ::-1], self.head.kernel[...], form)
        return logits * m0[:, None].astype(logits.dtype)
