"""The training engine: a pure train step, fused calls, and the host loop around them.

The training program is a pure function of (state, hyper-parameters, data): step s draws its
windows with the key `fold_in(state.key, s)`, so the result of a run does not depend on where it
was interrupted and resumed (on CPU a killed-and-resumed run ends bitwise equal to an
uninterrupted one; tests/train checks it). `steps_per_call` steps are fused into one jitted
`lax.scan` whose input state is donated; the host sees one metrics record per call.

Failure is data inside the program: a step whose loss, gradient norm or updated parameters are
not finite is *skipped* (parameters and optimizer state kept, `skipped` and `streak` counted).
The host stops the run when `streak` reaches `max_streak` consecutive skipped steps and never
writes a checkpoint after that, so the last checkpoint on disk is the last good state.

This module knows nothing about the model: a `Task` gives the parameter init, the unweighted loss
terms, the batch sampler and the evaluation; the optimizer is `contactjax.nn.optim`'s.
`contactjax.train.trainer` builds both for the real model.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from contactjax import parallel
from contactjax._files import atomic_write_text
from contactjax._types import Array, PRNGKey, PyTree

# ---------------------------------------------------------------------------- pytrees


class TrainState(NamedTuple):
    """Everything a run needs to continue; a pytree (leading [R] axis in a sweep).

    Fields:
      params: the model parameters (nested dicts).
      opt_state: the optimizer state (`contactjax.nn.optim.AdamState`; it holds the traced
        optimizer hyper-parameters lr, weight_decay, clip_norm, ...).
      weights: {term name: [] float32}, the traced loss weights of the total (equation 20).
      step: [] int32, steps taken (skipped ones included).
      key: [2] uint32, the run's data key; step s samples with fold_in(key, s).
      skipped: [] int32, steps skipped so far (non-finite loss, gradient or update).
      streak: [] int32, consecutive skipped steps up to now.
    """

    params: PyTree
    opt_state: PyTree
    weights: dict[str, Array]
    step: Array
    key: Array
    skipped: Array
    streak: Array


@dataclasses.dataclass(frozen=True, eq=False)
class Task:
    """What to train, as pure functions (compared by identity: one jitted program per Task).

    Fields:
      init_params: key -> params.
      loss_terms: (params, batch) -> {name: [] float32}, the *unweighted* loss terms; the total
        is sum(weights[name] * term) over `term_names`.
      sample: (data, key) -> batch, pure, for on-device data; None when batches are streamed
        from the host (then each call receives a stacked [steps_per_call, ...] batch pytree).
      batch_size: windows per batch (for throughput).
      term_names: the loss terms, in the order they are logged.
      eval_terms: (params, eval_data) -> {name: [] float32}; default: mean of `loss_terms` over
        the leading axis of eval_data (a stacked batch [E, ...]).
      aux_names: diagnostics that `loss_terms` also returns (logged, not in the total).
    """

    init_params: Callable[[PRNGKey], PyTree]
    loss_terms: Callable[[PyTree, Any], dict[str, Array]]
    sample: Callable[[Any, PRNGKey], Any] | None
    batch_size: int
    term_names: tuple[str, ...]
    eval_terms: Callable[[PyTree, Any], dict[str, Array]] | None = None
    aux_names: tuple[str, ...] = ()


def init_state(task: Task, optimizer: Any, key: PRNGKey, weights: dict[str, float],
               **opt_hparams: Any) -> TrainState:
    """A fresh state: params from split(key)[0], data key split(key)[1].

    Args:
      task: the problem.
      optimizer: a `contactjax.nn.optim.Optimizer` (init(params, **hparams), update).
      key: the run's key.
      weights: {term: weight} for every name of task.term_names.
      **opt_hparams: optimizer hyper-parameter overrides (lr, weight_decay, clip_norm, ...);
        may be traced (a sweep vmaps this function).
    Raises:
      ValueError: if `weights` does not name exactly task.term_names.
    """
    if set(weights) != set(task.term_names):
        raise ValueError(f"weights: expected the terms {sorted(task.term_names)}, "
                         f"got {sorted(weights)}")
    k_init, k_data = jax.random.split(key)
    params = task.init_params(k_init)
    return TrainState(params=params, opt_state=optimizer.init(params, **opt_hparams),
                      weights={k: jnp.asarray(weights[k], jnp.float32) for k in task.term_names},
                      step=jnp.zeros((), jnp.int32), key=k_data,
                      skipped=jnp.zeros((), jnp.int32), streak=jnp.zeros((), jnp.int32))


def tree_all_finite(tree: PyTree) -> Array:
    """[] bool: every element of every floating leaf is finite."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)
              if jnp.issubdtype(jnp.asarray(x).dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


# ---------------------------------------------------------------------------- the program


def _weighted_total(terms: dict[str, Array], weights: dict[str, Array],
                    names: Sequence[str]) -> Array:
    return sum(weights[k] * terms[k] for k in names)


def _train_step(task: Task, optimizer: Any, state: TrainState, data: Any, batch: Any,
                total_steps: Array, mesh: Any = None) -> tuple[TrainState, dict[str, Array]]:
    """One optimisation step; a no-op (state unchanged, metrics inactive) once
    state.step >= total_steps.

    The step is always computed and discarded when inactive (only the last call of a run has
    inactive steps): a `lax.cond` around it made the whole step ~8x slower on XLA:CPU.
    With a `mesh`, the batch's window axis is sharded over its data axis (data parallelism:
    parameters replicated, XLA all-reduces the gradients).
    """
    names = task.term_names
    b = batch if task.sample is None else task.sample(
        data, jax.random.fold_in(state.key, state.step))
    if mesh is not None:
        b = parallel.constrain_batch(b, mesh)

    def objective(params):
        terms = task.loss_terms(params, b)
        return _weighted_total(terms, state.weights, names), terms

    (total, terms), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
    new_params, new_opt, info = optimizer.update(grads, state.opt_state, state.params)
    active = state.step < total_steps
    # The optimizer skips non-finite gradients itself; this also catches a non-finite loss
    # with finite gradients and a non-finite update, and keeps the counters in one place.
    ok = (jnp.isfinite(total) & jnp.isfinite(info.grad_norm) & ~info.skipped
          & tree_all_finite(new_params))
    take = ok & active
    keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(take, a, b), new, old)
    bad = (active & ~ok).astype(jnp.int32)
    new_state = state._replace(
        params=keep(new_params, state.params), opt_state=keep(new_opt, state.opt_state),
        step=state.step + active.astype(jnp.int32), skipped=state.skipped + bad,
        streak=jnp.where(active, jnp.where(ok, 0, state.streak + 1), state.streak
                         ).astype(jnp.int32))
    m = {k: terms[k].astype(jnp.float32) for k in (*names, *task.aux_names)}
    m.update(loss=total.astype(jnp.float32), grad_norm=info.grad_norm.astype(jnp.float32),
             lr=info.lr.astype(jnp.float32), ok=take, active=active)
    return new_state, m


