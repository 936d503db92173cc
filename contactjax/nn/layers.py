"""Layers as `(init, apply)` pairs over nested-dict parameters, in the style of `stax`.

A `Layer` is a NamedTuple `(init, apply, kind)`:

- `init(key, in_shape) -> (out_shape, params)` builds the parameters and predicts the output
  shape before any array exists. `in_shape` is a tuple whose first entry is the batch size, given
  as a positive int or `-1` (unknown); the batch entry is passed through unchanged.
- `apply(params, x) -> y` is pure and works under `jit`, `vmap` and `grad`.
- `kind` is a short string used to name the layer inside `serial` (`"conv0"`, `"dense3"`).

Parameters are nested dicts with named leaves: Dense and convolutions hold `{"w", "b"}`, norms
hold `{"scale", "bias"}`, parameter-free layers hold `{}`. `serial` keys its children by name.

Conventions:
- Images are NHWC: `x: [B, H, W, C]`; convolution kernels are HWIO: `w: [kh, kw, C_in, C_out]`.
- Dense kernels are `w: [d_in, d_out]`; Dense acts on the last axis of an input of any rank.
- Fans (for the initializers): a Dense kernel `[d_in, d_out]` has fan_in = d_in and
  fan_out = d_out; an HWIO kernel has fan_in = kh*kw*C_in and fan_out = kh*kw*C_out, where for
  `ConvTranspose2D` C_in / C_out are that layer's own input / output channels.
- Parameters are float32 unless a layer is given another `dtype`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from contactjax._types import Array, PRNGKey, PyTree

Shape = tuple[int, ...]
Initializer = Callable[[PRNGKey, Shape, Any], Array]
Padding = str | int | Sequence[tuple[int, int]]


class Layer(NamedTuple):
    """A layer: `init(key, in_shape) -> (out_shape, params)`, `apply(params, x) -> y`."""

    init: Callable[[PRNGKey, Shape], tuple[Shape, PyTree]]
    apply: Callable[[PyTree, Array], Array]
    kind: str


# ---------------------------------------------------------------------------- initializers


def fans(shape: Shape) -> tuple[int, int]:
    """(fan_in, fan_out) of a kernel shape: `[d_in, d_out]` or HWIO `[..., C_in, C_out]`.

    A 1-D shape `[n]` has fan_in = fan_out = n.

    Raises:
        ValueError: if `shape` is empty.
    """
    if len(shape) == 0:
        raise ValueError("fans: shape must have at least one axis, got ()")
    if len(shape) == 1:
        return int(shape[0]), int(shape[0])
    receptive = math.prod(shape[:-2])
    return int(shape[-2] * receptive), int(shape[-1] * receptive)


def variance_scaling(scale: float, mode: str, distribution: str) -> Initializer:
    """An initializer with variance `scale / n`, n = fan_in, fan_out or their mean.

    `distribution="normal"` draws N(0, scale/n) (not truncated); `"uniform"` draws
    U(-a, a) with a = sqrt(3 scale / n), which has the same variance.

    Args:
        scale: positive variance scale (2 for He, 1 for LeCun and Glorot).
        mode: "fan_in", "fan_out" or "fan_avg".
        distribution: "normal" or "uniform".

    Returns:
        `init(key, shape, dtype=float32) -> Array`.

    Raises:
        ValueError: on an unknown mode or distribution or a non-positive scale.
    """
    if not scale > 0:
        raise ValueError(f"variance_scaling: scale must be > 0, got {scale!r}")
    if mode not in ("fan_in", "fan_out", "fan_avg"):
        raise ValueError(f"variance_scaling: mode must be fan_in|fan_out|fan_avg, got {mode!r}")
    if distribution not in ("normal", "uniform"):
        raise ValueError(
            f"variance_scaling: distribution must be normal|uniform, got {distribution!r}")

    def init(key: PRNGKey, shape: Shape, dtype: Any = jnp.float32) -> Array:
        fan_in, fan_out = fans(shape)
        n = {"fan_in": fan_in, "fan_out": fan_out, "fan_avg": 0.5 * (fan_in + fan_out)}[mode]
        var = scale / max(n, 1)
        if distribution == "normal":
            return (math.sqrt(var) * jax.random.normal(key, shape, jnp.float32)).astype(dtype)
        a = math.sqrt(3.0 * var)
        return jax.random.uniform(key, shape, jnp.float32, -a, a).astype(dtype)

    return init


# He et al. 2015 ("Delving deep into rectifiers"): Var = 2 / fan_in, for ReLU networks.
he_normal = variance_scaling(2.0, "fan_in", "normal")
he_uniform = variance_scaling(2.0, "fan_in", "uniform")
# LeCun et al. 1998 ("Efficient BackProp"): Var = 1 / fan_in.
lecun_normal = variance_scaling(1.0, "fan_in", "normal")
lecun_uniform = variance_scaling(1.0, "fan_in", "uniform")
# Glorot & Bengio 2010: Var = 2 / (fan_in + fan_out).
glorot_normal = variance_scaling(1.0, "fan_avg", "normal")
glorot_uniform = variance_scaling(1.0, "fan_avg", "uniform")


def zeros(key: PRNGKey, shape: Shape, dtype: Any = jnp.float32) -> Array:
    """All zeros (biases)."""
    del key
    return jnp.zeros(shape, dtype)


def ones(key: PRNGKey, shape: Shape, dtype: Any = jnp.float32) -> Array:
    """All ones (norm scales)."""
    del key
    return jnp.ones(shape, dtype)


INITIALIZERS: dict[str, Initializer] = {
    "he_normal": he_normal, "he_uniform": he_uniform,
    "lecun_normal": lecun_normal, "lecun_uniform": lecun_uniform,
    "glorot_normal": glorot_normal, "glorot_uniform": glorot_uniform,
    "zeros": zeros, "ones": ones,
}


def _initializer(w_init: Initializer | str, who: str) -> Initializer:
    if isinstance(w_init, str):
        if w_init not in INITIALIZERS:
            raise ValueError(f"{who}: w_init={w_init!r} unknown; expected one of "
                             f"{sorted(INITIALIZERS)} or a callable")
        return INITIALIZERS[w_init]
    if not callable(w_init):
        raise TypeError(f"{who}: w_init must be a name or a callable, got {type(w_init).__name__}")
    return w_init


# ---------------------------------------------------------------------------- shape checks


def _check_shape(who: str, in_shape: Shape, ndim: int | None = None, min_ndim: int = 1) -> Shape:
    try:
        shape = tuple(int(d) for d in in_shape)
    except TypeError as e:
        raise TypeError(f"{who}: in_shape must be a tuple of ints, got {in_shape!r}") from e
    if ndim is not None and len(shape) != ndim:
        raise ValueError(f"{who}: in_shape must have {ndim} axes, got {shape}")
    if len(shape) < min_ndim:
        raise ValueError(f"{who}: in_shape must have at least {min_ndim} axes, got {shape}")
    if shape and not (shape[0] == -1 or shape[0] > 0):
        raise ValueError(f"{who}: batch size in_shape[0] must be -1 or > 0, got {shape}")
    if any(d <= 0 for d in shape[1:]):
        raise ValueError(f"{who}: non-batch sizes must be positive, got {shape}")
    return shape


def _pair(who: str, name: str, v: int | Sequence[int]) -> tuple[int, int]:
    t = (v, v) if isinstance(v, int) else tuple(v)
    if len(t) != 2 or not all(isinstance(a, int) and a > 0 for a in t):
        raise ValueError(f"{who}: {name} must be a positive int or a pair of them, got {v!r}")
    return t  # type: ignore[return-value]


def _positive_int(who: str, name: str, v: Any) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
        raise ValueError(f"{who}: {name} must be a positive int, got {v!r}")
    return v


# ---------------------------------------------------------------------------- Dense


def Dense(out_dim: int, *, use_bias: bool = True, w_init: Initializer | str = lecun_normal,
          b_init: Initializer = zeros, dtype: Any = jnp.float32) -> Layer:
    """Affine map on the last axis: `y = x @ w + b`.

    Params: `{"w": [d_in, out_dim], "b": [out_dim]}` (no "b" without bias).
    Shapes: `x: [B, ..., d_in] -> y: [B, ..., out_dim]`.
    """
    _positive_int("Dense", "out_dim", out_dim)
    w_init = _initializer(w_init, "Dense")

    def init(key: PRNGKey, in_shape: Shape) -> tuple[Shape, PyTree]:
        shape = _check_shape("Dense", in_shape, min_ndim=2)
        kw, kb = jax.random.split(key)
        params = {"w": w_init(kw, (shape[-1], out_dim), dtype)}
        if use_bias:
            params["b"] = b_init(kb, (out_dim,), dtype)
        return shape[:-1] + (out_dim,), params

    def apply(params: PyTree, x: Array) -> Array:
        y = jnp.dot(x, params["w"])
        return y + params["b"] if use_bias else y

    return Layer(init, apply, "dense")


# ---------------------------------------------------------------------------- convolutions


def conv_padding(in_hw: tuple[int, int], kernel: tuple[int, int], stride: tuple[int, int],
                 padding: Padding) -> list[tuple[int, int]]:
    """Explicit (low, high) padding per spatial axis of a strided convolution.

    "SAME" pads so the output is ceil(n / s) with the extra pixel (if odd) at the high side
    (XLA's and TensorFlow's convention); "VALID" pads nothing; an int p pads p on both sides;
    a pair of (low, high) pairs is used as given.

    Raises:
        ValueError: on an unknown padding or a negative pad.
    """
    if isinstance(padding, str):
        p = padding.upper()
        if p == "VALID":
            return [(0, 0), (0, 0)]
        if p != "SAME":
            raise ValueError(f"padding must be 'SAME', 'VALID', an int or ((lo, hi), (lo, hi)), "
                             f"got {padding!r}")
        pads = []
        for n, k, s in zip(in_hw, kernel, stride, strict=True):
            out = -(-n // s)
            total = max((out - 1) * s + k - n, 0)
            pads.append((total // 2, total - total // 2))
        return pads
    if isinstance(padding, int) and not isinstance(padding, bool):
        if padding < 0:
            raise ValueError(f"padding must be >= 0, got {padding}")
        return [(padding, padding), (padding, padding)]
    try:
        pads = [(int(lo), int(hi)) for lo, hi in padding]
    except (TypeError, ValueError) as e:
        raise ValueError(f"padding must be 'SAME', 'VALID', an int or ((lo, hi), (lo, hi)), "
                         f"got {padding!r}") from e
    if len(pads) != 2 or any(lo < 0 or hi < 0 for lo, hi in pads):
        raise ValueError(f"padding must be two non-negative (lo, hi) pairs, got {padding!r}")
    return pads


def _conv_out(n: int, k: int, s: int, lo: int, hi: int) -> int:
    return (n + lo + hi - k) // s + 1


_NHWC = ("NHWC", "HWIO", "NHWC")


def _kernel_params(key: PRNGKey, w_shape: tuple[int, ...], use_bias: bool, w_init: Initializer,
                   b_init: Initializer, dtype: Any) -> dict[str, Array]:
    """{"w": w_shape, "b": [w_shape[-1]] if use_bias} from one split of `key`."""
    kw_, kb = jax.random.split(key)
    params = {"w": w_init(kw_, w_shape, dtype)}
    if use_bias:
        params["b"] = b_init(kb, (w_shape[-1],), dtype)
    return params


def Conv2D(out_channels: int, kernel_size: int | Sequence[int] = 3, *,
           stride: int | Sequence[int] = 1, padding: Padding = "SAME", use_bias: bool = True,
           w_init: Initializer | str = lecun_normal, b_init: Initializer = zeros,
           dtype: Any = jnp.float32) -> Layer:
    """2-D convolution (cross-correlation, as in every deep-learning library), NHWC / HWIO.

    `y[b, i, j, o] = sum_{u, v, c} x_pad[b, i*s0 + u, j*s1 + v, c] w[u, v, c, o] + b[o]`, with
    `x_pad` padded as `conv_padding` says. Runs through `lax.conv_general_dilated`.

    Params: `{"w": [kh, kw, C_in, out_channels], "b": [out_channels]}`.
    Shapes: `x: [B, H, W, C_in] -> y: [B, H', W', out_channels]`,
    `H' = floor((H + pad_lo + pad_hi - kh) / s0) + 1` ("SAME": `ceil(H / s0)`).

    Raises:
        ValueError: on non-positive sizes, a bad padding, or an input smaller than the kernel.
    """
    _positive_int("Conv2D", "out_channels", out_channels)
    k = _pair("Conv2D", "kernel_size", kernel_size)
    s = _pair("Conv2D", "stride", stride)
    w_init = _initializer(w_init, "Conv2D")
    conv_padding((k[0], k[1]), k, s, padding)  # validates the padding spec early

    def init(key: PRNGKey, in_shape: Shape) -> tuple[Shape, PyTree]:
        b, h, w, c = _check_shape("Conv2D", in_shape, ndim=4)
        pads = conv_padding((h, w), k, s, padding)
        hw = [_conv_out(n, kk, ss, lo, hi)
              for n, kk, ss, (lo, hi) in zip((h, w), k, s, pads, strict=True)]
        if min(hw) < 1:
            raise ValueError(f"Conv2D: input {in_shape} is smaller than kernel {k} "
                             f"with padding {pads}")
        params = _kernel_params(key, (k[0], k[1], c, out_channels), use_bias, w_init, b_init,
                                dtype)
        return (b, hw[0], hw[1], out_channels), params

    def apply(params: PyTree, x: Array) -> Array:
        pads = conv_padding((x.shape[1], x.shape[2]), k, s, padding)
        y = lax.conv_general_dilated(x, params["w"], window_strides=s, padding=pads,
                                     dimension_numbers=_NHWC)
        return y + params["b"] if use_bias else y

    return Layer(init, apply, "conv")


def _transpose_geometry(in_hw: tuple[int, int], k: tuple[int, int], s: tuple[int, int],
                        padding: Padding) -> tuple[tuple[int, int], list[tuple[int, int]]]:
    """Output size and the padding of the forward conv that ConvTranspose2D is the adjoint of."""
    out_hw, pads = [], []
    for n_in, kk, ss, ax in zip(in_hw, k, s, (0, 1), strict=True):
        if isinstance(padding, str) and padding.upper() == "SAME":
            n_out = n_in * ss
            pads.append(conv_padding((n_out, n_out), (kk, kk), (ss, ss), "SAME")[0])
        else:
            lo, hi = conv_padding((1, 1), (kk, kk), (ss, ss), padding)[ax]
            n_out = (n_in - 1) * ss + kk - lo - hi
            pads.append((lo, hi))
        out_hw.append(n_out)
    return (out_hw[0], out_hw[1]), pads


class _Phases(NamedTuple):
    """One axis of a transposed conv split into its `s` output phases (sub-pixel form)."""

    taps: tuple[tuple[int, ...], ...]  # [L][s] kernel tap of window offset l for phase r; k = 0
    pad: tuple[int, int]               # (lo, hi) of the input; negative crops
    n_phase: int                       # Q = ceil(H' / s) outputs per phase before the crop


def _phases(n_in: int, n_out: int, k: int, s: int, lo: int) -> _Phases:
    """Splits one axis of `y = conv(dilate_s(x), w, pad lo' = k-1-lo)` by output phase.

    Output `y[s q + r]` sums `x[q + c_r + j] w[t_r + s j]` over j with `t_r + s j < k`, where
    `t_r = (lo' - r) mod s` and `c_r = (r + t_r - lo') / s`: a stride-1 correlation of x itself.
    The phases share one window `[min c_r, max(c_r + J_r - 1)]` of L input pixels, so all s of
    them are one convolution with s times the output channels (taps outside a phase's own
    range point at the zero tap k).
    """
    plo = k - 1 - lo
    starts, lens, first = [], [], []
    for r in range(s):
        t = (plo - r) % s
        starts.append((r + t - plo) // s)
        lens.append(max(0, -(-(k - t) // s)))
        first.append(t)
    used = [r for r in range(s) if lens[r]]
    cmin = min(starts[r] for r in used)
    L = max(starts[r] + lens[r] for r in used) - cmin
    taps = tuple(tuple(first[r] + s * (l - starts[r] + cmin)
                       if 0 <= l - starts[r] + cmin < lens[r] else k for r in range(s))
                 for l in range(L))
    q = -(-n_out // s)
    return _Phases(taps, (-cmin, q + L - 1 + cmin - n_in), q)


def ConvTranspose2D(out_channels: int, kernel_size: int | Sequence[int] = 4, *,
                    stride: int | Sequence[int] = 2, padding: Padding = "SAME",
                    use_bias: bool = True, w_init: Initializer | str = lecun_normal,
                    b_init: Initializer = zeros, dtype: Any = jnp.float32) -> Layer:
    """Transposed 2-D convolution (upsampling), the exact adjoint of a strided `Conv2D`.

    The function is that of `lax.conv_transpose` and flax's ConvTranspose: one stride-1
    convolution of the `s`-dilated input with kernel `w: [kh, kw, C_in, C_out]` (HWIO over this
    layer's own input and output; Dumoulin & Visin 2016, sec. 4). This layer is the adjoint
    (transpose) of `Conv2D(C_in, stride, padding)` with kernel `w[::-1, ::-1].swapaxes(2, 3)`
    acting on images of the output size `[B, H', W', C_out]`:
    `<Conv2D(x), y> = <x, ConvTranspose2D(y)>` (bias aside). Equivalently
    `y[s m + u - lo] += x[m] @ w[kh - 1 - u]` (PyTorch's ConvTranspose2d with a flipped kernel).
    Output size per axis: "SAME": `H' = H * s`; otherwise
    `H' = (H - 1) * s + kh - pad_lo - pad_hi` (PyTorch's output_padding=0).

    It is computed in sub-pixel form: the `sh * sw` output phases are one stride-1 convolution
    of the undilated input, with `sh * sw * C_out` channels and a window of `ceil(kh / sh)` or
    one more taps, then interleaved. The dilated form multiplies s^2 - 1 of every s^2 inputs by
    zero, and its kernel gradient is a convolution whose window is the whole input image,
    which cuDNN runs slowly (`benchmarks/RESULTS.md`).

    Params: `{"w": [kh, kw, C_in, out_channels], "b": [out_channels]}`.
    Shapes: `x: [B, H, W, C_in] -> y: [B, H', W', out_channels]`.

    Raises:
        ValueError: on non-positive sizes, a bad padding, or a pad >= kernel size.
    """
    _positive_int("ConvTranspose2D", "out_channels", out_channels)
    k = _pair("ConvTranspose2D", "kernel_size", kernel_size)
    s = _pair("ConvTranspose2D", "stride", stride)
    w_init = _initializer(w_init, "ConvTranspose2D")
    _, pads0 = _transpose_geometry((1, 1), k, s, padding)
    for (lo, hi), kk in zip(pads0, k, strict=True):
        if lo >= kk or hi >= kk:
            raise ValueError(f"ConvTranspose2D: padding {padding!r} must be < kernel_size {k}")

    def init(key: PRNGKey, in_shape: Shape) -> tuple[Shape, PyTree]:
        b, h, w, c = _check_shape("ConvTranspose2D", in_shape, ndim=4)
        out_hw, _ = _transpose_geometry((h, w), k, s, padding)
        if min(out_hw) < 1:
            raise ValueError(f"ConvTranspose2D: input {in_shape} gives empty output {out_hw}")
        params = _kernel_params(key, (k[0], k[1], c, out_channels), use_bias, w_init, b_init,
                                dtype)
        return (b, out_hw[0], out_hw[1], out_channels), params

    def apply(params: PyTree, x: Array) -> Array:
        y = _conv_transpose_subpixel(params["w"], x, k, s, padding)
        return y + params["b"] if use_bias else y

    return Layer(init, apply, "convT")


def _conv_transpose_subpixel(w: Array, x: Array, k: tuple[int, int], s: tuple[int, int],
                             padding: Padding) -> Array:
    """ConvTranspose2D without its bias: the output phases as one conv, then interleaved."""
    bsz, h, wd, cin = x.shape
    out_hw, pads = _transpose_geometry((h, wd), k, s, padding)
    ph = [_phases(n, n_out, kk, ss, lo) for n, n_out, kk, ss, (lo, _)
          in zip((h, wd), out_hw, k, s, pads, strict=True)]
    # Kernel [L_h, L_w, C_in, s_h * s_w * C_out] from w and one zero tap per axis.
    w = jnp.pad(w, ((0, 1), (0, 1), (0, 0), (0, 0)))
    w = w[jnp.asarray(ph[0].taps)][:, :, jnp.asarray(ph[1].taps)]  # [Lh, sh, Lw, sw, I, O]
    w = w.transpose(0, 2, 4, 1, 3, 5).reshape(len(ph[0].taps), len(ph[1].taps), cin, -1)
    # Negative pads (inputs no phase reads) crop before the conv, which pads only.
    (th, bh), (lw, rw) = ph[0].pad, ph[1].pad
    x = x[:, max(-th, 0):h - max(-bh, 0), max(-lw, 0):wd - max(-rw, 0)]
    z = lax.conv_general_dilated(x, w, window_strides=(1, 1),
                                 padding=[(max(p.pad[0], 0), max(p.pad[1], 0)) for p in ph],
                                 dimension_numbers=_NHWC)
    qh, qw = ph[0].n_phase, ph[1].n_phase
    y = z.reshape(bsz, qh, qw, s[0], s[1], -1).transpose(0, 1, 3, 2, 4, 5)
    return y.reshape(bsz, qh * s[0], qw * s[1], -1)[:, :out_hw[0], :out_hw[1]]


def Upsample2D(factor: int = 2) -> Layer:
    """Nearest-neighbour upsampling by an integer factor (pair with a Conv2D: resize + conv).

    Shapes: `x: [B, H, W, C] -> y: [B, factor*H, factor*W, C]`. No params.
    """
    _positive_int("Upsample2D", "factor", factor)

    def init(key: PRNGKey, in_shape: Shape) -> tuple[Shape, PyTree]:
        b, h, w, c = _check_shape("Upsample2D", in_shape, ndim=4)
        return (b, h * factor, w * factor, c), {}

    def apply(params: PyTree, x: Array) -> Array:
        b, h, w, c = x.shape
        y = jnp.broadcast_to(x[:, :, None, :, None, :], (b, h, factor, w, factor, c))
        return y.reshape(b, h * factor, w * factor, c)

    return Layer(init, apply, "up")


def DepthToSpace(factor: int = 2) -> Layer:
    """Sub-pixel rearrangement (Shi et al. 2016, "pixel shuffle"): channel (a f + b) C' + c of
    input pixel (i, j) becomes channel c of output pixel (f i + a, f j + b).

    With a Conv2D before it, a learnt upsampling by `factor` whose convolution runs at the low
    resolution (f^2 fewer output pixels than a full-resolution convolution).

    Shapes: `x: [B, H, W, f^2 C'] -> y: [B, f H, f W, C']`. No params.

    Raises:
      ValueError: (at init) the channels are not a multiple of factor^2.
    """
    _positive_int("DepthToSpace", "factor", factor)

    def init(key: PRNGKey, in_shape: Shape) -> tuple[Shape, PyTree]:
        b, h, w, c = _check_shape("DepthToSpace", in_shape, ndim=4)
        if c % (factor * factor):
            raise ValueError(f"DepthToSpace: {c} input channels; expected a multiple of "
                             f"factor^2 = {factor * factor}")
        return (b, h * factor, w * factor, c // (factor * factor)), {}

    def apply(params: PyTree, x: Array) -> Array:
        b, h, w, c = x.shape
        y = x.reshape(b, h, w, factor, factor, c // (factor * factor))
        return y.transpose(0, 1, 3, 2, 4, 5).reshape(b, h * factor, w * factor, -1)

    return Layer(init, apply, "depth_to_space")


# ---------------------------------------------------------------------------- normalisation


def _normalize_affine(x: Array, groups: int, spatial: bool, scale: Array, bias: Array,
                      eps: float) -> Array:
    """Group-wise `(x - mean) / sqrt(var + eps) * scale + bias`, channels last.

    Channels split into `groups`; statistics over each group's channels and, if `spatial`,
    over all axes between batch and channels; computed in float32.

    One pass over x with the shifted-data formula (Chan, Golub & LeVeque 1983):
    var = E[d^2] - E[d]^2 with d = x - k, k the group's first element, so the sum and sum of
    squares fuse into one read of x yet keep two-pass accuracy when |mean| >> std (var does
    not depend on k, so k's gradient is exactly zero and is stopped). The spatial reductions
    run per channel, keeping channels minor (on a GPU a plain column reduction; reducing H, W
    and the group's channels at once moved ~10% more bytes per train step, see
    benchmarks/RESULTS.md): every channel of a group shares k, so the channels' E[d] and
    E[d^2] then average straight into the group's. The affine is folded into per-group
    coefficients, `y = d * a + (bias - E[d] * a)` with `a = scale / sqrt(var + eps)`: one
    multiply-add per element, forward and backward.
    """
    c = x.shape[-1]
    gshape = (groups, c // groups)
    xf = x.astype(jnp.promote_types(x.dtype, jnp.float32))
    sp = tuple(range(1, x.ndim - 1)) if spatial else ()
    k = xf
    for ax in sp:
        k = lax.slice_in_dim(k, 0, 1, axis=ax)
    shape = k.shape  # [B, 1.., C] (spatial) or x.shape
    to_g = lambda z: z.reshape(z.shape[:-1] + gshape)  # noqa: E731
    k = jnp.broadcast_to(to_g(k)[..., :1], shape[:-1] + gshape)  # k_g on each channel
    d = xf - lax.stop_gradient(k.reshape(shape))
    per_c = (lambda z: jnp.mean(z, axis=sp, keepdims=True)) if sp else (lambda z: z)
    m = jnp.mean(to_g(per_c(d)), axis=-1, keepdims=True)  # E[d] of each group
    s2 = jnp.mean(to_g(per_c(jnp.square(d))), axis=-1, keepdims=True)  # E[d^2]
    a = lax.rsqrt(jnp.maximum(s2 - jnp.square(m), 0.0) + eps) * scale.reshape(gshape)
    off = bias.reshape(gshape) - m * a  # y = (d - E[d]) a + bias
    y = d * a.reshape(shape) + off.reshape(shape)
    return y.astype(x.dtype)


def LayerNorm(*, eps: float = 1e-5, dtype: Any = jnp.float32) -> Layer:
    """Layer normalisation over the last axis with a learned scale and bias (Ba et al. 2016).

    `y = (x - mean) / sqrt(var + eps) * scale + bias`, statistics over the last axis.
    Params: `{"scale": [C], "bias": [C]}`. Shapes: `x: [B, ..., C] -> y: same`.
    """
    if not eps > 0:
        raise ValueError(f"LayerNorm: eps must be > 0, got {eps!r}")

    def init(key: PRNGKey, in_shape: Shape) -> tuple[Shape, PyTree]:
        shape = _check_shape("LayerNorm", in_shape, min_ndim=2)
        c = shape[-1]
        return shape, {"scale": jnp.ones((c,), dtype), "bias": jnp.zeros((c,), dtype)}

    def apply(params: PyTree, x: Array) -> Array:
        return _normalize_affine(x, 1, False, params["scale"], params["bias"], eps)

    return Layer(init, apply, "ln")


def GroupNorm(num_groups: int = 8, *, eps: float = 1e-5, dtype: Any = jnp.float32) -> Layer:
    """Group normalisation (Wu & He 2018): channels split into `num_groups` groups; each
    group is normalised over all non-batch axes (H, W and its C / G channels).

    Params: `{"scale": [C], "bias": [C]}`. Shapes: `x: [B, ..., C] -> y: same`, with
    C divisible by `num_groups`.

    Raises:
        ValueError: if C is not divisible by `num_groups` (at init).
    """
    _positive_int("GroupNorm", "num_groups", num_groups)
    if not eps > 0:
        raise ValueError(f"GroupNorm: eps must be > 0, got {eps!r}")

    def init(key: PRNGKey, in_shape: Shape) -> tuple[Shape, PyTree]:
        shape = _check_shape("GroupNorm", in_shape, min_ndim=2)
        c = shape[-1]
        if c % num_groups:
            raise ValueError(f"GroupNorm: channels {c} (in_shape {shape}) not divisible by "
                             f"num_groups={num_groups}")
        return shape, {"scale": jnp.ones((c,), dtype), "bias": jnp.zeros((c,), dtype)}

    def apply(params: PyTree, x: Array) -> Array:
        return _normalize_affine(x, num_groups, True, params["scale"], params["bias"], eps)

    return Layer(init, apply, "gn")


# ---------------------------------------------------------------------------- activations

ACTIVATIONS: dict[str, Callable[[Array], Array]] = {
    "relu": jax.nn.relu,
    # tanh approximation (Hendrycks & Gimpel 2016), as flax's default.
    "gelu": jax.nn.gelu,
    "tanh": jnp.tanh,
    "silu": jax.nn.silu,
    "swish": jax.nn.silu,
    "softplus": jax.nn.softplus,
    "sigmoid": jax.nn.sigmoid,
    "elu": jax.nn.elu,
    "identity": lambda x: x,
}


def Activation(name: str) -> Layer:
    """An elementwise activation by name: one of `ACTIVATIONS`. No params; shape unchanged.

    Raises:
        ValueError: on an unknown name.
    """
    if name not in ACTIVATIONS:
        raise ValueError(f"Activation: name={name!r} unknown; expected one of "
                         f"{sorted(ACTIVATIONS)}")
    fn = ACTIVATIONS[name]

    def init(key: PRNGKey, in_shape: Shape) -> tuple[Shape, PyTree]:
        return _check_shape(name, in_shape), {}

    def apply(params: PyTree, x: Array) -> Array:
        return fn(x)

    return Layer(init, apply, name)


Relu = Activation("relu")
Gelu = Activation("gelu")
Tanh = Activation("tanh")
Silu = Activation("silu")
Swish = Silu
Softplus = Activation("softplus")
Sigmoid = Activation("sigmoid")
Elu = Activation("elu")


# ---------------------------------------------------------------------------- reshaping


def Flatten() -> Layer:
    """Flattens all non-batch axes: `x: [B, ...] -> y: [B, prod(...)]`. No params."""

    def init(key: PRNGKey, in_shape: Shape) -> tuple[Shape, PyTree]:
        shape = _check_shape("Flatten", in_shape, min_ndim=1)
        return (shape[0], math.prod(shape[1:])), {}

    def apply(params: PyTree, x: Array) -> Array:
        return x.reshape(x.shape[0], -1)

    return Layer(init, apply, "flatten")


def Reshape(shape: Sequence[int]) -> Layer:
    """Reshapes the non-batch axes: `x: [B, ...] -> y: [B, *shape]`. No params.

    Raises:
        ValueError: if the sizes differ (at init) or `shape` has a non-positive entry.
    """
    target = tuple(int(d) for d in shape)
    if not target or any(d <= 0 for d in target):
        raise ValueError(f"Reshape: shape must be positive ints, got {shape!r}")

    def init(key: PRNGKey, in_shape: Shape) -> tuple[Shape, PyTree]:
        s = _check_shape("Reshape", in_shape, min_ndim=1)
        if math.prod(s[1:]) != math.prod(target):
            raise ValueError(f"Reshape: cannot reshape {s} to (batch, *{target})")
        return (s[0],) + target, {}

    def apply(params: PyTree, x: Array) -> Array:
        return x.reshape((x.shape[0],) + target)

    return Layer(init, apply, "reshape")


# ---------------------------------------------------------------------------- positions
# Layers that hand a network pixel coordinates, or take them out of its feature maps. Both use
# one grid: pixel centres at -1 + 2 j / (n - 1) along an axis of n pixels (the first and last
# centres at -1 and 1; 0 for an axis of one pixel), x across the width, y down the height.


def coordinate_grid(height: int, width: int, dtype: Any = jnp.float32) -> Array:
    """Pixel-centre coordinates in [-1, 1]: `[height, width, 2]`, (x, y) per pixel.

    Raises:
        ValueError: on a non-positive size.
    """
    _positive_int("coordinate_grid", "height", height)
    _positive_int("coordinate_grid", "width", width)

    def axis(n: int) -> Array:
        return jnp.linspace(-1.0, 1.0, n, dtype=dtype) if n > 1 else jnp.zeros((1,), dtype)

    ys, xs = jnp.meshgrid(axis(height), axis(width), indexing="ij")
    return jnp.stack([xs, ys], axis=-1)


def CoordChannels() -> Layer:
    """Appends the `coordinate_grid` (x, then y) as two channels: CoordConv's input (Liu et
    al. 2018, "An intriguing failing of convolutional neural networks and the CoordConv
    solution"), so that a convolution can tell where it is.

    Shapes: `x: [B, H, W, C] -> y: [B, H, W, C + 2]`. No params.
    """

    def init(key: PRNGKey, in_shape: Shape) -> tuple[Shape, PyTree]:
        b, h, w, c = _check_shape("CoordChannels", in_shape, ndim=4)
        return (b, h, w, c + 2), {}

    def apply(params: PyTree, x: Array) -> Array:
        b, h, w, _ = x.shape
        grid = jnp.broadcast_to(coordinate_grid(h, w, x.dtype), (b, h, w, 2))
        return jnp.concatenate([x, grid], axis=-1)

    return Layer(init, apply, "coords")


def SpatialSoftmax(temperature: float = 1.0, *, learn_temperature: bool = True) -> Layer:
    """Expected image position of each feature map (Finn et al. 2016, "Deep spatial
    autoencoders for visuomotor learning"): per channel c, a softmax over the pixels
    `p_c(i, j) = exp(a_cij / alpha) / sum_ij exp(a_cij / alpha)` and the keypoint
    `(sum_ij p_c(i, j) x_j, sum_ij p_c(i, j) y_i)` on the `coordinate_grid`, so each keypoint
    lies in [-1, 1]^2 and moves continuously with the feature.

    Params: `{"log_temperature": []}` (alpha = exp(log_temperature), learnt, starting at
    `temperature`), or `{}` with `learn_temperature=False` (alpha fixed at `temperature`).
    Shapes: `x: [B, H, W, C] -> y: [B, C, 2]` ((x, y) per channel); computed in at least
    float32.

    Raises:
        ValueError: if `temperature` is not a finite number > 0.
    """
    if not (isinstance(temperature, int | float) and math.isfinite(temperature)
            and temperature > 0):
        raise ValueError(f"SpatialSoftmax: temperature must be a finite number > 0, "
                         f"got {temperature!r}")

    def init(key: PRNGKey, in_shape: Shape) -> tuple[Shape, PyTree]:
        b, _, _, c = _check_shape("SpatialSoftmax", in_shape, ndim=4)
        params = ({"log_temperature": jnp.asarray(math.log(temperature), jnp.float32)}
                  if learn_temperature else {})
        return (b, c, 2), params

    def apply(params: PyTree, x: Array) -> Array:
        b, h, w, c = x.shape
        dt = jnp.promote_types(x.dtype, jnp.float32)
        log_t = params["log_temperature"] if learn_temperature else math.log(temperature)
        logits = x.astype(dt).reshape(b, h * w, c) * jnp.exp(-jnp.asarray(log_t, dt))
        p = jax.nn.softmax(logits, axis=1)  # [B, HW, C], max-shifted: no overflow
        grid = coordinate_grid(h, w, dt).reshape(h * w, 2)
        return jnp.einsum("bnc,nk->bck", p, grid)

    return Layer(init, apply, "ssm")


def SpatialBroadcast(height: int, width: int) -> Layer:
    """Tiles a vector over an image grid, the input of a spatial broadcast decoder (Watters et
    al. 2019, "Spatial broadcast decoder"): `y[b, i, j] = x[b]`.

    Shapes: `x: [B, D] -> y: [B, height, width, D]`. No params.

    Raises:
        ValueError: on a non-positive size.
    """
    _positive_int("SpatialBroadcast", "height", height)
    _positive_int("SpatialBroadcast", "width", width)

    def init(key: PRNGKey, in_shape: Shape) -> tuple[Shape, PyTree]:
        b, d = _check_shape("SpatialBroadcast", in_shape, ndim=2)
        return (b, height, width, d), {}

    def apply(params: PyTree, x: Array) -> Array:
        return jnp.broadcast_to(x[:, None, None, :], (x.shape[0], height, width, x.shape[1]))

    return Layer(init, apply, "broadcast")


# ---------------------------------------------------------------------------- composition


def serial(*layers: Layer | tuple[str, Layer]) -> Layer:
    """Composes layers in order. Params: a dict keyed by layer name.

    Each argument is a `Layer` (named `f"{kind}{index}"`, e.g. "conv0", "relu1") or a
    `(name, Layer)` pair.

    Raises:
        ValueError: on duplicate names or no layers; TypeError on a non-layer argument.
    """
    if not layers:
        raise ValueError("serial: needs at least one layer")
    named: list[tuple[str, Layer]] = []
    for i, item in enumerate(layers):
        if isinstance(item, Layer):
            named.append((f"{item.kind}{i}", item))
        elif (isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str)
              and isinstance(item[1], Layer)):
            named.append((item[0], item[1]))
        else:
            raise TypeError(f"serial: argument {i} must be a Layer or (name, Layer), "
                            f"got {type(item).__name__}")
    names = [n for n, _ in named]
    if len(set(names)) != len(names):
        raise ValueError(f"serial: duplicate layer names {names}")

    def init(key: PRNGKey, in_shape: Shape) -> tuple[Shape, PyTree]:
        keys = jax.random.split(key, len(named))
        params, shape = {}, tuple(in_shape)
        for k, (name, layer) in zip(keys, named, strict=True):
            shape, params[name] = layer.init(k, shape)
        return shape, params

    def apply(params: PyTree, x: Array) -> Array:
        for name, layer in named:
            x = layer.apply(params[name], x)
        return x

    return Layer(init, apply, "serial")


def _norm_layer(norm: str | None, groups: int, who: str) -> Layer | None:
    if norm is None:
        return None
    if norm == "group":
        return GroupNorm(groups)
    if norm == "layer":
        return LayerNorm()
    raise ValueError(f"{who}: norm={norm!r} unknown; expected None, 'group' or 'layer'")


def MLP(out_dim: int, width: int | Sequence[int], depth: int | None = None, *,
        activation: str = "relu", final_activation: str | None = None,
        norm: str | None = None, w_init: Initializer | str = lecun_normal) -> Layer:
    """A multilayer perceptron: `depth` hidden Dense layers (+ optional LayerNorm) and
    activations, then a Dense to `out_dim`.

    Args:
        out_dim: output size.
        width: hidden width (int, with `depth`), or a sequence of hidden widths.
        depth: number of hidden layers when `width` is an int (0 gives one Dense layer).
        activation: name from `ACTIVATIONS` after each hidden layer.
        final_activation: optional activation name after the output layer.
        norm: None or "layer" (LayerNorm before each hidden activation).
        w_init: initializer for every Dense kernel.

    Params: `{"dense0": ..., "tanh1": {}, ..., "out": {"w", "b"}}`.
    Shapes: `x: [B, ..., d_in] -> y: [B, ..., out_dim]`.

    Raises:
        ValueError: on bad sizes or names.
    """
    if isinstance(width, int):
        if not isinstance(depth, int) or depth < 0:
            raise ValueError(f"MLP: depth must be an int >= 0 when width is an int, got {depth!r}")
        widths = (width,) * depth
    else:
        widths = tuple(width)
        if depth is not None and depth != len(widths):
            raise ValueError(f"MLP: depth={depth} disagrees with widths {widths}")
    for w in widths:
        _positive_int("MLP", "width", w)
    if norm not in (None, "layer"):
        raise ValueError(f"MLP: norm={norm!r} unknown; expected None or 'layer'")
    act = Activation(activation)
    layers: list[Layer | tuple[str, Layer]] = []
    for i, w in enumerate(widths):
        layers.append((f"dense{i}", Dense(w, w_init=w_init)))
        if norm == "layer":
            layers.append((f"ln{i}", LayerNorm()))
        layers.append((f"{activation}{i}", act))
    layers.append(("out", Dense(out_dim, w_init=w_init)))
    if final_activation is not None:
        layers.append(("out_act", Activation(final_activation)))
    return serial(*layers)


def _per_layer(who: str, name: str, v: Any, n: int) -> tuple:
    t = tuple(v) if isinstance(v, list | tuple) else (v,) * n
    if len(t) != n:
        raise ValueError(f"{who}: {name} has {len(t)} entries, expected {n} (one per layer)")
    return t


def CNN(channels: Sequence[int], kernel_sizes: int | Sequence[int] = 3,
        strides: int | Sequence[int] = 2, *, activation: str = "relu",
        norm: str | None = None, groups: int = 8, padding: Padding = "SAME",
        transpose: bool = False, final_activation: bool = True,
        w_init: Initializer | str = lecun_normal) -> Layer:
    """A stack of convolutions (or transposed convolutions, `transpose=True`), each followed by
    an optional norm ("group": GroupNorm(groups), "layer": LayerNorm over channels) and the
    activation.

    Args:
        channels: output channels per layer, e.g. (32, 64, 128).
        kernel_sizes: one int for all layers or one per layer.
        strides: one int for all layers or one per layer.
        activation: name from `ACTIVATIONS`.
        norm: None, "group" or "layer".
        groups: groups for GroupNorm.
        padding: padding of every convolution (see `conv_padding`).
        transpose: use `ConvTranspose2D` (upsampling) instead of `Conv2D`.
        final_activation: if False, the last convolution has no norm and no activation
            (an output head).
        w_init: initializer for every kernel.

    Params: `{"conv0": {"w", "b"}, "gn0": {...}, "relu0": {}, "conv1": ...}`.
    Shapes: `x: [B, H, W, C] -> y: [B, H', W', channels[-1]]`.

    Raises:
        ValueError: on bad sizes or names.
    """
    channels = tuple(channels)
    if not channels:
        raise ValueError("CNN: channels must be non-empty")
    n = len(channels)
    ks = _per_layer("CNN", "kernel_sizes", kernel_sizes, n)
    ss = _per_layer("CNN", "strides", strides, n)
    act = Activation(activation)
    conv = ConvTranspose2D if transpose else Conv2D
    prefix = "convT" if transpose else "conv"
    layers: list[tuple[str, Layer]] = []
    for i, (c, k, s) in enumerate(zip(channels, ks, ss, strict=True)):
        layers.append((f"{prefix}{i}", conv(c, k, stride=s, padding=padding, w_init=w_init)))
        if i == n - 1 and not final_activation:
            break
        nl = _norm_layer(norm, groups, "CNN")
        if nl is not None:
            layers.append((f"{'gn' if norm == 'group' else 'ln'}{i}", nl))
        layers.append((f"{activation}{i}", act))
    return serial(*layers)


def param_count(params: PyTree) -> int:
    """Total number of scalars in a parameter pytree."""
    return int(sum(math.prod(jnp.shape(x)) for x in jax.tree_util.tree_leaves(params)))
