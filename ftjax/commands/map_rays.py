"""`ftjax map-rays RAYS_TXT --out VOXELS_CSV`: integrate a rays text file, write every voxel's layers as CSV.

The rays file is `ox oy oz sx sy sz intensity return_number` per line (`ftjax.io.rays_txt`). The defaults are
ohmpop's (hit 0.9, miss 0.45, clamp [-2, 3.511], resolution 0.1 m, NDT-TM, traversal and secondary-sample
layers on, no ray clipping). Rays with return_number > 0 are secondary rays whose origin (the primary sample)
is the one written in the file. Exclude-origin is off unless `--exclude-origin` is given: a rays file states
its rays completely, so nothing is switched on behind the user's back (the golden OHM data was made with
`--ray-length-max 5 --exclude-origin`).

This module also holds the map options shared with `ftjax map` (`add_map_options`, `map_params`).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ftjax.errors import InputError

ORDERINGS = ("exact", "batched")


def add_map_options(p: argparse.ArgumentParser) -> None:
    """Mapping options common to `map-rays` and `map` (defaults: ohmpop's, or a --config file's)."""
    g = p.add_argument_group("map options (defaults: ohmpop / OHM, or the --config file's values)")
    g.add_argument("--config", metavar="YAML",
                   help="MapParams fields as YAML (e.g. configs/map_foresttrav_online.yaml): every mapping "
                        "parameter; the options below override it where given")
    g.add_argument("--resolution", type=float, default=None, metavar="M",
                   help="voxel edge in metres (default 0.1)")
    g.add_argument("--hit-prob", type=float, default=None, metavar="P", help="hit probability (default 0.9)")
    g.add_argument("--miss-prob", type=float, default=None, metavar="P", help="miss probability (default 0.45)")
    g.add_argument("--clamp", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                   help="log-odds clamp range (default -2 3.511)")
    g.add_argument("--ray-length-max", type=float, default=None, metavar="M",
                   help="clip rays longer than M metres; the clipped end voxel is free, not a hit (0 = no clip, "
                        "the default)")
    g.add_argument("--exclude-origin", action="store_true",
                   help="skip every ray's start voxel (ohmpop does this whenever return numbers are used)")
    g.add_argument("--ordering", choices=ORDERINGS, default="batched",
                   help="'exact': OHM CPU ray-by-ray order (bit parity with OHM, slower); 'batched': OHM GPU-style "
                        "batches (misses of a batch before its hits; default)")
    g.add_argument("--batch-size", type=int, default=None, metavar="N",
                   help="rays per update batch (default: the mapper's)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")


_OPTIONS = {"resolution": "--resolution", "hit_prob": "--hit-prob", "miss_prob": "--miss-prob",
            "clamp_min": "--clamp", "clamp_max": "--clamp", "ray_length_max": "--ray-length-max"}


def map_params(args: argparse.Namespace):
    """MapParams from the shared options: the --config file's fields (none: MapParams' defaults, which are
    ohmpop's: NDT-TM, traversal and secondary samples on), then each option given on the command line.
    Bad values -> InputError naming the option or the file and key."""
    import dataclasses

    from ftjax.config import load_map_params
    from ftjax.mapping.params import MapParams

    base = load_map_params(args.config) if args.config else MapParams()
    kw = {k: v for k, v in dict(resolution=args.resolution, hit_prob=args.hit_prob, miss_prob=args.miss_prob,
                                ray_length_max=args.ray_length_max).items() if v is not None}
    if args.clamp is not None:
        kw.update(clamp_min=args.clamp[0], clamp_max=args.clamp[1])
    if args.exclude_origin:
        kw["exclude_origin"] = True
    if args.batch_size is not None and args.batch_size < 1:
        raise InputError(f"--batch-size {args.batch_size}: must be a positive number of rays")
    try:
        return dataclasses.replace(base, **kw)
    except ValueError as e:  # MapParams names the field and the rule; say which option (or file) set it
        field = str(e).split("=", 1)[0].removeprefix("MapParams.")
        where = f"option {_OPTIONS[field]}" if field in kw and field in _OPTIONS else (args.config or "map options")
        raise InputError(f"{where}: {e}") from None


def check_output(out: str | Path) -> None:
    """Fail before any work when an output cannot be written."""
    out = Path(out)
    if not out.parent.is_dir():
        raise InputError(f"{out}: the output folder {out.parent} does not exist")
    if out.is_dir():
        raise InputError(f"{out}: is a folder; give a file name")


def voxel_count(m) -> int:
    """Touched voxels of a map (the rows voxel_table/CSV export), counted without gathering the layers."""
    from ftjax.mapping.export import touched_rows

    return len(touched_rows(m))


def _run(args: argparse.Namespace) -> int:
    from ftjax.io.rays_txt import read_rays_txt

    t_start = time.perf_counter()
    check_output(args.out)
    params = map_params(args)
    got = read_rays_txt(args.rays)
    from ftjax.mapping import integrate, new_map, write_voxels_csv
    if got.rejected:
        print(f"{args.rays}: rejected {got.rejected} rays with a NaN/Inf origin or sample (lines "
              f"{', '.join(map(str, got.rejected_lines))}{', ...' if got.rejected > len(got.rejected_lines) else ''})",
              file=sys.stderr)
    t_map = time.perf_counter()
    m = integrate(new_map(params), got.rays, ordering=args.ordering, batch_size=args.batch_size,
                  progress=not args.no_progress)
    dt_map = time.perf_counter() - t_map
    write_voxels_csv(m, args.out)  # temp file + rename: an error leaves no partial output
    st = m.stats
    n_vox = voxel_count(m)
    print(f"map-rays: {len(got.rays) + got.rejected} rays read, {st.rays_integrated} integrated, "
          f"{got.rejected + st.rejected_nonfinite + st.rejected_outside} rejected, {st.clipped} clipped, "
          f"{n_vox} voxels -> {args.out} ({args.ordering}, {dt_map:.2f} s mapping, "
          f"{len(got.rays) / max(dt_map, 1e-9):.0f} rays/s, {time.perf_counter() - t_start:.2f} s total)")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("map-rays", help="integrate a rays text file into an NDT-TM map, write voxels CSV",
                              description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("rays", metavar="RAYS_TXT", help="rays file: `ox oy oz sx sy sz intensity return_number` lines")
    p.add_argument("--out", required=True, metavar="VOXELS_CSV",
                   help="per-voxel CSV (columns of golden_A_defaults.csv: gx,gy,gz,occ,...,sec_count)")
    add_map_options(p)
    p.set_defaults(func=_run)