def _reduce_call(ms: dict[str, Array], names: Sequence[str]) -> dict[str, Array]:
    """Per-call metrics from per-step ones [n]: means over good steps, counts, last lr.

    `names`: the per-step values averaged (loss terms and diagnostics).
    """
    ok = ms["ok"].astype(jnp.float32)
    n_ok = jnp.sum(ok)
    out = {}
    for k in (*names, "loss", "grad_norm"):
        # Mean over the steps that were taken; NaN when every step of the call was skipped.
        v = jnp.where(ms["ok"], ms[k], 0.0)
        out[k] = jnp.where(n_ok > 0, jnp.sum(v) / jnp.maximum(n_ok, 1.0), jnp.nan)
    active = ms["active"]
    n_active = jnp.sum(active.astype(jnp.int32))
    last = jnp.maximum(n_active - 1, 0)
    out["lr"] = ms["lr"][last]
    out["steps"] = n_active
    out["n_ok"] = n_ok.astype(jnp.int32)
    out["skipped"] = jnp.sum((active & ~ms["ok"]).astype(jnp.int32))
    return out


def _combine_host(parts: list[dict[str, Any]], names: Sequence[str]) -> dict[str, Any]:
    """Merges the reduced metrics of consecutive programs (numpy; any leading run axis)."""
    if len(parts) == 1:
        return parts[0]
    n_ok = np.stack([np.asarray(p["n_ok"]) for p in parts])  # [P, ...]
    total_ok = n_ok.sum(0)
    out: dict[str, Any] = {}
    for k in (*names, "loss", "grad_norm"):
        v = np.stack([np.where(np.asarray(p["n_ok"]) > 0, np.asarray(p[k]), 0.0)
                      for p in parts])
        with np.errstate(invalid="ignore", divide="ignore"):
            out[k] = np.where(total_ok > 0, (v * n_ok).sum(0) / np.maximum(total_ok, 1),
                              np.nan).astype(np.float32)
    steps = np.stack([np.asarray(p["steps"]) for p in parts])
    lrs = np.stack([np.asarray(p["lr"]) for p in parts])
    # lr of the last program that took a step
    last = np.where(steps > 0, np.arange(len(parts)).reshape((-1,) + (1,) * (steps.ndim - 1)),
                    -1).max(0)
    out["lr"] = np.take_along_axis(lrs, np.maximum(last, 0)[None], 0)[0]
    out["steps"] = steps.sum(0)
    out["n_ok"] = total_ok
    out["skipped"] = np.stack([np.asarray(p["skipped"]) for p in parts]).sum(0)
    return out


