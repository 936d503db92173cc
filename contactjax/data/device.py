"""On-device data: simulate + render trajectories into a `Pool` inside one jitted program.

Trajectories are made in chunks of `DataConfig.shard_traj` (one on-disk shard each): chunk c of a
pool made from key k uses the key `fold_in(k, c)`, so `make_pool` and `generate_dataset` (which
writes chunk c as shard c) produce the same trajectories from the same key. `make_pools` derives
independent train and held-out keys, `fold_in(key, 0)` and `fold_in(key, 1)`; the dataset on disk
is `make_pools(jax.random.key(DataConfig.seed), config)`.
"""

from __future__ import annotations

import functools
import math
import types
import warnings
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._types import Array, PRNGKey
from contactjax.config import Config
from contactjax.data.shards import RECORD_DTYPES, pool_from_record
from contactjax.data.windows import Pool, pool_counts
from contactjax.render.labels import make_render_scene, object_visibility, render_trajectories
from contactjax.sim.rollout import rollout, sample_batch
from contactjax.sim.scene import build_scene

TRAIN, EVAL = 0, 1
# Warn when an object is visible in fewer than this fraction of the frames.
VISIBLE_WARN_BELOW = 0.9


@functools.lru_cache(maxsize=8)
def _scenes(config: Config) -> tuple[Any, Any]:
    """(sim Scene, RenderScene) for a config, built once per config on the host."""
    scene = build_scene(config.sim)
    rscene = make_render_scene(scene.model, scene.geoms, scene.camera_name, config.render)
    return scene, rscene


def record_chunk(key: PRNGKey, config: Config, n: int) -> dict[str, Array]:
    """Simulates and renders `n` trajectories into a compact record (traceable; configs static).

    Args:
      key: PRNG key of this chunk.
      config: sim, render and data (n_frames) settings.
      n: trajectories.
    Returns:
      dict with the fields of `shards.RECORD_DTYPES` (stored dtypes), leading axes [n, T]
      (status: [n]); flows in pixels per frame interval.
    """
    t = config.data.n_frames
    # The render scene is built eagerly even when called under tracing, so no tracer ends up
    # in its cache (sim's programs guard themselves the same way).
    with jax.ensure_compile_time_eval():
        _, rscene = _scenes(config)
    # sim.rollout.simulate = sample_batch + rollout + a host check of status; the host check
    # cannot run under tracing, so the two traceable parts are called and status is kept.
    traj = rollout(config.sim, sample_batch(key, config.sim, n, t), t)
    fr = render_trajectories(rscene, traj)
    dt = config.sim.frame_dt
    rec = {
        "rgb": fr.rgb,
        "depth": fr.depth_m,
        "mask_m": fr.mask_m,
        "mask_e": fr.mask_e,
        "flow_m": fr.flow_m_px_per_s * dt,
        "flow_e": fr.flow_e_px_per_s * dt,
        "contact": traj.contact,
        "contact_true": traj.contact_true,
        "ft": jnp.concatenate([traj.force, traj.torque], axis=-1),
        "visible": jnp.any(fr.mask_e, axis=(-2, -1)),
        "ctrl": traj.ctrl,
        "time": jnp.broadcast_to(jnp.asarray(traj.time, jnp.float32), (n, t)),
        "qpos": traj.qpos,
        "qvel": traj.qvel,
        "xpos": traj.xpos,
        "xquat": traj.xquat,
        "status": traj.status,
    }
    return {k: jnp.asarray(v).astype(RECORD_DTYPES[k]) for k, v in rec.items()}


# One compiled chunk program per (config, n); the disk writer calls it once per shard.
record_chunk_jit = jax.jit(record_chunk, static_argnames=("config", "n"))


def _check_config(config: Any) -> Config:
    if not isinstance(config, Config):
        raise TypeError(f"config: expected a contactjax.config.Config, got "
                        f"{type(config).__name__}")
    return config


def chunk_keys(key: PRNGKey, n_chunks: int) -> Array:
    """[n_chunks] keys fold_in(key, c), one per chunk / shard."""
    return jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, jnp.arange(n_chunks))


def _is_traced(x: Any) -> bool:
    return isinstance(x, jax.core.Tracer)


def _records(key: PRNGKey, config: Config, n_traj: int,
             make: Callable[..., dict[str, Array]]) -> dict[str, Array]:
    chunk = config.data.shard_traj
    n_chunks = math.ceil(n_traj / chunk)
    keys = chunk_keys(key, n_chunks)
    if _is_traced(keys):
        # Inside a jitted program: lax.map keeps one chunk's sim + render intermediates alive at
        # a time and compiles the chunk once.
        rec = jax.lax.map(lambda k: make(k, config, chunk), keys)
        rec = jax.tree.map(lambda a: a.reshape(n_chunks * chunk, *a.shape[2:]), rec)
    else:
        # Eagerly: the compiled chunk program of `generate_dataset`, once per chunk, so a pool
        # is bitwise the dataset on disk; the arrays stay on the device.
        parts = [dict(make(keys[c], config, chunk)) for c in range(n_chunks)]
        # Field by field, dropping each field's chunks once joined: the peak is the pool plus
        # one field, not twice the pool.
        last = n_traj - (n_chunks - 1) * chunk
        return {k: jnp.concatenate([p.pop(k) if c < n_chunks - 1 else p.pop(k)[:last]
                                    for c, p in enumerate(parts)]) for k in list(parts[0])}
    return jax.tree.map(lambda a: a[:n_traj], rec)


