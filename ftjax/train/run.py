"""A training run folder: data -> trained ensemble, with a checkpoint per epoch and resume.

RUN/ holds:
* `config.yaml`: the resolved TrainConfig;
* `checkpoint/`: the latest training state and metadata (`ftjax.train.checkpoint`), written after every epoch;
* `metrics.csv`: one row per epoch and member (epoch, member, train_loss, val_loss, val_mcc, val_f1, best),
  rewritten from the checkpoint's history after every epoch, so it always matches the checkpoint;
* `summary.json`: per member the best epoch and its validation MCC / macro F1, and with a held-out scene the
  test MCC / F1 per member and of the ensemble under both combination rules.

Running again with the same RUN resumes after the last finished epoch, and gives the same numbers as a run
that was never interrupted: batch order is a function of (seed, member, epoch), PRNG keys and geometry specs
are in the checkpoint. The configuration must be the checkpoint's (max_epochs may change); otherwise, or for
different data, the run stops with an error unless `overwrite`, which starts afresh.
"""
from __future__ import annotations

import json
import math
import shutil
import sys
import time
from pathlib import Path


from ftjax.errors import InputError

METRIC_COLUMNS = ("epoch", "member", "train_loss", "val_loss", "val_mcc", "val_f1", "best")
RUN_FILES = ("config.yaml", "metrics.csv", "summary.json")


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def write_metrics_csv(path, rows) -> None:
    """rows: dicts with METRIC_COLUMNS; floats as %.9g (nan stays nan)."""
    lines = [",".join(METRIC_COLUMNS)]
    for r in rows:
        vals = []
        for c in METRIC_COLUMNS:
            v = r[c]
            vals.append(str(int(v)) if c in ("epoch", "member", "best") else f"{float(v):.9g}")
        lines.append(",".join(vals))
    _atomic_write(Path(path), "\n".join(lines) + "\n")


def _json_float(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _state_tree(ts, progress):
    return {"train": ts, "progress": progress.arrays()}


def _best_tree(ts):
    return {"params": ts.best_params, "stats": ts.best_stats}


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder; --out names the run folder")


def train_run(data_dir, out_dir, cfg, *, overwrite: bool = False, quiet: bool = False, log=None) -> dict:
    """Train (or resume) the run in `out_dir` on the dataset `data_dir` with TrainConfig `cfg`. Returns the
    summary (also written to out_dir/summary.json). log: callable(str) for progress lines (default stderr
    unless quiet)."""
    from ftjax.train import checkpoint as ck
    from ftjax.train.config import TrainConfig, config_differences
    from ftjax.train.data import load_training_data
    from ftjax.train.loop import Progress, Trainer, abstract_train_state, best_ensemble, fit, heldout_metrics

    t_start = time.perf_counter()
    if log is None:
        log = (lambda s: None) if quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    out = Path(out_dir)
    _check_out(out)
    member_ids = list(range(cfg.members))

    # everything that can fail on bad input happens before the run folder is touched
    resume = None
    if ck.has_checkpoint(out) and not overwrite:
        meta = ck.read_metadata(out)
        try:
            saved = TrainConfig.from_dict(meta["config"], source=f"{ck.checkpoint_dir(out)} (config)")
        except InputError as e:
            raise InputError(f"{out}: the checkpoint's configuration does not load ({e}); pass --overwrite to "
                             f"start afresh") from None
        diff = config_differences(cfg, saved)
        if diff:
            raise InputError(f"{out}: holds a run with a different configuration ({', '.join(diff)}); use another "
                             f"--out, the run's own config ({out / 'config.yaml'}), or --overwrite to replace it")
        resume = meta
    data = load_training_data(data_dir, cfg)
    if resume is not None and resume.get("data", {}).get("fingerprint") != data.fingerprint:
        raise InputError(f"{out}: holds a run on other data (scene files {resume.get('data', {}).get('fingerprint')}"
                         f"); use another --out or --overwrite")

    if overwrite and out.exists():
        if ck.has_checkpoint(out):
            shutil.rmtree(ck.checkpoint_dir(out))
        for f in RUN_FILES:
            (out / f).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    cfg.dump_yaml(out / "config.yaml")

    history = []
    ts = progress = None
    trainer = None
    if resume is not None:
        template = {"train": abstract_train_state(cfg, member_ids), "progress": Progress.new(cfg.members).arrays()}
        state, _, meta = ck.restore_checkpoint(out, template, None)
        ts = state["train"]
        progress = Progress.from_arrays(state["progress"])
        history = list(meta.get("history", []))
        trainer = Trainer(cfg, state=meta.get("trainer"))
        log(f"resuming {out} after epoch {progress.epoch}")

    base_meta = {
        "config": cfg.to_dict(), "feature_names": list(cfg.feature_names), "voxel_size": float(cfg.voxel_size),
        "coordinates": ck.COORDINATES, "members": member_ids, "folds": member_ids,
        "scalers": [ck.scaler_meta(f.scaler) for f in data.folds],
        "test_scenes": list(data.test_scenes),
        "data": {"folder": str(data.folder), "fingerprint": data.fingerprint},
    }

    def on_epoch(ts_, progress_, result, trainer_):
        history.extend(result.rows)
        meta = dict(base_meta, history=history,
                    trainer=trainer_.state(),
                    progress={"best_epoch": progress_.best_epoch.tolist(),
                              "stopped": progress_.stopped.tolist()})
        ck.save_checkpoint(out, result.epoch, _state_tree(ts_, progress_), _best_tree(ts_), meta)
        write_metrics_csv(out / "metrics.csv", history)

    bar = None
    if not quiet:
        from tqdm import tqdm

        start = 0 if progress is None else progress.epoch
        bar = tqdm(total=cfg.max_epochs, initial=min(start, cfg.max_epochs), desc="train", unit="epoch",
                   file=sys.stderr, dynamic_ncols=True)
    try:
        ts, progress, trainer = fit(cfg, data.folds, member_ids, ts, progress, trainer, on_epoch=on_epoch, bar=bar)
    finally:
        if bar is not None:
            bar.close()
    write_metrics_csv(out / "metrics.csv", history)  # also when a resumed run had nothing left to train

    ens = best_ensemble(ts)
    test = heldout_metrics(ens, data.folds)
    members = []
    for i, m in enumerate(member_ids):
        row = {"member": m, "fold": m, "best_epoch": int(progress.best_epoch[i]),
               "best_val_loss": _json_float(progress.best_val_loss[i]),
               "val_mcc": _json_float(progress.best_val_mcc[i]), "val_f1": _json_float(progress.best_val_f1[i]),
               "epochs_trained": int(progress.epochs_trained[i]), "stopped_early": bool(progress.stopped[i]),
               "train_cubes": len(data.folds[i].train), "val_cubes": len(data.folds[i].val)}
        if test:
            row["test_mcc"] = test["members"][i]["mcc"]
            row["test_f1"] = test["members"][i]["f1"]
        members.append(row)
    summary = {"run": str(out), "data": str(data.folder), "epochs": int(progress.epoch),
               "test_scenes": list(data.test_scenes), "cubes": len(data.cubes), "members": members,
               "compiles": trainer.compiles, "geometry_grows": trainer.grows,
               "seconds": round(time.perf_counter() - t_start, 3)}
    if test:
        summary["ensemble"] = {r: {k: test[r][k] for k in ("mcc", "f1", "precision", "recall", "n")}
                               for r in ("vote", "mean_prob")}
    _atomic_write(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    log(f"compiles: {trainer.compiles} (geometry grows: {trainer.grows})")
    return summary
