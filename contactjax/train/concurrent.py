"""A sweep's runs as concurrent processes on one machine (and one accelerator).

One run of the paper preset leaves the GPU idle between its many small kernels (its step is
bound by kernel launches, not by the card), so several runs started as separate processes
overlap on one device: each process has its own launch stream. `train_processes` starts up to
`processes` children at a time, each `contactjax train` of one run's config into
`run_dir/run_XXX/` (the directory a sweep program would write), with its share of the device
memory, and starts the next run when one ends.

Each child makes its own data from the same key (so every run sees the data of the in-process
sweep), resumes from its own checkpoint, and writes its output to `run_XXX/train.log`. A
SIGINT/SIGTERM to the parent is passed on as SIGTERM to every child, which checkpoints and
exits; running the same command again resumes every run. On CPU a child's run is bitwise the
run an in-process sweep makes (tests/train).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
from tqdm.auto import tqdm

from contactjax.config import Config
from contactjax.nn import serialize
from contactjax.train.checkpoint import checkpoint_path
from contactjax.train.engine import RunResult
from contactjax.train.metrics_log import METRICS_FILE
from contactjax.train.signals import StopFlag, graceful_signals
from contactjax.train.sweep import run_name

LAUNCH_FILE = "launch_config.json"  # the config a child was started with
LOG_FILE = "train.log"
POLL_S = 0.5


@dataclasses.dataclass(frozen=True)
class Launch:
    """How the children run.

    Fields:
      processes: children at a time.
      memory_fraction: each child's share of the accelerator's memory
        (XLA_PYTHON_CLIENT_MEM_FRACTION); None: 0.9 / processes (at most JAX's 0.75).
      data_dir, stream, resume: passed to each child's `contactjax train`.
    """

    processes: int
    memory_fraction: float | None = None
    data_dir: Path | None = None
    stream: bool = False
    resume: bool = True

    def __post_init__(self):
        if not isinstance(self.processes, int) or self.processes < 1:
            raise ValueError(f"processes={self.processes!r} is invalid; expected an integer >= 1")
        f = self.memory_fraction
        if f is not None and not 0.0 < f <= 1.0:
            raise ValueError(f"memory_fraction={f!r} is invalid; expected a value in (0, 1]")

    @property
    def fraction(self) -> float:
        return self.memory_fraction or min(0.75, 0.9 / self.processes)


def _command(run_dir: Path, launch: Launch) -> list[str]:
    cmd = [sys.executable, "-m", "contactjax", "train", "--config", str(run_dir / LAUNCH_FILE),
           "--out", str(run_dir), "--no-progress"]
    if launch.data_dir is not None:
        cmd += ["--data", str(launch.data_dir)] + (["--stream"] if launch.stream else [])
    return cmd + ([] if launch.resume else ["--no-resume"])


def _env(launch: Launch) -> dict[str, str]:
    env = dict(os.environ, XLA_PYTHON_CLIENT_MEM_FRACTION=f"{launch.fraction:.4f}")
    cache = jax.config.jax_compilation_cache_dir
    if cache and "JAX_COMPILATION_CACHE_DIR" not in env:  # the children share our cache
        env["CONTACTJAX_COMPILE_CACHE"] = str(cache)
    return env


def _last_step(run_dir: Path) -> int:
    """The step of the last train record of a run's metrics.jsonl (0 if none yet)."""
    path = run_dir / METRICS_FILE
    if not path.exists():
        return 0
    with path.open("rb") as f:
        f.seek(max(0, path.stat().st_size - 4096))
        tail = f.read().decode(errors="replace").splitlines()
    for line in reversed(tail):
        if '"kind": "train"' in line and '"step": ' in line:
            return int(line.split('"step": ')[1].split(",")[0].split("}")[0])
    return 0


def _result(run_dir: Path, returncode: int, stopped: bool, total: int) -> RunResult:
    """A child's RunResult from its exit status and the checkpoint it left.

    Raises:
      RuntimeError: the child failed (bad settings, a crash): its log's last line says why.
    """
    log = run_dir / LOG_FILE
    lines = log.read_text(errors="replace").strip().splitlines() if log.exists() else []
    last = lines[-1] if lines else ""
    if returncode not in (0, 1) and not (stopped and returncode == -signal.SIGTERM):
        raise RuntimeError(f"{run_dir}: `contactjax train` exited with status {returncode}: "
                           f"{last} (whole log: {log})")
    ckpt = checkpoint_path(run_dir)
    step = int(serialize.load_metadata(ckpt)["step"]) if ckpt.exists() else 0
    if returncode == 1:
        return RunResult(run_dir, "diverged", step, last, step)
    if step >= total:
        return RunResult(run_dir, "finished", step, f"finished {step} steps", step)
    return RunResult(run_dir, "interrupted", step, "interrupted; checkpoint written, run the "
                     "same command again to resume", step)


def train_processes(configs: Sequence[Config], run_dir: str | Path, launch: Launch, *,
                    progress: bool = True, stop: StopFlag | None = None) -> list[RunResult]:
    """Trains each config as its own `contactjax train` process, `launch.processes` at a time.

    Args:
      configs: one Config per run (a sweep's `sweep_configs`).
      run_dir: run i goes to run_dir/run_{i:03d}/, as in `trainer.train_sweep`.
      launch: how many at a time, their memory share, their data.
      progress: a tqdm bar over the runs' summed steps.
      stop: a StopFlag (SIGINT/SIGTERM are routed to it and passed on to the children).

    Returns:
      one RunResult per run.

    Raises:
      ValueError: no configs, or a multi-process (multi-host) JAX run.
      RuntimeError: a child that failed for another reason than a divergence or a stop (its
        log's last line and path are in the message).
    """
    if not configs:
        raise ValueError("configs: expected at least one run")
    if jax.process_count() > 1:
        raise ValueError("processes: concurrent runs are started on this machine only; a "
                         "multi-host run trains its sweep as one program")
    dirs = [Path(run_dir) / run_name(i) for i in range(len(configs))]
    for d, c in zip(dirs, configs, strict=True):
        d.mkdir(parents=True, exist_ok=True)
        c.save(d / LAUNCH_FILE)
    stop = stop if stop is not None else StopFlag()
    bar = tqdm(total=sum(c.train.steps for c in configs), unit="step", disable=not progress,
               dynamic_ncols=True)
    with graceful_signals(stop):
        try:
            done = _supervise(dirs, configs, launch, stop, bar)
        finally:
            bar.close()
    return [_result(d, done[i], bool(stop), c.train.steps) if i in done
            else RunResult(d, "interrupted", 0, "not started: the sweep was stopped first")
            for i, (d, c) in enumerate(zip(dirs, configs, strict=True))]


def _supervise(dirs: list[Path], configs: Sequence[Config], launch: Launch, stop: StopFlag,
               bar: Any) -> dict[int, int]:
    """Runs the children until each has ended or, after a stop, each started one has; returns
    {run index: exit status} of the runs that ran."""
    waiting, running, done, told = list(range(len(configs))), {}, {}, set()
    try:
        while waiting or running:
            while waiting and len(running) < launch.processes and not stop:
                i = waiting.pop(0)
                with (dirs[i] / LOG_FILE).open("a") as log:
                    running[i] = subprocess.Popen(_command(dirs[i], launch), stdout=log,
                                                  stderr=subprocess.STDOUT, env=_env(launch))
            if stop:
                waiting.clear()
                for i in set(running) - told:  # each child checkpoints and exits
                    running[i].send_signal(signal.SIGTERM)
                    told.add(i)
            for i, p in list(running.items()):
                if p.poll() is not None:
                    done[i] = p.returncode
                    del running[i]
            bar.n = sum(min(_last_step(d), c.train.steps)
                        for d, c in zip(dirs, configs, strict=True))
            bar.set_postfix_str(f"{len(running)} running, {len(done)} done", refresh=True)
            time.sleep(POLL_S if running else 0.0)
    finally:
        for p in running.values():  # an exception here: leave no orphan behind
            p.send_signal(signal.SIGTERM)
            p.wait()
    return done


__all__ = ["LAUNCH_FILE", "LOG_FILE", "Launch", "train_processes"]
