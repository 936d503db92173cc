"""Planners on linear dynamics with a quadratic cost against the finite-horizon LQR solution.

The reference is the discrete Riccati recursion in float64 numpy, checked itself against the
batch least-squares solution (scipy.linalg.solve of the stacked normal equations). Planners get
the problem through the generic `(x, actions) -> states` model and cost interface.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64

from contactjax.config import PlannerConfig
from contactjax.control import planners

scipy_linalg = pytest.importorskip("scipy.linalg")

N_X, N_U, T = 4, 2, 10


def _problem():
    rng = np.random.default_rng(0)
    th = 0.3
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    a = np.block([[1.02 * rot, 0.1 * np.eye(2)], [np.zeros((2, 2)), 0.9 * np.eye(2)]])
    b = 0.3 * rng.standard_normal((N_X, N_U))
    q = np.diag([1.0, 1.0, 0.5, 0.5])
    qf = 5.0 * q
    r = 0.5 * np.eye(N_U)
    x0 = np.array([0.25, -0.2, 0.15, 0.1])
    return a, b, q, qf, r, x0


def _riccati(a, b, q, qf, r, x0):
    """Optimal open-loop sequence [T, m] and cost of sum_{t=1}^{T-1} x'Qx + x_T'Qf x_T +
    sum_{t=0}^{T-1} u'Ru (finite-horizon LQR, backward Riccati recursion)."""
    p = qf
    gains = []
    for t in reversed(range(T)):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        gains.append(k)
        q_t = q if t > 0 else np.zeros_like(q)  # x_0 is given: it carries no cost
        p = q_t + a.T @ p @ (a - b @ k)
    gains = gains[::-1]
    x, us = x0, []
    for k in gains:
        u = -k @ x
        us.append(u)
        x = a @ x + b @ u
    us = np.array(us)
    return us, _cost_np(a, b, q, qf, r, x0, us)


def _cost_np(a, b, q, qf, r, x0, us):
    x, c = x0, 0.0
    for t, u in enumerate(us):
        c += u @ r @ u
        x = a @ x + b @ u
        c += x @ (qf if t == T - 1 else q) @ x
    return c


def _batch_least_squares(a, b, q, qf, r, x0):
    """The same optimum from the stacked quadratic: x = F x0 + G u."""
    f = np.vstack([np.linalg.matrix_power(a, t + 1) for t in range(T)])
    g = np.zeros((T * N_X, T * N_U))
    for t in range(T):
        for s in range(t + 1):
            g[t * N_X:(t + 1) * N_X, s * N_U:(s + 1) * N_U] = np.linalg.matrix_power(a, t - s) @ b
    qbar = scipy_linalg.block_diag(*([q] * (T - 1) + [qf]))
    rbar = scipy_linalg.block_diag(*([r] * T))
    u = scipy_linalg.solve(g.T @ qbar @ g + rbar, -g.T @ qbar @ f @ x0, assume_a="pos")
    return u.reshape(T, N_U)


def _model_and_cost(a, b, q, qf, r):
    a, b, q, qf, r = (jnp.asarray(m) for m in (a, b, q, qf, r))

    def model_fn(x0, actions):  # [N, T, m] -> [N, T + 1, n]
        def one(u_seq):
            def stepf(x, u):
                x = a @ x + b @ u
                return x, x
            _, xs = jax.lax.scan(stepf, x0, u_seq)
            return jnp.concatenate([x0[None], xs], axis=0)
        return jax.vmap(one)(actions)

    def cost_fn(states, actions, goal):
        x = states[:, 1:] - goal
        qs = jnp.concatenate([jnp.broadcast_to(q, (T - 1, N_X, N_X)), qf[None]], axis=0)
        cx = jnp.einsum("tij,ntj,nti->n", qs, x, x)
        cu = jnp.einsum("ij,ntj,nti->n", r, actions, actions)
        return cx + cu

    return model_fn, cost_fn


@pytest.fixture(scope="module")
def lqr():
    a, b, q, qf, r, x0 = _problem()
    u_star, c_star = _riccati(a, b, q, qf, r, x0)
    return (a, b, q, qf, r, x0), u_star, c_star