def make_call(task: Task, optimizer: Any, n_steps: int, mesh: Any = None) -> Callable:
    """The un-jitted call (state, data, xs, total_steps) -> (state, reduced metrics).

    `n_steps` steps are fused with `lax.scan` (n_steps == 1: a plain step, no loop); `xs` is
    None for on-device sampling, else a stacked batch [n_steps, ...]. Steps at or beyond
    `total_steps` are no-ops, so one compiled program serves every call, the last one included.
    `mesh`: a `parallel.make_mesh` mesh whose data axis shards each batch (None: no sharding).
    """
    names = (*task.term_names, *task.aux_names)

    def call(state, data, xs, total_steps):
        if n_steps == 1:
            x = None if xs is None else jax.tree_util.tree_map(lambda a: a[0], xs)
            state, m = _train_step(task, optimizer, state, data, x, total_steps, mesh)
            return state, _reduce_call(jax.tree_util.tree_map(lambda a: a[None], m), names)

        def body(s, x):
            return _train_step(task, optimizer, s, data, x, total_steps, mesh)

        state, ms = jax.lax.scan(body, state, xs, length=n_steps)
        return state, _reduce_call(ms, names)

    return call


def fuse_default() -> bool:
    """Whether to fuse steps_per_call steps into one lax.scan on this backend.

    On XLA:CPU (jax 0.10) a train step inside a rolled while loop ran ~14x slower than the same
    step on its own (measured with the quick preset's model at 32x32, see benchmarks/
    bench_train.py), so on CPU each program is one step and the host loops; on accelerators the
    scan saves the per-step dispatch.
    """
    return jax.default_backend() != "cpu"


def vmap_runs(fn: Callable) -> Callable:
    """fn(one run's state, *shared) -> the same over a stacked [R] state, vmapped; the run axis
    is sharded over the mesh's run axis (`spmd_axis_name`)."""
    def lifted(states, *shared):
        return jax.vmap(lambda st: fn(st, *shared), spmd_axis_name=parallel.RUN)(states)

    return lifted


def loop_runs(fn: Callable, n_runs: int) -> Callable:
    """fn(one run's state, *shared) -> the same over a stacked [R] state, run after run.

    `fn` is one compiled single-run program, called R times (no recompilation: the runs share
    shapes, their hyper-parameters are traced values in the state); outputs are restacked.
    vmapping a convolution over per-run weights makes it a grouped convolution, which the GPU
    runs far slower: three vmapped runs of the experiment's model took 365 ms per step on an
    H200 against 35 ms for one run; on a 2-core CPU two vmapped runs of the quick preset's
    model took 2.2 s per step against 0.31 s for one (benchmarks/RESULTS.md).
    """
    def lifted(states, *shared):
        return stack_trees([fn(index_run(states, i), *shared) for i in range(n_runs)])

    return lifted


