"""Training: configs -> optimizer and state, resume from the run directory, the fused loop.

`train_task` drives any `step.Task` for one run or a sweep of runs (same code path);
`train` / `train_sweep` (further below) build the Task of the real model from a `Config`.

Resume: when run_dir already holds a checkpoint of a run with the same configuration (the step
count, the eval/checkpoint cadence and the held-out set's size may differ:
`checkpoint.RESUME_FREE`), training continues from it; metrics lines
past the checkpoint's step are dropped from metrics.jsonl so the log reads as one run. Data for
step s are drawn with fold_in(key, s), so a resumed run repeats exactly what an uninterrupted run
does from that step (bitwise on CPU).

Best state: every evaluation whose weighted held-out loss beats the run's best so far writes the
state to best.ckpt (`contactjax.load(run_dir, "best")`), because a term that over-fits can make
the last state worse on held-out data than an earlier one.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from contactjax.config import Config, TrainConfig
from contactjax.data import device as data_device
from contactjax.data.shards import open_dataset
from contactjax.data.windows import gather_windows, sample_batch, spread_windows
from contactjax.model import losses, model
from contactjax.nn import optim
from contactjax.train import checkpoint as ckpt
from contactjax.train.engine import (
    Cadence,
    FitData,
    Monitor,
    Outputs,
    Placement,
    RunResult,
    fit,
)
from contactjax.train.metrics_log import MetricsLog
from contactjax.train.signals import StopFlag
from contactjax.train.step import Task, TrainState, index_run, init_state, stack_trees, to_host
from contactjax.train.sweep import run_name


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
                             f"within one sweep program")


def fresh_state(task: Task, optimizer: optim.Optimizer, configs: Sequence[Config],
                sweep: bool) -> TrainState:
    """The initial state of each run (stacked on a leading [R] axis when `sweep`)."""
    keys = [jax.random.PRNGKey(c.train.seed) for c in configs]
    weights = [_weights(task, c.train) for c in configs]
    hps = [_opt_hparams(c.train) for c in configs]
    init = lambda k, w, hp: init_state(task, optimizer, k, w, **hp)
    if not sweep:
        return jax.jit(init)(keys[0], weights[0], hps[0])
    stack = lambda xs: jax.tree_util.tree_map(lambda *v: jnp.stack(
        [jnp.asarray(a, jnp.float32 if isinstance(a, float) else None) for a in v]), *xs)
    return jax.jit(jax.vmap(init))(jnp.stack(keys), stack(weights), stack(hps))


def _template(task: Task, optimizer: optim.Optimizer, config: Config) -> Any:
    """ShapeDtypeStructs of one run's state (for a checked checkpoint load)."""
    init = lambda k, w, hp: init_state(task, optimizer, k, w, **hp)
    return jax.eval_shape(init, jax.random.PRNGKey(0), _weights(task, config.train),
                          _opt_hparams(config.train))


def _prepare_dirs(run_dirs: Sequence[Path], configs: Sequence[Config], resume: bool
                  ) -> tuple[list[bool], list[dict[str, list[Any]]]]:
    """Checks/creates run dirs; returns whether each holds a checkpoint to resume from, and
    each resumed run's held-out set changes (`checkpoint.heldout_changes`, {} if none)."""
    have, changes = [], []
    for d, c in zip(run_dirs, configs, strict=True):
        d.mkdir(parents=True, exist_ok=True)
        exists = ckpt.checkpoint_path(d).exists()
        if exists and not resume:
            raise ValueError(f"run_dir {d} already holds a checkpoint; resume it or choose "
                             f"another directory")
        old = (ckpt.read_config(d) if exists and (d / ckpt.CONFIG_FILE).exists() else None)
        if old is not None and ckpt.shapes_differ(old, c):
            raise ValueError(f"run_dir {d} holds a run with a different configuration "
                             f"({', '.join(ckpt.shapes_differ(old, c))}); choose another "
                             f"directory")
        have.append(exists)
        changes.append({} if old is None else ckpt.heldout_changes(old, c))
    if any(have) and not all(have):
        raise ValueError(f"run_dirs: only some runs have a checkpoint "
                         f"({[str(d) for d, h in zip(run_dirs, have, strict=True) if h]}); "
                         f"cannot resume a sweep partially")
    return have, changes


