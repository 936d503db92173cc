"""A small honest regression problem for testing the training machinery (not the model).

Two outputs of a linear model fitted to y = X w* + b*: term "mask_m" is the squared error of
output 0, term "dynamics" the absolute error of output 1 (names from LossWeights so the real
weights apply). `nan_above` makes the "dynamics" term NaN once the parameter sum exceeds it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from contactjax.config import Config, TrainConfig
from contactjax.train.engine import FitData, Monitor, Placement
from contactjax.train.signals import StopFlag
from contactjax.train.step import Task
from contactjax.train.trainer import train_task

D = 6
B = 16
TERMS = ("mask_m", "dynamics")


class StopAfter(StopFlag):
    """A stop request that arrives after the training loops have asked `calls` times."""

    def __init__(self, calls: int) -> None:
        super().__init__()
        self.left = calls

    def __bool__(self) -> bool:
        self.left -= 1
        if self.left < 0 and self.signum is None:
            self.request()
        return super().__bool__()


def make_data(key, n=256):
    k1, k2, k3 = jax.random.split(key, 3)
    x = jax.random.normal(k1, (n, D))
    w = jax.random.normal(jax.random.PRNGKey(123), (D, 2))
    y = x @ w + 0.5 + 0.01 * jax.random.normal(k3, (n, 2))
    return {"x": x, "y": y}


def eval_data():
    d = make_data(jax.random.PRNGKey(99), 64)
    return jax.tree_util.tree_map(lambda a: a.reshape(4, B, *a.shape[1:]), d)


def make_task(nan_above: float | None = None) -> Task:
    def init(key):
        return {"w": 0.1 * jax.random.normal(key, (D, 2)), "b": jnp.zeros((2,))}

    def terms(p, b):
        pred = b["x"] @ p["w"] + p["b"]
        dyn = jnp.mean(jnp.abs(pred[:, 1] - b["y"][:, 1]))
        if nan_above is not None:
            # log of a negative number is NaN: the loss turns non-finite past the threshold.
            dyn = dyn + 0.0 * jnp.log(nan_above - jnp.sum(p["b"]))
        return {"mask_m": jnp.mean(jnp.square(pred[:, 0] - b["y"][:, 0])), "dynamics": dyn}

    def sample(data, key):
        i = jax.random.randint(key, (B,), 0, data["x"].shape[0])
        return {"x": data["x"][i], "y": data["y"][i]}

    return Task(init, terms, sample, B, TERMS)


def host_stream(data):
    """`stream(step)` for host-streamed training: batch s is drawn with numpy seed s."""
    import numpy as np

    x, y = np.asarray(data["x"]), np.asarray(data["y"])

    def stream(step):
        while True:
            i = np.random.default_rng(step).integers(0, x.shape[0], B)
            yield {"x": x[i], "y": y[i]}
            step += 1

    return stream


def config(**train) -> Config:
    base = dict(steps=60, lr=0.1, warmup_steps=5, steps_per_call=10, eval_every=30,
                checkpoint_every=10, seed=0)
    base.update(train)
    return Config(train=TrainConfig(**base))


# ---------------------------------------------------------------------------- a synthetic pool


def synthetic_record(seed: int, n: int, t: int, hw: int = 16) -> dict:
    """Tiny rendered trajectories without the simulator: a pusher square moving with the
    velocity ctrl[:2] (px per frame) and an object square gliding at its own velocity,
    bouncing off the borders and carried along while the pusher touches it. Masks, flows
    (pixels per frame), contact and RGB-D frames are consistent with each other, so every loss
    term has something to learn."""
    import numpy as np

    rng = np.random.default_rng(seed)
    ctrl = np.zeros((n, t, 5), np.float32)
    # Drifts with a common direction: a decoder can first learn the mean flow, then the rest.
    ctrl[:, :, :2] = np.clip(0.6 + rng.uniform(-0.3, 0.3, (n, 1, 2))
                             + rng.normal(0, 0.1, (n, t, 2)), -1, 1)
    lo, hi = 2.0, hw - 3.0
    pm = np.zeros((n, t, 2))
    pe = np.zeros((n, t, 2))
    pm[:, 0] = rng.uniform(lo, hi, (n, 2))
    pe[:, 0] = rng.uniform(lo, hi, (n, 2))
    ve = 0.8 + rng.uniform(-0.3, 0.3, (n, 2))
    contact = np.zeros((n, t), np.uint8)
    for k in range(1, t):
        pm[:, k] = np.clip(pm[:, k - 1] + 1.5 * ctrl[:, k - 1, :2], lo, hi)
        touch = np.max(np.abs(pm[:, k] - pe[:, k - 1]), axis=1) < 4.0
        contact[:, k] = touch
        step = np.where(touch[:, None], pm[:, k] - pm[:, k - 1], ve)
        nxt = pe[:, k - 1] + step
        bounce = (nxt < lo) | (nxt > hi)
        ve = np.where(bounce, -ve, ve)
        pe[:, k] = np.clip(nxt, lo, hi)
    yy, xx = np.mgrid[0:hw, 0:hw]

    def square(p):  # [n, t, 2] (x, y) -> masks [n, t, hw, hw]
        return ((np.abs(xx - p[..., 0, None, None]) <= 2.0)
                & (np.abs(yy - p[..., 1, None, None]) <= 2.0)).astype(np.uint8)

    mask_m, mask_e = square(pm), square(pe)
    vm = np.diff(pm, axis=1, append=pm[:, -1:])  # displacement over the next frame interval
    vo = np.diff(pe, axis=1, append=pe[:, -1:])
    flow_m = (mask_m[..., None] * vm[:, :, None, None, :]).astype(np.float16)
    flow_e = (mask_e[..., None] * vo[:, :, None, None, :]).astype(np.float16)
    rgb = np.full((n, t, hw, hw, 3), 90, np.uint8)
    rgb[mask_e > 0] = (40, 60, 220)
    rgb[mask_m > 0] = (220, 50, 40)
    depth = np.where((mask_m | mask_e) > 0, 0.7, 0.8).astype(np.float16)
    return {"rgb": rgb, "depth": depth, "mask_m": mask_m, "mask_e": mask_e, "flow_m": flow_m,
            "flow_e": flow_e, "contact": contact, "ctrl": ctrl,
            "status": np.zeros((n,), np.int32), "visible": np.ones((n, t), np.uint8)}


def tiny_model_config(**train):
    from contactjax.config import DataConfig, ModelConfig, RenderConfig

    base = dict(steps=80, lr=3e-3, warmup_steps=5, steps_per_call=10, eval_every=40,
                checkpoint_every=40, eval_batches=2)
    base.update(train)
    return Config(
        data=DataConfig(n_traj=8, n_frames=12, K=3, H=3, batch_size=8, eval_traj=4),
        render=RenderConfig(width=16, height=16),
        model=ModelConfig(latent_dim=4, enc_channels=(8, 16), dec_channels=(16, 8),
                          mlp_width=16, mlp_depth=1, classifier_width=16),
        train=TrainConfig(**base))


def tiny_pools(config):
    from contactjax.data.shards import pool_from_record

    d = config.data
    return tuple(pool_from_record(synthetic_record(s, n, d.n_frames, config.render.height),
                                  config.render.channels, 0.025)
                 for s, n in ((0, d.n_traj), (1, d.eval_traj)))


def fit_task(task, configs, dirs, *, data=None, eval_data=None, stream=None, sweep=False,
             resume=True, progress=False, callback=None, stop=None, fuse=None, mesh=None,
             sweep_vmap=None):
    """`train_task` with its bundles spelled as keywords (the tests' shorthand)."""
    return train_task(task, configs, dirs, FitData(train=data, eval=eval_data, stream=stream),
                      sweep=sweep, resume=resume,
                      placement=Placement(fuse=fuse, mesh=mesh, sweep_vmap=sweep_vmap),
                      monitor=Monitor(progress=progress, callback=callback, stop=stop))