def test_riccati_reference_is_the_least_squares_optimum(lqr):
    prob, u_star, c_star = lqr
    np.testing.assert_allclose(u_star, _batch_least_squares(*prob), rtol=1e-9, atol=1e-12)
    # inside the planners' action bounds, so the bounded problem has the same optimum
    assert np.abs(u_star).max() < 0.7
    zero = _cost_np(*prob, np.zeros((T, N_U)))
    assert c_star < 0.8 * zero


def _solve(kind, prob, **kw):
    a, b, q, qf, r, x0 = prob
    model_fn, cost_fn = _model_and_cost(a, b, q, qf, r)
    cfg = PlannerConfig(kind=kind, horizon=T, **kw)
    objective = planners.make_objective(model_fn, cost_fn, jnp.asarray(x0), jnp.zeros(N_X))
    run = jax.jit(lambda m, k: planners.plan(cfg, objective, m, k))
    return run(jnp.zeros((T, N_U)), jax.random.key(0))


def test_gradient_planner_matches_lqr(lqr):
    prob, u_star, c_star = lqr
    with enable_x64():
        res = _solve("grad", prob, grad_iterations=3000, grad_lr=0.02)
        u = np.asarray(res.actions)
    assert u.dtype == np.float64
    np.testing.assert_allclose(u, u_star, atol=1e-5)
    np.testing.assert_allclose(float(res.cost), c_star, rtol=1e-8)


@pytest.mark.parametrize("kind", ["cem", "mppi", "cem_grad"])
def test_sampling_planners_reach_the_lqr_cost(lqr, kind):
    prob, u_star, c_star = lqr
    res = _solve(kind, prob, samples=512, elites=32, iterations=30, init_std=0.5,
                 min_std=0.005, temperature=0.5, momentum=0.1, grad_iterations=200,
                 grad_lr=0.02)
    cost = _cost_np(*prob, np.asarray(res.actions, np.float64))
    assert cost <= 1.03 * c_star, (kind, cost, c_star)
    np.testing.assert_allclose(float(res.cost), cost, rtol=1e-4)
    if kind == "cem_grad":  # the refinement brings it to the optimum itself
        np.testing.assert_allclose(cost, c_star, rtol=1e-4)


def test_warm_start_shift_and_bad_inputs():
    acts = jnp.arange(12.0).reshape(4, 3)
    np.testing.assert_array_equal(planners.shift(acts, 1),
                                  np.concatenate([acts[1:], acts[-1:]]))
    np.testing.assert_array_equal(planners.shift(acts, 0), acts)
    with pytest.raises(ValueError, match="n=5 is invalid"):
        planners.shift(acts, 5)
    cfg = PlannerConfig(horizon=4)
    with pytest.raises(ValueError, match=r"mean0: expected shape \[horizon=4, A\]"):
        planners.plan(cfg, lambda a: jnp.sum(a, axis=(1, 2)), jnp.zeros((3, 2)),
                      jax.random.key(0))
    with pytest.raises(TypeError, match="expected a PlannerConfig"):
        planners.plan({"kind": "cem"}, lambda a: a, jnp.zeros((4, 2)), jax.random.key(0))


def test_non_finite_costs_are_never_chosen():
    """A model that returns NaN for some sequences (a failed solve): the planner avoids them."""
    def objective(a):
        c = jnp.sum(jnp.square(a - 0.3), axis=(1, 2))
        return jnp.where(a[:, 0, 0] > 0.2, jnp.nan, c)  # the optimum itself is poisoned
    cfg = PlannerConfig(kind="cem", horizon=3, samples=64, elites=8, iterations=5)
    res = planners.plan(cfg, objective, jnp.zeros((3, 2)), jax.random.key(1))
    assert np.isfinite(float(res.cost)) and float(res.actions[0, 0]) <= 0.2


@pytest.mark.parametrize("bad, match", [
    (dict(kind="lbfgs"), "kind"), (dict(elites=300, samples=256), "elites"),
    (dict(execute=9, horizon=8), "execute"), (dict(min_std=1.0, init_std=0.5), "min_std"),
    (dict(momentum=1.0), "momentum"), (dict(samples=1), "samples")])
def test_bad_planner_config_raises(bad, match):
    with pytest.raises(ValueError, match=f"PlannerConfig.{match}="):
        PlannerConfig(**bad)
