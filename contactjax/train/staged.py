"""Staged training (TrainConfig.schedule = "staged", StagedConfig): the autoencoder on frames,
the latent dynamics on cached latents, then a short joint fine-tune on the whole of eq. 20.

    run_dir/                 the model, as a joint run's: config.json, checkpoint.ckpt,
                             best.ckpt and metrics.jsonl of the joint stage (`contactjax.load`)
      stages/autoencoder/    stage 1's run directory (or `ae_dir`, which the main job shares
                             between the residual model and the black box)
      stages/dynamics/       stage 2's run directory

1. **autoencoder**: the encoder, the shared decoder and the contact classifier (on
   stop-gradient latents) on windows of H = 1, eq. 20 without L^d (`losses.autoencoder_terms`).
   Its parameters are {"autoencoder", "dynamics": {"classifier"}}: no vector field, so one
   autoencoder serves both model kinds and every dynamics setting (its config records the
   vector field's settings at their defaults and nothing of the later stages).
2. **dynamics**: the stage-1 encoder's latent of every frame of both pools is cached once
   (`latents.encode_pool`); the vector field of the config's kind and the classifier (from
   stage 1) are fitted on windows of those latents (`losses.latent_terms`: L^d, L^c and the
   resting-object prior), so the ODE's training loop has no CNN and its windows can be long.
3. **joint**: TrainConfig's own training of eq. 20 (steps, lr, DataConfig's windows) from the
   two stages' parameters, with a fresh optimizer; TrainConfig.steps = 0 ends after stage 2.

Stages 1 and 2 hand on the parameters of their lowest weighted held-out loss (best.ckpt:
early stopping on the trainer's held-out pool, which no evaluation split shares).

Every stage is an ordinary run (`trainer.train_task`): progress, held-out evaluation,
checkpoints, and an exact resume, so an interrupted staged run resumes in the stage it stopped
in and ends bitwise equal to an uninterrupted one (the latent cache is a pure function of the
finished stage 1). A later stage's directory records the digest of the checkpoints it started
from (`sources.json`) and refuses to resume from other ones.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._files import atomic_write_text
from contactjax.config import Config, ModelConfig, StagedConfig
from contactjax.data.windows import gather_windows, sample_batch, spread_windows
from contactjax.model import dynamics, losses, model
from contactjax.train import checkpoint as ckpt
from contactjax.train.engine import FitData, Monitor, RunResult
from contactjax.train.latents import (
    LatentPool,
    encode_pool,
    gather_latent_windows,
    sample_latent_windows,
)
from contactjax.train.metrics_log import MetricsLog
from contactjax.train.signals import StopFlag, graceful_signals
from contactjax.train.step import Task, to_host
from contactjax.train.trainer import (
    DataSource,
    TrainResult,
    eval_indices,
    fresh_state,
    load_pools,
    make_optimizer,
    make_pools,
    model_task,
    raise_if_diverged,
    train_task,
)

STAGES = ("autoencoder", "dynamics", "joint")
STAGES_DIR = "stages"
SOURCES_FILE = "sources.json"


# ---------------------------------------------------------------------------- stage configs


def _stage_train(config: Config, steps: int, lr: float, **staged: Any) -> Any:
    """TrainConfig of a stage: steps and lr set, warm-up capped by the stage's steps, and only
    the StagedConfig fields the stage reads (so changing a later stage resumes an earlier)."""
    t = config.train
    return dataclasses.replace(t, steps=steps, lr=lr, warmup_steps=min(t.warmup_steps, steps),
                               staged=StagedConfig(**staged))


# ModelConfig fields of the vector field and of L^d alone: stage 1 records their defaults, so
# that one autoencoder serves every dynamics variant of the same representation.
_DYNAMICS_ONLY = ("kind", "mlp_width", "blackbox_width", "gate_grad", "rollout_target",
                  "rollout_scale")


def autoencoder_config(config: Config) -> Config:
    """The Config of stage 1: windows of H = 1 and ae_batch_size, ae_steps at ae_lr; the
    vector field's settings at their defaults (kind "residual": the stage trains none)."""
    s = config.train.staged
    default = ModelConfig()
    return config.replace(
        model=dataclasses.replace(config.model, **{k: getattr(default, k)
                                                   for k in _DYNAMICS_ONLY}),
        data=dataclasses.replace(config.data, H=1, batch_size=s.ae_batch_size),
        train=_stage_train(config, s.ae_steps, s.ae_lr, ae_steps=s.ae_steps,
                           ae_batch_size=s.ae_batch_size, ae_lr=s.ae_lr,
                           rest_flow_px=s.rest_flow_px))


