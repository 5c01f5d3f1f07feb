"""`ftjax train`, `ftjax predict`, `ftjax model-info` end to end on a tiny dataset: the run folder, resume equal to
an uninterrupted run, checkpoints and load_ensemble, prediction rows in order, and bad input (exit 2, nothing
already written lost)."""
from __future__ import annotations

import json
import shutil
from collections import OrderedDict

import jax
import numpy as np
import pytest

from ftjax.cli import main
from ftjax.features.sets import feature_set
from ftjax.io.foresttrav_csv import read_columns, write_columns
from ftjax.io.ply import read_ply
from ftjax.train.checkpoint import load_ensemble, read_metadata, restore_checkpoint
from ftjax.train.config import TrainConfig
from ftjax.train.data import load_training_data
from ftjax.train.loop import Progress, abstract_train_state

FEATURES = feature_set("ohm_mr")


def train(data, out, config, *extra):
    return main(["train", "--data", str(data), "--out", str(out), "--config", str(config), "-q", *extra])


@pytest.fixture(scope="module")
def run(tmp_path_factory, tiny_data, small_config_path):
    """A straight 2-epoch run of the small configuration."""
    out = tmp_path_factory.mktemp("runs") / "straight"
    assert train(tiny_data, out, small_config_path, "--max-epochs", "2") == 0
    return out


def _state(run_dir, cfg):
    template = {"train": abstract_train_state(cfg, range(cfg.members)), "progress": Progress.new(cfg.members).arrays()}
    return restore_checkpoint(run_dir, template, None)


def _snapshot(path):
    """{relative path: bytes} of every file under path."""
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_train_writes_the_run_folder(run, tiny_data, small_config_path, capsys):
    cfg = TrainConfig.from_yaml(small_config_path).replace(max_epochs=2)
    assert TrainConfig.from_yaml(run / "config.yaml") == cfg
    lines = (run / "metrics.csv").read_text().splitlines()
    assert lines[0] == "epoch,member,train_loss,val_loss,val_mcc,val_f1,best"
    assert [tuple(l.split(",")[:2]) for l in lines[1:]] == [("1", "0"), ("1", "1"), ("2", "0"), ("2", "1")]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["epochs"] == 2 and summary["test_scenes"] == [3]
    assert summary["compiles"]["train_step"] >= 1
    for m in summary["members"]:
        assert m["best_epoch"] in (1, 2)
        assert {"val_mcc", "val_f1", "test_mcc", "test_f1", "best_val_loss"} <= set(m)
    assert {"vote", "mean_prob"} <= set(summary["ensemble"])
    assert -1 <= summary["ensemble"]["vote"]["mcc"] <= 1

    meta = read_metadata(run)
    assert meta["format"] == "ftjax checkpoint" and meta["format_version"] == 1 and meta["epoch"] == 2
    assert meta["feature_names"] == list(FEATURES) and meta["voxel_size"] == 0.1
    assert meta["coordinates"] == "floor(xyz/voxel_size), absolute"
    assert TrainConfig.from_dict(meta["config"]) == cfg
    data = load_training_data(tiny_data, cfg)   # each member's own scaler, fit on its training cubes
    for s, fold in zip(meta["scalers"], data.folds):
        np.testing.assert_array_equal(np.asarray(s["mean_"]), np.asarray(fold.scaler.mean_))
        np.testing.assert_array_equal(np.asarray(s["scale_"]), np.asarray(fold.scaler.scale_))
    assert not np.array_equal(meta["scalers"][0]["mean_"], meta["scalers"][1]["mean_"])


def test_resume_equals_an_uninterrupted_run(run, tiny_data, small_config_path, tmp_path):
    out = tmp_path / "resumed"
    assert train(tiny_data, out, small_config_path, "--max-epochs", "1") == 0
    assert read_metadata(out)["epoch"] == 1
    assert train(tiny_data, out, small_config_path, "--max-epochs", "2") == 0
    assert (out / "metrics.csv").read_text() == (run / "metrics.csv").read_text()
    cfg = TrainConfig.from_yaml(small_config_path).replace(max_epochs=2)
    a, _, meta_a = _state(run, cfg)
    b, _, meta_b = _state(out, cfg)
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) > 10
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert meta_a["history"] == meta_b["history"]
    sa, sb = (json.loads((p / "summary.json").read_text()) for p in (run, out))
    assert sa["members"] == sb["members"] and sa["ensemble"] == sb["ensemble"]


