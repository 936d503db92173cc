"""Fixed-structure stepping: against the adaptive solver step for step, exact solutions of a
linear control system (convergence orders), the error check, the fallback, jit and vmap."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from jax import enable_x64

from contactjax.ode import (
    SUCCESS,
    TOLERANCE_EXCEEDED,
    Adjoint,
    Method,
    ODESolveError,
    StepController,
    odeint_controls,
    solve,
    solve_controls,
)


def _kw(**kw):
    """The controller keyword at the tests' tolerance (rtol 1e-4, atol 1e-5)."""
    return dict(controller=StepController(rtol=1e-4, atol=1e-5, **kw))


FIXED = _kw(stepping="fixed")


def _fc(y, t, u, k):
    return -k * y * jnp.abs(y) + u + 0.2 * jnp.cos(3 * t)


def _control_problem(n_times=21, t_end=1.0, seed=3):
    ts = np.linspace(0.0, t_end, n_times)
    us = jnp.asarray(np.random.default_rng(seed).normal(size=(n_times - 1, 2)))
    return ts, us, jnp.array([0.5, -1.0]), jnp.asarray(0.8)


@pytest.mark.parametrize("adjoint", ["checkpoint", "direct"])
def test_one_step_per_interval_is_the_adaptive_solve_step_for_step(adjoint):
    """Where the adaptive solver takes exactly one accepted step per control interval, the
    fixed solve computes the same steps: same values, same error norms, same gradients."""
    with enable_x64():
        ts, us, y0, k = _control_problem()

        def run(y0, us, k, adjoint="checkpoint", **kw):
            return solve_controls(_fc, y0, ts, us, k, adjoint=Adjoint(adjoint), **_kw(**kw))

        adaptive = run(y0, us, k)
        assert int(adaptive.stats.num_steps) == ts.size - 1  # the premise
        assert int(adaptive.stats.num_rejected) == 0
        fixed = run(y0, us, k, adjoint, stepping="fixed")
        assert int(fixed.status) == SUCCESS
        np.testing.assert_allclose(fixed.ys, adaptive.ys, rtol=1e-13, atol=1e-14)
        assert float(fixed.stats.max_error) == pytest.approx(float(adaptive.stats.max_error),
                                                             rel=1e-9)
        assert int(fixed.stats.num_steps) == int(fixed.stats.num_accepted) == ts.size - 1
        # f0, then per interval 5 stages and the (FSAL, reset) pair
        assert int(fixed.stats.num_fevals) == 1 + 7 * (ts.size - 1)

        wts = jnp.arange(1.0, ts.size + 1)[:, None]

        def loss(x, **kw):
            return jnp.sum(wts * run(*x, **kw).ys ** 2)

        g_ad = jax.grad(loss)((y0, us, k))
        g_fx = jax.grad(functools.partial(loss, stepping="fixed", adjoint=adjoint))((y0, us, k))
    for a, b in zip(jax.tree.leaves(g_fx), jax.tree.leaves(g_ad), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13)


def _linear_exact(a, b, y0, ts, us):
    """y' = A y + B u_i on [ts[i], ts[i+1]], exactly: expm of the augmented [[A, B u], [0, 0]]."""
    n = a.shape[0]
    ys = [y0]
    for i in range(ts.size - 1):
        m = np.zeros((n + 1, n + 1))
        m[:n, :n], m[:n, n] = a, b @ us[i]
        ys.append((scipy.linalg.expm(m * (ts[i + 1] - ts[i])) @ np.append(ys[-1], 1.0))[:n])
    return np.stack(ys)


@pytest.mark.parametrize(("method", "order"), [("dopri5", 5), ("bosh3", 3)])
def test_converges_at_the_pairs_order_on_a_linear_control_system(method, order):
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(4, 4)) * 0.8, rng.normal(size=(4, 2))
    y0, ts = rng.normal(size=4), np.array([0.0, 0.7, 1.2, 2.0, 2.5])
    us = rng.normal(size=(ts.size - 1, 2))
    exact = _linear_exact(a, b, y0, ts, us)
    steps = [4, 8, 16]
    errs, norms = [], []
    with enable_x64():
        f = lambda y, t, u, a, b: a @ y + b @ u  # noqa: E731
        for n in steps:
            sol = solve_controls(f, jnp.asarray(y0), ts, jnp.asarray(us), jnp.asarray(a),
                                 jnp.asarray(b), method=Method(method),
                                 controller=StepController(rtol=1e-6, atol=1e-6,
                                                           stepping="fixed", steps_per_interval=n))
            errs.append(np.max(np.abs(np.asarray(sol.ys) - exact)))
            norms.append(float(sol.stats.max_error))
            assert int(sol.stats.num_steps) == n * (ts.size - 1)
    rates = np.diff(np.log(errs)) / np.diff(np.log(1.0 / np.array(steps)))
    assert np.all(np.abs(rates - order) < 0.35), rates
    # the error estimate is the local error of the embedded (order - 1) solution: O(h^order)
    est = np.diff(np.log(norms)) / np.diff(np.log(1.0 / np.array(steps)))
    assert np.all(np.abs(est - order) < 0.5), est


