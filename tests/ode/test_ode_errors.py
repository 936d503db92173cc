"""Failure is never silent: status codes inside jit, clear exceptions outside, bad inputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax.ode import (
    INVALID_TS,
    MAX_STEPS_REACHED,
    NONFINITE,
    SUCCESS,
    ODESolveError,
    odeint,
    odeint_controls,
    solve,
)

TS = jnp.linspace(0.0, 1.0, 5)


def _decay(y, t):
    return -y


def _stiff(y, t):
    # Prothero–Robinson: stiff with lambda = -1e5; an explicit solver needs ~1e5 steps.
    return -1e5 * (y - jnp.cos(t)) - jnp.sin(t)


def test_max_steps_exhaustion_raises_outside_jit():
    with pytest.raises(ODESolveError, match="max_steps reached"):
        odeint(_stiff, jnp.array([1.0]), TS, max_steps=50)


def test_stiff_problem_reports_failure_inside_jit():
    sol = jax.jit(lambda y0: solve(_stiff, y0, TS, max_steps=50))(jnp.array([1.0]))
    assert int(sol.status) == MAX_STEPS_REACHED
    assert int(sol.stats.num_steps) == 50
    assert int(sol.stats.num_accepted) + int(sol.stats.num_rejected) == 50
    assert float(sol.t_final) < 1.0
    ys = np.asarray(sol.ys)
    assert np.isnan(ys[-1]).all() and np.isfinite(ys[0]).all()
    # odeint inside jit cannot raise: the unreached save times are NaN instead.
    ys_jit = jax.jit(lambda y0: odeint(_stiff, y0, TS, max_steps=50))(jnp.array([1.0]))
    assert np.isnan(np.asarray(ys_jit)[-1]).all()


def test_nan_in_vector_field_is_reported():
    def bad(y, t):
        return jnp.where(t > 0.3, jnp.nan, -y)

    sol = solve(bad, jnp.array([1.0, 2.0]), TS)
    assert int(sol.status) == NONFINITE
    with pytest.raises(ODESolveError, match="NaN"):
        odeint(bad, jnp.array([1.0, 2.0]), TS)
    sol0 = solve(lambda y, t: y * jnp.nan, jnp.array([1.0]), TS)
    assert int(sol0.status) == NONFINITE and int(sol0.stats.num_steps) == 0


def test_blow_up_reports_failure():
    # y' = y^2, y(0) = 1 blows up at t = 1: the solve must not claim success.
    sol = solve(lambda y, t: y**2, jnp.array([1.0]), jnp.array([0.0, 0.5, 2.0]))
    assert int(sol.status) != SUCCESS
    assert np.isfinite(np.asarray(sol.ys)[1]).all()


def test_traced_non_monotone_ts_gives_status():
    sol = jax.jit(lambda ts: solve(_decay, jnp.array([1.0]), ts))(jnp.array([0.0, 1.0, 0.5]))
    assert int(sol.status) == INVALID_TS


@pytest.mark.parametrize(("kwargs", "exc", "match"), [
    (dict(ts=np.array([0.0, 1.0, 0.5])), ValueError, "strictly monotone"),
    (dict(ts=np.array([0.0, 0.0, 1.0])), ValueError, "strictly monotone"),
    (dict(ts=np.array([0.0])), ValueError, "at least 2"),
    (dict(ts=np.zeros((2, 2))), ValueError, "1-D"),
    (dict(rtol=0.0), ValueError, "rtol must be a finite number > 0"),
    (dict(rtol=-1e-3), ValueError, "rtol"),
    (dict(atol=float("nan")), ValueError, "atol"),
    (dict(rtol=jnp.array(1e-3)), TypeError, "rtol must be a Python or NumPy real"),
    (dict(max_steps=0), ValueError, "max_steps must be an int >= 1"),
    (dict(method="euler"), ValueError, "method must be one of"),
    (dict(adjoint="magic"), ValueError, "adjoint must be one of"),
    (dict(precision="fast"), ValueError, "precision must be one of"),
    (dict(adjoint="backsolve", backsolve_method="rk4"), ValueError,
     "backsolve_method must be one of"),
    (dict(method="bosh3"), ValueError, "no dense output"),
    (dict(stepping="variable"), ValueError, "stepping must be one of"),
    (dict(stepping="fixed", steps_per_interval=0), ValueError,
     "steps_per_interval must be an int >= 1"),
    (dict(stepping="fixed", steps_per_interval=2.0), ValueError, "steps_per_interval"),
    (dict(stepping="fixed", fallback="yes"), TypeError, "fallback must be a bool"),
    (dict(stepping="fixed", method="rk4"), ValueError, "needs an embedded pair"),
    (dict(stepping="fixed", adjoint="backsolve"), ValueError,
     "supports adjoint 'checkpoint' or 'direct'"),
    (dict(stepping="fixed", method="bosh3", fallback=True), ValueError, "no dense output"),
    (dict(y0=jnp.array([1, 2])), TypeError, "floating point"),
    (dict(y0={}), ValueError, "at least one array leaf"),
    (dict(func=lambda y, t: {"a": y}), ValueError, "structure of y0"),
    (dict(func=lambda y, t: jnp.zeros(3)), ValueError, "shape"),
])
def test_bad_inputs_raise(kwargs, exc, match):
    call = dict(func=_decay, y0=jnp.array([1.0, 2.0]), ts=TS)
    call.update(kwargs)
    func, y0, ts = call.pop("func"), call.pop("y0"), call.pop("ts")
    with pytest.raises(exc, match=match):
        odeint(func, y0, ts, **call)


def test_bad_controls_raise():
    with pytest.raises(ValueError, match="leading axis of len"):
        odeint_controls(lambda y, t, u: -y + u, jnp.zeros(2), TS, jnp.zeros((5, 2)))


def test_dense_output_needs_dormand_prince():
    """Another pair may only be used for landing solves (backsolve's backward pass)."""
    from contactjax.ode._loop import Options, integrate
    from contactjax.ode.runge_kutta import BOSH3

    opts = Options(rtol=1e-5, atol=1e-6, max_steps=16, tableau=BOSH3)
    with pytest.raises(ValueError, match="dense output"):
        integrate(lambda y, t, seg, a: -y, jnp.ones(2), jnp.asarray(TS), (), opts)