def _resume_or_start(task: Task, optimizer: optim.Optimizer, configs: Sequence[Config],
                     run_dirs: Sequence[Path], have: Sequence[bool], sweep: bool
                     ) -> tuple[TrainState, int, list[float] | None]:
    """(state, its step, each run's best held-out loss to beat or None): the checkpoints of
    `run_dirs` when they all have one, else a fresh start (their old metrics removed)."""
    if all(have):
        template = _template(task, optimizer, configs[0])
        loaded = [ckpt.load_checkpoint(d, template)[0] for d in run_dirs]
        steps = {int(np.asarray(s.step)) for s in loaded}
        if len(steps) != 1:
            raise ValueError(f"run_dirs: the runs' checkpoints are at different steps {steps}")
        start = steps.pop()
        for d in run_dirs:
            MetricsLog(d / ckpt.METRICS_FILE).truncate_after(start)
        best = [ckpt.best_loss_to_beat(d, start, c)
                for d, c in zip(run_dirs, configs, strict=True)]
        return (stack_trees(loaded) if sweep else jax.device_put(loaded[0])), start, best
    for d in run_dirs:
        (d / ckpt.METRICS_FILE).unlink(missing_ok=True)
        ckpt.checkpoint_path(d, "best").unlink(missing_ok=True)  # another run's best
    return fresh_state(task, optimizer, configs, sweep), 0, None


def train_task(task: Task, configs: Sequence[Config], run_dirs: Sequence[str | Path],
               data: FitData = FitData(), *, sweep: bool = False, resume: bool = True,
               placement: Placement = Placement(), monitor: Monitor = Monitor(),
               data_s: float | None = None) -> tuple[TrainState, list[RunResult]]:
    """Trains `task` for each config (one run, or a sweep in one program), resuming where
    possible.

    Args:
      task: the problem (step.Task).
      configs: one Config per run; runs of a sweep differ only in TrainConfig.lr, weight_decay,
        clip_norm, seed and loss_weights.
      run_dirs: one directory per run (created; config.json written, checkpoint resumed).
      data: the on-device data for task.sample, the held-out data, or the host stream.
      sweep: train the runs as one program (required when len(configs) > 1).
      resume: continue from existing checkpoints (else an existing checkpoint is an error).
      placement, monitor: see engine.fit (mesh default: all devices).
      data_s: seconds this process spent making the data (simulating or reading it), logged
        as a "data" event so `contactjax.train.curves` counts it in the wall time.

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
    have, changes = _prepare_dirs(run_dirs, configs, resume)
    state, start, best = _resume_or_start(task, optimizer, configs, run_dirs, have, sweep)
    for d, c, changed in zip(run_dirs, configs, changes, strict=True):
        ckpt.write_config(d, c)
        log = MetricsLog(d / ckpt.METRICS_FILE)
        if changed:  # later evaluations measure another set: curves reads them apart
            log.event(start, "heldout_changed", changes=changed)
        if data_s is not None:
            log.event(start, "data", data_s=float(data_s))
    by_dir = {d: c for d, c in zip(run_dirs, configs, strict=True)}

    def save(run_dir: Path, host_state: TrainState, eval_loss: float | None = None) -> None:
        status = "finished" if int(host_state.step) >= tc.steps else "running"
        ckpt.save_checkpoint(run_dir, host_state, by_dir[run_dir], status, eval_loss=eval_loss)

    outputs = Outputs(run_dirs=tuple(run_dirs), save_checkpoint=save, save_best=save,
                      best_loss=None if best is None else tuple(best))
    cadence = Cadence(total_steps=tc.steps, steps_per_call=tc.steps_per_call,
                      checkpoint_every=tc.checkpoint_every, eval_every=tc.eval_every,
                      max_streak=tc.nan_patience)
    return fit(task, optimizer, state, data, outputs, cadence, sweep=sweep, placement=placement,
               monitor=monitor)


def raise_if_diverged(results: Sequence[RunResult]) -> None:
    """TrainingDiverged with the run's message when a run diverged."""
    bad = [r for r in results if r.status == "diverged"]
    if bad:
        raise TrainingDiverged("; ".join(f"{r.run_dir}: {r.message}" for r in bad))


# ---------------------------------------------------------------------------- the real model

AUX_NAMES = ("ode_steps", "ode_error", "latent_std", "contact_acc")


