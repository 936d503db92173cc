"""contactjax.train: the training loop, sweeps, the `train` / `run` commands and the main job.

    from contactjax.train import train, train_sweep, parse_sweep, sweep_configs
    result = train(cfg, "runs/x")                   # config.json, checkpoint.ckpt, metrics.jsonl
    result = train_sweep(sweep_configs(cfg, parse_sweep("seeds=3 lr=1e-3,3e-4")), "runs/sw")

Modules: `engine` (pure train step, fused lax.scan calls, the host loop: checkpoints, signals,
NaN stop, JSONL metrics, progress bar), `trainer` (configs -> optimizer, state, data; resume;
the real model's Task), `sweep` (the sweep grammar; what can vary under vmap), `checkpoint`
(the run-directory layout), `main_job` (`contactjax run`), `commands` (argparse front ends).
"""

from contactjax.train.engine import RunResult, StopFlag, TrainState, read_metrics
from contactjax.train.sweep import parse_sweep, sweep_configs
from contactjax.train.trainer import TrainingDiverged, TrainResult, train, train_sweep

__all__ = ["RunResult", "StopFlag", "TrainResult", "TrainState", "TrainingDiverged",
           "parse_sweep", "read_metrics", "sweep_configs", "train", "train_sweep"]