def make_eval(task: Task) -> Callable:
    """The un-jitted evaluation (params, eval_data) -> {term: [] float32, "loss" excluded}."""
    if task.eval_terms is not None:
        return task.eval_terms

    def evaluate(params, eval_data):
        terms = jax.lax.map(lambda b: task.loss_terms(params, b), eval_data)
        return {k: jnp.mean(v) for k, v in terms.items()}

    return evaluate


# ---------------------------------------------------------------------------- host helpers


class StopFlag:
    """Set by SIGINT/SIGTERM (or by `request`): the loop finishes its call, checkpoints, stops."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def request(self, signum: int = signal.SIGTERM) -> None:
        self.signum = signum

    def __bool__(self) -> bool:
        return self.signum is not None


@contextlib.contextmanager
def graceful_signals(flag: StopFlag) -> Iterator[StopFlag]:
    """Routes SIGINT and SIGTERM to `flag` for the duration (main thread only).

    A second SIGINT while a stop is pending raises KeyboardInterrupt (the user insists).
    Previous handlers are restored on exit.
    """
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return
    sigs = (signal.SIGINT, signal.SIGTERM)
    old = {s: signal.getsignal(s) for s in sigs}

    def handler(signum, frame):
        if flag and signum == signal.SIGINT:
            raise KeyboardInterrupt
        flag.request(signum)

    for s in sigs:
        signal.signal(s, handler)
    try:
        yield flag
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def to_host(tree: PyTree) -> PyTree:
    """A numpy copy of a pytree (blocks)."""
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def index_run(tree: PyTree, i: int) -> PyTree:
    """Run i of a stacked [R, ...] pytree."""
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def stack_trees(trees: Sequence[PyTree]) -> PyTree:
    """Stacks equal-structure pytrees on a new leading axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _json_value(v: Any) -> Any:
    v = np.asarray(v)
    if v.dtype == bool:
        return bool(v)
    if np.issubdtype(v.dtype, np.integer):
        return int(v)
    f = float(v)
    return f if math.isfinite(f) else str(f)  # JSON has no NaN/Inf: write "nan", "inf"


