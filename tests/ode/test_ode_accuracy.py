"""Accuracy against analytic solutions, scipy's DOP853 and measured convergence orders (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
from jax import enable_x64

from contactjax.ode import Method, StepController, odeint, solve
from contactjax.ode.dopri5 import DOPRI5, dense_weights
from contactjax.ode.runge_kutta import BOSH3, rk_step

TIGHT = dict(controller=StepController(rtol=1e-10, atol=1e-12, max_steps=20000))


@pytest.mark.parametrize("dense", [True, False])
def test_exponential_decay_both_directions(dense):
    with enable_x64():
        ts = np.linspace(0.0, 4.0, 9)
        y0 = jnp.array([1.0, -2.0])
        ys = odeint(lambda y, t, k: -k * y, y0, ts, 0.8, dense=dense, **TIGHT)
        exact = np.exp(-0.8 * ts)[:, None] * np.array([1.0, -2.0])
        np.testing.assert_allclose(ys, exact, rtol=1e-9, atol=1e-11)
        # Backwards in time from the end value recovers the start.
        back = odeint(lambda y, t, k: -k * y, ys[-1], ts[::-1], 0.8, dense=dense, **TIGHT)
        np.testing.assert_allclose(back, exact[::-1], rtol=1e-8)


def test_harmonic_oscillator_pytree_state():
    with enable_x64():
        w = 3.0
        ts = np.linspace(0.0, 2 * np.pi, 40)
        y0 = {"q": jnp.array(1.0), "p": jnp.array(0.0)}
        ys = odeint(lambda y, t: {"q": y["p"], "p": -(w**2) * y["q"]}, y0, ts, **TIGHT)
        np.testing.assert_allclose(ys["q"], np.cos(w * ts), atol=1e-8)
        np.testing.assert_allclose(ys["p"], -w * np.sin(w * ts), atol=3e-8)


def test_linear_system_against_expm():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 5)) * 0.6
    y0 = rng.normal(size=5)
    ts = np.array([0.0, 0.3, 1.1, 2.0])
    with enable_x64():
        ys = odeint(lambda y, t, a: a @ y, jnp.asarray(y0), ts, jnp.asarray(a), **TIGHT)
    exact = np.stack([scipy.linalg.expm(a * t) @ y0 for t in ts])
    np.testing.assert_allclose(ys, exact, rtol=1e-8, atol=1e-9)


def _vdp(y, t, mu, xp=jnp):
    return xp.stack([y[1], mu * (1 - y[0] ** 2) * y[1] - y[0]])


def _lotka(y, t, p, xp=jnp):
    a, b, c, d = p
    return xp.stack([a * y[0] - b * y[0] * y[1], c * y[0] * y[1] - d * y[1]])


_MU = 0.012277471


def _arenstorf(y, t, xp=jnp):
    x, yy, vx, vy = y
    mu, mu2 = _MU, 1 - _MU
    d1 = ((x + mu) ** 2 + yy**2) ** 1.5
    d2 = ((x - mu2) ** 2 + yy**2) ** 1.5
    ax = x + 2 * vy - mu2 * (x + mu) / d1 - mu * (x - mu2) / d2
    ay = yy - 2 * vx - mu2 * yy / d1 - mu * yy / d2
    return xp.stack([vx, vy, ax, ay])


_T_ARENSTORF = 17.0652165601579625588917206249

CASES = {
    "van_der_pol": (_vdp, [2.0, 0.0], (1.0,), 10.0, 1e-7),
    "lotka_volterra": (_lotka, [10.0, 5.0], ((1.1, 0.4, 0.1, 0.4),), 15.0, 1e-6),
    "arenstorf": (_arenstorf, [0.994, 0.0, 0.0, -2.00158510637908252240537862224], (),
                  _T_ARENSTORF, 1e-5),
}


@pytest.mark.parametrize("name", list(CASES))
def test_against_scipy_dop853(name):
    f, y0, args, t1, tol = CASES[name]
    ts = np.linspace(0.0, t1, 21)
    ref = scipy.integrate.solve_ivp(lambda t, y: f(y, t, *args, xp=np), (0.0, t1), y0,
                                    method="DOP853", t_eval=ts, rtol=1e-12, atol=1e-12)
    assert ref.success
    with enable_x64():
        sol = solve(f, jnp.asarray(y0, jnp.float64), ts, *args,
                    controller=StepController(rtol=1e-11, atol=1e-12, max_steps=20000))
        ys = np.asarray(sol.ys)
    assert int(sol.status) == 0
    assert int(sol.stats.num_accepted) + int(sol.stats.num_rejected) == int(sol.stats.num_steps)
    scale = np.max(np.abs(ref.y))
    assert np.max(np.abs(ys - ref.y.T)) / scale < tol
    if name == "arenstorf":  # the orbit is periodic: back at the start
        np.testing.assert_allclose(ys[-1], y0, atol=1e-5 * scale)


def _fixed_step_error(step_fn, h, t1=1.0):
    """Global error of n = t1/h fixed steps on y' = [y1, -y0] (exact: rotation)."""
    f = lambda y, t: jnp.stack([y[1], -y[0]])  # noqa: E731
    n = round(t1 / h)
    y = jnp.array([1.0, 0.0])
    for i in range(n):
        y = step_fn(f, i * h, y, h)
    return float(jnp.max(jnp.abs(y - jnp.array([np.cos(t1), -np.sin(t1)]))))


