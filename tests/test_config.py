"""configs/*.yaml load into MapParams; bad files name the file and the key."""
from pathlib import Path

import pytest

from ftjax.config import dump_map_params, load_map_params
from ftjax.errors import InputError
from ftjax.mapping import MapParams

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_ohmpop_config_is_the_default():
    assert load_map_params(CONFIGS / "map_ohmpop.yaml") == MapParams()


def test_online_config_values():
    p = load_map_params(CONFIGS / "map_foresttrav_online.yaml")
    assert (p.hit_prob, p.clamp_max, p.exclude_origin) == (0.7, 10.0, True)
    assert p.hit_value == pytest.approx(0.847297847, abs=1e-7)


def test_dump_load_round_trip(tmp_path):
    p = MapParams(ray_length_max=5.0, clip_box=(-1.0, -2.0, -3.0, 1.0, 2.0, 3.0), exclude_origin=True)
    dump_map_params(p, tmp_path / "p.yaml")
    assert load_map_params(tmp_path / "p.yaml") == p


@pytest.mark.parametrize("text, needle", [("hit_prb: 0.7\n", "hit_prb"), ("hit_prob: 1.5\n", "hit_prob"),
                                          ("- 1\n- 2\n", "mapping"), ("a: [\n", "cannot read")])
def test_bad_config_names_file_and_key(tmp_path, text, needle):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(InputError) as e:
        load_map_params(f)
    assert str(f) in str(e.value) and needle in str(e.value)
