"""Simulated held-out and fit trajectories: the data stage's records, made on demand.

A record is what the data stage stores per trajectory (`data.shards.RECORD_DTYPES`), simulated
and rendered in chunks of DataConfig.shard_traj with `fold_in(key, c)` per chunk, as the
trainer's on-device pools are; the probe's pose targets are read from its qpos.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._types import Array
from contactjax.config import Config, SimConfig
from contactjax.data.device import record_chunk_jit
from contactjax.eval import probes as pr
from contactjax.sim.scene import build_scene


def simulate_record(config: Config, key: Array, n_traj: int) -> dict[str, np.ndarray]:
    """Simulates and renders `n_traj` trajectories of `config.data.n_frames` frames (host numpy).

    Chunk c of DataConfig.shard_traj trajectories uses `fold_in(key, c)`, as the data stage's
    pools do, so the first chunks of a training key reproduce the trainer's first trajectories.

    Returns:
      the data stage's trajectory record (fields of `data.shards.RECORD_DTYPES`), [n, T, ...].
    """
    chunk = config.data.shard_traj
    recs = [jax.tree.map(np.asarray, record_chunk_jit(jax.random.fold_in(key, c), config, chunk))
            for c in range(math.ceil(n_traj / chunk))]
    return {k: np.concatenate([r[k] for r in recs])[:n_traj] for k in recs[0]}


def pose_targets_from_record(rec: dict[str, np.ndarray], sim: SimConfig) -> np.ndarray:
    """The probe targets [n, T, 9] (`probes.TARGET_NAMES`) from a record's qpos.

    Object 0's free joint gives its position and orientation (its yaw as n yaw, n its kind's
    `probes.yaw_symmetry`); the pusher's slide and hinge joints its state (addresses from
    `sim.scene.build_scene`).
    """
    scene = build_scene(sim)
    q = np.asarray(rec["qpos"], np.float32)
    a = int(scene.object_qpos_adr[0])
    pusher = np.concatenate([q[..., np.asarray(scene.pusher_qpos_adr)],
                             q[..., [scene.finger_qpos_adr]]], axis=-1)
    return np.asarray(pr.pose_targets(jnp.asarray(q[..., a:a + 3]),
                                      jnp.asarray(q[..., a + 3:a + 7]), jnp.asarray(pusher),
                                      pr.yaw_symmetry(sim.objects[0].kind)))


__all__ = ["pose_targets_from_record", "simulate_record"]
