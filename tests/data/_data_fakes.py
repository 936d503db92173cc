"""Helpers of the data tests: tiny configs and a synthetic (jax-traceable) chunk program."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from contactjax.config import Config, DataConfig, RenderConfig
from contactjax.data.shards import RECORD_DTYPES

NQ, NV, NBODY = 5, 4, 3


def tiny_config(**data) -> Config:
    kw = dict(n_traj=5, n_frames=12, K=3, H=2, stride=2, batch_size=4, shard_traj=2,
              eval_traj=1)
    kw.update(data)
    return Config(data=DataConfig(**kw), render=RenderConfig(width=8, height=8, chunk=64))


@functools.partial(jax.jit, static_argnames=("n", "t", "h", "w", "dt"))
def _fake(key, bad, visible, *, n: int, t: int, h: int, w: int, dt: float):
    """A random trajectory record with RECORD_DTYPES fields; `bad` [n] bool flags trajectories.

    Sizes are static ints (not the Config), so every test of the same sizes shares one compile.
    """
    ks = jax.random.split(key, 10)
    mask_e = jax.random.bernoulli(ks[3], 0.3, (n, t, h, w)) & visible
    rec = {
        "rgb": jax.random.randint(ks[0], (n, t, h, w, 3), 0, 256),
        "depth": jax.random.uniform(ks[1], (n, t, h, w), minval=0.3, maxval=1.5),
        "mask_m": jax.random.bernoulli(ks[2], 0.3, (n, t, h, w)),
        "mask_e": mask_e,
        "flow_m": jax.random.normal(ks[4], (n, t, h, w, 2)) * 3,
        "flow_e": jax.random.normal(ks[5], (n, t, h, w, 2)) * 3,
        "contact": jax.random.bernoulli(ks[6], 0.5, (n, t)),
        "contact_true": jax.random.bernoulli(jax.random.fold_in(ks[6], 1), 0.5, (n, t)),
        "ft": jax.random.normal(jax.random.fold_in(ks[7], 1), (n, t, 6)),
        "visible": jnp.any(mask_e, axis=(-2, -1)),
        "ctrl": jax.random.uniform(ks[7], (n, t, 5), minval=-1, maxval=1),
        "time": jnp.broadcast_to(jnp.arange(t) * dt, (n, t)),
        "qpos": jax.random.normal(ks[8], (n, t, NQ)),
        "qvel": jax.random.normal(ks[9], (n, t, NV)),
        "xpos": jax.random.normal(ks[8], (n, t, NBODY, 3)),
        "xquat": jax.random.normal(ks[9], (n, t, NBODY, 4)),
        "status": jnp.where(bad, 1, 0),
    }
    return {k: v.astype(RECORD_DTYPES[k]) for k, v in rec.items()}


def make_fake(bad: tuple[int, ...] = (), visible: bool = True):
    """A `(key, config, n) -> record` chunk program; chunk-local trajectories `bad` flagged.

    Works eagerly and under tracing (as `make_pool`'s lax.map path needs).
    """

    def fake(key, config: Config, n: int):
        bad_mask = np.zeros(n, bool)
        bad_mask[[i for i in bad if i < n]] = True
        return _fake(key, jnp.asarray(bad_mask), jnp.asarray(visible), n=n,
                     t=config.data.n_frames, h=config.render.height, w=config.render.width,
                     dt=config.sim.frame_dt)

    return fake


class Counting:
    """Wraps a chunk program and counts its calls (to check which shards a run writes)."""

    def __init__(self, fn):
        self.fn = fn
        self.calls = 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return self.fn(*args, **kwargs)