def dynamics_config(config: Config) -> Config:
    """The Config of stage 2: windows of dyn_H (0: DataConfig.H) and dyn_batch_size, dyn_steps
    at dyn_lr."""
    s = config.train.staged
    H = s.dyn_H or config.data.H
    return config.replace(
        data=dataclasses.replace(config.data, H=H, batch_size=s.dyn_batch_size),
        train=_stage_train(config, s.dyn_steps, s.dyn_lr, **{
            f.name: getattr(s, f.name) for f in dataclasses.fields(StagedConfig)}))


# ---------------------------------------------------------------------------- stage tasks


def _eval_over(terms, gather):
    """eval_terms over (data, traj [E, B], t0 [E, B]): the mean of `terms` over E batches."""
    def eval_terms(params, ev):
        data, traj, t0 = ev
        out = jax.lax.map(lambda idx: terms(params, gather(data, idx[0], idx[1])), (traj, t0))
        return {k: jnp.mean(v) for k, v in out.items()}

    return eval_terms


def autoencoder_task(config: Config) -> Task:
    """Stage 1's Task on `autoencoder_config(...)`: params {"autoencoder", "dynamics":
    {"classifier"}}, terms `losses.AUTOENCODER_TERMS` on windows sampled from a Pool."""
    spec, data = model.ModelSpec.from_config(config), config.data

    def init(key):
        p = model.init_params(key, spec)
        return {"autoencoder": p["autoencoder"],
                "dynamics": {"classifier": p["dynamics"]["classifier"]}}

    flow_px = config.train.staged.rest_flow_px

    def terms(params, batch):
        return losses.autoencoder_terms(params, spec, batch, rest_flow_px=flow_px, stats=True)

    # the encoder's resting-object prior is a term only when it is weighted (a stage trained
    # without it keeps the five terms of eq. 20 without L^d)
    rest = ("rest",) if config.train.loss_weights.rest > 0 else ()
    return Task(init_params=init, loss_terms=terms,
                sample=lambda pool, key: sample_batch(pool, key, data),
                batch_size=data.batch_size, term_names=losses.AUTOENCODER_TERMS + rest,
                eval_terms=_eval_over(terms, lambda p, tr, t0: gather_windows(p, tr, t0, data)),
                aux_names=("latent_std", "contact_acc") + (() if rest else ("rest",)))


def dynamics_task(config: Config, classifier: Any) -> Task:
    """Stage 2's Task on `dynamics_config(...)`: params {"dynamics"} (a fresh vector field of
    the config's kind, the classifier from stage 1), terms `losses.LATENT_TERMS` on windows
    sampled from a LatentPool."""
    spec, data = model.ModelSpec.from_config(config), config.data
    classifier = jax.tree_util.tree_map(jnp.asarray, classifier)

    def init(key):
        return {"dynamics": {**dynamics.init_dynamics(key, spec.model), "classifier": classifier}}

    def terms(params, b):
        return losses.latent_terms(params, spec, b.x, b.u, b.contact, b.rest, b.dt, stats=True)

    return Task(init_params=init, loss_terms=terms,
                sample=lambda lat, key: sample_latent_windows(lat, key, data),
                batch_size=data.batch_size, term_names=losses.LATENT_TERMS,
                eval_terms=_eval_over(terms, lambda lat, tr, t0: gather_latent_windows(
                    lat, tr, t0, data)),
                aux_names=("ode_steps", "ode_error", "contact_acc"))


def latent_eval_indices(lat: LatentPool, config: Config) -> tuple[np.ndarray, np.ndarray]:
    """Stage 2's held-out windows: (traj, t0) [eval_batches, batch_size], spread evenly."""
    E, B = config.train.eval_batches, config.data.batch_size
    traj, t0 = spread_windows(np.asarray(lat.ok), lat.n_frames, config.data, E * B)
    return traj.reshape(E, B), t0.reshape(E, B)