def test_error_flag_trips_when_the_steps_are_too_coarse():
    with enable_x64():
        ts, us, y0, k = _control_problem(n_times=6, t_end=2.0)
        coarse = jax.jit(lambda y: solve_controls(_fc, y, ts, us, k, **FIXED))(y0)
        fine = solve_controls(_fc, y0, ts, us, k,
                              **_kw(stepping="fixed", steps_per_interval=8))
        ref = solve_controls(_fc, y0, ts, us, k, controller=StepController(
            rtol=1e-12, atol=1e-12, max_steps=4000))
        with pytest.raises(ODESolveError, match="exceeded the tolerance"):
            odeint_controls(_fc, y0, ts, us, k, **FIXED)
    assert int(coarse.status) == TOLERANCE_EXCEEDED and float(coarse.stats.max_error) > 1.0
    assert np.all(np.isfinite(np.asarray(coarse.ys)))  # flagged, not poisoned
    assert int(fine.status) == SUCCESS and float(fine.stats.max_error) <= 1.0
    np.testing.assert_allclose(fine.ys, ref.ys, rtol=1e-4, atol=1e-4)


def test_fallback_redoes_a_flagged_solve_adaptively_with_its_gradient():
    with enable_x64():
        ts, us, y0, k = _control_problem(n_times=6, t_end=2.0)

        def loss(k, **kw):
            sol = solve_controls(_fc, y0, ts, us, k, **_kw(**kw))
            return jnp.sum(sol.ys ** 2), sol

        (v_fb, sol_fb), g_fb = jax.jit(jax.value_and_grad(
            lambda k: loss(k, stepping="fixed", fallback=True), has_aux=True))(k)
        (v_ad, sol_ad), g_ad = jax.value_and_grad(loss, has_aux=True)(k)
        # not flagged: the fixed solve stands
        ts2, us2, _, _ = _control_problem()
        kept = solve_controls(_fc, y0, ts2, us2, k, **_kw(stepping="fixed", fallback=True))
        alone = solve_controls(_fc, y0, ts2, us2, k, **FIXED)
    assert int(sol_fb.status) == SUCCESS
    assert int(sol_fb.stats.num_steps) == int(sol_ad.stats.num_steps) > ts.size - 1
    np.testing.assert_allclose(sol_fb.ys, sol_ad.ys, rtol=1e-12)
    assert float(v_fb) == pytest.approx(float(v_ad), rel=1e-12)
    assert float(g_fb) == pytest.approx(float(g_ad), rel=1e-10)
    np.testing.assert_array_equal(kept.ys, alone.ys)
    assert int(kept.stats.num_fevals) == int(alone.stats.num_fevals)


def test_without_controls_and_backwards_in_time():
    """`solve` with fixed stepping: exponential decay forwards and backwards (FSAL across save
    times, no reset), against the exact solution."""
    with enable_x64():
        ts = np.linspace(0.0, 2.0, 6)
        f = lambda y, t, r: -r * y  # noqa: E731
        four = StepController(stepping="fixed", steps_per_interval=4)
        fwd = solve(f, jnp.array([1.0, -2.0]), ts, 0.9, controller=four)
        back = solve(f, fwd.ys[-1], ts[::-1], 0.9, controller=four)
    exact = np.exp(-0.9 * ts)[:, None] * np.array([1.0, -2.0])
    np.testing.assert_allclose(fwd.ys, exact, rtol=1e-7)
    np.testing.assert_allclose(back.ys, exact[::-1], rtol=1e-6)
    assert int(fwd.stats.num_fevals) == 1 + 5 * 4 * 6  # f0, then 6 per step (FSAL)


def test_jit_and_vmap_equal_per_sample_solves():
    ts, us, _, k = _control_problem()
    y0 = jnp.asarray(np.random.default_rng(1).normal(size=(3, 2)), jnp.float32)
    run = lambda y, u: solve_controls(_fc, y, ts, u, k,  # noqa: E731
                                      **_kw(stepping="fixed", fallback=True))
    us3 = jnp.stack([us, -us, 2 * us]).astype(jnp.float32)
    batched = jax.jit(jax.vmap(run))(y0, us3)
    grad = jax.jit(jax.vmap(jax.grad(lambda y, u: jnp.sum(run(y, u).ys ** 2))))(y0, us3)
    for i in range(3):
        one = run(y0[i], us3[i])
        np.testing.assert_allclose(batched.ys[i], one.ys, rtol=1e-5, atol=1e-6)
        assert int(batched.status[i]) == int(one.status)
        g = jax.grad(lambda y, u: jnp.sum(run(y, u).ys ** 2))(y0[i], us3[i])
        np.testing.assert_allclose(grad[i], g, rtol=1e-5, atol=1e-6)
