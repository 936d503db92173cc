"""Training windows: K input frames ending at each window time, H future times, their labels.

A window of a trajectory starts at frame t_0 and has times t_i = t_0 + i S (i = 0..H), S =
`DataConfig.stride`. The encoder inputs for time t_i are the K frames t_i - (K-1) S, ..., t_i, so
a window touches frames t_0 - (K-1) S ... t_0 + H S, which must all lie inside the trajectory:
t_0 in [(K-1) S, T - 1 - H S]. Controls are per frame interval: ctrl[t] is held on [t, t + 1)
(the sim's convention), so u_j = ctrl[t_0 + j], j = 0..H S - 1.

`Pool` holds rendered trajectories compactly (uint8 images and masks, float16 depth and flow);
`gather_windows` turns (trajectory, start) indices into a float32 `Batch`; `sample_batch` draws
the indices uniformly over valid windows of non-diverged trajectories. Both are pure and jit-able.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._types import Array, ArrayLike, PRNGKey
from contactjax.config import Config, DataConfig

# uint8 -> [0, 1] by one float32 multiply (what XLA turns x / 255 into), so that the numpy reader
# gives the same bits; 255 * RGB_SCALE == 1 exactly in float32.
RGB_SCALE = np.float32(1.0 / 255.0)


class Batch(NamedTuple):
    """B training windows (CONTRACTS.md); a pytree.

    Fields:
      frames: [B, K + H, Hh, Wh, C] float32, frames t_0-(K-1)S, ..., t_0, t_1, ..., t_H (step S);
        the K inputs for time i are frames[:, i:i+K]. Channels in RenderConfig.channels order:
        rgb in [0, 1] (3 channels), depth in metres (1 channel).
      mask_m, mask_e: [B, H+1, Hh, Wh] float32 in {0, 1}, manipulator / object masks at t_0..t_H.
      flow_m, flow_e: [B, H+1, Hh, Wh, 2] float32, (du, dv) in pixels per window interval S*dt.
      contact: [B, H+1] float32 in {0, 1}, the contact label at t_0..t_H.
      u: [B, H*S, 5] float32 in [-1, 1], the control held on [t_0 + j dt, t_0 + (j+1) dt).
      dt: [] float32, seconds per frame; the window interval is S * dt.
    """

    frames: Array
    mask_m: Array
    mask_e: Array
    flow_m: Array
    flow_e: Array
    contact: Array
    u: Array
    dt: Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Pool:
    """N rendered trajectories of T frames, stored compactly; a pytree (device or host arrays).

    Fields:
      channels: (static) the frame channels of the batches, RenderConfig.channels.
      rgb: [N, T, Hh, Wh, 3] uint8, or None when RenderConfig.channels has no "rgb".
      depth: [N, T, Hh, Wh] float16 metres, or None when channels has no "depth".
      mask_m, mask_e: [N, T, Hh, Wh] uint8 in {0, 1}.
      flow_m, flow_e: [N, T, Hh, Wh, 2] float16, pixels per frame interval dt.
      contact: [N, T] uint8 in {0, 1}, the contact label.
      ctrl: [N, T, 5] float32, ctrl[:, t] held on [t dt, (t + 1) dt).
      ok: [N] bool, False for trajectories the sim flagged (status != 0): never sampled.
      status: [N] int32, the sim's status flags.
      visible: [N, T] bool, whether an object is visible in the frame.
      dt: [] float32, seconds per frame.
    """

    rgb: Array | None
    depth: Array | None
    mask_m: Array
    mask_e: Array
    flow_m: Array
    flow_e: Array
    contact: Array
    ctrl: Array
    ok: Array
    status: Array
    visible: Array
    dt: Array
    channels: tuple[str, ...] = dataclasses.field(default=("rgb", "depth"),
                                                  metadata=dict(static=True))

    def replace(self, **changes) -> Pool:
        return dataclasses.replace(self, **changes)

    @property
    def n_traj(self) -> int:
        return int(self.mask_m.shape[0])

    @property
    def n_frames(self) -> int:
        return int(self.mask_m.shape[1])


# ---------------------------------------------------------------------------- index arithmetic


def start_range(n_frames: int, data: DataConfig) -> tuple[int, int]:
    """The valid window starts [lo, hi] (inclusive) of a trajectory of `n_frames` frames.

    Raises:
      ValueError: if no window fits in `n_frames` frames.
    """
    lo = (data.K - 1) * data.stride
    hi = n_frames - 1 - data.H * data.stride
    if hi < lo:
        raise ValueError(f"n_frames={n_frames}: a window needs (K - 1 + H) * stride + 1 = "
                         f"{data.window_frames} frames (K={data.K}, H={data.H}, "
                         f"stride={data.stride})")
    return lo, hi


def frame_offsets(data: DataConfig) -> np.ndarray:
    """[K + H] frame offsets from t_0 of a window's image frames: (j - (K-1)) S."""
    return (np.arange(data.K + data.H) - (data.K - 1)) * data.stride


