"""The `ftjax` command: one entry point, one module per subcommand in `ftjax.commands`.

Each command module defines `register(subparsers)`, which adds its parser and sets `func(args) -> int`.
User-facing errors (`ftjax.errors.FtjaxError`) are printed as one message and exit with status 2.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

from ftjax.errors import FtjaxError

#: subcommand modules under ftjax.commands, in help order
COMMANDS = ["map_rays", "map", "simulate", "bag_info", "features", "dataset", "train", "predict", "model_info"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ftjax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"ftjax.commands.{name}")
        except ModuleNotFoundError as e:  # a command whose module is not present in this build
            if e.name != f"ftjax.commands.{name}":
                raise
            continue
        mod.register(sub)
    return parser


def _enable_compilation_cache() -> None:
    """Keep XLA compilations across `ftjax` runs (seconds each on a laptop CPU). FTJAX_CACHE_DIR moves the cache;
    FTJAX_CACHE_DIR=off disables it. Only the CLI does this (and `ftjax.runtime.configure_cpu`): importing
    ftjax never changes global JAX settings beyond float64 support."""
    where = os.environ.get("FTJAX_CACHE_DIR", str(Path.home() / ".cache" / "ftjax" / "jax"))
    if where.lower() in ("", "0", "off", "none"):
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from ftjax.runtime import configure_cpu

    configure_cpu()          # a second CPU device walks the rays while the first updates the map
    _enable_compilation_cache()
    try:
        return int(args.func(args) or 0)
    except FtjaxError as e:
        print(f"ftjax {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
