"""The host loop of training: compile the fused call once, then call, log, evaluate, checkpoint.

`fit` drives the pure program of `train.step` for one run or a sweep of runs. It compiles the
call once (timed apart), then loops: each call advances every run by `steps_per_call` steps and
returns one reduced metrics record per run, written to the run's metrics.jsonl
(`train.metrics_log`). Every `eval_every` steps the held-out terms are evaluated and a run whose
weighted held-out loss is its best so far has its state saved as its best; every
`checkpoint_every` steps, at the end and on a stop signal (`train.signals`) each run's state is
checkpointed. A run with `max_streak` consecutive skipped (non-finite) steps is diverged: it is
stopped and never checkpointed again, so its last checkpoint on disk is its last good state.
On CPU a killed-and-resumed run ends bitwise equal to an uninterrupted one (tests/train).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from contactjax import parallel
from contactjax.train.metrics_log import METRICS_FILE, MetricsLog
from contactjax.train.signals import StopFlag, graceful_signals
from contactjax.train.step import (
    Task,
    TrainState,
    combine_calls,
    fuse_default,
    index_run,
    loop_runs,
    make_call,
    make_eval,
    to_host,
    vmap_runs,
)

# ---------------------------------------------------------------------------- what a fit needs


@dataclasses.dataclass(frozen=True)
class Cadence:
    """When a fit acts, in steps.

    Fields:
      total_steps: train to this step.
      steps_per_call: steps per host call (fused into one program on accelerators).
      checkpoint_every, eval_every: write checkpoints / evaluate every this many steps (and at
        the end).
      max_streak: consecutive skipped steps after which a run is diverged.
    """

    total_steps: int
    steps_per_call: int
    checkpoint_every: int
    eval_every: int
    max_streak: int = 20

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"Cadence.{f.name}={v!r} is invalid; expected an integer >= 1")


@dataclasses.dataclass(frozen=True)
class Outputs:
    """Where each run's results go (process 0 writes them).

    Fields:
      run_dirs: one directory per run (metrics.jsonl is appended there).
      save_checkpoint: `save_checkpoint(run_dir, host_state)` writes one run's state (the
        caller owns the file format).
      save_best: `save_best(run_dir, host_state, loss)` keeps the state of a run's lowest
        finite weighted held-out loss; None: no best state.
      best_loss: each run's best held-out loss so far (None: inf, the first evaluation is the
        best), e.g. from the best state a resumed run kept.
    """

    run_dirs: tuple[Path, ...]
    save_checkpoint: Callable[[Path, TrainState], None]
    save_best: Callable[[Path, TrainState, float], None] | None = None
    best_loss: tuple[float, ...] | None = None


@dataclasses.dataclass(frozen=True)
class FitData:
    """The data of a fit.

    Fields:
      train: the on-device pytree passed to task.sample (None when streaming).
      eval: held-out data for the task's evaluation (None: no evaluation).
      stream: for host-streamed batches, `stream(step)` yields them from that step on
        (deterministic in step, so a resume is exact); None: on-device sampling from `train`.
    """

    train: Any = None
    eval: Any = None
    stream: Callable[[int], Iterator[Any]] | None = None


@dataclasses.dataclass(frozen=True)
class Placement:
    """How the program runs.

    Fields:
      fuse: run a call's steps as one lax.scan program (default `fuse_default()`); otherwise
        the host calls a one-step program steps_per_call times (same results and records).
      mesh: the device mesh (`contactjax.parallel.make_mesh`); default: every device, a
        sweep's runs spread over the run axis and each batch split over the data axis.
      sweep_vmap: vmap a sweep's runs into one program instead of calling one compiled
        single-run program run after run; default: only when the mesh's run axis is > 1.
    """

    fuse: bool | None = None
    mesh: Any = None
    sweep_vmap: bool | None = None


@dataclasses.dataclass(frozen=True)
class Monitor:
    """What watches a fit: a tqdm bar (labelled `desc`, on line `position` when several fits
    run at once), a callback with each call's record (of the first run; it may raise to
    abort), and a StopFlag (SIGINT/SIGTERM are routed to it)."""

    progress: bool = True
    callback: Callable[[dict[str, Any]], None] | None = None
    stop: StopFlag | None = None
    desc: str | None = None
    position: int | None = None


@dataclasses.dataclass
class RunResult:
    """How one run ended: status "finished" | "interrupted" | "diverged", at `step`."""

    run_dir: Path
    status: str
    step: int
    message: str = ""
    checkpoint_step: int | None = None


# ---------------------------------------------------------------------------- the programs


class _Programs(NamedTuple):
    call: Callable  # jitted (state, data, xs, total) -> (state, reduced metrics)
    evaluate: Callable  # (params, eval_data) -> terms
    mesh: Any
    inner: int  # steps per program
    looped: bool  # a sweep run after run


def _programs(task: Task, optimizer: Any, n_runs: int, sweep: bool, cadence: Cadence,
              placement: Placement) -> _Programs:
    fuse = fuse_default() if placement.fuse is None else placement.fuse
    mesh = parallel.make_mesh(n_runs if sweep else 1) if placement.mesh is None else placement.mesh
    parallel.check_batch(mesh, task.batch_size)
    vmapped = (mesh.shape[parallel.RUN] > 1 if placement.sweep_vmap is None
               else placement.sweep_vmap)
    if sweep and not vmapped and mesh.shape[parallel.RUN] > 1:
        raise ValueError(f"sweep_vmap=False: the mesh spreads the runs over "
                         f"{mesh.shape[parallel.RUN]} device groups, which needs the vmapped "
                         f"sweep; use a mesh with a run axis of 1 to loop over the runs")
    inner = cadence.steps_per_call if fuse else 1
    call, evaluate = make_call(task, optimizer, inner, mesh), make_eval(task)
    if sweep and vmapped:
        call, evaluate = vmap_runs(call), vmap_runs(evaluate)
    looped = sweep and not vmapped
    eval_jit = jax.jit(evaluate)
    return _Programs(call=jax.jit(call, donate_argnums=(0,)),
                     evaluate=loop_runs(eval_jit, n_runs) if looped else eval_jit,
                     mesh=mesh, inner=inner, looped=looped)


def _stack_xs(batches: list[Any], n: int) -> Any:
    """Stacks host batches to [n, ...], padding with the last (steps past the end are no-ops)."""
    batches = batches + [batches[-1]] * (n - len(batches))
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *batches)


def _slice_steps(xs: Any, j: int, inner: int, n_programs: int) -> Any:
    """Program j's share of a call's streamed batches (None for on-device sampling)."""
    if xs is None or n_programs == 1:
        return xs
    return jax.tree_util.tree_map(lambda a: a[j * inner:(j + 1) * inner], xs)


# ---------------------------------------------------------------------------- the host side


def _fmt(v: float) -> str:
    return f"{v:.3g}" if math.isfinite(v) else str(v)


class _Runs:
    """The host's view of a fit's runs: their logs, which are alive, best losses, results."""

    def __init__(self, task: Task, outputs: Outputs, sweep: bool, step: int) -> None:
        self.task, self.outputs, self.sweep = task, outputs, sweep
        self.dirs = [Path(d) for d in outputs.run_dirs]
        self.n = len(self.dirs)
        self.logs = [MetricsLog(d / METRICS_FILE) for d in self.dirs]
        self.results = [RunResult(d, "running", step) for d in self.dirs]
        self.alive = [True] * self.n
        best = outputs.best_loss
        self.best = [math.inf] * self.n if best is None else [float(b) for b in best]
        if len(self.best) != self.n:
            raise ValueError(f"best_loss: expected one value per run ({self.n}), got "
                             f"{len(self.best)}")

    def of(self, tree: Any, i: int) -> Any:
        """Run i's part of a (possibly stacked) host pytree."""
        return index_run(tree, i) if self.sweep else tree

    def streaks(self, state: TrainState) -> np.ndarray:
        return np.asarray(to_host(state.streak)).reshape(-1)

    def checkpoint(self, host_state: TrainState, step: int) -> None:
        """Saves every live run that is not inside a streak of skipped steps (a suspect state
        keeps the previous checkpoint)."""
        if not parallel.is_primary():
            return
        streaks = np.asarray(host_state.streak).reshape(-1)
        for i, d in enumerate(self.dirs):
            if self.alive[i] and streaks[i] == 0:
                self.outputs.save_checkpoint(d, self.of(host_state, i))
                self.results[i].checkpoint_step = step
                self.logs[i].event(step, "checkpoint")

    def evaluate(self, programs: _Programs, state: TrainState, eval_data: Any, step: int) -> None:
        """Logs each run's held-out terms and weighted loss; saves the improved bests."""
        terms, weights = to_host(programs.evaluate(state.params, eval_data)), to_host(state.weights)
        streaks, improved = self.streaks(state), []
        for i in range(self.n):
            rec = {"kind": "eval", "step": step, **{k: self.of(v, i) for k, v in terms.items()}}
            rec["loss"] = sum(float(self.of(weights[k], i)) * float(self.of(terms[k], i))
                              for k in self.task.term_names if k in terms)
            self.logs[i].write(rec)
            if (self.alive[i] and streaks[i] == 0 and math.isfinite(rec["loss"])
                    and rec["loss"] < self.best[i]):
                self.best[i] = rec["loss"]
                improved.append(i)
        if self.outputs.save_best is not None and improved and parallel.is_primary():
            host_state = to_host(state)
            for i in improved:
                self.outputs.save_best(self.dirs[i], self.of(host_state, i), self.best[i])
                self.logs[i].event(step, "best", loss=self.best[i])

    def log_call(self, m: dict[str, Any], state: TrainState, step: int, wall: dict[str, float],
                 max_streak: int) -> None:
        """Writes each run's train record of a call; stops the runs that diverged."""
        streak, skipped = self.streaks(state), to_host(state.skipped)
        for i in range(self.n):
            rec = {"kind": "train", "step": step,
                   **{k: self.of(v, i) for k, v in m.items() if k != "steps"},
                   "skipped_total": self.of(skipped, i), **wall}
            self.logs[i].write(rec)
            if self.alive[i] and streak[i] >= max_streak:
                self.alive[i] = False
                msg = (f"diverged at step {step}: {int(streak[i])} consecutive steps had a "
                       f"non-finite loss, gradient or update; the last good checkpoint (step "
                       f"{self.results[i].checkpoint_step}) is kept")
                r = self.results[i]
                r.status, r.step, r.message = "diverged", step, msg
                self.logs[i].event(step, "diverged", message=msg)

    def already_at(self, step: int, total_steps: int) -> list[RunResult]:
        """The results of a fit whose start state is at or past its last step."""
        for r in self.results:
            r.status = "finished"
            r.message = f"already at step {step} >= steps={total_steps}"
        return self.results

    def finish(self, step: int, total_steps: int, stop: StopFlag) -> list[RunResult]:
        for r in self.results:
            if r.status != "running":
                continue
            r.step = step
            if step >= total_steps:
                r.status, r.message = "finished", f"finished {step} steps"
            else:
                r.status = "interrupted"
                r.message = (f"interrupted by {stop.name} at step {step}; checkpoint written, "
                             f"run the same command again to resume")
        return self.results