class MetricsLog:
    """metrics.jsonl: one JSON object per line; `truncate_after(step)` drops lines past a resume.

    Lines: {"kind": "train" | "eval" | "event", "step": int, ...}.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def truncate_after(self, step: int) -> None:
        if not parallel.is_primary() or not self.path.exists():  # one writer, as in `write`
            return
        keep = [ln for ln in self.path.read_text().splitlines()
                if ln.strip() and json.loads(ln).get("step", 0) <= step]
        atomic_write_text(self.path, "".join(ln + "\n" for ln in keep))

    def write(self, record: dict[str, Any]) -> None:
        if not parallel.is_primary():  # one writer in a multi-host run
            return
        # strings and plain containers (an event's details) are written as they are
        rec = {k: (v if isinstance(v, str | dict | list) else _json_value(v))
               for k, v in record.items()}
        with self.path.open("a") as f:
            f.write(json.dumps(rec) + "\n")
            f.flush()

    def read(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        return [json.loads(ln) for ln in self.path.read_text().splitlines() if ln.strip()]


def read_metrics(path: str | Path, kind: str | None = "train") -> list[dict[str, Any]]:
    """The records of a metrics.jsonl (of one kind, or all when kind is None)."""
    recs = MetricsLog(Path(path)).read()
    return recs if kind is None else [r for r in recs if r.get("kind") == kind]


@dataclasses.dataclass
class RunResult:
    """How one run ended: status "finished" | "interrupted" | "diverged", at `step`."""

    run_dir: Path
    status: str
    step: int
    message: str = ""
    checkpoint_step: int | None = None


def _stack_xs(batches: list[Any], n: int) -> Any:
    """Stacks host batches to [n, ...], padding with the last (steps past the end are no-ops)."""
    batches = batches + [batches[-1]] * (n - len(batches))
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *batches)


def fit(task: Task, optimizer: Any, state: TrainState, data: Any, *, run_dirs: Sequence[Path],
        total_steps: int, steps_per_call: int, checkpoint_every: int, eval_every: int,
        save_checkpoint: Callable[[Path, TrainState], None], eval_data: Any = None,
        save_best: Callable[[Path, TrainState, float], None] | None = None,
        best_loss: Sequence[float] | None = None,
        stream: Callable[[int], Iterator[Any]] | None = None, sweep: bool = False,
        max_streak: int = 20, progress: bool = True,
        callback: Callable[[dict[str, Any]], None] | None = None,
        stop: StopFlag | None = None, fuse: bool | None = None, mesh: Any = None,
        sweep_vmap: bool | None = None) -> tuple[TrainState, list[RunResult]]:
    """Trains `state` to `total_steps` in fused calls; logs, evaluates, checkpoints.

    Args:
      task, optimizer: the problem and the nn.optim optimizer.
      state: the start state (fresh or resumed); with `sweep`, every leaf has a leading [R] axis
        and all runs are at the same step. Its buffers are donated (do not reuse them).
      data: the on-device data pytree passed to task.sample (None when streaming).
      run_dirs: one directory per run (R of them with `sweep`, else 1): metrics.jsonl is
        appended there and `save_checkpoint(run_dir, host_state)` is called with that run's
        state (numpy) every `checkpoint_every` steps, at the end and on a stop signal.
      total_steps, steps_per_call, checkpoint_every, eval_every: the cadence (steps).
      save_checkpoint: writes one run's state (the caller owns the file format).
      eval_data: held-out data for `make_eval(task)`, evaluated every `eval_every` steps and at
        the end; None: no evaluation.
      save_best: `save_best(run_dir, host_state, loss)` is called when an evaluation's weighted
        held-out loss is finite and below that run's best so far (and the run is neither
        diverged nor inside a streak of skipped steps); None: keep no best state.
      best_loss: each run's best held-out loss so far (default inf: the first evaluation is
        the best), e.g. from the best state a resumed run kept.
      stream: for host-streamed data, `stream(step)` yields batches from that step on
        (deterministic in `step`, so resume is exact); None: on-device sampling from `data`.
      sweep: vmap over the runs' leading axis.
      max_streak: a run with this many consecutive skipped (non-finite) steps is diverged: it is
        stopped and never checkpointed again (its last checkpoint is the last good state).
        No checkpoint is written while a run is inside a streak of skipped steps.
      progress: show a tqdm bar.
      callback: called with each train record (the first run's) after its call; it may raise to
        abort (the tests use it to simulate a crash).
      stop: a StopFlag to watch (SIGINT/SIGTERM are routed to it while fitting).
      fuse: run the steps_per_call steps of a call as one lax.scan program (default:
        `fuse_default()`, i.e. on accelerators); otherwise the host runs a one-step program
        steps_per_call times per call (same results, same metrics records).
      mesh: the device mesh (`contactjax.parallel.make_mesh`); default: every device, with the
        sweep's runs spread over the run axis and each batch split over the data axis. One
        device is the 1 x 1 mesh, so there is one code path. Only process 0 writes files.
      sweep_vmap: vmap a sweep's runs into one program (`vmap_runs`) instead of calling one
        compiled single-run program run after run (`loop_runs`). Default: vmap only when the
        mesh spreads the runs over several device groups (its run axis > 1).

    Returns:
      (final state, one RunResult per run).
    """
    from tqdm.auto import tqdm

    run_dirs = [Path(d) for d in run_dirs]
    n_runs = len(run_dirs)
    if (n_runs > 1) != sweep and not (sweep and n_runs >= 1):
        raise ValueError(f"run_dirs: {n_runs} directories given but sweep={sweep}")
    if task.sample is None and stream is None:
        raise ValueError("stream: task.sample is None, so batches must be streamed")
    fuse = fuse_default() if fuse is None else fuse
    inner = steps_per_call if fuse else 1
    n_programs = steps_per_call // inner
    names = (*task.term_names, *task.aux_names)
    mesh = parallel.make_mesh(n_runs if sweep else 1) if mesh is None else mesh
    parallel.check_batch(mesh, task.batch_size)
    if stream is not None and jax.process_count() > 1:
        raise ValueError("stream: host-streamed batches are single-process only; use on-device "
                         "data (the default) for a multi-host run")
    call = make_call(task, optimizer, inner, mesh)
    evaluate = make_eval(task)
    if sweep_vmap is None:
        sweep_vmap = mesh.shape[parallel.RUN] > 1
    if sweep and not sweep_vmap and mesh.shape[parallel.RUN] > 1:
        raise ValueError(f"sweep_vmap=False: the mesh spreads the runs over "
                         f"{mesh.shape[parallel.RUN]} device groups, which needs the vmapped "
                         f"sweep; use a mesh with a run axis of 1 to loop over the runs")
    looped = sweep and not sweep_vmap
    if sweep and sweep_vmap:
        call, evaluate = vmap_runs(call), vmap_runs(evaluate)
    state = parallel.put_state(state, mesh, sweep)
    if data is not None:
        data = jax.device_put(data, parallel.replicated(mesh))
    if eval_data is not None:
        eval_data = jax.device_put(eval_data, parallel.replicated(mesh))
    call_jit = jax.jit(call, donate_argnums=(0,))
    eval_jit = jax.jit(evaluate)
    if looped:
        eval_jit = loop_runs(eval_jit, n_runs)
    logs = [MetricsLog(d / "metrics.jsonl") for d in run_dirs]
    stop = stop if stop is not None else StopFlag()
    total_arr = jnp.asarray(total_steps, jnp.int32)
    per_run = lambda tree, i: index_run(tree, i) if sweep else tree

    step = int(np.asarray(state.step).reshape(-1)[0])
    results = [RunResult(d, "running", step) for d in run_dirs]
    alive = [True] * n_runs
    best = [math.inf] * n_runs if best_loss is None else [float(b) for b in best_loss]
    if len(best) != n_runs:
        raise ValueError(f"best_loss: expected one value per run ({n_runs}), got {len(best)}")
    it = stream(step) if stream is not None else None

    def next_xs():
        if it is None:
            return None
        batches = []
        for _ in range(min(steps_per_call, total_steps - step)):
            batches.append(next(it))
        return parallel.put_steps(_stack_xs(batches, steps_per_call), mesh)

    def checkpoint(host_state, at_step):
        if not parallel.is_primary():
            return
        streaks = np.asarray(host_state.streak).reshape(-1)
        for i, d in enumerate(run_dirs):
            # A run in a streak of skipped steps is suspect: keep its previous checkpoint.
            if alive[i] and streaks[i] == 0:
                save_checkpoint(d, per_run(host_state, i))
                results[i].checkpoint_step = at_step
                logs[i].write({"kind": "event", "step": at_step, "event": "checkpoint"})

    def run_eval(at_step):
        terms = to_host(eval_jit(state.params, eval_data))
        weights = to_host(state.weights)
        streaks = np.asarray(to_host(state.streak)).reshape(-1)
        improved = []
        for i in range(n_runs):
            rec = {"kind": "eval", "step": at_step}
            rec.update({k: per_run(v, i) for k, v in terms.items()})
            rec["loss"] = sum(float(per_run(weights[k], i)) * float(per_run(terms[k], i))
                              for k in task.term_names if k in terms)
            logs[i].write(rec)
            if alive[i] and streaks[i] == 0 and math.isfinite(rec["loss"]) and (
                    rec["loss"] < best[i]):
                best[i] = rec["loss"]
                improved.append(i)
        if save_best is not None and improved and parallel.is_primary():
            host_state = to_host(state)
            for i in improved:
                save_best(run_dirs[i], per_run(host_state, i), best[i])
                logs[i].write({"kind": "event", "step": at_step, "event": "best",
                               "loss": best[i]})
        return terms

    if step >= total_steps:
        for r in results:
            r.status, r.message = "finished", f"already at step {step} >= steps={total_steps}"
        return state, results

    # Signals are routed to `stop` from here on, so a SIGTERM during the (long) compile also
    # ends in a clean checkpoint-and-exit after it.
    with graceful_signals(stop):
        xs = next_xs()
        x0 = xs if xs is None or n_programs == 1 else jax.tree_util.tree_map(
            lambda a: a[:inner], xs)
        t0 = time.perf_counter()
        if looped:  # one single-run program, called for each run
            compiled = loop_runs(call_jit.lower(index_run(state, 0), data, x0, total_arr)
                                 .compile(), n_runs)
        else:
            compiled = call_jit.lower(state, data, x0, total_arr).compile()
        compile_s = time.perf_counter() - t0
        for lg in logs:
            lg.write({"kind": "event", "step": step, "event": "compiled",
                      "compile_s": compile_s})
        bar = tqdm(total=total_steps, initial=step, unit="step", disable=not progress,
                   dynamic_ncols=True, leave=True)
        last_ckpt = step
        start_wall = time.perf_counter()
        try:
            while step < total_steps and not stop and any(alive):
                t_call = time.perf_counter()
                parts = []
                for j in range(n_programs):
                    xj = xs if n_programs == 1 or xs is None else jax.tree_util.tree_map(
                        lambda a, j=j: a[j * inner:(j + 1) * inner], xs)
                    state, mj = compiled(state, data, xj, total_arr)
                    parts.append(mj)
                m = _combine_host(to_host(parts), names)
                m.pop("n_ok")
                dt = time.perf_counter() - t_call
                n_done = int(np.asarray(m["steps"]).reshape(-1)[0])
                step += n_done
                wps = n_runs * task.batch_size * n_done / max(dt, 1e-9)
                streak = np.asarray(to_host(state.streak)).reshape(-1)
                for i in range(n_runs):
                    rec = {"kind": "train", "step": step}
                    rec.update({k: per_run(v, i) for k, v in m.items() if k != "steps"})
                    rec.update(skipped_total=per_run(to_host(state.skipped), i),
                               windows_per_s=wps, call_s=dt,
                               wall_s=time.perf_counter() - start_wall)
                    logs[i].write(rec)
                    if alive[i] and streak[i] >= max_streak:
                        alive[i] = False
                        msg = (f"diverged at step {step}: {int(streak[i])} consecutive steps had "
                               f"a non-finite loss, gradient or update; the last good "
                               f"checkpoint (step {results[i].checkpoint_step}) is kept")
                        results[i].status, results[i].step, results[i].message = (
                            "diverged", step, msg)
                        logs[i].write({"kind": "event", "step": step, "event": "diverged",
                                       "message": msg})
                first = {k: float(np.asarray(per_run(m[k], 0))) for k in (*task.term_names,
                                                                        "loss")}
                bar.update(n_done)
                bar.set_postfix({**{k: _fmt(v) for k, v in first.items()},
                                 "win/s": f"{wps:.0f}"}, refresh=False)
                if callback is not None:
                    callback({"step": step, **first, "windows_per_s": wps})
                if step >= total_steps or step // checkpoint_every > last_ckpt // checkpoint_every:
                    checkpoint(to_host(state), step)
                    last_ckpt = step
                crossed_eval = step // eval_every > (step - n_done) // eval_every
                if eval_data is not None and (step >= total_steps or crossed_eval):
                    run_eval(step)
                if step < total_steps and not stop and any(alive):
                    xs = next_xs()
            if stop and last_ckpt != step:
                checkpoint(to_host(state), step)
                last_ckpt = step
        finally:
            bar.close()
    for r in results:
        if r.status == "running":
            r.step = step
            if step >= total_steps:
                r.status, r.message = "finished", f"finished {step} steps"
            else:
                name = signal.Signals(stop.signum).name if stop else "stop"
                r.status = "interrupted"
                r.message = (f"interrupted by {name} at step {step}; checkpoint written, "
                             f"run the same command again to resume")
    return state, results


def _fmt(v: float) -> str:
    return f"{v:.3g}" if math.isfinite(v) else str(v)


__all__ = ["MetricsLog", "RunResult", "StopFlag", "Task", "TrainState", "fit", "fuse_default",
           "graceful_signals", "index_run", "init_state", "loop_runs", "make_call", "make_eval",
           "read_metrics", "stack_trees", "to_host", "tree_all_finite", "vmap_runs"]
