"""The autoencoder's representation options (ModelConfig.encoder / decoder / latent_norm):
a checkpoint of the model from before they existed, wiring against references assembled here
from the layers and numpy, gradients, and the config's checks."""

import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _fd import directional_derivatives
from jax import enable_x64

import contactjax as cj
from contactjax.config import Config, ModelConfig, ODEConfig, with_overrides
from contactjax.data.windows import Batch
from contactjax.model import autoencoder as ae
from contactjax.model import losses
from contactjax.model import model as model_lib
from contactjax.nn import layers as L
from contactjax.nn import serialize

GOLDEN = Path(__file__).parent / "data" / "conv_v1"
CH = ("rgb", "depth")
HW = (16, 12)
BASE = ModelConfig(latent_dim=4, enc_channels=(4, 8), dec_channels=(8, 4))
VARIANTS = {
    "conv": {}, "coordconv": dict(encoder="coordconv"), "keypoints": dict(encoder="keypoints"),
    "broadcast": dict(decoder="broadcast"), "layer_norm": dict(latent_norm="layer"),
    "subpixel": dict(decoder_head="subpixel"),
    "keypoints_broadcast": dict(encoder="keypoints", decoder="broadcast", n_keypoints=5,
                                keypoint_downsample=0, broadcast_convs=1),
}


def _frames(seed=0, b=2, hw=HW):
    r = np.random.default_rng(seed)
    rgb = r.uniform(0, 1, (b, 3) + hw + (3,))
    depth = r.uniform(0.5, 1.2, (b, 3) + hw + (1,))
    return np.concatenate([rgb, depth], -1).astype(np.float32)


def _normalised_stack(cfg, frames):
    """numpy float64: the encoder's input [B, Hh, Wh, K*C] (frame-major channels)."""
    f = np.asarray(frames, np.float64)
    off = np.array([0.5, 0.5, 0.5, cfg.depth_center])
    sc = np.array([0.5, 0.5, 0.5, cfg.depth_scale])
    x = (f - off) / sc
    b, k, h, w, c = x.shape
    return np.concatenate([x[:, i] for i in range(k)], axis=-1)


def _np_grid(h, w):
    ax = lambda n: np.linspace(-1, 1, n) if n > 1 else np.zeros(1)  # noqa: E731
    ys, xs = np.meshgrid(ax(h), ax(w), indexing="ij")
    return np.stack([xs, ys], -1)


def _with_grid(x):
    b, h, w, _ = x.shape
    return np.concatenate([x, np.broadcast_to(_np_grid(h, w), (b, h, w, 2))], -1)


@pytest.fixture(scope="module")
def variants():
    out = {}
    for name, kw in VARIANTS.items():
        cfg = dataclasses.replace(BASE, **kw)
        out[name] = cfg, ae.init_autoencoder(jax.random.PRNGKey(1), cfg, (3,) + HW + (4,))
    return out


# ---------------------------------------------------------------------------- today's model


def _golden_frames(model):
    k, h, w, _ = model.frame_shape
    rng = np.random.default_rng(11)  # tests/model/data/README.md
    return np.concatenate([rng.uniform(0, 1, (2, k, h, w, 3)),
                           rng.uniform(0.5, 1.2, (2, k, h, w, 1))], -1).astype(np.float32)