def _orders(errors, hs):
    return np.diff(np.log(errors)) / np.diff(np.log(hs))


def test_dopri5_convergence_orders_fixed_step():
    """Global order 5 of the solution, 4 of the embedded one, on a fixed-step sweep."""
    hs = np.array([0.2, 0.1, 0.05])
    with enable_x64():
        step5 = jax.jit(lambda y, t, h: rk_step(lambda y, t: jnp.stack([y[1], -y[0]]), t, y,
                                                jnp.stack([y[1], -y[0]]), h, DOPRI5))

        def fifth(f, t, y, h):
            return step5(y, t, h)[0]

        def fourth(f, t, y, h):
            y1, err, _ = step5(y, t, h)
            return y1 - err

        e5 = [_fixed_step_error(fifth, h) for h in hs]
        e4 = [_fixed_step_error(fourth, h) for h in hs]
    assert np.all(np.abs(_orders(e5, hs) - 5) < 0.3), _orders(e5, hs)
    assert np.all(np.abs(_orders(e4, hs) - 4) < 0.3), _orders(e4, hs)


def test_bosh3_convergence_orders_fixed_step():
    """Global order 3 of the Bogacki–Shampine solution, 2 of its embedded one."""
    hs = np.array([0.1, 0.05, 0.025])
    with enable_x64():
        step3 = jax.jit(lambda y, t, h: rk_step(lambda y, t: jnp.stack([y[1], -y[0]]), t, y,
                                                jnp.stack([y[1], -y[0]]), h, BOSH3))
        e3 = [_fixed_step_error(lambda f, t, y, h: step3(y, t, h)[0], h) for h in hs]
        e2 = [_fixed_step_error(lambda f, t, y, h: (lambda r: r[0] - r[1])(step3(y, t, h)), h)
              for h in hs]
    assert np.all(np.abs(_orders(e3, hs) - 3) < 0.3), _orders(e3, hs)
    assert np.all(np.abs(_orders(e2, hs) - 2) < 0.3), _orders(e2, hs)


def test_bosh3_adaptive_against_scipy_and_tolerance():
    """method='bosh3' lands on every save time and meets its tolerance on Van der Pol; it needs
    more steps than dopri5 at the same tolerance (3rd vs 5th order)."""
    ts = np.linspace(0.0, 10.0, 11)
    ref = scipy.integrate.solve_ivp(lambda t, y: _vdp(y, t, 1.0, xp=np), (0, 10), [2.0, 0.0],
                                    method="DOP853", t_eval=ts, rtol=1e-13, atol=1e-13)
    with enable_x64():
        kw = dict(controller=StepController(rtol=1e-8, atol=1e-8, max_steps=20000), dense=False)
        sol = solve(_vdp, jnp.array([2.0, 0.0]), ts, 1.0, method=Method("bosh3"), **kw)
        sol5 = solve(_vdp, jnp.array([2.0, 0.0]), ts, 1.0, method=Method("dopri5"), **kw)
    assert int(sol.status) == 0
    np.testing.assert_allclose(sol.ys, ref.y.T, atol=1e-6)
    assert int(sol.stats.num_steps) > 2 * int(sol5.stats.num_steps)
    assert int(sol.stats.num_fevals) == 2 + 3 * int(sol.stats.num_steps)  # f0, h0 probe


