"""DMDc, eDMDc and SINDYc recover known systems; hold predicts no change."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from contactjax.eval import baselines as BL

rollout = jax.jit(BL.rollout_baseline)


def _linear_data(stride, n=24, h=6, d=4, m=2, seed=0):
    rng = np.random.default_rng(seed)
    a = np.eye(d) + 0.1 * rng.standard_normal((d, d))
    b = 0.3 * rng.standard_normal((d, m))
    u = rng.uniform(-1, 1, (n, h * stride, m))
    xf = np.zeros((n, h * stride + 1, d))
    xf[:, 0] = rng.standard_normal((n, d))
    for j in range(h * stride):
        xf[:, j + 1] = xf[:, j] @ a.T + u[:, j] @ b.T
    return a, b, u, xf[:, ::stride]


def test_dmdc_recovers_linear_system_with_control():
    a, b, u, x = _linear_data(stride=1)
    for kw in ({}, {"affine": False}, {"rank": 6, "affine": False}):
        mdl = BL.fit_dmdc(x, u, **kw)
        np.testing.assert_allclose(mdl.params["A"], a, atol=1e-6)
        np.testing.assert_allclose(mdl.params["B"], b, atol=1e-6)
        np.testing.assert_allclose(mdl.params["b"], 0.0, atol=1e-6)
    xh = rollout(mdl, jnp.asarray(x[:, 0], jnp.float32), jnp.asarray(u, jnp.float32))
    np.testing.assert_allclose(xh, x, atol=1e-4)


def test_dmdc_with_stride_learns_the_exact_discretisation():
    # two frames per window interval: x_{k+1} = A^2 x_k + A B u_{2k} + B u_{2k+1}
    a, b, u, x = _linear_data(stride=2)
    mdl = BL.fit_dmdc(x, u, stride=2, affine=False)
    np.testing.assert_allclose(mdl.params["A"], a @ a, atol=1e-5)
    np.testing.assert_allclose(mdl.params["B"], np.concatenate([a @ b, b], axis=1), atol=1e-5)
    xh = rollout(mdl, jnp.asarray(x[:, 0], jnp.float32), jnp.asarray(u, jnp.float32))
    assert xh.shape == x.shape
    np.testing.assert_allclose(xh, x, atol=1e-4)


def test_monomial_features():
    z = np.array([[2.0, 3.0]])
    idx = BL.monomial_index(2, 2)
    f = BL.poly_features(z, idx, np)
    # 1, z1, z2, z1^2, z1 z2, z2^2
    np.testing.assert_allclose(f, [[1, 2, 3, 4, 6, 9]])
    np.testing.assert_allclose(BL.poly_features(jnp.asarray(z), idx), f)


def test_edmdc_is_exact_on_a_koopman_invariant_system():
    # x1' = a x1, x2' = b x2 + c x1^2 + d u: span{x1, x2, x1^2} is invariant (Brunton et al. 2016)
    rng = np.random.default_rng(1)
    n, h = 30, 8
    u = rng.uniform(-1, 1, (n, h, 1))
    x = np.zeros((n, h + 1, 2))
    x[:, 0] = rng.uniform(-1, 1, (n, 2))
    for k in range(h):
        x1, x2 = x[:, k, 0], x[:, k, 1]
        x[:, k + 1, 0] = 0.9 * x1
        x[:, k + 1, 1] = 0.5 * x2 + 0.4 * x1**2 + 0.2 * u[:, k, 0]
    mdl = BL.fit_edmdc(x, u, options=BL.EdmdcOptions(dictionary="poly", degree=2, ridge=0.0))
    xh = rollout(mdl, jnp.asarray(x[:, 0], jnp.float32), jnp.asarray(u, jnp.float32))
    np.testing.assert_allclose(xh, x, atol=1e-4)
    # DMDc, linear in x, cannot represent the x1^2 term
    lin = BL.fit_dmdc(x, u)
    xl = rollout(lin, jnp.asarray(x[:, 0], jnp.float32), jnp.asarray(u, jnp.float32))
    assert np.abs(np.asarray(xl) - x).max() > 1e-2
    rbf = BL.fit_edmdc(x, u, options=BL.EdmdcOptions(dictionary="rbf", n_centers=8))
    xr = rollout(rbf, jnp.asarray(x[:, 0], jnp.float32), jnp.asarray(u, jnp.float32))
    assert xr.shape == x.shape and np.all(np.isfinite(np.asarray(xr)))


def _sparse_rhs(x, u):
    x1, x2 = x[..., 0], x[..., 1]
    return np.stack([-0.5 * x1 + 2.0 * x2, -1.0 * x1 - 0.2 * x2 - 0.8 * x1 * x2 + 0.5 * u[..., 0]],
                    axis=-1)


def test_stlsq_recovers_sparse_coefficients_from_exact_derivatives():
    rng = np.random.default_rng(2)
    x = rng.uniform(-1, 1, (400, 2))
    u = rng.uniform(-1, 1, (400, 1))
    fit = BL.fit_sindyc_from_derivatives(x, u, _sparse_rhs(x, u), degree=2, threshold=0.05,
                                         standardize=False)
    # library order for (x1, x2, u): 1, x1, x2, u, x1^2, x1 x2, x1 u, x2^2, x2 u, u^2
    true = np.zeros((10, 2))
    true[1, 0], true[2, 0] = -0.5, 2.0
    true[1, 1], true[2, 1], true[5, 1], true[3, 1] = -1.0, -0.2, -0.8, 0.5
    np.testing.assert_allclose(fit["xi"], true, atol=1e-10)


def _sparse_trajectories(n, h, dt, seed):
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, (n, h, 1))
    x = np.zeros((n, h + 1, 2))
    x[:, 0] = rng.uniform(-1, 1, (n, 2))
    for j in range(h):
        sol = solve_ivp(lambda t, y, j=j: _sparse_rhs(y.reshape(n, 2), u[:, j]).ravel(), (0, dt),
                        x[:, j].ravel(), rtol=1e-11, atol=1e-12)
        x[:, j + 1] = sol.y[:, -1].reshape(n, 2)
    return x, u


def test_sindyc_from_trajectories_recovers_the_vector_field_and_rolls_out():
    rng = np.random.default_rng(3)
    n, h, dt = 12, 40, 0.02
    x, u = _sparse_trajectories(n, h, dt, 3)
    mdl = BL.fit_sindyc(x, u, dt=dt,
                        options=BL.SindycOptions(degree=2, threshold=0.02, substeps=2))
    pts = rng.uniform(-0.8, 0.8, (50, 2))
    up = rng.uniform(-1, 1, (50, 1))
    got = np.asarray(BL.sindy_rhs(mdl, jnp.asarray(pts, jnp.float32), jnp.asarray(up, jnp.float32)))
    # midpoint differences are second order in dt: a few per cent of the field's size
    np.testing.assert_allclose(got, _sparse_rhs(pts, up), atol=0.08)
    xh = rollout(mdl, jnp.asarray(x[:, 0], jnp.float32), jnp.asarray(u, jnp.float32))
    assert np.abs(np.asarray(xh) - x).max() < 0.03
    disc = BL.fit_sindyc(x, u, dt=dt, options=BL.SindycOptions(time="discrete", threshold=1e-4))
    xd = rollout(disc, jnp.asarray(x[:, 0], jnp.float32), jnp.asarray(u, jnp.float32))
    assert np.abs(np.asarray(xd) - x).max() < 0.02


def test_select_sindyc_picks_the_library_that_predicts_held_out_rollouts():
    dt = 0.02
    x, u = _sparse_trajectories(12, 40, dt, 4)
    mdl, info = BL.select_sindyc(x, u, dt=dt, thresholds=(0.02, 0.2))
    # the x1 x2 term needs the quadratic library: every degree-1 fit predicts worse
    assert info["degree"] == 2 and len(info["tried"]) == 4
    errs = [t[2] for t in info["tried"]]
    assert info["val_error"] == min(errs) and max(errs[2:]) > 10 * info["val_error"]
    xh = rollout(mdl, jnp.asarray(x[:, 0], jnp.float32), jnp.asarray(u, jnp.float32))
    assert np.abs(np.asarray(xh) - x).max() < 0.03


def test_select_sindyc_never_picks_a_diverging_fit(monkeypatch):
    dt = 0.02
    x, u = _sparse_trajectories(12, 40, dt, 5)
    real = BL.fit_sindyc

    def fit(x, u, **kw):
        mdl = real(x, u, **kw)
        # a fit that blows up when integrated
        if kw["options"].threshold == 0.02 and x.shape[0] < 12:
            xi = np.zeros(mdl.params["xi"].shape, np.float32)
            xi[4, 0] = 100.0  # dx1/dt = 100 x1^2 (x1 standardised): finite-time blow-up
            mdl = dataclasses.replace(mdl, params=dict(mdl.params, xi=jnp.asarray(xi)))
        return mdl

    monkeypatch.setattr(BL, "fit_sindyc", fit)
    _, info = BL.select_sindyc(x, u, dt=dt, degrees=(2,), thresholds=(0.02, 0.2))
    bad = info["tried"][0]
    assert bad[1] == 0.02 and bad[2] is None and bad[3] < 1.0
    assert info["threshold"] == 0.2 and info["val_error"] is not None


def test_hold_predicts_x0_at_every_time_and_its_error_is_the_displacement():
    _, _, u, x = _linear_data(stride=2)
    model = BL.fit_baseline("hold", x, u, stride=2, dt=0.5)
    assert model.kind == "hold" and model.dim == x.shape[-1]
    xh = np.asarray(rollout(model, jnp.asarray(x[:, 0], jnp.float32), jnp.asarray(u)))
    assert xh.shape == x.shape
    np.testing.assert_array_equal(xh, np.broadcast_to(x[:, :1], x.shape).astype(np.float32))
    # its squared error at t_k is |x(t_k) - x(t_0)|^2, the trajectory's own displacement
    err = np.sum((xh - x) ** 2, axis=-1)
    np.testing.assert_allclose(err, np.sum((x - x[:, :1]) ** 2, axis=-1), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="u: expected"):
        BL.fit_hold(x, u[:, :1], stride=2)


def test_errors():
    x = np.zeros((2, 3, 2))
    u = np.zeros((2, 2, 1))
    with pytest.raises(ValueError, match="u: expected"):
        BL.fit_dmdc(x, np.zeros((2, 3, 1)))
    with pytest.raises(ValueError, match="x: expected"):
        BL.fit_dmdc(np.zeros((2, 2)), u)
    with pytest.raises(ValueError, match="finite"):
        BL.fit_dmdc(np.full((2, 3, 2), np.nan), u)
    with pytest.raises(ValueError, match="rank"):
        BL.fit_dmdc(x, u, rank=0)
    with pytest.raises(ValueError, match="dictionary"):
        BL.fit_edmdc(x, u, options=BL.EdmdcOptions(dictionary="fourier"))
    with pytest.raises(ValueError, match="degree"):
        BL.fit_edmdc(x, u, options=BL.EdmdcOptions(degree=1))
    with pytest.raises(ValueError, match="n_centers"):
        BL.fit_edmdc(x, u, options=BL.EdmdcOptions(dictionary="rbf", n_centers=0))
    with pytest.raises(ValueError, match="time"):
        BL.fit_sindyc(x, u, options=BL.SindycOptions(time="hybrid"))
    with pytest.raises(ValueError, match="substeps"):
        BL.fit_sindyc(x, u, options=BL.SindycOptions(substeps=0))
    with pytest.raises(ValueError, match="kind"):
        BL.fit_baseline("gp", x, u, stride=1, dt=1.0)
    with pytest.raises(ValueError, match="divisible by stride"):
        BL.control_blocks(np.zeros((1, 3, 1)), 2)
    with pytest.raises(ValueError, match="degree"):
        BL.fit_sindyc_from_derivatives(x[0], u[0, :1].repeat(3, 0), x[0], degree=0)