def test_load_ensemble_has_the_best_weights(run, small_config_path):
    cfg = TrainConfig.from_yaml(small_config_path).replace(max_epochs=2)
    ens, meta = load_ensemble(run)
    state, _, _ = _state(run, cfg)
    assert ens.members == 2 and ens.cfg == cfg.model and len(meta["scalers"]) == 2
    for x, y in zip(jax.tree.leaves((ens.params, ens.stats)),
                    jax.tree.leaves((state["train"].best_params, state["train"].best_stats))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # and the restored ensemble predicts exactly what the trained state's best weights predict
    from ftjax.models.ensemble import Ensemble
    from ftjax.models.predict import predict

    rng = np.random.default_rng(1)
    keys = np.unique(rng.integers(0, 24, (600, 3)), axis=0).astype(np.int32)
    feats = rng.normal(size=(len(keys), ens.cfg.in_features)).astype(np.float32)
    trained = Ensemble(state["train"].best_params, state["train"].best_stats, cfg.model)
    for rule in ("vote", "mean_prob"):
        a, b = predict(ens, keys, feats, rule=rule), predict(trained, keys, feats, rule=rule)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])


def _feature_csv(path, make_scene, order=None, extra=True):
    cols = make_scene(7)
    for k in ("label", "label_prob", "label_obs"):
        cols.pop(k)
    perm = np.random.default_rng(3).permutation(len(cols["x"]))
    names = ["x", "y", "z"] + list(order or FEATURES)
    out = OrderedDict((n, np.asarray(cols[n])[perm]) for n in names)
    if extra:
        out["extra_col"] = np.arange(len(perm), dtype=np.int64)
    write_columns(path, out)
    return out