def model_task(config: Config, *, streamed: bool = False) -> Task:
    """The Task of the model of `config`: eq. 20's six terms on Batches of `config.data`.

    Training batches are sampled on device from a `Pool` (`sample_batch`, keyed by step), or,
    with `streamed`, come from the host. Evaluation data is `(pool, traj, t0)` with index arrays
    [E, B] (see `eval_indices`): windows are gathered inside the jitted evaluation, so only the
    compact pool sits in memory.
    """
    spec = model.ModelSpec.from_config(config)
    data_cfg = config.data

    def init(key):
        return model.init_params(key, spec)

    def terms(params, batch):
        return losses.loss_terms(params, spec, batch, stats=True)

    def sample(pool, key):
        return sample_batch(pool, key, data_cfg)

    def eval_terms(params, ev):
        pool, traj, t0 = ev

        def one(idx):
            return terms(params, gather_windows(pool, idx[0], idx[1], data_cfg))

        out = jax.lax.map(one, (traj, t0))
        return {k: jnp.mean(v) for k, v in out.items()}

    return Task(init_params=init, loss_terms=terms, sample=None if streamed else sample,
                batch_size=data_cfg.batch_size, term_names=losses.TERM_NAMES,
                eval_terms=eval_terms, aux_names=AUX_NAMES)


