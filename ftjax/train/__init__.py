"""Training: the configuration schema, the vmapped ensemble train step and epoch loop, checkpoints, run folders."""
from ftjax.train.checkpoint import load_ensemble, read_metadata
from ftjax.train.config import TrainConfig
from ftjax.train.loop import Progress, Trainer, TrainState, fit, init_train_state
from ftjax.train.run import train_run

__all__ = ["TrainConfig", "Progress", "Trainer", "TrainState", "fit", "init_train_state", "load_ensemble",
           "read_metadata", "train_run"]