def label_offsets(data: DataConfig) -> np.ndarray:
    """[H + 1] frame offsets from t_0 of the window times: i S."""
    return np.arange(data.H + 1) * data.stride


def all_windows(ok: ArrayLike, n_frames: int, data: DataConfig) -> tuple[np.ndarray, np.ndarray]:
    """Every valid (trajectory, start) pair of the usable trajectories, in order (host numpy).

    Args:
      ok: [N] bool, usable trajectories.
      n_frames: frames per trajectory.
      data: window sizes.
    Returns:
      (traj, t0): two [M] int32 arrays, M = (number of ok trajectories) * (hi - lo + 1).
    """
    lo, hi = start_range(n_frames, data)
    traj = np.flatnonzero(np.asarray(ok)).astype(np.int32)
    starts = np.arange(lo, hi + 1, dtype=np.int32)
    return np.repeat(traj, starts.size), np.tile(starts, traj.size)


def spread_windows(ok: ArrayLike, n_frames: int, data: DataConfig, n: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """`n` windows at evenly spaced positions of `all_windows` (host numpy, deterministic).

    A fixed held-out set that covers every usable trajectory and start; windows repeat only
    when there are fewer than `n`.

    Returns:
      (traj, t0): two [n] int32 arrays.

    Raises:
      ValueError: if no trajectory is usable, or n < 1.
    """
    if n < 1:
        raise ValueError(f"n={n} is invalid; expected at least one window")
    traj, t0 = all_windows(ok, n_frames, data)
    if traj.size == 0:
        raise ValueError("pool: no usable trajectory (all flagged by the sim)")
    pick = np.linspace(0, traj.size - 1, n).round().astype(np.int64)
    return traj[pick], t0[pick]


# ---------------------------------------------------------------------------- gather


def data_config(config: Config | DataConfig) -> DataConfig:
    """The DataConfig of a Config (or the DataConfig itself)."""
    if isinstance(config, Config):
        return config.data
    if isinstance(config, DataConfig):
        return config
    raise TypeError(f"config: expected a Config or DataConfig, got {type(config).__name__}")


def _check_pool(pool: Pool, data: DataConfig) -> None:
    """Host-side shape checks (shapes are static, so this also works on tracers)."""
    if not isinstance(pool, Pool):
        raise TypeError(f"pool: expected a contactjax.data.Pool, got {type(pool).__name__}")
    for ch, arr in (("rgb", pool.rgb), ("depth", pool.depth)):
        if ch in pool.channels and arr is None:
            raise ValueError(f"pool: channels={pool.channels} needs {ch!r} "
                             f"but the pool holds no {ch} images")
    start_range(pool.n_frames, data)


def gather_windows(pool: Pool, traj: ArrayLike, t0: ArrayLike,
                   config: Config | DataConfig) -> Batch:
    """The windows starting at frames `t0` of trajectories `traj`, as a float32 `Batch`.

    Pure and jit-able (configs static). Indices are not checked inside jit: use
    `sample_indices` or `all_windows` to make valid ones (out-of-range indices are clamped by
    XLA's gather, which returns a wrong window, not an error).

    Args:
      pool: the trajectories.
      traj: [B] int, trajectory indices.
      t0: [B] int, window starts, in `start_range(pool.n_frames, data)`.
      config: window sizes (a Config or its DataConfig); channels come from the pool.
    Returns:
      a `Batch` with B windows.
    Raises:
      ValueError / TypeError: (host) if the pool does not match the config or the index
        arrays are not 1-D of equal length.
    """
    data = data_config(config)
    _check_pool(pool, data)
    traj = jnp.asarray(traj)
    t0 = jnp.asarray(t0)
    if traj.ndim != 1 or t0.shape != traj.shape:
        raise ValueError(f"traj, t0: expected two [B] arrays of equal length, got shapes "
                         f"{traj.shape} and {t0.shape}")
    S = data.stride
    n = traj[:, None]
    f_idx = t0[:, None] + jnp.asarray(frame_offsets(data))  # [B, K+H]
    l_idx = t0[:, None] + jnp.asarray(label_offsets(data))  # [B, H+1]
    u_idx = t0[:, None] + jnp.arange(data.H * S)  # [B, H*S]
    # Flow is stored per frame interval; a window interval is S frames.
    return Batch(
        frames=_frames(pool, n, f_idx),
        mask_m=pool.mask_m[n, l_idx].astype(jnp.float32),
        mask_e=pool.mask_e[n, l_idx].astype(jnp.float32),
        flow_m=pool.flow_m[n, l_idx].astype(jnp.float32) * S,
        flow_e=pool.flow_e[n, l_idx].astype(jnp.float32) * S,
        contact=pool.contact[n, l_idx].astype(jnp.float32),
        u=pool.ctrl[n, u_idx].astype(jnp.float32),
        dt=jnp.asarray(pool.dt, jnp.float32),
    )


def _frames(pool: Pool, n: Array, f_idx: Array) -> Array:
    """float32 frames pool[n, f_idx] ([B, F, Hh, Wh, C]; rgb in [0, 1], depth in metres)."""
    chans = []
    for ch in pool.channels:
        if ch == "rgb":
            chans.append(pool.rgb[n, f_idx].astype(jnp.float32) * RGB_SCALE)
        else:
            chans.append(pool.depth[n, f_idx].astype(jnp.float32)[..., None])
    return jnp.concatenate(chans, axis=-1)


def frame_stacks(pool: Pool, traj: ArrayLike, t: ArrayLike,
                 config: Config | DataConfig) -> Array:
    """The encoder inputs of times `t` of trajectories `traj`: the K frames t - (K-1) S, ..., t.

    Pure and jit-able; the frames are exactly those `gather_windows` gives for a window time t.
    Indices are not checked inside jit (t >= (K-1) S is the caller's to ensure).

    Args:
      pool: the trajectories.
      traj: [B] int trajectory indices (or a scalar, broadcast against t).
      t: [B] int frame indices.
      config: K and stride (a Config or its DataConfig).
    Returns:
      [B, K, Hh, Wh, C] float32 frames.
    """
    data = data_config(config)
    t = jnp.asarray(t)
    n = jnp.broadcast_to(jnp.asarray(traj), t.shape)[:, None]
    f_idx = t[:, None] + (jnp.arange(data.K) - (data.K - 1)) * data.stride  # [B, K]
    return _frames(pool, n, f_idx)


def sample_indices(pool: Pool, key: PRNGKey,
                   config: Config | DataConfig) -> tuple[Array, Array]:
    """Uniform random (trajectory, start) pairs over the usable trajectories' valid windows.

    Every usable trajectory has the same number of valid starts, so drawing the trajectory
    uniformly among `pool.ok` and then the start uniformly is uniform over windows. If no
    trajectory is usable, every index is 0 (check `pool_counts` on the host first).

    Args:
      pool: the trajectories (only `ok` and the frame count `n_frames` are used, so a
        `train.latents.LatentPool` also does).
      key: PRNG key.
      config: window sizes; `batch_size` indices are drawn.
    Returns:
      (traj, t0): two [batch_size] int32 arrays.
    """
    data = data_config(config)
    lo, hi = start_range(pool.n_frames, data)
    k_traj, k_t0 = jax.random.split(key)
    logits = jnp.where(pool.ok, 0.0, -jnp.inf)
    traj = jax.random.categorical(k_traj, logits, shape=(data.batch_size,))
    traj = jnp.where(jnp.any(pool.ok), traj, 0).astype(jnp.int32)
    t0 = jax.random.randint(k_t0, (data.batch_size,), lo, hi + 1, dtype=jnp.int32)
    return traj, t0


def sample_batch(pool: Pool, key: PRNGKey, config: Config | DataConfig) -> Batch:
    """`data.batch_size` windows drawn uniformly from the pool's usable trajectories.

    Pure and jit-able (configs static); the arrays stay wherever the pool is.

    Args:
      pool: trajectories from `make_pool` (or `pool_from_arrays`).
      key: PRNG key.
      config: window sizes (a Config or its DataConfig); channels come from the pool.
    Returns:
      a `Batch` of `batch_size` windows.
    """
    with jax.named_scope("data"):  # profiles attribute the ops by scope (benchmarks/_hlo.py)
        traj, t0 = sample_indices(pool, key, config)
        return gather_windows(pool, traj, t0, config)


def _still(flow: Array, contact: Array, flow_px: Array | float) -> Array:
    """Untouched (contact label 0) and slower than flow_px: flow [..., Hh, Wh, 2]."""
    speed = jnp.sqrt(jnp.sum(jnp.square(flow.astype(jnp.float32)), axis=-1))
    return (jnp.max(speed, axis=(-2, -1)) < flow_px) & (contact < 0.5)


def rest_labels(pool: Pool, flow_px: float) -> Array:
    """[N, T] float32: 1 where the object rests untouched, i.e. the contact label is 0 and its
    largest analytic flow over the frame's pixels is below `flow_px` pixels per frame.

    An object out of view has no flow and counts as resting when untouched.
    """
    return _still(pool.flow_e, pool.contact, flow_px).astype(jnp.float32)


def batch_rest(batch: Batch, flow_px: float) -> Array:
    """[B, H+1] float32: `rest_labels` at a Batch's window times (its flow is per window
    interval of S frames, so the bound is S * flow_px there)."""
    S = batch.u.shape[1] // (batch.contact.shape[1] - 1)
    return _still(batch.flow_e, batch.contact, flow_px * S).astype(jnp.float32)


def pool_counts(pool: Pool) -> dict[str, int | float]:
    """Host summary: trajectories, how many the sim flagged (excluded), object visibility.

    Returns:
      {"n_traj", "n_ok", "n_excluded", "visible_fraction"} where visible_fraction is the
      fraction of frames of usable trajectories in which an object is visible.
    """
    ok = np.asarray(pool.ok)
    vis = np.asarray(pool.visible)[ok]
    return {"n_traj": int(ok.size), "n_ok": int(ok.sum()), "n_excluded": int((~ok).sum()),
            "visible_fraction": float(vis.mean()) if vis.size else 0.0}


__all__ = ["Batch", "Pool", "all_windows", "batch_rest", "frame_offsets", "frame_stacks",
           "gather_windows", "label_offsets", "rest_labels",
           "data_config", "pool_counts", "sample_batch", "sample_indices", "spread_windows",
           "start_range"]
