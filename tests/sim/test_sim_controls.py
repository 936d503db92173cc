"""Control generators: OU statistics against the analytic process, bounds, scripted feedback."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax.config import ControlConfig
from contactjax.sim import controls

THETA, SIGMA, DT, T_PLAN, N_KEYS = 2.0, 0.8, 0.025, 60, 1000
# large noise so that clipping is exercised; p_scripted away from the default
CFG = ControlConfig(p_scripted=0.3, ou_sigma=5.0, push_noise=3.0)


@pytest.fixture(scope="module")
def batch():
    """One compiled program: N_KEYS plans (2 objects) and raw OU paths."""
    def one(k):
        plan = controls.sample_plan(k, CFG, T_PLAN, DT, 2)
        raw = controls.ou_sequence(jax.random.fold_in(k, 7), T_PLAN, DT, THETA, SIGMA, dim=5)
        return plan, raw

    return jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(0), N_KEYS))


def test_ou_matches_analytic_statistics(batch):
    """Stationary std sigma / sqrt(2 theta) and lag-k autocorrelation exp(-theta k dt)."""
    x = np.asarray(batch[1], np.float64)  # [N_KEYS, T, 5]
    std = SIGMA / np.sqrt(2 * THETA)
    assert abs(x.std() - std) < 0.03 * std
    assert abs(x.mean()) < 0.02
    for lag in (1, 10):
        a, b = x[:, :-lag].ravel(), x[:, lag:].ravel()
        rho = np.corrcoef(a, b)[0, 1]
        assert abs(rho - np.exp(-THETA * lag * DT)) < 0.02, (lag, rho)


def test_plans_and_controls_respect_bounds_under_jit_vmap(batch):
    plans = jax.tree.map(lambda x: x[:64], batch[0])
    assert plans.ou.shape == (64, T_PLAN, 5)
    assert np.all(np.abs(batch[0].ou) <= 1.0)
    assert set(np.unique(batch[0].target).tolist()) == {0, 1}
    lo, hi = controls.OVERSHOOT_RANGE
    assert np.all((batch[0].overshoot >= lo) & (batch[0].overshoot <= hi))

    def run(plan):
        far = jnp.array([[5.0, -5.0], [3.0, 3.0]])  # huge errors: saturating feedback
        return jax.vmap(lambda t: controls.control_at(plan, t, jnp.zeros(2), jnp.zeros(2),
                                                      jnp.array(2.0), jnp.array(9.0), far,
                                                      6.0, 0.2))(jnp.arange(T_PLAN))

    u = np.asarray(jax.jit(jax.vmap(run))(plans))
    assert u.shape == (64, T_PLAN, 5) and np.all(np.abs(u) <= 1.0)
    assert np.any(np.abs(u) == 1.0)  # saturated somewhere: the clip acted
    # random trajectories use the OU plan verbatim
    rand = ~np.asarray(plans.scripted)
    np.testing.assert_array_equal(u[rand], np.asarray(plans.ou)[rand])


def test_p_scripted_fraction(batch):
    frac = float(np.mean(batch[0].scripted))
    assert abs(frac - CFG.p_scripted) < 4 * np.sqrt(0.3 * 0.7 / N_KEYS)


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
