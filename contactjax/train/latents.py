"""The latent cache of staged training: every frame's encoder latent, and windows over them.

Staged training's second stage fits the latent dynamics on trajectories of latents that the
first stage's encoder produced once (`encode_pool`), so the ODE's training loop holds no CNN.
A `LatentPool` mirrors a `data.Pool` with images replaced by latents; its windows are the
same (trajectory, start) pairs as a `Pool`'s (`data.windows.start_range`), with window times
t_i = t_0 + i S and the controls of every frame interval between them.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from contactjax._types import Array, ArrayLike, PRNGKey, PyTree
from contactjax.config import DataConfig
from contactjax.data.windows import (
    Pool,
    frame_stacks,
    label_offsets,
    rest_labels,
    sample_indices,
    start_range,
)
from contactjax.model import model
from contactjax.model.model import ModelSpec


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LatentPool:
    """N trajectories of T frames as encoder latents; a pytree.

    Fields:
      x: [N, T, 2d] float32, the encoder's latent of the K frames ending at each frame (frames
        before the first full encoder input, t < (K-1) S, hold zeros and are never read).
      ctrl: [N, T, control_dim] float32, ctrl[:, t] held on [t dt, (t + 1) dt).
      contact: [N, T] float32 in {0, 1}, the contact label.
      rest: [N, T] float32 in {0, 1}, 1 where the object rests untouched (`rest_labels`).
      ok: [N] bool, usable trajectories (the Pool's).
      dt: [] float32, seconds per frame.
    """

    x: Array
    ctrl: Array
    contact: Array
    rest: Array
    ok: Array
    dt: Array

    @property
    def n_frames(self) -> int:
        return int(self.x.shape[1])


class LatentBatch(NamedTuple):
    """B windows of a LatentPool: x [B, H+1, 2d] at the window times, u [B, H*S, nu], contact
    and rest [B, H+1], dt [] (`model.losses.latent_terms`' arguments)."""

    x: Array
    u: Array
    contact: Array
    rest: Array
    dt: Array


def encode_pool(params: PyTree, spec: ModelSpec, pool: Pool, data: DataConfig,
                flow_px: float) -> LatentPool:
    """The encoder's latent at every frame of every trajectory (pure; jit it with spec, data
    and flow_px static).

    Frame t of trajectory n is encoded from `data.windows.frame_stacks(pool, n, t)`, the input
    a training window gives the encoder at a window time t; one trajectory per encoder call.

    Args:
      params: model params (only "autoencoder" is read).
      spec: the model spec (its K must be data.K).
      pool: the rendered trajectories.
      data: K and stride of the encoder's input.
      flow_px: the resting threshold (`rest_labels`).

    Returns:
      LatentPool of pool's N trajectories and T frames.
    """
    pool = jax.tree_util.tree_map(jnp.asarray, pool)  # a host pool is indexed by tracers below
    lo = (data.K - 1) * data.stride
    T = pool.n_frames
    ts = jnp.arange(lo, T)

    def one(n):
        return model.encode(params, spec, frame_stacks(pool, n, ts, data))  # [T - lo, 2d]

    x = jax.lax.map(one, jnp.arange(pool.n_traj))
    x = jnp.pad(x, ((0, 0), (lo, 0), (0, 0)))
    return LatentPool(x=x, ctrl=pool.ctrl.astype(jnp.float32),
                      contact=pool.contact.astype(jnp.float32), rest=rest_labels(pool, flow_px),
                      ok=pool.ok, dt=jnp.asarray(pool.dt, jnp.float32))


def gather_latent_windows(lat: LatentPool, traj: ArrayLike, t0: ArrayLike,
                          data: DataConfig) -> LatentBatch:
    """The windows starting at frames `t0` of trajectories `traj` (H = data.H times after t_0,
    data.stride frames apart); indices as `data.windows.gather_windows` (not checked in jit).

    Raises:
      ValueError: (host) no window of data's size fits the pool's trajectories.
    """
    start_range(lat.n_frames, data)
    traj, t0 = jnp.asarray(traj), jnp.asarray(t0)
    n = traj[:, None]
    l_idx = t0[:, None] + jnp.asarray(label_offsets(data))  # [B, H+1]
    u_idx = t0[:, None] + jnp.arange(data.H * data.stride)  # [B, H*S]
    return LatentBatch(x=lat.x[n, l_idx], u=lat.ctrl[n, u_idx], contact=lat.contact[n, l_idx],
                       rest=lat.rest[n, l_idx], dt=lat.dt)


def sample_latent_windows(lat: LatentPool, key: PRNGKey, data: DataConfig) -> LatentBatch:
    """`data.batch_size` windows drawn uniformly over the usable trajectories' valid starts
    (the indices of `data.windows.sample_indices`)."""
    traj, t0 = sample_indices(lat, key, data)
    return gather_latent_windows(lat, traj, t0, data)


__all__ = ["LatentBatch", "LatentPool", "encode_pool", "gather_latent_windows",
           "sample_latent_windows"]
