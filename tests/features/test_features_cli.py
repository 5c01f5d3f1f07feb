"""`ftjax features MAP --out CSV`: column layout choices, errors, and the saved-map path end to end."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from ftjax.cli import main
from ftjax.commands.features import export_features
from ftjax.features import FEATURE_COLUMNS, RELEASED_COLUMNS, extract_features, feature_set
from ftjax.io.foresttrav_csv import read_columns, read_scene_csv

_spec = importlib.util.spec_from_file_location("extract_tables", Path(__file__).with_name("test_features_extract.py"))
_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_mod)
make_table = _mod.make_table


def _header(p):
    return open(p).readline().strip().split(",")


def test_default_layout_is_released_schema_without_labels(tmp_path):
    t = make_table()
    p, n = export_features(t, tmp_path / "a.csv")
    hdr = _header(p)
    assert hdr == [c for c in RELEASED_COLUMNS if c not in ("label", "label_prob", "label_obs")]
    s = read_scene_csv(p, require_labels=False, features=FEATURE_COLUMNS)
    c = extract_features(t)
    assert n == len(c)
    np.testing.assert_array_equal(s.cloud.features, c.features)
    np.testing.assert_array_equal(s.cloud.coords, c.coords)


def test_set_layout_and_adjacency(tmp_path):
    t = make_table()
    p, _ = export_features(t, tmp_path / "s.csv", feature_set_key="ohm_mr", min_count=4)
    assert _header(p) == ["x", "y", "z"] + list(feature_set("ohm_mr"))
    assert len(read_columns(p)["x"]) == (t["count"] >= 4).sum()
    p, _ = export_features(t, tmp_path / "adj.csv", feature_set_key="ndt", adjacency=True)
    hdr = _header(p)
    assert hdr[3:8] == list(feature_set("ndt")) and hdr[8] == "adj_mean_count" and len(hdr) == 8 + 27


def test_cli_errors(tmp_path, capsys):
    assert main(["features", str(tmp_path / "none.npz"), "--out", str(tmp_path / "o.csv")]) == 2
    assert "no such map file" in capsys.readouterr().err
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a map")
    assert main(["features", str(bad), "--out", str(tmp_path / "o.csv")]) == 2
    assert "bad.npz" in capsys.readouterr().err
    with pytest.raises(Exception, match="--set"):
        export_features(make_table(), tmp_path / "o.csv", feature_set_key="qqq")
    assert not (tmp_path / "o.csv").exists()


def _mapping_api():
    try:
        from ftjax.mapping.export import save_map, voxel_table
        from ftjax.mapping.state import new_map
    except ImportError as e:
        pytest.skip(f"ftjax.mapping save/load is not in this tree yet ({e})")
    return new_map, save_map, voxel_table


def test_cli_on_saved_empty_map(tmp_path):
    new_map, save_map, _ = _mapping_api()
    save_map(new_map(), tmp_path / "m.npz")
    assert main(["features", str(tmp_path / "m.npz"), "--out", str(tmp_path / "c.csv"), "--set", "ohm_mr"]) == 0
    cols = read_columns(tmp_path / "c.csv")
    assert list(cols) == ["x", "y", "z"] + list(feature_set("ohm_mr")) and len(cols["x"]) == 0


def test_cli_on_saved_populated_map(tmp_path):
    new_map, save_map, voxel_table = _mapping_api()
    try:
        from ftjax.mapping import integrate
        from ftjax.mapping.rays import RayBatch
    except ImportError as e:
        pytest.skip(f"ftjax.mapping.integrate is not in this tree yet ({e})")
    rng = np.random.default_rng(0)
    n = 400
    origins = np.zeros((n, 3))
    samples = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), np.full(n, -0.55)], 1)
    rays = RayBatch(origins=origins, samples=samples, intensity=rng.uniform(0, 50, n).astype(np.float32),
                    return_number=np.zeros(n, np.uint8), time=None)
    m = integrate(new_map(), rays)
    save_map(m, tmp_path / "m.npz")
    assert main(["features", str(tmp_path / "m.npz"), "--out", str(tmp_path / "c.csv"), "--min-count", "1"]) == 0
    s = read_scene_csv(tmp_path / "c.csv", require_labels=False)
    want = extract_features(voxel_table(m), min_count=1)
    assert len(s.cloud) == len(want) > 0
    np.testing.assert_array_equal(s.cloud.features, want.features)
