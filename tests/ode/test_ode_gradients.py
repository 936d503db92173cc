"""All gradient modes against central finite differences and against each other (float64)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64

from contactjax.ode import Adjoint, Method, StepController, odeint, odeint_controls

MODES = ["checkpoint", "backsolve", "direct"]
# every gradient mode plus backsolve with the Bogacki–Shampine backward pair, RK4, and fixed
# stepping (contactjax.ode.fixed) with either gradient and either pair
FIXED = ["fixed-checkpoint", "fixed-direct", "fixed-bosh3"]
ALL = [*MODES, "backsolve-bosh3", "rk4", *FIXED]
TS = np.array([0.0, 0.4, 0.5, 1.3, 2.0])
TOL = StepController(rtol=1e-10, atol=1e-10, max_steps=400)
TOL3 = StepController(rtol=1e-9, atol=1e-9, max_steps=4000)  # 3rd order: smaller steps


def _kw(mode):
    if mode == "rk4":
        return dict(method=Method("rk4", rk4_substeps=64))
    if mode.startswith("fixed-"):
        pair, adjoint = ("bosh3", "checkpoint") if mode == "fixed-bosh3" else (
            "dopri5", mode.removeprefix("fixed-"))
        return dict(method=Method(pair), adjoint=Adjoint(adjoint),
                    controller=StepController(stepping="fixed", steps_per_interval=3))
    if mode.startswith("bosh3-"):  # the Bogacki–Shampine forward (landing) in each mode
        return dict(method=Method("bosh3"), adjoint=Adjoint(mode.removeprefix("bosh3-")),
                    controller=TOL3)
    if mode == "backsolve-bosh3":
        return dict(adjoint=Adjoint("backsolve", backsolve_method="bosh3"), controller=TOL3)
    return dict(adjoint=Adjoint(mode), controller=TOL)


def _f(y, t, p, scale):
    # non-autonomous, nonlinear, parameters in a dict plus a separate scalar argument
    return {"x": jnp.tanh(p["w"] @ y["x"] + p["b"]) * scale - 0.3 * y["x"] + 0.1 * jnp.sin(t),
            "v": -p["k"] * y["v"] * y["x"][0]}


def _loss(ys):
    wts = jnp.arange(1, TS.size + 1, dtype=ys["x"].dtype)
    return jnp.sum(wts[:, None] * ys["x"] ** 2) + jnp.sum(ys["v"] ** 3)


def _problem():
    rng = np.random.default_rng(1)
    p = {"w": jnp.asarray(rng.normal(size=(3, 3))), "b": jnp.asarray(rng.normal(size=3)),
         "k": jnp.asarray(0.7)}
    y0 = {"x": jnp.asarray(rng.normal(size=3)), "v": jnp.asarray([1.0, -0.5])}
    return y0, p, jnp.asarray(1.3)


def _fd(fun, x, v, eps=1e-5):
    plus = jax.tree.map(lambda a, b: a + eps * b, x, v)
    minus = jax.tree.map(lambda a, b: a - eps * b, x, v)
    return (fun(plus) - fun(minus)) / (2 * eps)


def _dot(a, b):
    return sum(jnp.vdot(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b),
                                                strict=True))


@functools.cache
def _grads():
    """{mode: (loss, grads w.r.t. (y0, p, scale))} plus the FD directional derivatives."""
    out = {}
    with enable_x64():
        y0, p, scale = _problem()
        for mode in ALL:
            kw = _kw(mode)

            def loss(y0, p, scale, kw=kw):
                return _loss(odeint(_f, y0, TS, p, scale, **kw))

            lg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))
            val, g = lg(y0, p, scale)
            rng = np.random.default_rng(7)
            direction = jax.tree.map(lambda a, rng=rng: jnp.asarray(rng.normal(size=np.shape(a))),
                                     (y0, p, scale))
            # FD through the same compiled program (its value output): one compile per mode.
            fd = float(_fd(lambda x, lg=lg: lg(*x)[0], (y0, p, scale), direction))
            out[mode] = (float(val), jax.tree.map(np.asarray, g), float(_dot(g, direction)), fd)
    return out


@pytest.mark.parametrize("mode", ALL)
def test_gradient_matches_finite_differences(mode):
    _, _, ad, fd = _grads()[mode]
    assert ad == pytest.approx(fd, rel=1e-5)


def test_checkpoint_equals_direct_and_backsolve_is_close():
    g = {m: _grads()[m][1] for m in MODES}
    for a, b in zip(jax.tree.leaves(g["checkpoint"]), jax.tree.leaves(g["direct"]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-11)
    for other in ("backsolve", "backsolve-bosh3"):
        for a, b in zip(jax.tree.leaves(g["checkpoint"]), jax.tree.leaves(_grads()[other][1]),
                        strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-8)
    vals = [_grads()[m][0] for m in MODES]
    assert vals[0] == vals[1] == pytest.approx(vals[2], rel=1e-13)


def test_fixed_checkpoint_equals_direct():
    """The reverse scan's recomputed intervals give plain autodiff's gradient of the scan."""
    g = {m: _grads()[m] for m in FIXED[:2]}
    assert g[FIXED[0]][0] == pytest.approx(g[FIXED[1]][0], rel=1e-14)
    for a, b in zip(jax.tree.leaves(g[FIXED[0]][1]), jax.tree.leaves(g[FIXED[1]][1]),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)


def _fc(y, t, u, k):
    return -k * y * jnp.abs(y) + u + 0.2 * jnp.cos(3 * t)


@pytest.mark.parametrize("mode", [*ALL, *(f"bosh3-{m}" for m in MODES)])
def test_control_gradients(mode):
    """Gradients w.r.t. piecewise-constant controls, y0 and args; u jumps at every ts[i]."""
    with enable_x64():
        rng = np.random.default_rng(3)
        us = jnp.asarray(rng.normal(size=(TS.size - 1, 2)))
        y0 = jnp.asarray([0.5, -1.0])
        kw = _kw(mode)

        def loss(x, wts):
            ys = odeint_controls(_fc, x[0], TS, x[1], x[2], **kw)
            return jnp.sum(ys**2 * wts[:, None])

        lg = jax.jit(jax.value_and_grad(loss))
        x = (y0, us, jnp.asarray(0.8))
        wts = jnp.arange(1.0, TS.size + 1)
        _, g = lg(x, wts)
        direction = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=np.shape(a))), x)
        fd = float(_fd(lambda x: lg(x, wts)[0], x, direction))
        assert float(_dot(g, direction)) == pytest.approx(fd, rel=1e-5)
        # Controls later than a save time cannot influence it: d ys[1] / d us[1:] = 0.
        _, g1 = lg(x, jnp.zeros(TS.size).at[1].set(1.0))
        np.testing.assert_array_equal(np.asarray(g1[1][1:]), 0.0)
        assert np.all(np.asarray(g1[1][0]) != 0.0)
