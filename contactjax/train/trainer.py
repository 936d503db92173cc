"""Training: configs -> optimizer and state, resume from the run directory, the fused loop.

`train_task` drives any `engine.Task` for one run or a vmapped sweep of runs (same code path);
`train` / `train_sweep` (further below) build the Task of the real model from a `Config`.

Resume: when run_dir already holds a checkpoint of a run with the same configuration (the step
count and the eval/checkpoint cadence may differ), training continues from it; metrics lines
past the checkpoint's step are dropped from metrics.jsonl so the log reads as one run. Data for
step s are drawn with fold_in(key, s), so a resumed run repeats exactly what an uninterrupted run
does from that step (bitwise on CPU).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from contactjax.config import Config, TrainConfig
from contactjax.nn import optim
from contactjax.train import checkpoint as ckpt
from contactjax.train import engine
from contactjax.train.engine import RunResult, StopFlag, Task, TrainState

# A run with this many consecutive skipped (non-finite) steps has diverged.
MAX_STREAK = 20


class TrainingDiverged(RuntimeError):
    """The loss, gradient or update stayed non-finite; the last good checkpoint is kept."""


def make_optimizer(train: TrainConfig) -> optim.Optimizer:
    """AdamW with linear warm-up and cosine decay over `train.steps` (nn.optim).

    Warm-up is capped at steps - 1 (so a run shorter than its warm-up still decays to the end).
    lr, weight_decay and clip_norm are the defaults of `init` and may be overridden per run.
    """
    warmup = min(train.warmup_steps, train.steps - 1)
    schedule = (optim.warmup_cosine(warmup, train.steps) if train.steps > 1
                else optim.constant())
    return optim.adamw(train.lr, weight_decay=train.weight_decay, clip_norm=train.clip_norm,
                       schedule=schedule)


def _opt_hparams(train: TrainConfig) -> dict[str, float]:
    return {"lr": train.lr, "weight_decay": train.weight_decay, "clip_norm": train.clip_norm}


def _weights(task: Task, train: TrainConfig) -> dict[str, float]:
    lw = dataclasses.asdict(train.loss_weights)
    missing = [k for k in task.term_names if k not in lw]
    if missing:
        raise ValueError(f"loss_weights: no weight for the task's terms {missing}")
    return {k: float(lw[k]) for k in task.term_names}


def _check_shared(configs: Sequence[Config]) -> None:
    """All runs of one program must agree on everything that is not traced."""
    base = configs[0]
    for i, c in enumerate(configs[1:], 1):
        diff = [n for n in ("sim", "render", "data", "ode", "model") if getattr(c, n) !=
                getattr(base, n)]
        t0 = dataclasses.replace(base.train, lr=0.1, weight_decay=0.0, clip_norm=1.0, seed=0,
                                 loss_weights=c.train.loss_weights)
        t1 = dataclasses.replace(c.train, lr=0.1, weight_decay=0.0, clip_norm=1.0, seed=0)
        if t0 != t1:
            diff.append("train (other than lr, weight_decay, clip_norm, seed, loss_weights)")
        if diff:
            raise ValueError(f"configs: run {i} differs from run 0 in {diff}, which cannot vary "
                             f"within one vmapped program")


def fresh_state(task: Task, optimizer: optim.Optimizer, configs: Sequence[Config],
                sweep: bool) -> TrainState:
    """The initial state of each run (stacked on a leading [R] axis when `sweep`)."""
    keys = [jax.random.PRNGKey(c.train.seed) for c in configs]
    weights = [_weights(task, c.train) for c in configs]
    hps = [_opt_hparams(c.train) for c in configs]
    init = lambda k, w, hp: engine.init_state(task, optimizer, k, w, **hp)
    if not sweep:
        return jax.jit(init)(keys[0], weights[0], hps[0])
    stack = lambda xs: jax.tree_util.tree_map(lambda *v: jnp.stack(
        [jnp.asarray(a, jnp.float32 if isinstance(a, float) else None) for a in v]), *xs)
    return jax.jit(jax.vmap(init))(jnp.stack(keys), stack(weights), stack(hps))


def _template(task: Task, optimizer: optim.Optimizer, config: Config) -> Any:
    """ShapeDtypeStructs of one run's state (for a checked checkpoint load)."""
    init = lambda k, w, hp: engine.init_state(task, optimizer, k, w, **hp)
    return jax.eval_shape(init, jax.random.PRNGKey(0), _weights(task, config.train),
                          _opt_hparams(config.train))


