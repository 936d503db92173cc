"""The pure training program: one optimisation step, fused calls of steps, the evaluation.

The program is a pure function of (state, hyper-parameters, data): step s draws its windows
with the key `fold_in(state.key, s)`, so the result of a run does not depend on where it was
interrupted and resumed. `make_call` fuses `steps_per_call` steps into one `lax.scan`; the host
sees one reduced metrics record per call (`engine.fit` drives it).

Failure is data inside the program: a step whose loss, gradient norm or updated parameters are
not finite is *skipped* (parameters and optimizer state kept, `skipped` and `streak` counted);
the host loop decides when a run has diverged.

This module knows nothing about the model: a `Task` gives the parameter init, the unweighted
loss terms, the batch sampler and the evaluation; the optimizer is `contactjax.nn.optim`'s.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from contactjax import parallel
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
    inactive steps): a `lax.cond` around it made the whole step several times slower on
    XLA:CPU.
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


def combine_calls(parts: list[dict[str, Any]], names: Sequence[str]) -> dict[str, Any]:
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

    On accelerators the scan saves the per-step dispatch; on XLA:CPU a step inside a rolled
    loop runs many times slower than on its own (benchmarks/RESULTS.md), so there each program
    is one step and the host loops.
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
    vmapping a convolution over per-run weights makes it a grouped convolution, which runs far
    slower than R separate calls (benchmarks/RESULTS.md).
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


def to_host(tree: PyTree) -> PyTree:
    """A numpy copy of a pytree (blocks)."""
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def index_run(tree: PyTree, i: int) -> PyTree:
    """Run i of a stacked [R, ...] pytree."""
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def stack_trees(trees: Sequence[PyTree]) -> PyTree:
    """Stacks equal-structure pytrees on a new leading axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


__all__ = ["Task", "TrainState", "combine_calls", "fuse_default", "index_run", "init_state",
           "loop_runs", "make_call", "make_eval", "stack_trees", "to_host", "tree_all_finite",
           "vmap_runs"]
