"""`ftjax model-info [--channels C] [--levels L] [--features SET] [--skip KEY]`: the U-Net's size, as JSON.

Prints one JSON object: "params" (trainable parameters; BatchNorm running statistics excluded), "model" (the
reference class name), "config" (the UNetConfig), "features" (the input columns in order), "channels" ([C_in,
C_out] per block: encoder, decoder, head) and "layers" (per block its operation, channels, the skip channels
concatenated after it and its parameters).

Example: ftjax model-info --channels 16   (the reference code's 3.67 M-parameter variant)
"""
from __future__ import annotations

import argparse
import json

from ftjax.errors import InputError


def model_info(channels: int = 12, levels: int = 5, features: str = "ohm_mr", skip: str | None = None) -> dict:
    """The dict `ftjax model-info` prints: params, config, model name, features, and per block its channels
    and parameters (conv 27 C_in C_out, plus BatchNorm scale and bias 2 C_out except on the head)."""
    from ftjax.features.sets import feature_set
    from ftjax.models.unet import UNetConfig, count_params, layer_channels

    try:
        names = feature_set(features)
    except KeyError as e:
        raise InputError(f"--features: {e.args[0]}") from None
    kw = {"channels": int(channels), "levels": int(levels), "in_features": len(names)}
    if skip is not None:
        kw["skip"] = skip
    cfg = UNetConfig(**kw)  # InputError for bad levels / skip / channels
    ch = layer_channels(cfg)
    layers = []
    for i, (a, b) in enumerate(ch["encoder"]):
        layers.append({"block": f"encoder{i}", "op": "subm conv" if i == 0 else "conv stride 2", "in": a, "out": b,
                       "params": 27 * a * b + 2 * b})
    for i, ((a, b), cat) in enumerate(zip(ch["decoder"], ch["concat"])):
        layers.append({"block": f"decoder{i}", "op": "transposed conv stride 2", "in": a, "out": b,
                       "concat": cat, "params": 27 * a * b + 2 * b})
    a, b = ch["head"]
    layers.append({"block": "head", "op": "transposed conv stride 1", "in": a, "out": b, "params": 27 * a * b})
    return {"params": int(count_params(cfg)), "model": cfg.name, "config": cfg.to_dict(), "feature_set": features,
            "features": list(names), "channels": [[l["in"], l["out"]] for l in layers], "layers": layers}


def _run(args: argparse.Namespace) -> int:
    print(json.dumps(model_info(args.channels, args.levels, args.features, args.skip)))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("model-info", help="print the U-Net's parameter count and layers (JSON)",
                              description=__doc__.splitlines()[0], epilog=__doc__.split("\n\n", 1)[1],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--channels", type=int, default=12, metavar="C", help="channels after the first layer (12)")
    p.add_argument("--levels", type=int, default=5, metavar="L", help="U-Net levels (5)")
    p.add_argument("--features", default="ohm_mr", metavar="SET", help="feature set, sets in_features (ohm_mr)")
    p.add_argument("--skip", default=None, metavar="KEY", help="skip-connection key (default: the model's, s3)")
    p.set_defaults(func=_run)
