"""Dynamics (eq. 11), classifier, black box: against an independent numpy MLP, counts, gradients."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64

from contactjax.config import ModelConfig
from contactjax.model import dynamics

CFG = ModelConfig(latent_dim=4, enc_channels=(4, 8), dec_channels=(8, 4), mlp_width=16,
                  mlp_depth=2, classifier_width=8)


def _np_mlp(p, x):
    """Independent float64 numpy tanh MLP."""
    hidden = sorted((k for k in p if k.startswith("dense")), key=lambda k: int(k[5:]))
    for k in hidden + ["out"]:
        y = x @ np.asarray(p[k]["w"], np.float64) + np.asarray(p[k]["b"], np.float64)
        x = y if k == "out" else np.tanh(y)
    return x


def _n_leaves(tree):
    return sum(math.prod(v.shape) for v in jax.tree_util.tree_leaves(tree))


@pytest.fixture(scope="module")
def setup():
    params = dynamics.init_dynamics(jax.random.PRNGKey(0), CFG)
    kx, ku = jax.random.split(jax.random.PRNGKey(1))
    x = jax.random.normal(kx, (3, 2 * CFG.latent_dim))
    u = jax.random.uniform(ku, (3, CFG.control_dim), minval=-1, maxval=1)
    return params, np.asarray(x, np.float64), np.asarray(u, np.float64)


def _with_gate_bias(params, bias):
    p = jax.tree_util.tree_map(lambda a: a, params)
    p["classifier"]["out"]["b"] = jnp.full((1,), bias)
    return p


def _np_residual(params, x, u, c, d=CFG.latent_dim):
    xm, xe = x[..., :d], x[..., d:]
    xu = np.concatenate([x, u], -1)
    dxm = _np_mlp(params["f_m"], np.concatenate([xm, u], -1)) + c * _np_mlp(params["r_m"], xu)
    dxe = _np_mlp(params["f_e"], xe) + c * _np_mlp(params["r_e"], xu)
    return np.concatenate([dxm, dxe], -1)


def test_gate_off_reduces_to_canonical_dynamics(setup):
    params, x, u = setup
    p0 = _with_gate_bias(params, -1e4)
    assert np.all(np.asarray(jax.nn.sigmoid(dynamics.contact_logits(p0, CFG, x))) == 0.0)
    got = dynamics.vector_field(p0, CFG, jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32))
    np.testing.assert_allclose(got, _np_residual(params, x, u, 0.0), rtol=1e-4, atol=1e-5)
    # and the residual is really there: gate on gives f + r, different from f
    p1 = _with_gate_bias(params, 1e4)
    got1 = dynamics.vector_field(p1, CFG, jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32))
    np.testing.assert_allclose(got1, _np_residual(params, x, u, 1.0), rtol=1e-4, atol=1e-5)
    assert np.max(np.abs(np.asarray(got1) - np.asarray(got))) > 1e-3


def test_soft_and_hard_gate_match_numpy(setup):
    params, x, u = setup
    c = 1 / (1 + np.exp(-_np_mlp(params["classifier"], x)))  # [3, 1]
    xf, uf = jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32)
    np.testing.assert_allclose(dynamics.vector_field(params, CFG, xf, uf),
                               _np_residual(params, x, u, c), rtol=1e-4, atol=1e-5)
    hard = dynamics.vector_field(params, CFG, xf, uf, hard_gate=True)
    np.testing.assert_allclose(hard, _np_residual(params, x, u, (c > 0.5).astype(float)),
                               rtol=1e-4, atol=1e-5)


def test_blackbox_matches_numpy_and_broadcasts_u(setup):
    _, x, u = setup
    cfg = dataclasses.replace(CFG, kind="blackbox")
    params = dynamics.init_dynamics(jax.random.PRNGKey(2), cfg)
    got = dynamics.vector_field(params, cfg, jnp.asarray(x, jnp.float32),
                                jnp.asarray(u[0], jnp.float32))
    want = _np_mlp(params["f"], np.concatenate([x, np.broadcast_to(u[0], u.shape)], -1))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    assert got.shape == x.shape


@pytest.mark.parametrize("cfg", [CFG, ModelConfig(), ModelConfig(mlp_depth=1, latent_dim=6),
                                 ModelConfig(latent_dim=16, mlp_width=128, mlp_depth=3)])
def test_param_counts_match_and_blackbox_is_matched(cfg):
    counts = dynamics.param_counts(cfg)
    shapes = lambda c: jax.eval_shape(lambda k: dynamics.init_dynamics(k, c),
                                      jax.random.PRNGKey(0))
    res = shapes(dataclasses.replace(cfg, kind="residual"))
    bb = shapes(dataclasses.replace(cfg, kind="blackbox"))
    assert _n_leaves(res) == counts["residual_vector_field"]
    assert _n_leaves(res["classifier"]) == counts["classifier"]
    assert _n_leaves(bb["f"]) == counts["blackbox_vector_field"]
    rel = abs(counts["blackbox_vector_field"] / counts["residual_vector_field"] - 1)
    assert rel < 0.03, counts
    # explicit width wins
    assert dynamics.blackbox_width(dataclasses.replace(cfg, blackbox_width=7)) == 7


def test_directional_derivative_float64(setup):
    params, x, u = setup
    with enable_x64():
        p64 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), params)
        x64, u64 = jnp.asarray(x), jnp.asarray(u)
        w = jnp.asarray(np.random.default_rng(0).normal(size=x.shape))

        def scalar(p, x):
            return jnp.sum(w * dynamics.vector_field(p, CFG, x, u64))

        gp, gx = jax.grad(scalar, argnums=(0, 1))(p64, x64)
        v = jax.tree_util.tree_map(lambda a: jnp.asarray(
            np.random.default_rng(a.size).normal(size=a.shape)), p64)
        vx = jnp.asarray(np.random.default_rng(1).normal(size=x.shape))
        eps = 1e-6
        plus = scalar(jax.tree_util.tree_map(lambda a, b: a + eps * b, p64, v), x64 + eps * vx)
        minus = scalar(jax.tree_util.tree_map(lambda a, b: a - eps * b, p64, v), x64 - eps * vx)
        fd = (plus - minus) / (2 * eps)
        ad = sum(jnp.vdot(a, b) for a, b in zip(jax.tree_util.tree_leaves(gp),
                                                 jax.tree_util.tree_leaves(v), strict=True))
        ad = ad + jnp.vdot(gx, vx)
        np.testing.assert_allclose(float(ad), float(fd), rtol=1e-6)


def test_gate_grad_stop_blocks_classifier_gradient(setup):
    params, x, u = setup
    xf, uf = jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32)

    def loss(p, cfg):
        return jnp.sum(dynamics.vector_field(p, cfg, xf, uf) ** 2)

    g_full = jax.grad(loss)(params, CFG)
    g_stop = jax.grad(loss)(params, dataclasses.replace(CFG, gate_grad="stop"))
    norm = lambda t: sum(float(jnp.sum(a * a)) for a in jax.tree_util.tree_leaves(t))
    assert norm(g_full["classifier"]) > 1e-8
    assert norm(g_stop["classifier"]) == 0.0
    np.testing.assert_allclose(g_stop["r_m"]["dense0"]["w"], g_full["r_m"]["dense0"]["w"],
                               rtol=1e-5, atol=1e-7)


def _unpacked_field(p, cfg, x, u):
    """eq. 11 MLP by MLP (no stacking): the layout `pack` replaces."""
    d, w, L = cfg.latent_dim, cfg.mlp_width, cfg.mlp_depth
    u = jnp.broadcast_to(u, x.shape[:-1] + u.shape[-1:])
    xm, xe = x[..., :d], x[..., d:]
    xu = jnp.concatenate([x, u], -1)
    c = jax.nn.sigmoid(dynamics.contact_logits(p, cfg, x))[..., None]
    f = lambda n, z: dynamics.apply_mlp(p[n], z, w, L, d)
    return jnp.concatenate([f("f_m", jnp.concatenate([xm, u], -1)) + c * f("r_m", xu),
                            f("f_e", xe) + c * f("r_e", xu)], -1)


@pytest.mark.parametrize("depth,cls_width", [(2, 16), (1, 16), (3, 16), (2, 8)])
def test_packed_field_is_the_mlp_by_mlp_field(depth, cls_width):
    # classifier_width == mlp_width stacks the classifier too; 8 keeps it separate
    cfg = dataclasses.replace(CFG, mlp_depth=depth, classifier_width=cls_width, latent_dim=3)
    with enable_x64():
        params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64),
                                        dynamics.init_dynamics(jax.random.PRNGKey(3), cfg))
        # larger output weights than the init's 0.1 scale, so every term matters
        params = jax.tree_util.tree_map(lambda a: 10.0 * a if a.ndim == 2 and a.shape[1] == 3
                                        else a, params)
        rng = np.random.default_rng(4)
        x = jnp.asarray(rng.normal(size=(2, 5, 6)))
        u = jnp.asarray(rng.uniform(-1, 1, (5, cfg.control_dim)))  # broadcast over the batch
        got = dynamics.vector_field(params, cfg, x, u)
        c = 1 / (1 + np.exp(-_np_mlp(params["classifier"], np.asarray(x))))
        want = _np_residual(params, np.asarray(x), np.broadcast_to(np.asarray(u), (2, 5, 5)), c,
                            d=3)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        packed = dynamics.pack(params, cfg)
        assert ("classifier" in packed) == (cls_width != cfg.mlp_width)
        assert packed["w0"].shape[:2] == (6 + cfg.control_dim, 4 + (cls_width == 16))
        # gradients through the packing reach every per-MLP parameter exactly
        wts = jnp.asarray(rng.normal(size=got.shape))
        g = jax.grad(lambda p: jnp.sum(wts * dynamics.vector_field(p, cfg, x, u)))(params)
        g_ref = jax.grad(lambda p: jnp.sum(wts * _unpacked_field(p, cfg, x, u)))(params)
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-10,
                                                                       atol=1e-12), g, g_ref)
        assert all(float(jnp.max(jnp.abs(a))) > 0 for a in jax.tree_util.tree_leaves(g))
