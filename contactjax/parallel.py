"""Device meshes for data-parallel training and sweeps, on JAX's own sharding machinery.

One code path for every device count: a `jax.sharding.Mesh` with two axes,

  - `"run"`:  the runs of a sweep (each device group trains its own runs),
  - `"data"`: the windows of a batch (parameters replicated, gradients all-reduced by XLA),

and one device is simply the 1 x 1 mesh. The training program stays a single `jit`; the
shardings are annotations (`NamedSharding` on the state, `with_sharding_constraint` on the batch
that the program samples on device), so GSPMD inserts the collectives. Multi-host runs call
`initialize` first (`jax.distributed.initialize`), after which `jax.devices()` lists every
host's devices and the same mesh spans them.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from contactjax._types import PRNGKey, PyTree

RUN = "run"
DATA = "data"

_ENV_VARS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> bool:
    """Joins a multi-host run through `jax.distributed.initialize`; a no-op for one process.

    Args:
      coordinator: "host:port" of process 0's coordination service; None reads
        JAX_COORDINATOR_ADDRESS (or lets JAX auto-detect on clusters it knows, e.g. SLURM).
      num_processes: how many processes take part (JAX_NUM_PROCESSES).
      process_id: this process's index in [0, num_processes) (JAX_PROCESS_ID).

    Returns:
      True if a distributed run was initialised, False for a single process.

    Raises:
      ValueError: if only some of the three are given, or the values are out of range.
    """
    given = [coordinator, num_processes, process_id]
    env_set = [os.environ.get(v) for v in _ENV_VARS]
    if all(g is None for g in given) and all(e is None for e in env_set):
        return False
    if any(g is not None for g in given) and any(g is None for g in given):
        raise ValueError(
            f"coordinator={coordinator!r}, num_processes={num_processes!r}, "
            f"process_id={process_id!r}: give all three for a multi-host run, or none")
    if num_processes is not None:
        if num_processes < 1:
            raise ValueError(f"num_processes={num_processes} is invalid; expected >= 1")
        if not 0 <= process_id < num_processes:
            raise ValueError(f"process_id={process_id} is invalid; expected an integer in "
                             f"[0, {num_processes})")
        if num_processes == 1:
            return False
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)
    return True


def is_primary() -> bool:
    """True on the process that writes checkpoints, metrics and reports (process 0)."""
    return jax.process_index() == 0


def process_key(key: PRNGKey) -> PRNGKey:
    """A per-process key, so that each host draws different data from the same run key."""
    return jax.random.fold_in(key, jax.process_index())


def make_mesh(n_runs: int = 1, devices: Sequence[Any] | None = None) -> Mesh:
    """A (run, data) mesh over `devices` (default: all devices of all processes).

    The run axis takes the largest divisor of the device count that also divides `n_runs`
    (runs spread across devices first; each run's batch is split across the rest).

    Raises:
      ValueError: if n_runs < 1 or no devices are given.
    """
    if n_runs < 1:
        raise ValueError(f"n_runs={n_runs} is invalid; expected >= 1")
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("devices: expected at least one device, got none")
    n = len(devs)
    n_run_axis = math.gcd(n, n_runs)
    grid = np.asarray(devs, dtype=object).reshape(n_run_axis, n // n_run_axis)
    return Mesh(grid, (RUN, DATA))


def check_batch(mesh: Mesh, batch_size: int) -> None:
    """Raises ValueError unless the batch splits evenly over the mesh's data axis."""
    n = mesh.shape[DATA]
    if batch_size % n:
        raise ValueError(f"batch_size={batch_size} is invalid for {n} data-parallel devices; "
                         f"expected a multiple of {n}")


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array (parameters of a single run)."""
    return NamedSharding(mesh, PartitionSpec())


def runs_sharding(mesh: Mesh) -> NamedSharding:
    """The leading [R] axis of a sweep's state split over the run axis."""
    return NamedSharding(mesh, PartitionSpec(RUN))


def put_state(state: PyTree, mesh: Mesh, sweep: bool) -> PyTree:
    """Places a train state on the mesh: replicated, or runs split over the run axis."""
    sharding = runs_sharding(mesh) if sweep else replicated(mesh)
    return jax.device_put(state, sharding)


def put_steps(xs: PyTree, mesh: Mesh) -> PyTree:
    """Places host batches stacked as [n_steps, B, ...] with B split over the data axis."""
    def one(x):
        spec = PartitionSpec() if np.ndim(x) < 2 else PartitionSpec(None, DATA)
        return jax.device_put(x, NamedSharding(mesh, spec))

    return jax.tree_util.tree_map(one, xs)


def constrain_batch(batch: PyTree, mesh: Mesh) -> PyTree:
    """Inside jit: shards the leading (window) axis of every batch leaf over the data axis.

    Scalars (e.g. the frame interval) stay replicated. Under `jax.vmap(...,
    spmd_axis_name=RUN)` the vmapped run axis is added in front automatically.
    """
    def one(x):
        if np.ndim(x) == 0:
            return x
        return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, PartitionSpec(DATA)))

    return jax.tree_util.tree_map(one, batch)


__all__ = ["DATA", "RUN", "check_batch", "constrain_batch", "initialize", "is_primary",
           "make_mesh", "process_key", "put_state", "put_steps", "replicated", "runs_sharding"]
