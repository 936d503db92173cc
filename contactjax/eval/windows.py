"""Held-out and fit windows: a compact on-device `Pool` and the (trajectory, start) of each
window, gathered one batch at a time so that memory does not grow with the number of windows.

`split_windows` and `fit_windows` simulate a run's held-out splits (`splits`) and its first
training trajectories (`simulate`); a `DataCache` shares them between runs of the same
sim/render/data settings. `pool_windows` takes windows of a pool already on the device (the
main job's held-out pool).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._types import Array
from contactjax.config import Config, DataConfig, EvalConfig
from contactjax.data.shards import pool_from_record
from contactjax.data.windows import Batch, Pool, gather_windows, spread_windows, start_range
from contactjax.eval.runs import LoadedRun
from contactjax.eval.simulate import pose_targets_from_record, simulate_record
from contactjax.eval.splits import SPLIT_KEYS, split_configs


@functools.partial(jax.jit, static_argnames=("data",))
def _gather(pool: Pool, traj: Array, t0: Array, data: DataConfig) -> Batch:
    return gather_windows(pool, traj, t0, data)


@dataclass(frozen=True, eq=False)
class WindowSet:
    """M windows of a pool, gathered one batch at a time.

    Fields:
      pool: the trajectories (on the device).
      traj, t0: [M] int32 host arrays, each window's trajectory and start frame.
      data: the window geometry (K, H, stride).
      targets: [M, H+1, 9] float32 probe targets (`probes.TARGET_NAMES`), or None (no probe).
    """

    pool: Pool
    traj: np.ndarray
    t0: np.ndarray
    data: DataConfig
    targets: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.traj.shape[0])

    def batches(self, size: int) -> Iterator[tuple[Batch, Array | None, Array]]:
        """(batch, targets [size, H+1, 9] or None, valid [size]) with the last batch padded by
        repeating the first window (valid 0), so every batch has one shape (one compile)."""
        size = min(size, self.n)
        for lo in range(0, self.n, size):
            idx = np.arange(lo, lo + size)
            valid = (idx < self.n).astype(np.float32)
            idx = np.where(idx < self.n, idx, 0)
            batch = _gather(self.pool, jnp.asarray(self.traj[idx]), jnp.asarray(self.t0[idx]),
                            self.data)
            t = None if self.targets is None else jnp.asarray(self.targets[idx])
            yield batch, t, jnp.asarray(valid)

    def controls(self) -> np.ndarray:
        """[M, H*S, control_dim] float32, every window's controls (host)."""
        u_idx = self.t0[:, None] + np.arange(self.data.H * self.data.stride)
        return np.asarray(self.pool.ctrl)[self.traj[:, None], u_idx].astype(np.float32)


def make_windows(rec: dict[str, np.ndarray], config: Config, starts_per_traj: int,
                 targets: np.ndarray | None) -> WindowSet:
    """Evenly spaced windows (`starts_per_traj` per usable trajectory) of a record.

    Raises:
      ValueError: if no trajectory is usable (all flagged by the sim).
    """
    data = config.data
    ok = np.asarray(rec["status"]) == 0
    if not ok.any():
        raise ValueError(f"all {ok.size} held-out trajectories were flagged by the simulator "
                         f"(status {sorted(set(np.asarray(rec['status']).tolist()))})")
    lo, hi = start_range(int(rec["mask_m"].shape[1]), data)
    starts = np.unique(np.linspace(lo, hi, starts_per_traj).round().astype(np.int32))
    traj = np.repeat(np.flatnonzero(ok).astype(np.int32), starts.size)
    t0 = np.tile(starts, int(ok.sum()))
    pool = jax.device_put(pool_from_record(rec, config.render.channels, config.sim.frame_dt))
    lab = t0[:, None] + np.arange(data.H + 1) * data.stride
    return WindowSet(pool=pool, traj=traj, t0=t0, data=data,
                     targets=None if targets is None else targets[traj[:, None], lab])


def pool_windows(pool: Pool, data: DataConfig, n: int) -> WindowSet:
    """`n` evenly spread windows of an on-device pool (`data.windows.spread_windows`): the main
    job's held-out set, the same windows the trainer's held-out loss uses. No probe targets."""
    traj, t0 = spread_windows(np.asarray(pool.ok), pool.n_frames, data, n)
    return WindowSet(pool=pool, traj=traj, t0=t0, data=data)


class DataCache:
    """Simulated window sets shared by runs with the same sim/render/data settings."""

    def __init__(self, progress: Callable[[str], Any] | None = None):
        self._store: dict[Any, Any] = {}
        self.progress = progress

    def get(self, key: Any, make: Callable[[], Any]) -> Any:
        if key not in self._store:
            if self.progress is not None:
                self.progress(f"simulating {key[0]}")
            self._store[key] = make()
        return self._store[key]


def fit_windows(run: LoadedRun, ecfg: EvalConfig, cache: DataCache) -> WindowSet:
    """Training-distribution windows (the run's own first training trajectories)."""
    cfg = run.config
    chunk = cfg.data.shard_traj
    n = math.ceil(ecfg.fit_traj / chunk) * chunk
    key = jax.random.fold_in(jax.random.key(cfg.data.seed), 0)

    def make():
        rec = simulate_record(cfg, key, n)
        return make_windows(rec, cfg, ecfg.fit_starts, pose_targets_from_record(rec, cfg.sim))

    return cache.get(("fit", cfg.sim, cfg.render, cfg.data, n, ecfg.fit_starts), make)


def split_windows(run: LoadedRun, ecfg: EvalConfig, cache: DataCache) -> dict[str, WindowSet]:
    """The simulated held-out windows of every split for this run's config."""
    out = {}
    for split, cfg in split_configs(run.config, ecfg).items():
        key = jax.random.fold_in(jax.random.key(cfg.data.seed), SPLIT_KEYS[split])

        def make(cfg=cfg, key=key):
            rec = simulate_record(cfg, key, ecfg.n_traj)
            targets = pose_targets_from_record(rec, cfg.sim) if ecfg.probe else None
            return make_windows(rec, cfg, ecfg.starts_per_traj, targets)

        out[split] = cache.get((split, cfg.sim, cfg.render, cfg.data, ecfg.n_traj,
                                ecfg.starts_per_traj, ecfg.probe), make)
    return out


__all__ = ["DataCache", "WindowSet", "fit_windows", "make_windows", "pool_windows",
           "split_windows"]