# ---------------------------------------------------------------------------- fit


def _check(task: Task, n_runs: int, sweep: bool, data: FitData) -> None:
    if n_runs < 1 or (n_runs > 1 and not sweep):
        raise ValueError(f"run_dirs: {n_runs} directories given with sweep={sweep}; expected "
                         f"one directory, or one per run of a sweep")
    if task.sample is None and data.stream is None:
        raise ValueError("stream: task.sample is None, so batches must be streamed")
    if data.stream is not None and jax.process_count() > 1:
        raise ValueError("stream: host-streamed batches are single-process only; use on-device "
                         "data (the default) for a multi-host run")


def _compile(programs: _Programs, state: TrainState, train: Any, xs: Any, total: jax.Array,
             n_runs: int) -> tuple[Callable, float]:
    """The compiled call (looped over a sweep's runs when they are not vmapped), and seconds."""
    t0 = time.perf_counter()
    if programs.looped:  # one single-run program, called for each run
        one = programs.call.lower(index_run(state, 0), train, xs, total).compile()
        return loop_runs(one, n_runs), time.perf_counter() - t0
    return programs.call.lower(state, train, xs, total).compile(), time.perf_counter() - t0



def fit(task: Task, optimizer: Any, state: TrainState, data: FitData, outputs: Outputs,
        cadence: Cadence, *, sweep: bool = False, placement: Placement = Placement(),
        monitor: Monitor = Monitor()) -> tuple[TrainState, list[RunResult]]:
    """Trains `state` to `cadence.total_steps` in fused calls; logs, evaluates, checkpoints.

    Args:
      task, optimizer: the problem and the nn.optim optimizer.
      state: the start state (fresh or resumed); with `sweep`, every leaf has a leading [R] axis
        and all runs are at the same step. Its buffers are donated (do not reuse them).
      data: the training data, the held-out data and the stream (FitData).
      outputs: the run directories and the checkpoint writers (Outputs).
      cadence: the step counts (Cadence).
      sweep: the state holds R runs on a leading axis, one per directory.
      placement: fusion, the mesh, vmapped or looped sweeps (Placement).
      monitor: progress bar, callback, stop flag (Monitor).

    Returns:
      (final state, one RunResult per run).

    Raises:
      ValueError: a directory count that does not fit `sweep`, streaming that is not possible,
        a mesh that does not fit.
    """
    n_runs = len(outputs.run_dirs)
    _check(task, n_runs, sweep, data)
    programs = _programs(task, optimizer, n_runs, sweep, cadence, placement)
    n_programs = cadence.steps_per_call // programs.inner
    state = parallel.put_state(state, programs.mesh, sweep)
    rep = parallel.replicated(programs.mesh)
    train = None if data.train is None else jax.device_put(data.train, rep)
    eval_data = None if data.eval is None else jax.device_put(data.eval, rep)
    stop = monitor.stop if monitor.stop is not None else StopFlag()
    total = jnp.asarray(cadence.total_steps, jnp.int32)
    step = int(np.asarray(state.step).reshape(-1)[0])
    runs = _Runs(task, outputs, sweep, step)
    if step >= cadence.total_steps:
        return state, runs.already_at(step, cadence.total_steps)
    next_xs = _streamed_steps(data, step, cadence, programs.mesh)

    # Signals are routed to `stop` from here on, so a SIGTERM during the (long) compile also
    # ends in a clean checkpoint-and-exit after it.
    with graceful_signals(stop):
        xs = next_xs(step)
        compiled, compile_s = _compile(programs, state, train,
                                       _slice_steps(xs, 0, programs.inner, n_programs), total,
                                       n_runs)
        for log in runs.logs:
            log.event(step, "compiled", compile_s=compile_s)
        bar = tqdm(total=cadence.total_steps, initial=step, unit="step", desc=monitor.desc,
                   position=monitor.position, disable=not monitor.progress,
                   dynamic_ncols=True, leave=True)
        loop = _Loop(compiled, programs, n_programs, train, eval_data, total, cadence, runs,
                     stop, bar, monitor.callback, next_xs)
        try:
            state, step = loop.run(state, xs, step)
        finally:
            bar.close()
    return state, runs.finish(step, cadence.total_steps, stop)


