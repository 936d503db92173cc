"""Metrics against hand-computed cases, empty masks and empty classes included."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from contactjax.eval import metrics as M


def test_latent_rollout_error_hand_case():
    x = jnp.array([[[0.0, 0.0], [1.0, 2.0]]])
    xh = jnp.array([[[0.0, 0.0], [0.0, 0.0]]])
    np.testing.assert_allclose(M.latent_rollout_error(x, xh), [[0.0, 5.0]])


def test_latent_scale_is_mean_squared_deviation():
    x = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 2.0], [0.0, -2.0]])
    # mean is 0; squared norms 1, 1, 4, 4
    assert float(M.latent_scale(jnp.asarray(x))) == pytest.approx(2.5)


def test_mask_iou_hand_cases_and_empty_masks():
    pred = jnp.array([[[1, 1], [0, 0]], [[0, 0], [0, 0]], [[0, 0], [0, 0]], [[1, 0], [0, 0]]])
    gt = jnp.array([[[1, 0], [1, 0]], [[0, 0], [0, 0]], [[0, 1], [0, 0]], [[0, 0], [0, 0]]])
    np.testing.assert_allclose(M.mask_iou(pred, gt), [1 / 3, 1.0, 0.0, 0.0])


def test_mask_cross_entropy_matches_probability_formula():
    rng = np.random.default_rng(0)
    logits = rng.normal(0, 3, (3, 4, 5))
    mask = (rng.random((3, 4, 5)) > 0.5).astype(np.float64)
    p = 1 / (1 + np.exp(-logits))
    ref = -(mask * np.log(p) + (1 - mask) * np.log(1 - p)).mean(axis=(-2, -1))
    np.testing.assert_allclose(M.mask_cross_entropy(jnp.asarray(logits, jnp.float32),
                                                    jnp.asarray(mask)), ref, rtol=1e-5)
    # logit 0 is p = 1/2 everywhere: ln 2 whatever the mask
    ce0 = M.mask_cross_entropy(jnp.zeros((4, 4)), jnp.asarray(mask[0, :4, :4]))
    np.testing.assert_allclose(ce0, math.log(2), rtol=1e-6)


def test_masked_flow_errors_hand_case_and_empty_mask():
    flow = np.zeros((2, 2, 3, 2), np.float32)
    flow_hat = np.zeros_like(flow)
    mask = np.zeros((2, 2, 3), np.float32)
    mask[0, 0, 0] = 1
    mask[0, 1, 2] = 1
    flow_hat[0, 0, 0] = (3.0, 4.0)  # error 5 px on the first mask pixel
    flow_hat[0, 1, 1] = (100.0, 100.0)  # off the mask: ignored
    flow_hat[1] = 7.0  # second image has an empty mask
    mse, epe, w = M.masked_flow_errors(jnp.asarray(flow_hat), jnp.asarray(flow), jnp.asarray(mask))
    np.testing.assert_allclose(mse, [12.5, 0.0])
    np.testing.assert_allclose(epe, [2.5, 0.0])
    np.testing.assert_allclose(w, [1.0, 0.0])


def test_masked_flow_gradient_is_finite_at_zero_error():
    f = lambda fh: M.masked_flow_errors(fh, jnp.zeros((2, 2, 2)), jnp.ones((2, 2)))[1]
    g = jax.grad(f)(jnp.zeros((2, 2, 2)))
    assert np.all(np.isfinite(g))


def test_reconstruction_metrics_under_jit_and_vmap():
    rng = np.random.default_rng(1)
    logits = jnp.asarray(rng.normal(size=(3, 2, 4, 4)), jnp.float32)
    mask = jnp.asarray(rng.random((3, 2, 4, 4)) > 0.5, jnp.float32)
    flow = jnp.asarray(rng.normal(size=(3, 2, 4, 4, 2)), jnp.float32)
    r = jax.jit(M.reconstruction_metrics)(logits, flow, mask, flow)
    assert r.mask_iou.shape == (3, 2)
    np.testing.assert_allclose(r.flow_epe, 0.0, atol=1e-6)
    rv = jax.vmap(M.reconstruction_metrics)(logits, flow, mask, flow)
    np.testing.assert_allclose(rv.mask_ce, r.mask_ce, rtol=1e-6)
    inter = np.sum((np.asarray(logits) > 0) & (np.asarray(mask) > 0), axis=(-2, -1))
    union = np.sum((np.asarray(logits) > 0) | (np.asarray(mask) > 0), axis=(-2, -1))
    np.testing.assert_allclose(r.mask_iou, np.where(union > 0, inter / np.maximum(union, 1), 1))


def test_weighted_mean_ignores_undefined_values():
    v = jnp.array([[1.0, jnp.nan], [3.0, 4.0]])
    w = jnp.array([[1.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(M.weighted_mean(v, w, axis=0), [2.0, 4.0])
    np.testing.assert_allclose(M.weighted_mean(v, jnp.zeros_like(w), axis=0), [0.0, 0.0])


def test_classification_scores_hand_case():
    prob = jnp.array([0.9, 0.8, 0.2, 0.6, 0.1, 0.4])
    label = jnp.array([1, 1, 1, 0, 0, 0])
    c = M.confusion_counts(prob, label)
    assert (float(c.tp), float(c.fp), float(c.fn), float(c.tn)) == (2, 1, 1, 2)
    s = M.classification_scores(c)
    assert float(s["accuracy"]) == pytest.approx(4 / 6)
    assert float(s["precision"]) == pytest.approx(2 / 3)
    assert float(s["recall"]) == pytest.approx(2 / 3)
    assert float(s["f1"]) == pytest.approx(2 / 3)


def test_classification_scores_with_empty_classes():
    # no positives anywhere, none predicted: perfect
    s = M.classification_scores(M.confusion_counts(jnp.zeros(4), jnp.zeros(4)))
    assert [float(s[k]) for k in ("accuracy", "precision", "recall", "f1")] == [1, 1, 1, 1]
    # positives exist, none predicted: precision 0 (missed), recall 0, F1 0
    s = M.classification_scores(M.confusion_counts(jnp.zeros(4), jnp.array([1, 0, 0, 0])))
    assert [float(s[k]) for k in ("precision", "recall", "f1")] == [0, 0, 0]
    assert float(s["accuracy"]) == pytest.approx(0.75)
    # no actual positives, one false alarm: recall 0, precision 0
    s = M.classification_scores(M.confusion_counts(jnp.array([0.9, 0, 0]), jnp.zeros(3)))
    assert [float(s[k]) for k in ("precision", "recall", "f1")] == [0, 0, 0]
    # all positive, all found
    s = M.classification_scores(M.confusion_counts(jnp.ones(3), jnp.ones(3)))
    assert [float(s[k]) for k in ("accuracy", "precision", "recall", "f1")] == [1, 1, 1, 1]
    # no samples at all
    s = M.classification_scores(M.confusion_counts(jnp.zeros(0), jnp.zeros(0)))
    assert float(s["accuracy"]) == 0.0 and float(s["f1"]) == 1.0


def test_confusion_counts_per_horizon_axis():
    prob = jnp.array([[0.9, 0.1], [0.9, 0.9]])
    label = jnp.array([[1, 1], [0, 1]])
    c = M.confusion_counts(prob, label, axis=0)
    np.testing.assert_allclose(c.tp, [1, 1])
    np.testing.assert_allclose(c.fp, [1, 0])
    np.testing.assert_allclose(c.fn, [0, 1])


def test_yaw_from_quat_matches_scipy_intrinsic_zyx():
    r = Rotation.random(20, random_state=3)
    xyzw = r.as_quat()
    wxyz = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    ref = r.as_euler("ZYX")[:, 0]
    got = np.asarray(M.yaw_from_quat(jnp.asarray(wxyz, jnp.float32)))
    np.testing.assert_allclose(np.angle(np.exp(1j * (got - ref))), 0.0, atol=1e-5)


def test_angle_and_position_errors():
    np.testing.assert_allclose(M.angle_error_deg(jnp.array([math.pi - 0.01]),
                                                 jnp.array([-math.pi + 0.01])),
                               [math.degrees(0.02)], rtol=1e-4)
    np.testing.assert_allclose(M.position_error_cm(jnp.array([0.03, 0.04]), jnp.zeros(2)), 5.0,
                               rtol=1e-6)
