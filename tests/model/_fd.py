"""Directional-derivative check shared by the model tests (float64, central differences)."""

import jax
import jax.numpy as jnp
import numpy as np


def directional_derivatives(f, p, rng: np.random.Generator, eps: float = 1e-6):
    """(autodiff, finite-difference) derivative of the scalar f at pytree p along a random
    direction v drawn from rng (one normal draw per leaf, in tree order); also returns grad f."""
    g = jax.jit(jax.grad(f))(p)
    v = jax.tree_util.tree_map(lambda a: jnp.asarray(rng.normal(size=a.shape)), p)
    shifted = jax.jit(jax.vmap(lambda s: f(jax.tree_util.tree_map(
        lambda a, b: a + s * b, p, v))))
    plus, minus = shifted(jnp.array([eps, -eps]))
    ad = sum(jnp.vdot(a, b) for a, b in zip(jax.tree_util.tree_leaves(g),
                                             jax.tree_util.tree_leaves(v), strict=True))
    return float(ad), float((plus - minus) / (2 * eps)), g
