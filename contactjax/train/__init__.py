"""contactjax.train: the training program, its host loop, sweeps and the `train` command.

    from contactjax.train import train, train_sweep, parse_sweep, sweep_configs
    result = train(cfg, "runs/x")                   # config.json, checkpoint.ckpt, metrics.jsonl
    result = train_sweep(sweep_configs(cfg, parse_sweep("seeds=3 lr=1e-3,3e-4")), "runs/sw")

Modules: `step` (the pure program: one step, fused calls, the evaluation), `engine` (the host
loop: compile, call, log, evaluate, checkpoint), `signals` (SIGINT/SIGTERM -> a clean stop),
`metrics_log` (metrics.jsonl), `trainer` (configs -> optimizer, state, data; resume; the real
model's Task), `sweep` (the sweep grammar; what can vary under vmap), `checkpoint` (the run
directory), `curves` (time to convergence), `commands` (`contactjax train`).
"""

from contactjax.train.engine import RunResult
from contactjax.train.metrics_log import read_metrics
from contactjax.train.signals import StopFlag
from contactjax.train.step import TrainState
from contactjax.train.sweep import parse_sweep, sweep_configs
from contactjax.train.trainer import TrainingDiverged, TrainResult, train, train_sweep

__all__ = ["RunResult", "StopFlag", "TrainResult", "TrainState", "TrainingDiverged",
           "parse_sweep", "read_metrics", "sweep_configs", "train", "train_sweep"]