def visible_fraction(mask_e: Any) -> float:
    """Fraction of frames whose object mask has a pixel (render.labels.object_visibility).

    Args:
      mask_e: [..., H, W] object masks (bool or uint8).
    """
    if np.size(mask_e) == 0:
        return 0.0
    return object_visibility(types.SimpleNamespace(mask_e=np.asarray(mask_e) > 0),
                             warn_below=0.0)


def _report(status: np.ndarray, visible: np.ndarray, label: str) -> None:
    """Host callback: warn about excluded trajectories and an object the camera misses."""
    status = np.asarray(status)
    ok = status == 0
    if not ok.all():
        warnings.warn(f"{label}: {int((~ok).sum())} of {ok.size} trajectories are flagged by "
                      f"the sim (status != 0: diverged or off the table) and are excluded from "
                      f"sampling", UserWarning, stacklevel=3)
    if ok.any():
        # Per-frame flags as [N, T, 1, 1] "masks": the same >= 1 pixel test as on the masks,
        # without moving the masks to the host.
        frac = visible_fraction(np.asarray(visible)[ok][..., None, None])
        if frac < VISIBLE_WARN_BELOW:
            warnings.warn(f"{label}: an object is visible in only {frac:.1%} of the frames of "
                          f"the usable trajectories; check the camera pose and field of view",
                          UserWarning, stacklevel=3)


def make_pool(key: PRNGKey, config: Config, n_traj: int | None = None, *,
              report: bool = True, make_record: Callable[..., dict[str, Array]] | None = None
              ) -> Pool:
    """Simulates and renders trajectories into a device `Pool`, without a host round trip.

    Pure and jit-able (config static): inside a jitted training program the chunks run under
    `lax.map`; called eagerly, it runs the compiled chunk program of `generate_dataset` once per
    chunk (so the pool equals the dataset on disk made from the same key, bit for bit). Memory:
    about (3 + 2 + 2 + 8) bytes per pixel per frame (uint8 rgb and masks, float16 depth and
    flows) times n_traj * n_frames.

    Args:
      key: PRNG key; chunk c of `DataConfig.shard_traj` trajectories uses fold_in(key, c).
      config: the run's Config (sim, render, data).
      n_traj: trajectories (default `DataConfig.n_traj`).
      report: warn (eagerly, or through a host callback under jit) about trajectories the sim
        flagged, which are excluded, and about an object visible in fewer than 90% of frames.
      make_record: `(key, config, n) -> record` override of the chunk program (tests).
    Returns:
      a Pool; `pool.ok` marks the usable trajectories (`pool_counts` / `check_pool` summarise).
    Raises:
      TypeError / ValueError: on a bad config or n_traj.
    """
    config = _check_config(config)
    if n_traj is not None and (not isinstance(n_traj, int) or isinstance(n_traj, bool)
                               or n_traj < 1):
        raise ValueError(f"n_traj={n_traj!r} is invalid; expected an int >= 1 or None")
    n = config.data.n_traj if n_traj is None else n_traj
    make = make_record or (record_chunk if _is_traced(key) else record_chunk_jit)
    rec = _records(key, config, n, make)
    if report:
        if _is_traced(rec["status"]):
            jax.debug.callback(functools.partial(_report, label="make_pool"), rec["status"],
                               rec["visible"])
        else:
            _report(rec["status"], rec["visible"], "make_pool")
    return pool_from_record(rec, config.render.channels, config.sim.frame_dt)


def split_keys(key: PRNGKey) -> tuple[PRNGKey, PRNGKey]:
    """(train_key, eval_key) = (fold_in(key, 0), fold_in(key, 1)): independent streams."""
    return jax.random.fold_in(key, TRAIN), jax.random.fold_in(key, EVAL)


def make_pools(key: PRNGKey, config: Config, *, report: bool = True
               ) -> tuple[Pool, Pool | None]:
    """A training pool and a held-out pool simulated from independent keys.

    Args:
      key: PRNG key (the on-disk dataset uses jax.random.key(DataConfig.seed)).
      config: the run's Config; DataConfig.n_traj training and DataConfig.eval_traj held-out
        trajectories.
      report: see `make_pool`.
    Returns:
      (train_pool, eval_pool); eval_pool is None when eval_traj == 0.
    """
    config = _check_config(config)
    k_train, k_eval = split_keys(key)
    train = make_pool(k_train, config, report=report)
    ev = (make_pool(k_eval, config, config.data.eval_traj, report=report)
          if config.data.eval_traj else None)
    return train, ev


def check_pool(pool: Pool) -> dict[str, int | float]:
    """Host check of a pool: raises if no trajectory is usable, else returns `pool_counts`.

    Raises:
      ValueError: if every trajectory was flagged by the sim.
    """
    counts = pool_counts(pool)
    if counts["n_ok"] == 0:
        raise ValueError(f"pool: all {counts['n_traj']} trajectories are flagged by the sim "
                         f"(status {sorted(set(np.asarray(pool.status).tolist()))}); no "
                         f"window can be sampled")
    return counts


__all__ = ["VISIBLE_WARN_BELOW", "check_pool", "chunk_keys", "make_pool", "make_pools",
           "record_chunk", "record_chunk_jit", "split_keys", "visible_fraction"]