def test_dense_output_local_order():
    """Interpolation error at θ = 0.5 of one step scales like h^5 (a 4th-order interpolant)."""
    hs = np.array([0.4, 0.2, 0.1])
    errs = []
    with enable_x64():
        f = lambda y, t: jnp.stack([y[1], -y[0]])  # noqa: E731
        y = jnp.array([1.0, 0.0])
        for h in hs:
            _, _, ks = rk_step(f, 0.0, y, f(y, 0.0), h, DOPRI5)
            w = dense_weights(jnp.float64(0.5))
            mid = y + h * sum(w[j] * ks[j] for j in range(7))
            errs.append(float(jnp.max(jnp.abs(mid - jnp.array([np.cos(h / 2), -np.sin(h / 2)])))))
    assert np.all(np.abs(_orders(errs, hs) - 5) < 0.4), _orders(errs, hs)


def test_rk4_convergence_order_and_interface():
    with enable_x64():
        f = lambda y, t: jnp.stack([y[1], -y[0]])  # noqa: E731
        ts = np.linspace(0.0, 2.0, 5)
        errs = []
        subs = [1, 2, 4]
        for s in subs:
            sol = solve(f, jnp.array([1.0, 0.0]), ts, method=Method("rk4", rk4_substeps=s))
            errs.append(float(jnp.max(jnp.abs(sol.ys[:, 0] - np.cos(ts)))))
            assert int(sol.stats.num_fevals) == 4 * 4 * s
    orders = _orders(errs, 1.0 / np.array(subs))
    assert np.all(np.abs(orders - 4) < 0.3), orders


def test_tolerance_is_respected_and_steps_grow_with_accuracy():
    ts = np.linspace(0.0, 10.0, 11)
    ref = scipy.integrate.solve_ivp(lambda t, y: _vdp(y, t, 1.0, xp=np), (0, 10), [2.0, 0.0],
                                    method="DOP853", t_eval=ts, rtol=1e-13, atol=1e-13)
    steps, errs = [], []
    with enable_x64():
        for rtol in (1e-4, 1e-8):
            sol = solve(_vdp, jnp.array([2.0, 0.0]), ts, 1.0,
                        controller=StepController(rtol=rtol, atol=rtol))
            steps.append(int(sol.stats.num_steps))
            errs.append(np.max(np.abs(np.asarray(sol.ys) - ref.y.T)))
    assert steps[0] < steps[1]
    assert errs[0] > 10 * errs[1]
    assert errs[0] < 1e-2
    assert errs[1] < 1e-6


def test_static_args_int_args_and_decreasing_controls():
    """Non-array args (a config object) are passed through; integer args get no gradient;
    controls integrate backwards in time too (analytic: y' = u_i on each interval)."""

    class Gain:
        value = 2.0

    def f(y, t, p, cfg, n):
        return -p * cfg.value * n * y

    ts = np.linspace(1.0, 0.0, 4)
    g = jax.grad(lambda p: jnp.sum(odeint(f, jnp.ones(2), ts, p, Gain(), jnp.int32(2),
                                          controller=StepController(rtol=1e-7, atol=1e-9))))(0.5)
    s = 1.0 - ts  # y(t) = exp(4 p (1 - t))
    assert float(g) == pytest.approx(2 * np.sum(4 * s * np.exp(2.0 * s)), rel=1e-5)
    from contactjax.ode import odeint_controls

    us = jnp.array([1.0, 2.0, 3.0])
    for method in ("dopri5", "rk4"):
        ys = odeint_controls(lambda y, t, u: u * jnp.ones_like(y), jnp.zeros(2), ts, us,
                             method=Method(method))
        np.testing.assert_allclose(ys[:, 0], [0.0, -1 / 3, -1.0, -2.0], atol=1e-6)
