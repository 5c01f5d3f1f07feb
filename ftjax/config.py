"""YAML configuration files (configs/*.yaml) -> the frozen dataclasses that hold ftjax's settings."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import yaml

from ftjax.errors import InputError


def load_map_params(path):
    """A `MapParams` from a YAML mapping of its field names (missing fields keep their defaults).

    An unknown key, a value of the wrong kind or an out-of-range value raises InputError naming the file and key.
    """
    from ftjax.mapping.params import MapParams

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise InputError(f"{path}: cannot read the map configuration ({e})") from None
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a mapping of MapParams fields, got {type(data).__name__}")
    fields = {f.name for f in dataclasses.fields(MapParams)}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise InputError(f"{path}: unknown key(s) {', '.join(map(str, unknown))}; valid keys: {', '.join(sorted(fields))}")
    if isinstance(data.get("clip_box"), list):
        data["clip_box"] = tuple(data["clip_box"])
    try:
        return MapParams(**data)
    except (TypeError, ValueError) as e:
        raise InputError(f"{path}: {e}") from None


def dump_map_params(params, path) -> None:
    """Write every field of `params` as YAML (the resolved configuration of a run)."""
    d = dataclasses.asdict(params)
    if d.get("clip_box") is not None:
        d["clip_box"] = list(d["clip_box"])
    Path(path).write_text(yaml.safe_dump(d, sort_keys=False))