def eval_indices(pool: Any, config: Config, n_batches: int | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The held-out set of the periodic evaluation: (traj, t0), each [E, B] int32, evenly
    spread over every valid window of the pool's usable trajectories (`spread_windows`).

    Raises:
      ValueError: if the pool has no usable trajectory.
    """
    E = config.train.eval_batches if n_batches is None else n_batches
    B = config.data.batch_size
    traj, t0 = spread_windows(np.asarray(pool.ok), int(pool.mask_m.shape[1]), config.data, E * B)
    return traj.reshape(E, B), t0.reshape(E, B)


def make_pools(config: Config) -> tuple[Any, Any]:
    """(train_pool, eval_pool) simulated and rendered on the default device.

    The dataset key is jax.random.key(DataConfig.seed), as on disk (`data.device.make_pools`).

    Raises:
      ValueError: if DataConfig.eval_traj is 0 or no trajectory is usable.
    """
    if config.data.eval_traj == 0:
        raise ValueError("DataConfig.eval_traj=0: training needs held-out trajectories")
    train_pool, eval_pool = data_device.make_pools(jax.random.key(config.data.seed), config)
    data_device.check_pool(train_pool)
    data_device.check_pool(eval_pool)
    return train_pool, eval_pool


def load_pools(data_dir: str | Path, config: Config) -> tuple[Any, Any]:
    """(train_pool, eval_pool) read from a dataset on disk (verified) and put on device."""
    pools = tuple(jax.device_put(open_dataset(data_dir, config, split).to_pool())
                  for split in ("train", "eval"))
    for p in pools:
        data_device.check_pool(p)
    return pools


def disk_stream(data_dir: str | Path, config: Config) -> Callable[[int], Iterator[Any]]:
    """`stream(step)`: the dataset's shuffled batches from `step` on (endless epochs).

    Deterministic in TrainConfig.seed, so a resumed run reads the same batches (the first
    `step` batches are generated and dropped: exact, at some host cost).
    """
    ds = open_dataset(data_dir, config, "train")

    def stream(step: int) -> Iterator[Any]:
        return itertools.islice(ds.batches(config.train.seed, epochs=None), step, None)

    return stream


@dataclasses.dataclass
class TrainResult:
    """What `train` / `train_sweep` return.

    Fields:
      results: one RunResult per run (run_dir, status, step, message, checkpoint_step).
      params: the final parameters of each run (host numpy pytrees).
    """

    results: list[RunResult]
    params: list[Any]


@dataclasses.dataclass(frozen=True)
class DataSource:
    """Where a training's data come from (at most one of pools and data_dir).

    Fields:
      pools: (train_pool, eval_pool) already on the device (the main job shares them).
      data_dir: a dataset written by `generate_dataset` with this config (verified).
      stream: with data_dir, stream host batches instead of loading the split into device
        memory (for datasets larger than the device).
      Neither pools nor data_dir: simulate and render the pools (`make_pools`).
    """

    pools: tuple[Any, Any] | None = None
    data_dir: str | Path | None = None
    stream: bool = False

    def __post_init__(self):
        if self.stream and self.data_dir is None:
            raise ValueError("stream=True needs data_dir (a dataset on disk)")
        if self.pools is not None and self.data_dir is not None:
            raise ValueError("pools and data_dir: give one data source, not both")


def train(config: Config, run_dir: str | Path, *, pools: tuple[Any, Any] | None = None,
          data_dir: str | Path | None = None, stream: bool = False, resume: bool = True,
          progress: bool = True, stop: StopFlag | None = None) -> TrainResult:
    """Trains the model of `config` into `run_dir` (config.json, checkpoint.ckpt, best.ckpt,
    metrics.jsonl).

    Args:
      config: the run (ModelConfig.kind picks the residual model or the black box).
      run_dir: output directory; an existing checkpoint of the same config is resumed.
      pools, data_dir, stream: the data (`DataSource`); default: simulate them.
      resume: see `train_task`.
      progress: show a progress bar; stop: a StopFlag (SIGINT/SIGTERM are routed to it).

    Returns:
      TrainResult; its run's status is "finished" or "interrupted" (by SIGINT/SIGTERM, with a
      checkpoint written).

    Raises:
      TrainingDiverged: the loss stayed non-finite for TrainConfig.nan_patience steps; the
        last good checkpoint is kept in run_dir.
      ValueError: bad arguments, or run_dir holds a run with another configuration.
    """
    return _train_runs([config], [Path(run_dir)], False,
                       DataSource(pools=pools, data_dir=data_dir, stream=stream), resume,
                       Monitor(progress=progress, stop=stop))


def train_sweep(configs: Sequence[Config], run_dir: str | Path, *,
                pools: tuple[Any, Any] | None = None, data_dir: str | Path | None = None,
                stream: bool = False, resume: bool = True, progress: bool = True,
                stop: StopFlag | None = None) -> TrainResult:
    """Trains the runs of a sweep (see `sweep.sweep_configs`) as one program.

    Run i goes to run_dir/run_{i:03d}/ (its own config.json, checkpoint.ckpt, metrics.jsonl).
    A run that diverges is stopped (its last good checkpoint kept) while the others go on; its
    RunResult says so. With streamed disk data every run sees the same batch order. The other
    arguments are `train`'s.

    Raises:
      ValueError: runs that differ in a setting that cannot vary under vmap.
    """
    dirs = [Path(run_dir) / run_name(i) for i in range(len(configs))]
    return _train_runs(list(configs), dirs, True,
                       DataSource(pools=pools, data_dir=data_dir, stream=stream), resume,
                       Monitor(progress=progress, stop=stop))


def _fit_data(config: Config, source: DataSource) -> tuple[FitData, float | None]:
    """The fit's data (held-out windows gathered in the evaluation program) and the seconds
    spent making them here (None for pools the caller passed in)."""
    t0 = time.perf_counter()
    if source.stream:
        eval_pool = jax.device_put(open_dataset(source.data_dir, config, "eval").to_pool())
        train_pool, stream = None, disk_stream(source.data_dir, config)
    else:
        pools = source.pools
        if pools is None:
            pools = (load_pools(source.data_dir, config) if source.data_dir is not None
                     else make_pools(config))
        (train_pool, eval_pool), stream = pools, None
    data_s = None
    if source.pools is None:
        jax.block_until_ready((train_pool, eval_pool))
        data_s = time.perf_counter() - t0
    traj, t0s = eval_indices(eval_pool, config)
    return FitData(train=train_pool, eval=(eval_pool, jnp.asarray(traj), jnp.asarray(t0s)),
                   stream=stream), data_s


def _train_runs(configs: list[Config], dirs: list[Path], sweep: bool, source: DataSource,
                resume: bool, monitor: Monitor) -> TrainResult:
    data, data_s = _fit_data(configs[0], source)
    task = model_task(configs[0], streamed=source.stream)
    state, results = train_task(task, configs, dirs, data, sweep=sweep, resume=resume,
                                monitor=monitor, data_s=data_s)
    if not sweep:
        raise_if_diverged(results)
    host = to_host(state.params)
    params = [index_run(host, i) for i in range(len(dirs))] if sweep else [host]
    return TrainResult(results=results, params=params)


__all__ = ["AUX_NAMES", "DataSource", "TrainResult", "TrainingDiverged", "disk_stream",
           "eval_indices", "fresh_state", "load_pools", "make_optimizer", "make_pools",
           "model_task", "raise_if_diverged", "train", "train_sweep", "train_task"]