def test_predict_keeps_rows_in_order_and_adds_prob_var(run, make_scene, tmp_path, capsys):
    src = _feature_csv(tmp_path / "f.csv", make_scene)
    assert main(["predict", str(tmp_path / "f.csv"), "--model", str(run), "--out", str(tmp_path / "p.csv"),
                 "--rule", "mean_prob"]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    out = read_columns(tmp_path / "p.csv")
    assert list(out) == list(src) + ["prob", "var"] and info["rows"] == len(src["x"])
    for k in src:   # float32 columns are written with 9 digits: exact in float32
        np.testing.assert_array_equal(out[k].astype(src[k].dtype), src[k])
    assert np.all((out["prob"] >= 0) & (out["prob"] <= 1)) and np.all(out["var"] >= 0)
    assert np.ptp(out["prob"]) > 0

    # columns are matched by name: a file with the features in another order predicts the same
    _feature_csv(tmp_path / "g.csv", make_scene, order=list(reversed(FEATURES)), extra=False)
    assert main(["predict", str(tmp_path / "g.csv"), "--model", str(run), "--out", str(tmp_path / "q.csv"),
                 "--rule", "mean_prob"]) == 0
    np.testing.assert_array_equal(read_columns(tmp_path / "q.csv")["prob"], out["prob"])

    # the paper's vote rule over two members: 0, 1/2 or 1; PLY output with colours
    assert main(["predict", str(tmp_path / "f.csv"), "--model", str(run), "--out", str(tmp_path / "p.ply")]) == 0
    ply = read_ply(tmp_path / "p.ply")
    assert set(ply.dtype.names) == {"x", "y", "z", "prob", "var", "red", "green", "blue"}
    assert len(ply) == len(src["x"]) and set(np.unique(ply["prob"])) <= {0.0, 0.5, 1.0}
    np.testing.assert_allclose(ply["x"], src["x"].astype(np.float32))
    assert ply["red"].dtype == np.uint8 and np.all(ply["green"][ply["prob"] == 1.0] == 255)
    np.testing.assert_allclose(ply["var"], out["var"], atol=1e-7)


def test_model_info(capsys):
    assert main(["model-info"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["params"] == 2_068_812 and info["config"]["channels"] == 12 and len(info["features"]) == 13
    assert info["channels"][0] == [13, 12] and sum(l["params"] for l in info["layers"]) == info["params"]
    assert main(["model-info", "--channels", "16"]) == 0
    assert json.loads(capsys.readouterr().out)["params"] == 3_674_256
    assert main(["model-info", "--levels", "3", "--channels", "4", "--features", "occ"]) == 0
    assert json.loads(capsys.readouterr().out)["channels"][0] == [2, 4]
    assert main(["model-info", "--levels", "9"]) == 2


# ----------------------------------------------------------------------------------------------------------------
# Bad input: one message, exit 2, nothing already written lost
# ----------------------------------------------------------------------------------------------------------------
def _error(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_train_bad_data(tmp_path, small_config_path, make_dataset, capsys):
    (tmp_path / "empty").mkdir()
    assert train(tmp_path / "empty", tmp_path / "r1", small_config_path) == 2
    assert "no scene CSVs" in _error(capsys) and not (tmp_path / "r1").exists()

    make_dataset(tmp_path / "unlabelled", unlabelled=True)
    assert train(tmp_path / "unlabelled", tmp_path / "r2", small_config_path) == 2
    assert "no labelled voxels" in _error(capsys) and not (tmp_path / "r2").exists()

    ds = make_dataset(tmp_path / "nocol")
    f = sorted((ds / "lfe_hl_v0.1").iterdir())[0]
    cols = read_columns(f)
    cols.pop("hit_count")
    write_columns(f, cols)
    assert train(ds, tmp_path / "r3", small_config_path) == 2
    msg = _error(capsys)
    assert "hit_count" in msg and f.name in msg and not (tmp_path / "r3").exists()


def test_train_refuses_another_config_and_corrupt_checkpoints(run, tiny_data, small_config_path, tmp_path, capsys):
    before = _snapshot(run)
    assert train(tiny_data, run, small_config_path, "--max-epochs", "2", "--seed", "5") == 2
    assert "different configuration (seed)" in _error(capsys)
    assert _snapshot(run) == before

    broken = tmp_path / "broken"
    shutil.copytree(run, broken)
    (step,) = [p for p in (broken / "checkpoint").iterdir() if p.is_dir()]
    (step / "meta" / "metadata").write_text("{not json")
    kept = _snapshot(broken)
    assert train(tiny_data, broken, small_config_path, "--max-epochs", "2") == 2
    assert "is not an ftjax checkpoint" in _error(capsys) and _snapshot(broken) == kept
    assert main(["predict", str(tmp_path / "x.csv"), "--model", str(broken), "--out", str(tmp_path / "o.csv")]) == 2
    _error(capsys)
    # --overwrite replaces the broken run
    assert train(tiny_data, broken, small_config_path, "--max-epochs", "1", "--seed", "5", "--overwrite") == 0
    assert read_metadata(broken)["epoch"] == 1 and TrainConfig.from_yaml(broken / "config.yaml").seed == 5
    assert len((broken / "metrics.csv").read_text().splitlines()) == 3

    foreign = tmp_path / "foreign"
    (foreign / "checkpoint" / "3").mkdir(parents=True)
    (foreign / "checkpoint" / "3" / "junk.bin").write_bytes(b"\0" * 10)
    assert train(tiny_data, foreign, small_config_path) == 2
    assert "is not an ftjax checkpoint" in _error(capsys)


def test_predict_bad_input(run, make_scene, tmp_path, capsys):
    src = _feature_csv(tmp_path / "f.csv", make_scene)
    (tmp_path / "o.csv").write_text("keep me\n")

    cols = OrderedDict((k, v) for k, v in src.items() if k != "miss_count")
    write_columns(tmp_path / "nocol.csv", cols)
    assert main(["predict", str(tmp_path / "nocol.csv"), "--model", str(run), "--out", str(tmp_path / "o.csv")]) == 2
    assert "miss_count" in _error(capsys)

    assert main(["predict", str(tmp_path / "f.csv"), "--model", str(run), "--out", str(tmp_path / "o.csv"),
                 "--voxel-size", "0.2"]) == 2
    assert "voxel size" in _error(capsys)

    assert main(["predict", str(tmp_path / "f.csv"), "--model", str(tmp_path), "--out", str(tmp_path / "o.csv")]) == 2
    assert "is not an ftjax checkpoint" in _error(capsys)

    assert main(["predict", str(tmp_path / "f.csv"), "--model", str(run), "--out", str(tmp_path / "o.txt")]) == 2
    _error(capsys)
    assert (tmp_path / "o.csv").read_text() == "keep me\n" and not (tmp_path / "o.txt").exists()
