"""Encoder ψ and shared decoder φ: shapes, normalisation, frame order, gradients (float64)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _fd import directional_derivatives
from jax import enable_x64

from contactjax.config import ModelConfig
from contactjax.model import autoencoder as ae

CFG = ModelConfig(latent_dim=4, enc_channels=(4, 8), dec_channels=(8, 4))
CH = ("rgb", "depth")


@pytest.fixture(scope="module")
def setup():
    params = ae.init_autoencoder(jax.random.PRNGKey(0), CFG, (3, 16, 16, 4))
    rng = np.random.default_rng(0)
    rgb = rng.uniform(0, 1, (2, 3, 16, 16, 3))
    depth = rng.uniform(0.5, 1.2, (2, 3, 16, 16, 1))
    frames = jnp.asarray(np.concatenate([rgb, depth], -1), jnp.float32)
    return params, frames


def test_shapes_and_odd_sizes(setup):
    params, frames = setup
    x = ae.encode(params, CFG, CH, frames)
    assert x.shape == (2, 8) and x.dtype == jnp.float32
    m, f = ae.decode(params, CFG, (16, 16), x[:, :4])
    assert m.shape == (2, 16, 16) and f.shape == (2, 16, 16, 2)
    p2 = ae.init_autoencoder(jax.random.PRNGKey(1), CFG, (3, 15, 13, 1))
    x2 = ae.encode(p2, CFG, ("depth",), jnp.ones((1, 3, 15, 13, 1)))
    m2, f2 = ae.decode(p2, CFG, (15, 13), x2[:, 4:])
    assert m2.shape == (1, 15, 13) and f2.shape == (1, 15, 13, 2)


def test_input_normalizer_by_hand():
    off, sc = ae.input_normalizer(dataclasses.replace(CFG, depth_center=1.0, depth_scale=0.5),
                                  ("depth", "rgb"))
    assert off == (1.0, 0.5, 0.5, 0.5) and sc == (0.5, 0.5, 0.5, 0.5)
    assert ae.channel_count(("rgb", "depth")) == 4
    with pytest.raises(ValueError, match="unknown channel 'ir'"):
        ae.input_normalizer(CFG, ("rgb", "ir"))


def test_depth_normalisation_is_applied(setup):
    # A change of depth_center/scale must be exactly compensated by the same affine map of the
    # depth channel: (d' - c') / s' == (d - c) / s for d' = c' + s' (d - c) / s.
    params, frames = setup
    c2, s2 = 0.3, 2.0
    d = frames[..., 3:]
    d2 = c2 + s2 * (d - CFG.depth_center) / CFG.depth_scale
    frames2 = jnp.concatenate([frames[..., :3], d2], -1)
    cfg2 = dataclasses.replace(CFG, depth_center=c2, depth_scale=s2)
    np.testing.assert_allclose(ae.encode(params, cfg2, CH, frames2),
                               ae.encode(params, CFG, CH, frames), rtol=1e-4, atol=1e-5)
    # and the normalisation matters: unnormalised-equal inputs give different codes
    assert not np.allclose(ae.encode(params, cfg2, CH, frames), ae.encode(params, CFG, CH, frames))


def test_frame_order_matters_and_batch_rows_independent(setup):
    params, frames = setup
    x = ae.encode(params, CFG, CH, frames)
    x_rev = ae.encode(params, CFG, CH, frames[:, ::-1])
    assert np.max(np.abs(np.asarray(x - x_rev))) > 1e-4
    np.testing.assert_allclose(ae.encode(params, CFG, CH, frames[1:]), x[1:], rtol=1e-5,
                               atol=1e-6)
    m, f = ae.decode(params, CFG, (16, 16), x[:, 4:])
    m1, f1 = ae.decode(params, CFG, (16, 16), x[:1, 4:])
    np.testing.assert_allclose(m[:1], m1, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(f[:1], f1, rtol=1e-5, atol=1e-6)


def test_directional_derivative_float64(setup):
    params, frames = setup
    with enable_x64():
        p64 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), params)
        f64 = jnp.asarray(frames, jnp.float64)
        rng = np.random.default_rng(3)
        wm = jnp.asarray(rng.normal(size=(2, 16, 16)))
        wf = jnp.asarray(rng.normal(size=(2, 16, 16, 2)))

        def scalar(p):
            x = ae.encode(p, CFG, CH, f64).astype(jnp.float64)
            m, f = ae.decode(p, CFG, (16, 16), jnp.tanh(x[:, :4]) + x[:, 4:])
            return jnp.sum(wm * m) + jnp.sum(wf * f)

        ad, fd, g = directional_derivatives(scalar, p64, rng)
        np.testing.assert_allclose(ad, fd, rtol=1e-6)
        # every parameter leaf gets a gradient
        for leaf in jax.tree_util.tree_leaves(g):
            assert float(jnp.max(jnp.abs(leaf))) > 0
