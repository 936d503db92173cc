"""A small honest regression problem for testing the training machinery (not the model).

Two outputs of a linear model fitted to y = X w* + b*: term "mask_m" is the squared error of
output 0, term "dynamics" the absolute error of output 1 (names from LossWeights so the real
weights apply). `nan_above` makes the "dynamics" term NaN once the parameter sum exceeds it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from contactjax.config import Config, TrainConfig
from contactjax.train.engine import Task

D = 6
B = 16
TERMS = ("mask_m", "dynamics")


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


def config(**train) -> Config:
    base = dict(steps=60, lr=0.1, warmup_steps=5, steps_per_call=10, eval_every=30,
                checkpoint_every=10, seed=0)
    base.update(train)
    return Config(train=TrainConfig(**base))
