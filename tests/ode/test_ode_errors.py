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
    Adjoint,
    Method,
    ODESolveError,
    PIController,
    StepController,
    config_kwargs,
    odeint,
    odeint_controls,
    solve,
)

TS = jnp.linspace(0.0, 1.0, 5)
FIFTY = StepController(max_steps=50)


def _decay(y, t):
    return -y


def _stiff(y, t):
    # Prothero–Robinson: stiff with lambda = -1e5; an explicit solver needs ~1e5 steps.
    return -1e5 * (y - jnp.cos(t)) - jnp.sin(t)


def test_max_steps_exhaustion_raises_outside_jit():
    with pytest.raises(ODESolveError, match="max_steps reached"):
        odeint(_stiff, jnp.array([1.0]), TS, controller=FIFTY)


def test_stiff_problem_reports_failure_inside_jit():
    sol = jax.jit(lambda y0: solve(_stiff, y0, TS, controller=FIFTY))(jnp.array([1.0]))
    assert int(sol.status) == MAX_STEPS_REACHED
    assert int(sol.stats.num_steps) == 50
    assert int(sol.stats.num_accepted) + int(sol.stats.num_rejected) == 50
    assert float(sol.t_final) < 1.0
    ys = np.asarray(sol.ys)
    assert np.isnan(ys[-1]).all() and np.isfinite(ys[0]).all()
    # odeint inside jit cannot raise: the unreached save times are NaN instead.
    ys_jit = jax.jit(lambda y0: odeint(_stiff, y0, TS, controller=FIFTY))(jnp.array([1.0]))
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


def _fixed(**kw):
    return StepController(stepping="fixed", **kw)


# Each case is made inside the test: an option object checks its fields when it is made.
@pytest.mark.parametrize(("make", "exc", "match"), [
    (lambda: dict(ts=np.array([0.0, 1.0, 0.5])), ValueError, "strictly monotone"),
    (lambda: dict(ts=np.array([0.0, 0.0, 1.0])), ValueError, "strictly monotone"),
    (lambda: dict(ts=np.array([0.0])), ValueError, "at least 2"),
    (lambda: dict(ts=np.zeros((2, 2))), ValueError, "1-D"),
    (lambda: dict(controller=StepController(rtol=0.0)), ValueError,
     "rtol must be a finite number > 0"),
    (lambda: dict(controller=StepController(rtol=-1e-3)), ValueError, "rtol"),
    (lambda: dict(controller=StepController(atol=float("nan"))), ValueError, "atol"),
    (lambda: dict(controller=StepController(rtol=jnp.array(1e-3))), TypeError,
     "rtol must be a Python or NumPy real"),
    (lambda: dict(controller=StepController(max_steps=0)), ValueError,
     "max_steps must be an int >= 1"),
    (lambda: dict(controller=StepController(pi=(0.9, 0.2))), TypeError,
     "pi must be a PIController, got tuple"),
    (lambda: dict(method=Method("euler")), ValueError, "method must be one of"),
    (lambda: dict(method=Method("rk4", rk4_substeps=0)), ValueError,
     "rk4_substeps must be an int >= 1"),
    (lambda: dict(adjoint=Adjoint("magic")), ValueError, "adjoint must be one of"),
    (lambda: dict(precision="fast"), ValueError, "precision must be one of"),
    (lambda: dict(adjoint=Adjoint("backsolve", backsolve_method="rk4")), ValueError,
     "backsolve_method must be one of"),
    (lambda: dict(method="bosh3"), TypeError,
     "method must be a contactjax.ode.Method, got str: 'bosh3'"),
    (lambda: dict(controller=PIController()), TypeError,
     "controller must be a contactjax.ode.StepController, got PIController"),
    (lambda: dict(adjoint="direct"), TypeError, "adjoint must be a contactjax.ode.Adjoint"),
    (lambda: dict(method=Method("bosh3")), ValueError, "no dense output"),
    (lambda: dict(controller=StepController(stepping="variable")), ValueError,
     "stepping must be one of"),
    (lambda: dict(controller=_fixed(steps_per_interval=0)), ValueError,
     "steps_per_interval must be an int >= 1"),
    (lambda: dict(controller=_fixed(steps_per_interval=2.0)), ValueError, "steps_per_interval"),
    (lambda: dict(controller=_fixed(fallback="yes")), TypeError, "fallback must be a bool"),
    (lambda: dict(controller=_fixed(), method=Method("rk4")), ValueError,
     "needs an embedded pair"),
    (lambda: dict(controller=_fixed(), adjoint=Adjoint("backsolve")), ValueError,
     "supports adjoint 'checkpoint' or 'direct'"),
    (lambda: dict(controller=_fixed(fallback=True), method=Method("bosh3")), ValueError,
     "no dense output"),
    (lambda: dict(y0=jnp.array([1, 2])), TypeError, "floating point"),
    (lambda: dict(y0={}), ValueError, "at least one array leaf"),
    (lambda: dict(func=lambda y, t: {"a": y}), ValueError, "structure of y0"),
    (lambda: dict(func=lambda y, t: jnp.zeros(3)), ValueError, "shape"),
])
def test_bad_inputs_raise(make, exc, match):
    with pytest.raises(exc, match=match):
        call = dict(func=_decay, y0=jnp.array([1.0, 2.0]), ts=TS)
        call.update(make())
        func, y0, ts = call.pop("func"), call.pop("y0"), call.pop("ts")
        odeint(func, y0, ts, **call)


def test_the_options_are_hashable_static_arguments():
    """Equal options hash equal, so jit with them static compiles once."""
    opts = dict(method=Method("bosh3"), controller=StepController(rtol=1e-4),
                adjoint=Adjoint("direct"))
    again = dict(method=Method("bosh3"), controller=StepController(rtol=1e-4),
                 adjoint=Adjoint("direct"))
    assert hash(tuple(opts.values())) == hash(tuple(again.values())) and opts == again
    traces = []

    def run(y0, method, controller, adjoint):
        traces.append(1)
        return solve(_decay, y0, TS, method=method, controller=controller, adjoint=adjoint,
                     dense=False).ys

    jitted = jax.jit(run, static_argnums=(1, 2, 3))
    a = jitted(jnp.array([1.0]), *opts.values())
    b = jitted(jnp.array([1.0]), *again.values())
    assert len(traces) == 1
    np.testing.assert_allclose(a, b)
    np.testing.assert_allclose(a[:, 0], np.exp(-np.asarray(TS)), rtol=1e-3)


def test_config_kwargs_maps_every_ode_config_field():
    from contactjax.config import ODEConfig

    cfg = ODEConfig(method="bosh3", adjoint="direct", rtol=1e-3, atol=1e-4, max_steps=77,
                    rk4_substeps=5, backsolve_method="bosh3", stepping="fixed",
                    steps_per_interval=3, fixed_fallback=False)
    assert config_kwargs(cfg) == dict(
        method=Method("bosh3", rk4_substeps=5),
        controller=StepController(rtol=1e-3, atol=1e-4, max_steps=77, stepping="fixed",
                                  steps_per_interval=3, fallback=False),
        adjoint=Adjoint("direct", backsolve_method="bosh3"))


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
