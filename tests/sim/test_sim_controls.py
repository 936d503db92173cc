"""Control generators: OU statistics against the analytic process, bounds, scripted feedback."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax.config import ControlConfig
from contactjax.sim import controls


def test_ou_matches_analytic_statistics():
    """Stationary std sigma / sqrt(2 theta) and lag-k autocorrelation exp(-theta k dt)."""
    theta, sigma, dt = 2.0, 0.8, 0.025
    keys = jax.random.split(jax.random.key(0), 400)
    xs = jax.vmap(lambda k: controls.ou_sequence(k, 200, dt, theta, sigma, dim=5))(keys)
    x = np.asarray(xs, np.float64)  # [400, 200, 5]
    std = sigma / np.sqrt(2 * theta)
    assert abs(x.std() - std) < 0.03 * std
    assert abs(x.mean()) < 0.02
    for lag in (1, 10):
        a, b = x[:, :-lag].ravel(), x[:, lag:].ravel()
        rho = np.corrcoef(a, b)[0, 1]
        assert abs(rho - np.exp(-theta * lag * dt)) < 0.02, (lag, rho)


def test_plans_and_controls_respect_bounds_under_jit_vmap():
    cfg = ControlConfig(ou_sigma=5.0, push_noise=3.0)  # large noise: clipping must hold
    keys = jax.random.split(jax.random.key(1), 64)
    plans = jax.jit(jax.vmap(lambda k: controls.sample_plan(k, cfg, 30, 0.025, 2)))(keys)
    assert plans.ou.shape == (64, 30, 5)
    assert np.all(np.abs(plans.ou) <= 1.0)
    assert set(np.unique(plans.target).tolist()) <= {0, 1}
    lo, hi = controls.OVERSHOOT_RANGE
    assert np.all((plans.overshoot >= lo) & (plans.overshoot <= hi))

    def run(plan):
        far = jnp.array([[5.0, -5.0], [3.0, 3.0]])  # huge errors: saturating feedback
        return jax.vmap(lambda t: controls.control_at(plan, t, jnp.zeros(2), jnp.zeros(2),
                                                      jnp.array(2.0), jnp.array(9.0), far,
                                                      6.0, 0.2))(jnp.arange(30))

    u = np.asarray(jax.jit(jax.vmap(run))(plans))
    assert u.shape == (64, 30, 5) and np.all(np.abs(u) <= 1.0)
    # random trajectories use the OU plan verbatim
    rand = ~np.asarray(plans.scripted)
    np.testing.assert_array_equal(u[rand], np.asarray(plans.ou)[rand])


def test_p_scripted_fraction():
    cfg = ControlConfig(p_scripted=0.3)
    keys = jax.random.split(jax.random.key(2), 2000)
    s = jax.vmap(lambda k: controls.sample_plan(k, cfg, 4, 0.025, 1).scripted)(keys)
    assert abs(float(np.mean(s)) - 0.3) < 0.04  # 4 sigma of a binomial(2000, 0.3)


def test_scripted_feedback_pushes_through_the_object():
    """At rest on the target point the feedback equals the spring feed-forward p*/reach; the
    push points from the pusher through the object."""
    obj = jnp.array([0.05, 0.02])
    p = jnp.array([-0.1, 0.02])
    u = controls.scripted_control(p, jnp.zeros(2), obj, jnp.array(0.03), 6.0, 0.2)
    target = np.array([0.08, 0.02])
    np.testing.assert_allclose(u, target / 0.2 + 6.0 * (target - np.asarray(p)), rtol=1e-6)
    # from beyond the object the target flips to the object's other side: the policy always
    # aims through the object as seen from the pusher
    q = jnp.array([0.08, 0.02])
    back = controls.scripted_control(q, jnp.zeros(2), obj, jnp.array(0.03), 6.0, 0.2)
    target_back = np.array([0.02, 0.02])
    np.testing.assert_allclose(back, target_back / 0.2 + 6.0 * (target_back - np.asarray(q)),
                               rtol=1e-5)
    # velocity damping opposes motion
    moving = controls.scripted_control(p, jnp.array([1.0, 0.0]), obj, jnp.array(0.03), 6.0, 0.2)
    np.testing.assert_allclose(np.asarray(u) - np.asarray(moving),
                               [controls.DAMPING_GAIN, 0.0], atol=1e-6)


@pytest.mark.parametrize("bad", [dict(p_scripted=1.5), dict(ou_theta=-1.0),
                                 dict(push_noise=float("nan"))])
def test_bad_control_config_raises(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        ControlConfig(**bad)