def test_checkpoint_of_the_model_before_the_options_loads_and_computes_the_same():
    model = cj.load(GOLDEN)
    cfg = model.spec.model
    assert (cfg.encoder, cfg.decoder, cfg.latent_norm) == ("conv", "upsample", "none")
    # the default config's parameter tree is exactly the checkpoint's: no leaf added or renamed
    stored, _ = serialize.load(GOLDEN / "checkpoint.ckpt")
    paths = lambda t: {jax.tree_util.keystr(p) for p, _ in  # noqa: E731
                       jax.tree_util.tree_flatten_with_path(t)[0]}
    assert paths(stored["params"]) == paths(model.params)
    expected = np.load(GOLDEN / "expected.npz")
    frames = _golden_frames(model)
    x = np.asarray(cj.encode(model, frames))
    _assert_float32_close(x, expected["x"])
    dec = cj.decode(model, x)
    _assert_float32_close(np.asarray(dec.mask_m), expected["mask_m"])
    _assert_float32_close(np.asarray(dec.flow_e), expected["flow_e"])
    # the tolerance still tells models apart: one weight moved by 1e-4 fails it
    nudged = dataclasses.replace(model, params=jax.tree_util.tree_map_with_path(
        lambda path, a: a.at[0, 0].add(1e-4) if jax.tree_util.keystr(path) ==
        "['autoencoder']['encoder']['out']['w']" else a, model.params))
    with pytest.raises(AssertionError):
        _assert_float32_close(np.asarray(cj.encode(nudged, frames)), expected["x"])


def _assert_float32_close(actual: np.ndarray, expected: np.ndarray) -> None:
    """Equal up to float32 rounding. The saved outputs came from another machine's XLA code,
    which may sum in another order or fuse differently: each op rounds to half an ulp, so two
    correct programs differ by a few ulps of the array's largest value per layer (another
    CPU differed by 8.6e-8 = 2 ulps of |x| <= 0.33, issue 32). 64 ulps of the largest value
    leave a margin of 30x that over this model's 5 layers."""
    tol = 64 * np.finfo(np.float32).eps * float(np.abs(expected).max())
    np.testing.assert_allclose(actual, expected, rtol=0, atol=tol)


def test_default_param_tree_written_out():
    # today's layer names and shapes, by hand (K * C = 12 input channels, 16 x 12 images)
    p = ae.init_autoencoder(jax.random.PRNGKey(0), BASE, (3,) + HW + (4,))
    shapes = {jax.tree_util.keystr(k): v.shape for k, v in
              jax.tree_util.tree_flatten_with_path(p)[0]}
    assert shapes == {
        "['decoder']['dense']['b']": (4 * 3 * 8,), "['decoder']['dense']['w']": (4, 96),
        "['decoder']['head']['b']": (3,), "['decoder']['head']['w']": (3, 3, 4, 3),
        "['decoder']['up']['conv0']['b']": (8,), "['decoder']['up']['conv0']['w']": (3, 3, 8, 8),
        "['decoder']['up']['conv1']['b']": (4,), "['decoder']['up']['conv1']['w']": (3, 3, 8, 4),
        "['encoder']['conv']['conv0']['b']": (4,),
        "['encoder']['conv']['conv0']['w']": (3, 3, 12, 4),
        "['encoder']['conv']['conv1']['b']": (8,),
        "['encoder']['conv']['conv1']['w']": (3, 3, 4, 8),
        "['encoder']['out']['b']": (8,), "['encoder']['out']['w']": (4 * 3 * 8, 8)}


# ---------------------------------------------------------------------------- each option


@pytest.mark.parametrize("name", list(VARIANTS))
def test_shapes_and_gradients_finite(variants, name):
    cfg, params = variants[name]
    frames = jnp.asarray(_frames())
    x = ae.encode(params, cfg, CH, frames)
    assert x.shape == (2, 8) and x.dtype == jnp.float32
    m, f = ae.decode(params, cfg, HW, x[:, 4:])
    assert m.shape == (2,) + HW and f.shape == (2,) + HW + (2,)
    odd = ae.init_autoencoder(jax.random.PRNGKey(2), cfg, (3, 15, 13, 1))
    m2, f2 = ae.decode(odd, cfg, (15, 13), ae.encode(odd, cfg, ("depth",),
                                                     jnp.ones((1, 3, 15, 13, 1)))[:, :4])
    assert m2.shape == (1, 15, 13) and f2.shape == (1, 15, 13, 2)

    def scalar(p):
        z = ae.encode(p, cfg, CH, frames)
        lo, fl = ae.decode(p, cfg, HW, z[:, :4] + jnp.tanh(z[:, 4:]))
        return jnp.mean(jax.nn.softplus(lo)) + jnp.mean(fl ** 2)

    g = jax.grad(scalar)(params)
    for path, leaf in jax.tree_util.tree_flatten_with_path(g)[0]:
        assert np.all(np.isfinite(leaf)), jax.tree_util.keystr(path)
        assert float(jnp.max(jnp.abs(leaf))) > 0, jax.tree_util.keystr(path)