def cache_latents(params: Any, config: Config, pools: tuple[Any, Any]
                  ) -> tuple[LatentPool, LatentPool]:
    """(train, held-out) LatentPools of stage 1's encoder (`latents.encode_pool`)."""
    spec = model.ModelSpec.from_config(config)
    enc = jax.jit(encode_pool, static_argnums=(1, 3, 4))
    flow_px = config.train.staged.rest_flow_px
    return tuple(enc(params, spec, p, config.data, flow_px) for p in pools)


# ---------------------------------------------------------------------------- sources


def file_digest(path: str | Path) -> str:
    """sha256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_sources(run_dir: Path, sources: dict[str, str]) -> None:
    """Records the digests of the checkpoints a stage starts from (a fresh stage), or checks
    them against the recorded ones (a stage with a checkpoint).

    Raises:
      ValueError: the stage was trained from other checkpoints (one line naming the file).
    """
    path = run_dir / SOURCES_FILE
    if ckpt.checkpoint_path(run_dir).exists() and path.exists():
        old = json.loads(path.read_text())
        changed = [k for k in sources if old.get(k) != sources[k]]
        if changed:
            raise ValueError(f"{run_dir}: trained from another {', '.join(changed)} checkpoint "
                             f"than the one there now ({path}); remove {run_dir} to train it "
                             f"again")
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(sources, indent=2, sort_keys=True))


# ---------------------------------------------------------------------------- the driver


@dataclasses.dataclass
class _Stage:
    """How one stage ended: its RunResult, parameters (host), wall seconds in this process, and
    the checkpoint file the parameters are from."""

    result: RunResult
    params: Any
    wall_s: float
    source: Path


def _run_stage(task: Task, config: Config, run_dir: Path, data: FitData, monitor: Monitor,
               data_s: float | None = None, best: bool = False) -> _Stage:
    """Trains one stage; with `best`, a finished stage hands on the parameters of its lowest
    held-out loss (best.ckpt: early stopping on the trainer's held-out pool, which the
    evaluation's simulated splits never share) instead of its last ones."""
    t0 = time.perf_counter()
    state, results = train_task(task, [config], [run_dir], data, monitor=monitor, data_s=data_s)
    raise_if_diverged(results)
    source = ckpt.checkpoint_path(run_dir)
    if best and results[0].status == "finished" and ckpt.checkpoint_path(run_dir, "best").exists():
        source = ckpt.checkpoint_path(run_dir, "best")
        state = ckpt.load_checkpoint(run_dir, to_host(state), "best")[0]
    return _Stage(results[0], to_host(state.params), time.perf_counter() - t0, source)


def _announce(progress: bool, i: int, text: str) -> None:
    if progress:
        print(f"stage {i}/{len(STAGES)}: {text}", flush=True)


def _pools(config: Config, source: DataSource) -> tuple[tuple[Any, Any], float | None]:
    if source.stream:
        raise ValueError("stream: staged training keeps its data on the device (it caches "
                         "every frame's latent); drop --stream")
    if source.pools is not None:
        return source.pools, None
    t0 = time.perf_counter()
    pools = (load_pools(source.data_dir, config) if source.data_dir is not None
             else make_pools(config))
    jax.block_until_ready(pools)
    return pools, time.perf_counter() - t0


def _check_staged(config: Config) -> None:
    if config.train.schedule != "staged":
        raise ValueError(f"config.train.schedule={config.train.schedule!r}; train_staged "
                         f"needs 'staged' (use trainer.train for 'joint')")


def autoencoder_stage(config: Config, ae_dir: str | Path, pools: tuple[Any, Any],
                      monitor: Monitor, data_s: float | None = None) -> _Stage:
    """Stage 1 of `config` into ae_dir (resumed, or reused as it is when finished)."""
    train_pool, eval_pool = pools
    ae_cfg = autoencoder_config(config)
    _announce(monitor.progress, 1, f"autoencoder and contact classifier on frames -> {ae_dir}")
    traj, t0 = eval_indices(eval_pool, ae_cfg)
    return _run_stage(autoencoder_task(ae_cfg), ae_cfg, Path(ae_dir),
                      FitData(train=train_pool, eval=(eval_pool, jnp.asarray(traj),
                                                      jnp.asarray(t0))), monitor, data_s,
                      best=True)


def later_stages(config: Config, run_dir: str | Path, pools: tuple[Any, Any], ae: _Stage,
                 monitor: Monitor, timings: dict[str, float]) -> TrainResult:
    """Stages 2 and 3 of `config` into run_dir from the finished stage 1 `ae`."""
    run_dir = Path(run_dir)
    train_pool, eval_pool = pools
    kind = config.model.kind
    t = time.perf_counter()
    lat_train, lat_eval = jax.block_until_ready(cache_latents(ae.params, config, pools))
    timings["cache latents"] = time.perf_counter() - t
    dyn_cfg, dyn_dir = dynamics_config(config), run_dir / STAGES_DIR / "dynamics"
    ae_digest = file_digest(ae.source)
    check_sources(dyn_dir, {"autoencoder": ae_digest})
    _announce(monitor.progress, 2, f"{kind} latent dynamics on cached latents -> {dyn_dir}")
    traj, t0 = latent_eval_indices(lat_eval, dyn_cfg)
    dyn = _run_stage(dynamics_task(dyn_cfg, ae.params["dynamics"]["classifier"]), dyn_cfg,
                     dyn_dir, FitData(train=lat_train, eval=(lat_eval, jnp.asarray(traj),
                                                             jnp.asarray(t0))), monitor,
                     best=True)
    timings["dynamics"] = dyn.wall_s
    if dyn.result.status != "finished":
        return TrainResult([dyn.result], [dyn.params])

    params = {"autoencoder": ae.params["autoencoder"], "dynamics": dyn.params["dynamics"]}
    check_sources(run_dir, {"autoencoder": ae_digest, "dynamics": file_digest(dyn.source)})
    t = time.perf_counter()
    task = dataclasses.replace(model_task(config), init_params=lambda key: params)
    traj, t0 = eval_indices(eval_pool, config)
    data = FitData(train=train_pool, eval=(eval_pool, jnp.asarray(traj), jnp.asarray(t0)))
    if config.train.steps == 0:
        _announce(monitor.progress, 3, f"no joint fine-tune of {kind} (train.steps=0) -> "
                                       f"{run_dir}")
        result = _save_unrefined(task, config, run_dir, params, data)
        timings["joint"] = time.perf_counter() - t
        return TrainResult([result], [params])
    _announce(monitor.progress, 3, f"joint fine-tune of {kind} on eq. 20 "
                                   f"({config.train.steps} steps) -> {run_dir}")
    joint = _run_stage(task, config, run_dir, data, monitor)
    timings["joint"] = joint.wall_s
    return TrainResult([joint.result], [joint.params])


def train_staged(config: Config, run_dir: str | Path, *, pools: tuple[Any, Any] | None = None,
                 data_dir: str | Path | None = None, ae_dir: str | Path | None = None,
                 progress: bool = True, stop: StopFlag | None = None,
                 timings: dict[str, float] | None = None) -> TrainResult:
    """Trains the model of `config` in StagedConfig's three stages into `run_dir`, resuming
    each stage where a previous process left it.

    Args:
      config: the run; its TrainConfig.schedule must be "staged".
      run_dir: the model's directory (layout in the module docstring).
      pools, data_dir: the data (`trainer.DataSource`; default: simulate the pools).
      ae_dir: stage 1's run directory (default run_dir/stages/autoencoder); a finished one is
        reused as it is.
      progress: progress bars and a line per stage; stop: a StopFlag (SIGINT/SIGTERM).
      timings: filled with each stage's seconds in this process ("autoencoder", "cache
        latents", "dynamics", "joint").

    Returns:
      TrainResult: the run's result is the last stage reached ("interrupted" if a stop came
      before the end, "finished" otherwise) and its parameters.

    Raises:
      TrainingDiverged: a stage's loss stayed non-finite (its last good checkpoint is kept).
      ValueError: a config that is not staged, streamed data, a stage directory holding a run
        of another configuration or trained from other checkpoints.
    """
    _check_staged(config)
    run_dir = Path(run_dir)
    ae_dir = Path(ae_dir) if ae_dir is not None else run_dir / STAGES_DIR / "autoencoder"
    timings = {} if timings is None else timings
    monitor = Monitor(progress=progress, stop=stop if stop is not None else StopFlag())
    pools, data_s = _pools(config, DataSource(pools=pools, data_dir=data_dir))
    ae = autoencoder_stage(config, ae_dir, pools, monitor, data_s)
    timings["autoencoder"] = ae.wall_s
    if ae.result.status != "finished":
        return TrainResult([ae.result], [ae.params])
    return later_stages(config, run_dir, pools, ae, monitor, timings)


def train_kinds(configs: Sequence[Config], run_dirs: Sequence[str | Path], ae_dir: str | Path,
                pools: tuple[Any, Any], *, progress: bool = True, stop: StopFlag | None = None,
                timings: Sequence[dict[str, float]] | None = None,
                parallel: bool = True) -> list[TrainResult]:
    """Staged training of several configs (the main job's two model kinds) on one stage 1: the
    autoencoder of configs[0] (all must give the same `autoencoder_config`), then each
    config's stages 2 and 3, in one thread each when `parallel`.

    XLA:CPU runs two of these small programs side by side faster than one after the other
    (benchmarks/RESULTS.md); the runs are independent, so each ends as it would alone. A stop
    request (SIGINT/SIGTERM, routed to `stop` here) ends every run at its next checkpoint.

    Returns:
      one TrainResult per config, in order; a stop during stage 1 gives its result to each.

    Raises:
      ValueError: configs that are not staged or disagree on stage 1; TrainingDiverged or any
        other error of a run (raised after every thread has ended).
    """
    for c in configs:
        _check_staged(c)
        if autoencoder_config(c) != autoencoder_config(configs[0]):
            raise ValueError("configs: they differ in the autoencoder stage, which they share")
    stop = stop if stop is not None else StopFlag()
    timings = [{} for _ in configs] if timings is None else timings
    first = Monitor(progress=progress, stop=stop)
    ae = autoencoder_stage(configs[0], ae_dir, pools, first)
    timings[0]["autoencoder"] = ae.wall_s
    if ae.result.status != "finished":
        return [TrainResult([ae.result], [ae.params]) for _ in configs]

    def one(i: int) -> TrainResult:
        mon = Monitor(progress=progress, stop=stop, desc=configs[i].model.kind,
                      position=i if parallel else None)
        return later_stages(configs[i], run_dirs[i], pools, ae, mon, timings[i])

    if not parallel or len(configs) == 1:
        return [one(i) for i in range(len(configs))]
    out: list[Any] = [None] * len(configs)

    def worker(i: int) -> None:
        try:
            out[i] = one(i)
        except BaseException as e:  # noqa: BLE001 - re-raised in the calling thread
            out[i] = e

    threads = [threading.Thread(target=worker, args=(i,), name=f"staged-{configs[i].model.kind}")
               for i in range(len(configs))]
    with graceful_signals(stop):  # the workers' own loops cannot install handlers
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    for r in out:
        if isinstance(r, BaseException):
            raise r
    return out


def _save_unrefined(task: Task, config: Config, run_dir: Path, params: Any,
                    data: FitData) -> RunResult:
    """The stages' parameters as the model (no joint stage): a finished checkpoint at step 0,
    and one held-out evaluation of eq. 20 in metrics.jsonl for the reports."""
    state = fresh_state(task, make_optimizer(dataclasses.replace(config.train, steps=1)),
                        [config], False)
    ckpt.write_config(run_dir, config)
    ckpt.save_checkpoint(run_dir, state, config, "finished")
    log = MetricsLog(run_dir / ckpt.METRICS_FILE)
    log.truncate_after(-1)
    terms = to_host(jax.jit(task.eval_terms)(state.params, data.eval))
    lw = config.train.loss_weights
    rec = {k: float(v) for k, v in terms.items()}
    rec["loss"] = sum(getattr(lw, k) * rec[k] for k in losses.TERM_NAMES)
    log.write({"kind": "eval", "step": 0, **rec})
    return RunResult(run_dir, "finished", 0, "the stages' parameters, no joint fine-tune", 0)


__all__ = ["STAGES", "autoencoder_config", "autoencoder_stage", "autoencoder_task",
           "cache_latents", "check_sources", "dynamics_config", "dynamics_task", "file_digest",
           "latent_eval_indices", "later_stages", "train_kinds", "train_staged"]