def _prepare_dirs(run_dirs: Sequence[Path], configs: Sequence[Config], resume: bool
                  ) -> list[bool]:
    """Checks/creates run dirs; returns whether each holds a checkpoint to resume from."""
    have = []
    for d, c in zip(run_dirs, configs, strict=True):
        d.mkdir(parents=True, exist_ok=True)
        exists = ckpt.checkpoint_path(d).exists()
        if exists and not resume:
            raise ValueError(f"run_dir {d} already holds a checkpoint; resume it or choose "
                             f"another directory")
        if exists:
            old = ckpt.read_config(d) if (d / ckpt.CONFIG_FILE).exists() else None
            if old is not None and ckpt.shapes_differ(old, c):
                raise ValueError(f"run_dir {d} holds a run with a different configuration "
                                 f"({', '.join(ckpt.shapes_differ(old, c))}); choose another "
                                 f"directory")
        have.append(exists)
    if any(have) and not all(have):
        raise ValueError(f"run_dirs: only some runs have a checkpoint "
                         f"({[str(d) for d, h in zip(run_dirs, have, strict=True) if h]}); "
                         f"cannot resume a sweep partially")
    return have


def train_task(task: Task, configs: Sequence[Config], run_dirs: Sequence[str | Path], *,
               data: Any = None, eval_data: Any = None,
               stream: Callable[[int], Iterator[Any]] | None = None, sweep: bool = False,
               resume: bool = True, progress: bool = True,
               callback: Callable[[dict[str, Any]], None] | None = None,
               stop: StopFlag | None = None) -> tuple[TrainState, list[RunResult]]:
    """Trains `task` for each config (one run, or a vmapped sweep), resuming where possible.

    Args:
      task: the problem (engine.Task).
      configs: one Config per run; runs of a sweep differ only in TrainConfig.lr, weight_decay,
        clip_norm, seed and loss_weights.
      run_dirs: one directory per run (created; config.json written, checkpoint resumed).
      data: on-device data for task.sample.
      eval_data: held-out data for the periodic evaluation (None: none).
      stream: host batches `stream(step)` when task.sample is None.
      sweep: train the runs as one vmapped program (required when len(configs) > 1).
      resume: continue from existing checkpoints (else an existing checkpoint is an error).
      progress: tqdm bar.
      callback, stop: see engine.fit.

    Returns:
      (final state, one RunResult per run).

    Raises:
      ValueError: configs that cannot share a program, run dirs with another configuration.
    """
    configs = list(configs)
    run_dirs = [Path(d) for d in run_dirs]
    if not configs or len(configs) != len(run_dirs):
        raise ValueError(f"configs / run_dirs: need one directory per config, got "
                         f"{len(configs)} configs and {len(run_dirs)} directories")
    if len(configs) > 1 and not sweep:
        raise ValueError(f"configs: {len(configs)} runs need sweep=True")
    _check_shared(configs)
    tc = configs[0].train
    optimizer = make_optimizer(tc)
    have = _prepare_dirs(run_dirs, configs, resume)
    if all(have):
        template = _template(task, optimizer, configs[0])
        loaded = [ckpt.load_checkpoint(d, template)[0] for d in run_dirs]
        steps = {int(np.asarray(s.step)) for s in loaded}
        if len(steps) != 1:
            raise ValueError(f"run_dirs: the runs' checkpoints are at different steps {steps}")
        state = engine.stack_trees(loaded) if sweep else jax.device_put(loaded[0])
        start = steps.pop()
        for d in run_dirs:
            engine.MetricsLog(d / ckpt.METRICS_FILE).truncate_after(start)
    else:
        state = fresh_state(task, optimizer, configs, sweep)
        for d in run_dirs:
            (d / ckpt.METRICS_FILE).unlink(missing_ok=True)
    for d, c in zip(run_dirs, configs, strict=True):
        ckpt.write_config(d, c)
    by_dir = {d: c for d, c in zip(run_dirs, configs, strict=True)}

    def save(run_dir: Path, host_state: TrainState) -> None:
        status = "finished" if int(host_state.step) >= tc.steps else "running"
        ckpt.save_checkpoint(run_dir, host_state, by_dir[run_dir], status)

    return engine.fit(
        task, optimizer, state, data, run_dirs=run_dirs, total_steps=tc.steps,
        steps_per_call=tc.steps_per_call, checkpoint_every=tc.checkpoint_every,
        eval_every=tc.eval_every, save_checkpoint=save, eval_data=eval_data, stream=stream,
        sweep=sweep, max_streak=MAX_STREAK, progress=progress, callback=callback, stop=stop)


def raise_if_diverged(results: Sequence[RunResult]) -> None:
    """TrainingDiverged with the run's message when a run diverged."""
    bad = [r for r in results if r.status == "diverged"]
    if bad:
        raise TrainingDiverged("; ".join(f"{r.run_dir}: {r.message}" for r in bad))


__all__ = ["MAX_STREAK", "TrainingDiverged", "fresh_state", "make_optimizer",
           "raise_if_diverged", "train_task"]
