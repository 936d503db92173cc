"""The full objective (eq. 20) on a window Batch: a per-time numpy reference, target modes,
a float64 directional-derivative check, and every term falling under a few Adam steps."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _fd import directional_derivatives
from jax import enable_x64

from contactjax.config import LossWeights, ModelConfig, ODEConfig
from contactjax.data.windows import Batch
from contactjax.model import losses
from contactjax.model import model as model_lib
from contactjax.nn import optim

K, HW, H, S = 3, 16, 3, 2
SPEC = model_lib.ModelSpec(
    model=ModelConfig(latent_dim=4, enc_channels=(4, 8), dec_channels=(8, 4), mlp_width=16,
                      mlp_depth=2, classifier_width=8),
    ode=ODEConfig(method="rk4", rk4_substeps=1), K=K, height=HW, width=HW,
    channels=("rgb", "depth"))


def _batch(seed=0, B=2):
    r = np.random.default_rng(seed)
    f = lambda *s: jnp.asarray(r.uniform(0, 1, s), jnp.float32)
    b = lambda *s: jnp.asarray(r.integers(0, 2, s), jnp.float32)
    return Batch(frames=f(B, K + H, HW, HW, 4), mask_m=b(B, H + 1, HW, HW),
                 mask_e=b(B, H + 1, HW, HW),
                 flow_m=jnp.asarray(r.normal(size=(B, H + 1, HW, HW, 2)), jnp.float32),
                 flow_e=jnp.asarray(r.normal(size=(B, H + 1, HW, HW, 2)), jnp.float32),
                 contact=b(B, H + 1),
                 u=jnp.asarray(r.uniform(-1, 1, (B, H * S, 5)), jnp.float32),
                 dt=jnp.float32(0.05))


@pytest.fixture(scope="module")
def setup():
    params = model_lib.init_params(jax.random.PRNGKey(0), SPEC)
    return params, _batch()


def _np_bce(z, y):
    z, y = np.asarray(z, np.float64), np.asarray(y, np.float64)
    p = 1 / (1 + np.exp(-z))
    return np.mean(-(y * np.log(p) + (1 - y) * np.log(1 - p)))


@pytest.mark.parametrize("recon_every", [1, 2])
def test_terms_match_a_per_time_numpy_reference(setup, recon_every):
    params, batch = setup
    spec = dataclasses.replace(SPEC, model=dataclasses.replace(SPEC.model,
                                                               recon_every=recon_every))
    terms = jax.jit(lambda p, b: losses.loss_terms(p, spec, b, stats=True))(params, batch)
    assert set(losses.TERM_NAMES) <= set(terms)
    B = batch.frames.shape[0]
    # encoder on the K frames of every window time, one time at a time
    xs = np.stack([np.asarray(model_lib.encode(params, SPEC, batch.frames[:, i:i + K]))
                   for i in range(H + 1)], axis=1)  # [B, H+1, 8]
    d = SPEC.latent_dim
    want = {"mask_m": [], "mask_e": [], "flow_m": [], "flow_e": [], "contact": []}
    for i in range(H + 1):
        for half, sl in (("m", slice(0, d)), ("e", slice(d, 2 * d))):
            if i % recon_every:  # only t_0, t_e, t_2e, ... are decoded
                continue
            from contactjax.model import autoencoder
            logit, flow = autoencoder.decode(params["autoencoder"], SPEC.model, (HW, HW),
                                             jnp.asarray(xs[:, i, sl]))
            mask = np.asarray(getattr(batch, f"mask_{half}")[:, i], np.float64)
            want[f"mask_{half}"].append(_np_bce(logit, mask))
            err = mask[..., None] * (np.asarray(getattr(batch, f"flow_{half}")[:, i])
                                     - np.asarray(flow))
            want[f"flow_{half}"].append(np.mean(np.sum(err ** 2, -1)))
        c_logit = model_lib.contact_logits(params, SPEC, jnp.asarray(xs[:, i]))
        want["contact"].append(_np_bce(c_logit, batch.contact[:, i]))
    for k, v in want.items():
        np.testing.assert_allclose(float(terms[k]), np.mean(v), rtol=1e-4, err_msg=k)
    # rollout from x(t_0) over every frame interval; compare at frames S, 2S, ..., HS
    ts = np.arange(H * S + 1) * 0.05
    ro = jax.jit(model_lib.rollout, static_argnums=1)(params, SPEC, jnp.asarray(xs[:, 0]),
                                                      batch.u, jnp.asarray(ts))
    x_hat = np.asarray(ro.x)[:, [S * i for i in range(1, H + 1)]]
    np.testing.assert_allclose(float(terms["dynamics"]), np.mean((x_hat - xs[:, 1:]) ** 2),
                               rtol=1e-4)
    assert float(terms["ode_status"]) == 0.0
    np.testing.assert_allclose(float(terms["latent_std"]),
                               np.mean(np.std(xs.reshape(-1, 2 * d), axis=0)), rtol=1e-4)
    assert B == 2
    w = LossWeights(mask_m=2.0, dynamics=0.5)
    tot = losses.total_loss(terms, w)
    hand = sum(float(terms[k]) for k in losses.TERM_NAMES) + float(terms["mask_m"]) \
        - 0.5 * float(terms["dynamics"])
    np.testing.assert_allclose(float(tot), hand, rtol=1e-5)


def test_rollout_target_modes_change_only_the_encoder_gradient(setup):
    params, batch = setup

    # adjoint "direct" (reverse mode through the scan) compiles fastest; the modes agree (tests/ode)
    def dyn_grad(p, cfg):
        spec = dataclasses.replace(SPEC, model=cfg, ode=dataclasses.replace(SPEC.ode,
                                                                            adjoint="direct"))
        return jax.grad(lambda p: losses.loss_terms(p, spec, batch)["dynamics"])(p)

    grad = dataclasses.replace(SPEC.model, rollout_target="grad")
    stop = dataclasses.replace(SPEC.model, rollout_target="stop")
    g_grad, g_stop = jax.jit(lambda p: (dyn_grad(p, grad), dyn_grad(p, stop)))(params)
    enc = lambda g: np.asarray(g["autoencoder"]["encoder"]["out"]["w"])
    assert np.max(np.abs(enc(g_grad) - enc(g_stop))) > 1e-6
    assert np.max(np.abs(enc(g_stop))) > 0  # still through x(t_0)
    # the dynamics parameters see the same gradient either way (targets are constants to them)
    np.testing.assert_allclose(g_stop["dynamics"]["f_m"]["out"]["w"],
                               g_grad["dynamics"]["f_m"]["out"]["w"], rtol=1e-5, atol=1e-8)
    # the decoder never sees L^d
    assert np.all(np.asarray(g_grad["autoencoder"]["decoder"]["dense"]["w"]) == 0)


def test_contact_grad_stop_keeps_the_encoder_out_of_the_contact_term(setup):
    params, batch = setup

    def contact_grad(cfg):
        spec = dataclasses.replace(SPEC, model=cfg)
        return jax.grad(lambda p: losses.loss_terms(p, spec, batch)["contact"])(params)

    full = contact_grad(SPEC.model)
    stop = contact_grad(dataclasses.replace(SPEC.model, contact_grad="stop"))
    leaves = lambda t: [np.asarray(a) for a in jax.tree_util.tree_leaves(t)]
    assert max(np.max(np.abs(a)) for a in leaves(full["autoencoder"]["encoder"])) > 1e-6
    assert all(np.all(a == 0) for a in leaves(stop["autoencoder"]["encoder"]))
    # the classifier itself is trained the same way in both modes
    for a, b in zip(leaves(full["dynamics"]["classifier"]),
                    leaves(stop["dynamics"]["classifier"]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)
    assert max(np.max(np.abs(a)) for a in leaves(stop["dynamics"]["classifier"])) > 1e-6


def test_batch_shape_errors(setup):
    params, batch = setup
    with pytest.raises(ValueError, match="batch.u has shape"):
        losses.loss_terms(params, SPEC, batch._replace(u=batch.u[:, :5]))
    with pytest.raises(ValueError, match="expected K \\+ H"):
        losses.loss_terms(params, SPEC, batch._replace(frames=batch.frames[:, 1:]))
    with pytest.raises(ValueError, match="batch.frames has shape"):
        losses.loss_terms(params, SPEC, batch._replace(frames=batch.frames[..., :3]))


def test_total_loss_directional_derivative_float64(setup):
    params, batch = setup
    # rollout_target="grad": the objective's true derivative (the default "stop" deliberately
    # leaves the target's dependence out of the gradient; the test above covers it).
    spec = dataclasses.replace(SPEC, model=dataclasses.replace(SPEC.model, rollout_target="grad"))
    with enable_x64():
        p64 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), params)
        b64 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), batch)
        f = lambda p: losses.total_loss(losses.loss_terms(p, spec, b64), LossWeights())
        ad, fd, _ = directional_derivatives(f, p64, np.random.default_rng(5))
        np.testing.assert_allclose(ad, fd, rtol=1e-6)


def test_every_term_falls_under_adam(setup):
    params, batch = setup
    opt = optim.adam(3e-3)
    state = opt.init(params)

    @jax.jit
    def step(p, s):
        terms, g = jax.value_and_grad(
            lambda p: (lambda t: (losses.total_loss(t, LossWeights()), t))(
                losses.loss_terms(p, SPEC, batch)), has_aux=True)(p)
        p, s, _ = opt.update(g, s, p)
        return p, s, terms[1]

    first = None
    for _ in range(60):
        params, state, terms = step(params, state)
        first = terms if first is None else first
    for k in losses.TERM_NAMES:
        assert float(terms[k]) < float(first[k]), (k, float(first[k]), float(terms[k]))
