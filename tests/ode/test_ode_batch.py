"""jit and vmap equal the eager call; batch-as-one-system vs per-sample steps; matmul precision."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64

from contactjax.ode import Adjoint, StepController, solve

TS = np.linspace(0.0, 1.0, 6)


def _mlp(y, t, p):
    return jnp.tanh(y @ p["w1"]) @ p["w2"] - 0.5 * y


def _params(key=0, d=3, h=8):
    k1, k2 = jax.random.split(jax.random.PRNGKey(key))
    return {"w1": jax.random.normal(k1, (d, h)), "w2": jax.random.normal(k2, (h, d)) / 2}


def test_jit_and_vmap_equal_eager_per_sample():
    p = _params()
    y0 = jax.random.normal(jax.random.PRNGKey(5), (4, 3)) * jnp.arange(1.0, 5.0)[:, None]
    run = lambda y: solve(_mlp, y, TS, p, controller=StepController(rtol=1e-5, atol=1e-6))  # noqa: E731
    eager = [run(y0[i]) for i in range(4)]
    batched = jax.jit(jax.vmap(run))(y0)
    for i, sol in enumerate(eager):
        # float32: vmapped kernels round differently; step counts must still agree
        np.testing.assert_allclose(batched.ys[i], sol.ys, rtol=1e-5, atol=1e-5)
        assert int(batched.stats.num_steps[i]) == int(sol.stats.num_steps)
    # per-sample step sizes: samples of different scale take different step counts
    assert len(set(np.asarray(batched.stats.num_steps).tolist())) > 1
    jitted = jax.jit(run)(y0[0])
    np.testing.assert_allclose(jitted.ys, eager[0].ys, rtol=1e-6, atol=1e-6)
    assert int(jitted.stats.num_fevals) == int(eager[0].stats.num_fevals)


@pytest.mark.parametrize("adjoint", ["checkpoint", "backsolve"])
def test_batch_as_one_system_matches_per_sample(adjoint):
    """x0: [B, D] with a shared step size agrees with vmap (per-sample steps), values and grads."""
    with enable_x64():
        p = jax.tree.map(lambda a: a.astype(jnp.float64), _params())
        y0 = jax.random.normal(jax.random.PRNGKey(2), (3, 3), jnp.float64)
        kw = dict(controller=StepController(rtol=1e-9, atol=1e-9, max_steps=200),
                  adjoint=Adjoint(adjoint))

        def shared(p):
            return jnp.sum(solve(_mlp, y0, TS, p, **kw).ys ** 2)

        def per_sample(p):
            ys = jax.vmap(lambda y: solve(_mlp, y, TS, p, **kw).ys)(y0)
            return jnp.sum(ys**2)

        v1, g1 = jax.jit(jax.value_and_grad(shared))(p)
        v2, g2 = jax.jit(jax.value_and_grad(per_sample))(p)
    assert float(v1) == pytest.approx(float(v2), rel=1e-8)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-8)


def test_matmul_precision_is_set_in_the_traced_vector_field():
    p = _params()
    for precision, expect in (("highest", "HIGHEST"), ("default", "DEFAULT")):
        def run(y, precision=precision):
            return solve(_mlp, y, TS, p, precision=precision).ys

        jaxpr = str(jax.make_jaxpr(run)(jnp.ones(3)))
        assert f"Precision.{expect}" in jaxpr, precision
