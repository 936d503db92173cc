"""The linear probe recovers a known linear map; pose targets and errors in physical units."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from contactjax.eval import probes as P


def test_probe_recovers_known_linear_map():
    rng = np.random.default_rng(0)
    z = rng.normal(2.0, 3.0, (500, 6))
    w = rng.normal(size=(6, 9))
    b = rng.normal(size=9)
    y = z @ w + b
    probe = P.fit_linear_probe(z, y)
    assert float(probe.ridge) <= 1e-4  # noise-free: the weakest ridge on the grid wins
    zt = rng.normal(2.0, 3.0, (50, 6))
    np.testing.assert_allclose(P.apply_probe(probe, jnp.asarray(zt, jnp.float32)), zt @ w + b,
                               atol=2e-3 * np.abs(zt @ w + b).max())
    # the standardised weights map back to the true ones
    np.testing.assert_allclose(np.asarray(probe.w) / np.asarray(probe.sd)[:, None], w, rtol=1e-4,
                               atol=1e-4)


def test_probe_with_fixed_ridge_shrinks_weights():
    rng = np.random.default_rng(1)
    z = rng.normal(size=(200, 3))
    y = z @ np.array([[1.0], [2.0], [-1.0]])
    weak = P.fit_linear_probe(z, y, ridge=0.0)
    strong = P.fit_linear_probe(z, y, ridge=10.0)
    assert np.linalg.norm(strong.w) < 0.5 * np.linalg.norm(weak.w)
    # ridge on the centred, standardised Gram matrix: w = (G + lam I)^-1 Z^T y with lam = 10 tr/d
    zs = (z - z.mean(0)) / z.std(0)
    g = zs.T @ zs
    ref = np.linalg.solve(g + 10.0 * np.trace(g) / 3 * np.eye(3), zs.T @ (y - y.mean(0)))
    np.testing.assert_allclose(strong.w, ref, rtol=1e-5)


def test_pose_targets_and_errors():
    yaw = 0.7
    quat = jnp.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    qpos = jnp.array([0.1, -0.2, 0.05, 0.3, -0.4])
    y = P.pose_targets(jnp.array([0.01, 0.02, 0.03]), quat, qpos)
    np.testing.assert_allclose(y, [0.01, 0.02, math.cos(yaw), math.sin(yaw), 0.1, -0.2, 0.05, 0.3,
                                   -0.4], atol=1e-6)
    y_hat = y.at[0].add(0.03).at[1].add(0.04)  # 5 cm off in the plane
    y_hat = y_hat.at[2].set(math.cos(yaw + 0.1)).at[3].set(2 * math.sin(yaw + 0.1))  # not unit
    y_hat = y_hat.at[6].add(0.01).at[8].add(math.radians(3.0))
    e = P.pose_errors(y_hat, y)
    assert float(e["object_pos_cm"]) == pytest.approx(5.0, rel=1e-5)
    # atan2 of a non-unit (cos, sin) still reads a heading
    ref = math.degrees(math.atan2(2 * math.sin(yaw + 0.1), math.cos(yaw + 0.1)) - yaw)
    assert float(e["object_yaw_deg"]) == pytest.approx(ref, rel=1e-4)
    assert float(e["pusher_pos_cm"]) == pytest.approx(1.0, rel=1e-4)
    assert float(e["pusher_yaw_deg"]) == pytest.approx(0.0, abs=1e-4)
    assert float(e["finger_deg"]) == pytest.approx(3.0, rel=1e-4)


@pytest.mark.parametrize("n", [1, 2])
def test_yaw_error_respects_the_object_symmetry(n):
    yaw = np.linspace(-3.0, 3.0, 7)
    quat = lambda a: jnp.stack([jnp.cos(a / 2), 0 * a, 0 * a, jnp.sin(a / 2)], axis=-1)
    pos, qpos = jnp.zeros((7, 3)), jnp.zeros((7, 5))
    y = P.pose_targets(pos, quat(jnp.asarray(yaw)), qpos, n)
    for off, want in ((0.2, 0.2), (math.pi, 0.0 if n == 2 else math.pi),
                      (math.pi + 0.3, 0.3 if n == 2 else math.pi - 0.3)):
        y_hat = P.pose_targets(pos, quat(jnp.asarray(yaw + off)), qpos, n)
        np.testing.assert_allclose(P.pose_errors(y_hat, y, n)["object_yaw_deg"],
                                   math.degrees(want), atol=2e-3)
    assert P.yaw_symmetry("box") == 2 and P.yaw_symmetry("mesh") == 1


def test_sphere_yaw_is_unobservable():
    y = P.pose_targets(jnp.zeros(3), jnp.array([1.0, 0, 0, 0]), jnp.zeros(5),
                       P.yaw_symmetry("sphere"))
    assert math.isnan(float(P.pose_errors(y, y, 0)["object_yaw_deg"]))
    with pytest.raises(ValueError, match="kind"):
        P.yaw_symmetry("torus")


def test_errors():
    with pytest.raises(ValueError, match="same N"):
        P.fit_linear_probe(np.zeros((3, 2)), np.zeros((4, 1)))
    with pytest.raises(ValueError, match="at least 2 samples"):
        P.fit_linear_probe(np.zeros((1, 2)), np.zeros((1, 1)))
    with pytest.raises(ValueError, match="finite"):
        P.fit_linear_probe(np.full((3, 2), np.inf), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="ridge"):
        P.fit_linear_probe(np.zeros((3, 2)), np.zeros((3, 1)), ridge=-1.0)
