"""`ftjax train --data DIR --out RUN [--config YAML] [--members E] [--max-epochs N] [--seed S]`: train an ensemble.

Reads a ForestTrav dataset folder (DIR/lfe_hl_v0.1/{id}_{timestamp}.csv; DIR/dataset.json, when present, names
the held-out test scenes, otherwise scene 9 or the last scene is held out), cuts the training scenes into cubes,
splits them into max(E, n_splits) cross-validation folds and trains member e on fold e (its own scaler and
validation set), all members in one vmapped step. After every epoch RUN/checkpoint/ and RUN/metrics.csv are
written; RUN/summary.json at the end (best epochs, validation and test-scene MCC / F1). Running the same command
again resumes after the last finished epoch (--max-epochs may grow); a different configuration needs --overwrite.

Example: ftjax train --data data/synthetic --out runs/ens --config configs/train_small.yaml
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def _run(args: argparse.Namespace) -> int:
    from ftjax.train.config import TrainConfig
    from ftjax.train.run import train_run

    cfg = TrainConfig.from_yaml(args.config) if args.config else TrainConfig()
    over = {k: v for k, v in (("members", args.members), ("max_epochs", args.max_epochs), ("seed", args.seed))
            if v is not None}
    if over:
        d = cfg.to_dict()
        d.update(over)
        cfg = TrainConfig.from_dict(d, source="command line")
    summary = train_run(Path(args.data), Path(args.out), cfg, overwrite=args.overwrite, quiet=args.quiet)
    brief = {"out": summary["run"], "epochs": summary["epochs"],
             "members": [{k: m.get(k) for k in ("member", "best_epoch", "val_mcc", "val_f1", "test_mcc", "test_f1")
                          if k in m} for m in summary["members"]]}
    if "ensemble" in summary:
        brief["ensemble"] = {r: {"mcc": v["mcc"], "f1": v["f1"]} for r, v in summary["ensemble"].items()}
    print(json.dumps(brief))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a ForestTrav ensemble on a dataset folder (resumable)",
                              description=__doc__.splitlines()[0], epilog=__doc__.split("\n\n", 1)[1],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, metavar="DIR", help="dataset folder (holding lfe_hl_v0.1/)")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder (created; an existing run resumes)")
    p.add_argument("--config", metavar="YAML", help="training configuration (default: the paper's values, "
                                                    "configs/train_default.yaml)")
    p.add_argument("--members", type=int, metavar="E", help="ensemble members (overrides the config)")
    p.add_argument("--max-epochs", type=int, metavar="N", help="epoch limit (overrides the config)")
    p.add_argument("--seed", type=int, metavar="S", help="initialisation/augmentation seed (overrides the config)")
    p.add_argument("--overwrite", action="store_true", help="replace a run in RUN instead of resuming it")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar; print only the JSON summary")
    p.set_defaults(func=_run)
