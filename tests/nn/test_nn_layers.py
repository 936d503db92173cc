"""Layers against float64 numpy references written here, shape predictions, initializers."""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax.nn import layers as L

RNG = np.random.default_rng(0)


def abstract_init(layer, in_shape):
    """(out_shape, params as ShapeDtypeStructs) without running (or compiling) anything."""
    box = {}

    def f(key):
        box["out"], params = layer.init(key, in_shape)
        return params

    params = jax.eval_shape(f, jax.random.key(0))
    return box["out"], params


def _same_pads(n, k, s):
    out = -(-n // s)
    total = max((out - 1) * s + k - n, 0)
    return total // 2, total - total // 2


def _ref_pads(n_hw, k, s, padding):
    if padding == "SAME":
        return [_same_pads(n_hw[a], k[a], s[a]) for a in range(2)]
    if padding == "VALID":
        return [(0, 0), (0, 0)]
    if isinstance(padding, int):
        return [(padding, padding)] * 2
    return [tuple(p) for p in padding]


def ref_conv(x, w, s, padding):
    """Direct float64 cross-correlation, NHWC / HWIO."""
    x, w = np.asarray(x, np.float64), np.asarray(w, np.float64)
    b, h, wd, c = x.shape
    kh, kw, _, o = w.shape
    (pt, pb), (pl, pr) = _ref_pads((h, wd), (kh, kw), s, padding)
    xp = np.zeros((b, h + pt + pb, wd + pl + pr, c))
    xp[:, pt:pt + h, pl:pl + wd] = x
    ho = (h + pt + pb - kh) // s[0] + 1
    wo = (wd + pl + pr - kw) // s[1] + 1
    y = np.zeros((b, ho, wo, o))
    for i in range(ho):
        for j in range(wo):
            for u in range(kh):
                for v in range(kw):
                    y[:, i, j] += xp[:, i * s[0] + u, j * s[1] + v] @ w[u, v]
    return y


def ref_conv_transpose(x, w, s, padding):
    """Direct float64 transposed convolution by scattering each input pixel (PyTorch's
    definition with the spatially flipped kernel, output_padding 0; "SAME" gives H * s)."""
    x, w = np.asarray(x, np.float64), np.asarray(w, np.float64)[::-1, ::-1]
    b, h, wd, _ = x.shape
    kh, kw, _, o = w.shape
    if padding == "SAME":
        size = (h * s[0], wd * s[1])
        lo = [max(kk - ss, 0) // 2 for kk, ss in zip((kh, kw), s, strict=True)]
    else:
        pads = _ref_pads(None, None, None, padding)
        lo = [p[0] for p in pads]
        size = tuple((n - 1) * ss + kk - p[0] - p[1]
                     for n, ss, kk, p in zip((h, wd), s, (kh, kw), pads, strict=True))
    y = np.zeros((b, *size, o))
    for m in range(h):
        for n in range(wd):
            for u in range(kh):
                for v in range(kw):
                    i, j = m * s[0] + u - lo[0], n * s[1] + v - lo[1]
                    if 0 <= i < size[0] and 0 <= j < size[1]:
                        y[:, i, j] += x[:, m, n] @ w[u, v]
    return y


CONV_CASES = [
    # (H, W, C_in, C_out, kernel, stride, padding)
    (7, 6, 3, 2, (3, 3), (1, 1), "SAME"),
    (8, 9, 2, 3, (3, 3), (2, 2), "SAME"),
    (9, 7, 2, 2, (4, 4), (3, 2), "SAME"),
    (7, 7, 2, 2, (2, 3), (2, 1), "VALID"),
    (6, 5, 3, 2, (3, 3), (3, 3), 1),
    (6, 6, 1, 2, (3, 2), (2, 2), ((1, 2), (0, 1))),
]


CONVT_CASES = [
    # (H, W, C_in, C_out, kernel, stride, padding)
    (4, 3, 3, 2, (4, 4), (2, 2), "SAME"),
    (3, 4, 2, 3, (3, 3), (2, 2), "SAME"),
    (3, 3, 2, 2, (3, 2), (3, 1), "SAME"),
    (3, 4, 2, 2, (3, 3), (2, 2), "VALID"),
    (4, 4, 2, 1, (4, 4), (2, 2), 1),
    (3, 3, 1, 2, (3, 3), (2, 3), ((1, 2), (0, 2))),
    (3, 2, 2, 2, (1, 2), (3, 4), "VALID"),  # kernel < stride: phases with no tap (bias only)
    (3, 4, 2, 2, (5, 3), (2, 1), ((4, 3), (2, 0))),  # pads crop inputs that no phase reads
]


@pytest.mark.parametrize("layer_fn, reference, case",
                         [(L.Conv2D, ref_conv, c) for c in CONV_CASES]
                         + [(L.ConvTranspose2D, ref_conv_transpose, c) for c in CONVT_CASES])
def test_conv_layers_match_float64_reference(layer_fn, reference, case):
    h, w, c, o, k, s, pad = case
    layer = layer_fn(o, k, stride=s, padding=pad)
    out_shape, params = abstract_init(layer, (2, h, w, c))
    params = {"w": jnp.asarray(RNG.normal(size=params["w"].shape), jnp.float32),
              "b": jnp.asarray(RNG.normal(size=(o,)), jnp.float32)}
    x = RNG.normal(size=(2, h, w, c)).astype(np.float32)
    with jax.default_matmul_precision("highest"):
        y = np.asarray(layer.apply(params, jnp.asarray(x)))
    ref = reference(x, params["w"], s, pad) + np.asarray(params["b"], np.float64)
    assert y.shape == ref.shape == out_shape
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("case", [
    # (N, C_x, C_y, kernel, stride, padding): N is the conv's input size
    (8, 3, 2, (3, 3), (2, 2), "SAME"),
    (9, 2, 3, (4, 4), (3, 3), "SAME"),
    (7, 2, 2, (3, 3), (2, 2), "VALID"),
    (8, 2, 3, (4, 4), (2, 2), 1),
])
def test_conv_transpose_is_adjoint_of_conv(case):
    """<conv_W(x), y> = <x, convT_V(y)>, V = W flipped with I/O swapped, to float64 rounding."""
    n, cx, cy, k, s, pad = case
    conv = L.Conv2D(cy, k, stride=s, padding=pad, use_bias=False)
    (_, ho, wo, _), _ = abstract_init(conv, (2, n, n, cx))
    convt = L.ConvTranspose2D(cx, k, stride=s, padding=pad, use_bias=False)
    (_, hn, wn, _), _ = abstract_init(convt, (2, ho, wo, cy))
    assert (hn, wn) == (n, n)
    with jax.enable_x64(True):
        w = jnp.asarray(RNG.normal(size=(*k, cx, cy)))
        x = jnp.asarray(RNG.normal(size=(2, n, n, cx)))
        y = jnp.asarray(RNG.normal(size=(2, ho, wo, cy)))
        lhs = float(jnp.vdot(conv.apply({"w": w}, x), y))
        rhs = float(jnp.vdot(x, convt.apply({"w": w[::-1, ::-1].swapaxes(2, 3)}, y)))
    assert abs(lhs - rhs) <= 1e-10 * max(1.0, abs(lhs))


@pytest.mark.parametrize("case", [CONVT_CASES[0], CONVT_CASES[3], CONVT_CASES[5]])
def test_conv_transpose_gradients_match_the_dilated_form(case):
    """Sub-pixel form vs the dilated form (lax.conv_general_dilated with lhs_dilation, as
    lax.conv_transpose) in float64: values and both gradients; the sub-pixel step's program
    dilates nothing, forward or backward."""
    h, w, c, o, k, s, pad = case
    layer = L.ConvTranspose2D(o, k, stride=s, padding=pad, use_bias=False)

    def dilated(wt, x):
        out_hw, pads = L._transpose_geometry((h, w), k, s, pad)
        tpads = [(kk - 1 - lo, kk - 1 - hi + (n + lo + hi - kk) % ss)
                 for n, kk, ss, (lo, hi) in zip(out_hw, k, s, pads, strict=True)]
        return jax.lax.conv_general_dilated(x, wt, (1, 1), tpads, lhs_dilation=s,
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"))

    with jax.enable_x64(True):
        wt = jnp.asarray(RNG.normal(size=(*k, c, o)))
        x = jnp.asarray(RNG.normal(size=(2, h, w, c)))
        g = jnp.asarray(RNG.normal(size=dilated(wt, x).shape))
        ours = jax.value_and_grad(lambda a, b: jnp.vdot(layer.apply({"w": a}, b), g), (0, 1))
        ref = jax.value_and_grad(lambda a, b: jnp.vdot(dilated(a, b), g), (0, 1))
        (v1, (dw1, dx1)), (v2, (dw2, dx2)) = ours(wt, x), ref(wt, x)
        np.testing.assert_allclose(v1, v2, rtol=1e-12)
        np.testing.assert_allclose(dw1, dw2, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(dx1, dx2, rtol=1e-10, atol=1e-12)
        hlo = jax.jit(ours).lower(wt, x).as_text()
        ref_hlo = jax.jit(ref).lower(wt, x).as_text()
    ours_dil = re.findall(r"[lr]hs_dilate = \[([^\]]*)\]", hlo)
    # the forward, input-gradient and kernel-gradient convolutions, none dilated
    assert len(ours_dil) == 6 and set(ours_dil) == {"1, 1"}, ours_dil
    assert set(re.findall(r"[lr]hs_dilate = \[([^\]]*)\]", ref_hlo)) > {"1, 1"}


def test_norms_match_float64_reference():
    x = RNG.normal(size=(3, 4, 5, 6)).astype(np.float32) * 3 + 1
    scale = RNG.normal(size=(6,)).astype(np.float32)
    bias = RNG.normal(size=(6,)).astype(np.float32)
    p = {"scale": jnp.asarray(scale), "bias": jnp.asarray(bias)}
    xd = x.astype(np.float64)
    g = xd.reshape(3, 4, 5, 2, 3)
    mu = g.mean(axis=(1, 2, 4), keepdims=True)
    var = ((g - mu) ** 2).mean(axis=(1, 2, 4), keepdims=True)
    ref = ((g - mu) / np.sqrt(var + 1e-5)).reshape(x.shape) * scale + bias
    np.testing.assert_allclose(jax.jit(L.GroupNorm(2).apply)(p, jnp.asarray(x)), ref, atol=1e-5)
    mu = xd.mean(-1, keepdims=True)
    var = xd.var(-1, keepdims=True)
    ref = (xd - mu) / np.sqrt(var + 1e-5) * scale + bias
    np.testing.assert_allclose(jax.jit(L.LayerNorm().apply)(p, jnp.asarray(x)), ref, atol=1e-5)


def test_activations_match_formulas():
    x = np.linspace(-4, 4, 41)
    sig = 1 / (1 + np.exp(-x))
    expected = {
        "relu": np.maximum(x, 0),
        "gelu": 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x ** 3))),
        "tanh": np.tanh(x),
        "silu": x * sig, "swish": x * sig,
        "softplus": np.log1p(np.exp(x)),
        "sigmoid": sig,
        "elu": np.where(x > 0, x, np.expm1(x)),
    }
    for name, ref in expected.items():
        y = L.Activation(name).apply({}, jnp.asarray(x, jnp.float32))
        np.testing.assert_allclose(y, ref, atol=2e-6, err_msg=name)


def test_dense_and_upsample_match_numpy():
    x = RNG.normal(size=(2, 3, 5)).astype(np.float32)
    layer = L.Dense(4)
    _, p = layer.init(jax.random.key(3), (2, 3, 5))
    p = {"w": p["w"], "b": jnp.arange(4.0)}
    ref = x.astype(np.float64) @ np.asarray(p["w"], np.float64) + np.arange(4.0)
    with jax.default_matmul_precision("highest"):
        np.testing.assert_allclose(layer.apply(p, jnp.asarray(x)), ref, rtol=1e-5, atol=1e-5)
    img = RNG.normal(size=(1, 2, 3, 2)).astype(np.float32)
    up = np.asarray(L.Upsample2D(2).apply({}, jnp.asarray(img)))
    np.testing.assert_array_equal(up, img.repeat(2, axis=1).repeat(2, axis=2))


def test_depth_to_space_moves_each_channel_group_to_its_sub_pixel():
    f, c = 3, 2
    x = RNG.normal(size=(2, 4, 5, f * f * c)).astype(np.float32)
    y = np.asarray(L.DepthToSpace(f).apply({}, jnp.asarray(x)))
    want = np.zeros((2, 4 * f, 5 * f, c), np.float32)
    for i in range(4):
        for j in range(5):
            for a in range(f):
                for b in range(f):
                    want[:, f * i + a, f * j + b] = x[:, i, j, (a * f + b) * c:(a * f + b + 1) * c]
    np.testing.assert_array_equal(y, want)
    with pytest.raises(ValueError, match="multiple of factor"):
        L.DepthToSpace(2).init(jax.random.key(0), (1, 3, 3, 6))


def _every_layer():
    img = (-1, 9, 8, 4)
    return [
        (L.Dense(7), (-1, 3, 5)), (L.Conv2D(6, 3, stride=2), img),
        (L.Conv2D(6, (2, 3), stride=(3, 1), padding="VALID"), img),
        (L.Conv2D(3, 3, stride=2, padding=((0, 2), (1, 0))), img),
        (L.ConvTranspose2D(5, 4, stride=2), img),
        (L.ConvTranspose2D(5, 3, stride=3, padding="VALID"), img),
        (L.ConvTranspose2D(5, 3, stride=2, padding=1), img),
        (L.Upsample2D(3), img), (L.DepthToSpace(2), img), (L.GroupNorm(2), img),
        (L.LayerNorm(), img),
        (L.Relu, img), (L.Gelu, img), (L.Flatten(), img), (L.Reshape((12, 24)), img),
        (L.MLP(3, 8, 2, activation="tanh", norm="layer"), (-1, 4)),
        (L.CNN((8, 16), (3, 5), (2, 1), norm="group", groups=4), img),
        (L.CNN((8, 4), 4, 2, transpose=True, final_activation=False), img),
        (L.serial(L.Conv2D(8, 3, stride=2), L.Flatten(), L.Dense(10), L.Reshape((1, 2, 5)),
                  L.ConvTranspose2D(2, 4, stride=2)), img),
    ]


@pytest.mark.parametrize("batch", [-1, 2])
def test_predicted_out_shape_equals_real_shape(batch):
    for layer, in_shape in _every_layer():
        in_shape = (batch,) + in_shape[1:]
        out_shape, params = abstract_init(layer, in_shape)
        real = jax.eval_shape(layer.apply, params,
                              jax.ShapeDtypeStruct((2,) + in_shape[1:], jnp.float32))
        assert out_shape == (batch,) + real.shape[1:], (layer.kind, in_shape)


def test_fans_and_initializer_variances():
    assert L.fans((5, 7)) == (5, 7)
    assert L.fans((3, 2, 4, 6)) == (24, 36)
    assert L.fans((9,)) == (9, 9)
    shape = (3, 3, 64, 128)
    fan_in, fan_out = 576, 1152
    cases = {
        "he_normal": 2 / fan_in, "he_uniform": 2 / fan_in,
        "lecun_normal": 1 / fan_in, "lecun_uniform": 1 / fan_in,
        "glorot_normal": 2 / (fan_in + fan_out), "glorot_uniform": 2 / (fan_in + fan_out),
    }
    for i, (name, var) in enumerate(cases.items()):
        w = np.asarray(L.INITIALIZERS[name](jax.random.key(i), shape), np.float64)
        assert w.dtype == np.float64 and w.shape == shape
        assert abs(w.var() / var - 1) < 0.03, name
        assert abs(w.mean()) < 5 * math.sqrt(var / w.size), name
        if name.endswith("uniform"):
            assert np.abs(w).max() <= math.sqrt(3 * var) * (1 + 1e-6)


def test_builders_param_names_and_counts():
    _, p = abstract_init(L.MLP(2, 5, 2), (-1, 3))
    assert set(p) == {"dense0", "relu0", "dense1", "relu1", "out"}
    assert L.param_count(p) == (3 * 5 + 5) + (5 * 5 + 5) + (5 * 2 + 2)
    _, p = abstract_init(L.MLP(2, (4, 6)), (-1, 3))
    assert L.param_count(p) == (3 * 4 + 4) + (4 * 6 + 6) + (6 * 2 + 2)
    _, p = abstract_init(L.CNN((4, 8), 3, 2, norm="group", groups=2), (1, 8, 8, 3))
    assert set(p["conv0"]) == {"w", "b"} and set(p["gn0"]) == {"scale", "bias"}
    assert L.param_count(p) == (27 * 4 + 4) + 8 + (36 * 8 + 8) + 16


def test_serial_is_the_composition():
    a, b = L.Dense(4), L.Dense(3)
    net = L.serial(("first", a), L.Tanh, ("second", b))
    _, p = net.init(jax.random.key(0), (-1, 2))
    x = jnp.ones((5, 2))
    np.testing.assert_array_equal(
        net.apply(p, x), b.apply(p["second"], jnp.tanh(a.apply(p["first"], x))))
    assert set(p) == {"first", "tanh1", "second"}


def test_layer_errors():
    with pytest.raises(ValueError, match="padding"):
        L.Conv2D(3, 3, padding="FULL")
    with pytest.raises(ValueError, match="padding"):
        L.Conv2D(3, 3, padding=-1)
    with pytest.raises(ValueError, match="kernel_size"):
        L.Conv2D(3, 0)
    with pytest.raises(ValueError, match="out_channels"):
        L.Conv2D(0)
    with pytest.raises(ValueError, match="4 axes"):
        L.Conv2D(3).init(jax.random.key(0), (2, 8, 8))
    with pytest.raises(ValueError, match="smaller than kernel"):
        L.Conv2D(3, 5, padding="VALID").init(jax.random.key(0), (2, 3, 3, 1))
    with pytest.raises(ValueError, match="must be < kernel_size"):
        L.ConvTranspose2D(3, 3, stride=2, padding=3)
    with pytest.raises(ValueError, match="batch size"):
        L.Dense(3).init(jax.random.key(0), (0, 4))
    with pytest.raises(ValueError, match="not divisible"):
        L.GroupNorm(4).init(jax.random.key(0), (1, 4, 4, 6))
    with pytest.raises(ValueError, match="cannot reshape"):
        L.Reshape((5,)).init(jax.random.key(0), (1, 4))
    with pytest.raises(ValueError, match="unknown"):
        L.Activation("relu6")
    with pytest.raises(ValueError, match="duplicate"):
        L.serial(("a", L.Relu), ("a", L.Tanh))
    with pytest.raises(TypeError, match="Layer"):
        L.serial(jnp.tanh)
    with pytest.raises(ValueError, match="depth"):
        L.MLP(2, (4, 4), depth=3)
    with pytest.raises(ValueError, match="norm"):
        L.CNN((4,), norm="batch")
    with pytest.raises(ValueError, match="kernel_sizes"):
        L.CNN((4, 8), kernel_sizes=(3, 3, 3))
    with pytest.raises(ValueError, match="mode"):
        L.variance_scaling(1.0, "fan_max", "normal")
    with pytest.raises(ValueError, match="w_init"):
        L.Dense(3, w_init="he")


def test_norm_one_pass_statistics_survive_large_offsets_and_have_exact_gradients():
    """The shifted one-pass variance keeps two-pass accuracy at |mean| >> std, and stopping
    the shift's gradient loses nothing (compared with a float64 two-pass reference)."""
    x = (1e4 + RNG.normal(size=(2, 3, 3, 4))).astype(np.float32)
    gn = L.GroupNorm(2)
    p = {"scale": jnp.asarray(RNG.normal(size=(4,)), jnp.float32), "bias": jnp.zeros(4)}

    def two_pass(x):
        g = x.reshape(2, 3, 3, 2, 2)
        mu = g.mean(axis=(1, 2, 4), keepdims=True)
        var = ((g - mu) ** 2).mean(axis=(1, 2, 4), keepdims=True)
        return ((g - mu) / jnp.sqrt(var + 1e-5)).reshape(x.shape) * p["scale"] + p["bias"]

    y = jax.jit(gn.apply)(p, jnp.asarray(x))
    with jax.enable_x64(True):
        ref = jax.jit(two_pass)(jnp.asarray(x, jnp.float64))
    np.testing.assert_allclose(y, ref, atol=2e-4)
    # channels of one group at different large offsets (the group's one shift is near the
    # first, far from the second): the between-channel spread enters the variance
    for offsets in (1e4 + 3.0 * np.arange(4), np.array([0.0, 1e4, 1e4, 0.0])):
        xc = (offsets + RNG.normal(size=(2, 3, 3, 4))).astype(np.float32)
        with jax.enable_x64(True):
            ref = jax.jit(two_pass)(jnp.asarray(xc, jnp.float64))
        np.testing.assert_allclose(jax.jit(gn.apply)(p, jnp.asarray(xc)), ref, atol=2e-4)
    x0 = jnp.asarray(x - 1e4)
    g_small = jax.jit(jax.grad(lambda x: jnp.sum(jnp.sin(gn.apply(p, x)))))(x0)
    with jax.enable_x64(True):
        gref_small = jax.jit(jax.grad(lambda x: jnp.sum(jnp.sin(two_pass(x)))))(
            jnp.asarray(x0, jnp.float64))
    np.testing.assert_allclose(g_small, gref_small, rtol=1e-4, atol=1e-5)