def test_coordconv_encoder_is_the_cnn_on_input_plus_coordinates(variants):
    cfg, params = variants["coordconv"]
    frames = _frames(3)
    enc = params["encoder"]
    assert enc["conv"]["conv0"]["w"].shape == (3, 3, 12 + 2, 4)
    ref_in = _with_grid(_normalised_stack(cfg, frames)).astype(np.float32)
    h = L.CNN(cfg.enc_channels, 3, 2, activation="silu").apply(enc["conv"], jnp.asarray(ref_in))
    ref = np.asarray(h).reshape(2, -1) @ np.asarray(enc["out"]["w"]) + np.asarray(enc["out"]["b"])
    np.testing.assert_allclose(ae.encode(params, cfg, CH, jnp.asarray(frames)), ref,
                               rtol=1e-4, atol=1e-5)


def _np_keypoints(maps, log_t):
    b, h, w, c = maps.shape
    a = maps.reshape(b, h * w, c) / math.exp(log_t)
    p = np.exp(a - a.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    return np.einsum("bnc,nk->bck", p, _np_grid(h, w).reshape(h * w, 2))


@pytest.mark.parametrize("downsample", [0, 1, 2])
def test_keypoint_encoder_matches_a_reference(downsample):
    cfg = dataclasses.replace(BASE, encoder="keypoints", n_keypoints=3,
                              keypoint_downsample=downsample)
    params = ae.init_autoencoder(jax.random.PRNGKey(4), cfg, (3,) + HW + (4,))
    enc = params["encoder"]
    assert enc["maps"]["w"].shape == (1, 1, 8, 3) and enc["out"]["w"].shape == (6, 8)
    frames = _frames(5)
    strides = (2,) * downsample + (1,) * (2 - downsample)
    feat = L.CNN(cfg.enc_channels, 3, strides, activation="silu").apply(
        enc["conv"], jnp.asarray(_with_grid(_normalised_stack(cfg, frames)), jnp.float32))
    f = 2 ** downsample  # only the first `downsample` convs halve the resolution
    assert feat.shape == (2, math.ceil(HW[0] / f), math.ceil(HW[1] / f), 8)
    maps = np.einsum("bhwc,ck->bhwk", np.asarray(feat, np.float64),
                     np.asarray(enc["maps"]["w"][0, 0], np.float64)) + np.asarray(enc["maps"]["b"])
    kp = _np_keypoints(maps, float(enc["keypoints"]["log_temperature"]))
    assert np.all(np.abs(kp) <= 1)
    ref = kp.reshape(2, 6) @ np.asarray(enc["out"]["w"]) + np.asarray(enc["out"]["b"])
    np.testing.assert_allclose(ae.encode(params, cfg, CH, jnp.asarray(frames)), ref,
                               rtol=1e-4, atol=1e-5)


def test_broadcast_decoder_matches_a_reference(variants):
    cfg, params = variants["broadcast"]
    dec = params["decoder"]
    assert "dense" not in dec and dec["grid"]["conv0"]["w"].shape == (3, 3, 4 + 2, 8)
    assert dec["grid"]["conv1"]["w"].shape == (3, 3, 8, 8)  # broadcast_convs = 2
    z = np.random.default_rng(6).normal(size=(3, 4)).astype(np.float32)
    h0, w0 = math.ceil(HW[0] / 4), math.ceil(HW[1] / 4)  # two upsamplings
    y = jnp.asarray(_with_grid(np.broadcast_to(z[:, None, None], (3, h0, w0, 4))), jnp.float32)
    for i in range(2):
        y = jax.nn.silu(L.Conv2D(8, 3).apply(dec["grid"][f"conv{i}"], y))
    for i, c in enumerate(cfg.dec_channels):
        y = jax.nn.silu(L.Conv2D(c, 3).apply(dec["up"][f"conv{i}"], y))
        y = np.repeat(np.repeat(np.asarray(y), 2, axis=1), 2, axis=2)
    y = np.asarray(L.Conv2D(3, 3).apply(dec["head"], jnp.asarray(y)))[:, :HW[0], :HW[1]]
    m, f = ae.decode(params, cfg, HW, jnp.asarray(z))
    np.testing.assert_allclose(m, y[..., 0], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(f, y[..., 1:], rtol=1e-4, atol=1e-5)


def test_subpixel_head_is_a_half_resolution_conv_then_depth_to_space(variants):
    cfg, params = variants["subpixel"]
    dec = params["decoder"]
    assert dec["head"]["w"].shape == (3, 3, cfg.dec_channels[-1], 12) and "up1" not in dec["up"]
    z = np.random.default_rng(7).normal(size=(3, 4)).astype(np.float32)
    h0, w0 = math.ceil(HW[0] / 4), math.ceil(HW[1] / 4)
    y = jax.nn.silu(jnp.asarray(z) @ dec["dense"]["w"] + dec["dense"]["b"]).reshape(3, h0, w0, 8)
    y = jax.nn.silu(L.Conv2D(8, 3).apply(dec["up"]["conv0"], y))
    y = np.repeat(np.repeat(np.asarray(y), 2, axis=1), 2, axis=2)  # the one upsampling left
    y = np.asarray(jax.nn.silu(L.Conv2D(4, 3).apply(dec["up"]["conv1"], jnp.asarray(y))))
    y = np.asarray(L.Conv2D(12, 3).apply(dec["head"], jnp.asarray(y)))  # [3, h, w, 12]
    out = np.zeros((3, 2 * y.shape[1], 2 * y.shape[2], 3), np.float32)
    for a in range(2):
        for b in range(2):
            out[:, a::2, b::2] = y[..., (2 * a + b) * 3:(2 * a + b + 1) * 3]
    m, f = ae.decode(params, cfg, HW, jnp.asarray(z))
    np.testing.assert_allclose(m, out[:, :HW[0], :HW[1], 0], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(f, out[:, :HW[0], :HW[1], 1:], rtol=1e-4, atol=1e-5)


def test_latent_norm_standardises_each_half(variants):
    cfg, params = variants["layer_norm"]
    _, plain = variants["conv"]
    frames = jnp.asarray(_frames(7))
    x = np.asarray(ae.encode(params, cfg, CH, frames), np.float64)
    raw = np.asarray(ae.encode(plain, BASE, CH, frames), np.float64)  # same init key and tree
    for half in (slice(0, 4), slice(4, 8)):
        r = raw[:, half]
        ref = (r - r.mean(1, keepdims=True)) / np.sqrt(r.var(1, keepdims=True) + 1e-5)
        np.testing.assert_allclose(x[:, half], ref, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.mean(x[:, half] ** 2, 1), 1.0, atol=2e-3)
    # a constant half (all components equal) maps to 0 with a finite gradient
    zero = jax.tree_util.tree_map(jnp.zeros_like, params)
    g = jax.grad(lambda p: jnp.sum(ae.encode(p, cfg, CH, frames) ** 2))(zero)
    assert all(np.all(np.isfinite(v)) for v in jax.tree_util.tree_leaves(g))


def test_keypoints_and_broadcast_directional_derivative_float64(variants):
    cfg, params = variants["keypoints_broadcast"]
    frames = _frames(8)
    with enable_x64():
        p64 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), params)
        f64 = jnp.asarray(frames, jnp.float64)
        rng = np.random.default_rng(9)
        wm = jnp.asarray(rng.normal(size=(2,) + HW))

        def scalar(p):
            x = ae.encode(p, cfg, CH, f64)
            m, f = ae.decode(p, cfg, HW, jnp.tanh(x[:, :4]) + x[:, 4:])
            return jnp.sum(wm * m) + jnp.sum(f ** 2)

        ad, fd, _ = directional_derivatives(scalar, p64, rng)
        np.testing.assert_allclose(ad, fd, rtol=1e-6)


def test_loss_terms_finite_with_every_option_on():
    cfg = dataclasses.replace(BASE, encoder="keypoints", decoder="broadcast",
                              latent_norm="layer", mlp_width=8, mlp_depth=1, classifier_width=8)
    spec = model_lib.ModelSpec(model=cfg, ode=ODEConfig(method="rk4", rk4_substeps=1), K=3,
                               height=8, width=8, channels=CH)
    params = model_lib.init_params(jax.random.PRNGKey(0), spec)
    r = np.random.default_rng(0)
    H = 2
    batch = Batch(frames=jnp.asarray(r.uniform(0.5, 1, (2, 3 + H, 8, 8, 4)), jnp.float32),
                  mask_m=jnp.asarray(r.integers(0, 2, (2, H + 1, 8, 8)), jnp.float32),
                  mask_e=jnp.asarray(r.integers(0, 2, (2, H + 1, 8, 8)), jnp.float32),
                  flow_m=jnp.zeros((2, H + 1, 8, 8, 2)), flow_e=jnp.zeros((2, H + 1, 8, 8, 2)),
                  contact=jnp.asarray(r.integers(0, 2, (2, H + 1)), jnp.float32),
                  u=jnp.asarray(r.uniform(-1, 1, (2, H, 5)), jnp.float32), dt=jnp.float32(0.05))
    terms, g = jax.value_and_grad(
        lambda p: sum(losses.loss_terms(p, spec, batch)[k] for k in losses.TERM_NAMES))(params)
    assert np.isfinite(float(terms))
    assert all(np.all(np.isfinite(v)) for v in jax.tree_util.tree_leaves(g))


# ---------------------------------------------------------------------------- config


def test_config_round_trip_and_override():
    cfg = Config(model=ModelConfig(encoder="keypoints", n_keypoints=8, keypoint_downsample=2,
                                   decoder="broadcast", broadcast_convs=3, latent_norm="layer"))
    assert Config.from_json(cfg.to_json()) == cfg
    c2 = with_overrides(Config(), ["model.encoder=coordconv", "model.decoder=broadcast"])
    assert (c2.model.encoder, c2.model.decoder) == ("coordconv", "broadcast")


@pytest.mark.parametrize("kw, match", [
    (dict(encoder="vit"), r"ModelConfig.encoder='vit' is invalid; expected one of \['conv', "
                          r"'coordconv', 'keypoints'\]"),
    (dict(decoder="deconv"), r"ModelConfig.decoder='deconv' is invalid; expected one of "
                             r"\['broadcast', 'upsample'\]"),
    (dict(latent_norm="batch"), r"ModelConfig.latent_norm='batch' is invalid"),
    (dict(n_keypoints=0), r"ModelConfig.n_keypoints=0 is invalid; expected .*\[1, 4096\]"),
    (dict(n_keypoints=2.0), r"ModelConfig.n_keypoints=2.0 is invalid; expected an integer"),
    (dict(broadcast_convs=0), r"ModelConfig.broadcast_convs=0 is invalid"),
    (dict(encoder="keypoints", keypoint_downsample=4),
     r"ModelConfig.keypoint_downsample=4 is invalid; expected "
                                  r".*\[0, 3\]"),
    (dict(keypoint_downsample=-1), r"ModelConfig.keypoint_downsample=-1 is invalid"),
    (dict(latent_norm="layer", latent_dim=1), r"ModelConfig.latent_dim=1 is invalid; expected "
                                              r">= 2 with latent_norm='layer'"),
])
def test_config_errors(kw, match):
    with pytest.raises(ValueError, match=match):
        ModelConfig(**kw)


def test_keypoint_downsample_is_checked_against_the_keypoint_encoder_only():
    ModelConfig(enc_channels=(4,))  # the conv encoder does not read keypoint_downsample=2
    with pytest.raises(ValueError, match=r"keypoint_downsample=2 is invalid; expected .*\[0, 1\]"):
        ModelConfig(enc_channels=(4,), encoder="keypoints")