def _streamed_steps(data: FitData, step: int, cadence: Cadence,
                    mesh: Any) -> Callable[[int], Any]:
    """`next_xs(at)`: the stacked, placed batches of the call that starts at step `at`, drawn
    from `data.stream(step)` (None for every call without a stream)."""
    it = data.stream(step) if data.stream is not None else None

    def next_xs(at: int) -> Any:
        if it is None:
            return None
        n = min(cadence.steps_per_call, cadence.total_steps - at)
        return parallel.put_steps(_stack_xs([next(it) for _ in range(n)],
                                            cadence.steps_per_call), mesh)

    return next_xs


@dataclasses.dataclass
class _Loop:
    """A fit's calls, from the first until its end, a stop, or every run's divergence."""

    compiled: Callable
    programs: _Programs
    n_programs: int
    train: Any
    eval_data: Any
    total: jax.Array
    cadence: Cadence
    runs: _Runs
    stop: StopFlag
    bar: Any
    callback: Callable[[dict[str, Any]], None] | None
    next_xs: Callable[[int], Any]

    def call(self, state: TrainState, xs: Any) -> tuple[TrainState, dict[str, Any]]:
        """One host call: its programs, their metrics combined (numpy)."""
        parts = []
        for j in range(self.n_programs):
            state, mj = self.compiled(state, self.train,
                                      _slice_steps(xs, j, self.programs.inner, self.n_programs),
                                      self.total)
            parts.append(mj)
        task = self.runs.task
        m = combine_calls(to_host(parts), (*task.term_names, *task.aux_names))
        m.pop("n_ok")
        return state, m

    def show(self, m: dict[str, Any], step: int, n_done: int, wps: float) -> None:
        """The progress bar's postfix and the callback, from the first run's record."""
        names = (*self.runs.task.term_names, "loss")
        first = {k: float(np.asarray(self.runs.of(m[k], 0))) for k in names}
        self.bar.update(n_done)
        self.bar.set_postfix({**{k: _fmt(v) for k, v in first.items()}, "win/s": f"{wps:.0f}"},
                             refresh=False)
        if self.callback is not None:
            self.callback({"step": step, **first, "windows_per_s": wps})

    def run(self, state: TrainState, xs: Any, step: int) -> tuple[TrainState, int]:
        cad, runs, stop = self.cadence, self.runs, self.stop
        last_ckpt, start_wall = step, time.perf_counter()
        while step < cad.total_steps and not stop and any(runs.alive):
            t_call = time.perf_counter()
            state, m = self.call(state, xs)
            dt = time.perf_counter() - t_call
            n_done = int(np.asarray(m["steps"]).reshape(-1)[0])
            step += n_done
            wps = runs.n * runs.task.batch_size * n_done / max(dt, 1e-9)
            runs.log_call(m, state, step, {"windows_per_s": wps, "call_s": dt,
                                           "wall_s": time.perf_counter() - start_wall},
                          cad.max_streak)
            self.show(m, step, n_done, wps)
            end = step >= cad.total_steps
            if end or step // cad.checkpoint_every > last_ckpt // cad.checkpoint_every:
                runs.checkpoint(to_host(state), step)
                last_ckpt = step
            if self.eval_data is not None and (
                    end or step // cad.eval_every > (step - n_done) // cad.eval_every):
                runs.evaluate(self.programs, state, self.eval_data, step)
            if not end and not stop and any(runs.alive):
                xs = self.next_xs(step)
        if stop and last_ckpt != step:
            runs.checkpoint(to_host(state), step)
        return state, step


__all__ = ["Cadence", "FitData", "Monitor", "Outputs", "Placement", "RunResult", "fit"]
