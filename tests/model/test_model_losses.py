"""Losses (eqs. 14-16, 19) against hand-computed numpy values on tiny arrays."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax.model import losses


def _bce_by_hand(z, y):
    p = 1.0 / (1.0 + math.exp(-z))
    return -(y * math.log(p) + (1 - y) * math.log(1 - p))


def test_mask_loss_matches_hand_computed():
    z = np.array([[0.0, 2.0], [-1.0, 3.0]], np.float32)
    y = np.array([[1.0, 0.0], [0.0, 1.0]], np.float32)
    want = np.mean([_bce_by_hand(a, b) for a, b in zip(z.ravel(), y.ravel(), strict=True)])
    # Independent arithmetic for one entry: z=0, y=1 -> ln 2.
    assert _bce_by_hand(0.0, 1.0) == pytest.approx(math.log(2.0))
    np.testing.assert_allclose(losses.mask_loss(jnp.asarray(z), jnp.asarray(y)), want, rtol=1e-6)


def test_cross_entropy_is_stable_for_huge_logits():
    z = jnp.array([1e4, -1e4, 80.0, -80.0])
    y = jnp.array([1.0, 0.0, 0.0, 1.0])
    v = losses.sigmoid_cross_entropy(z, y)
    np.testing.assert_allclose(v, [0.0, 0.0, 80.0, 80.0], atol=1e-6)
    g = jax.grad(lambda z: losses.contact_loss(z, y))(z)
    assert np.all(np.isfinite(g))
    # d/dz mean BCE = (sigmoid(z) - y) / n
    np.testing.assert_allclose(g, np.array([0.0, 0.0, 1.0, -1.0]) / 4, atol=1e-6)


def test_flow_loss_matches_hand_computed():
    # 1 image of 1x2 pixels, 2 flow components.
    pred = np.array([[[1.0, 2.0], [0.5, -1.0]]], np.float32)
    flow = np.array([[[3.0, 2.0], [10.0, 10.0]]], np.float32)
    mask = np.array([[1.0, 0.0]], np.float32)
    # pixel 0: (3-1)^2 + (2-2)^2 = 4; pixel 1 is masked out -> 0; mean over 2 pixels = 2.
    got = losses.flow_loss(jnp.asarray(pred), jnp.asarray(flow), jnp.asarray(mask))
    assert float(got) == pytest.approx(2.0)


def test_contact_loss_matches_hand_computed():
    z = np.array([[0.5, -2.0, 4.0]], np.float32)
    c = np.array([[1.0, 1.0, 0.0]], np.float32)
    want = (_bce_by_hand(0.5, 1) + _bce_by_hand(-2.0, 1) + _bce_by_hand(4.0, 0)) / 3
    np.testing.assert_allclose(losses.contact_loss(jnp.asarray(z), jnp.asarray(c)), want,
                               rtol=1e-6)


def test_rollout_loss_matches_hand_computed_and_target_modes():
    x_hat = jnp.array([[[1.0, 0.0], [2.0, 2.0]]])  # B=1, H=2, D=2
    x_tgt = jnp.array([[[0.0, 0.0], [2.0, 4.0]]])
    # squared errors 1, 0, 0, 4 -> mean 5/4
    assert float(losses.rollout_loss(x_hat, x_tgt)) == pytest.approx(1.25)
    g_grad = jax.grad(lambda t: losses.rollout_loss(x_hat, t, target="grad"))(x_tgt)
    g_stop = jax.grad(lambda t: losses.rollout_loss(x_hat, t, target="stop"))(x_tgt)
    np.testing.assert_allclose(g_grad, 2 * (x_tgt - x_hat) / 4)
    np.testing.assert_allclose(g_stop, 0.0)
    # variance scale: component variances over the 2 samples: [(0-1)^2, (0-2)^2] = [1, 4]/... :
    # col 0 values (0, 2): var 1; col 1 values (0, 4): var 4; mean var 2.5.
    v = losses.rollout_loss(x_hat, x_tgt, scale="variance", eps=0.0)
    assert float(v) == pytest.approx(1.25 / 2.5)
    # Scaling every latent by a shrinks the unscaled loss by a^2 but leaves the scaled one alone.
    a = 0.1
    np.testing.assert_allclose(losses.rollout_loss(a * x_hat, a * x_tgt, scale="variance",
                                                   eps=0.0), v, rtol=1e-5)


def test_rollout_loss_bad_arguments():
    x = jnp.zeros((1, 2, 3))
    with pytest.raises(ValueError, match="target='bad'"):
        losses.rollout_loss(x, x, target="bad")
    with pytest.raises(ValueError, match="scale='bad'"):
        losses.rollout_loss(x, x, scale="bad")
    with pytest.raises(ValueError, match="x_target has shape"):
        losses.rollout_loss(x, jnp.zeros((1, 2, 4)))
