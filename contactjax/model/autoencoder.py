"""The convolutional autoencoder: encoder ψ (eq. 12) and the shared decoder φ (eq. 13).

Encoder ψ: K stacked RGB-D frames -> [x_m, x_e].
  frames [B, K, Hh, Wh, C] (channels in RenderConfig.channels order) are normalised per channel,
  stacked along channels to [B, Hh, Wh, K*C] (frame-major: frame k's channels at k*C..k*C+C-1),
  then a stride-2 3x3 convolution per entry of ModelConfig.enc_channels (SiLU after each), a
  flatten and one Dense layer to 2 * latent_dim; x_m is the first half, x_e the second. The
  encoder is deliberately one network with one output split in two: nothing but the decoder's
  targets (manipulator vs object masks and flows) and the dynamics' structure makes the halves
  differ.

Input normalisation (fixed, not learnt, so that a checkpoint is self-describing):
  rgb in [0, 1]  ->  2 rgb - 1  (in [-1, 1]);
  depth in metres  ->  (depth - depth_center) / depth_scale  (ModelConfig, default 0.8 m and
  0.25 m: the pusher scene's camera sees the table at about 0.5-1.2 m). The renderer writes depth
  0 for background pixels (no surface); those map to -depth_center / depth_scale (-3.2 with the
  defaults), a constant the network learns to ignore.

Decoder φ, shared by x_m and x_e (eq. 13: the same weights decode both halves, so the encoder is
not pushed to tell manipulator and object apart by anything but the targets): Dense from
latent_dim to a feature map of (ceil(Hh / 2^n), ceil(Wh / 2^n), dec_channels[0]), n =
len(dec_channels), SiLU, then n times: a 3x3 convolution with dec_channels[i] channels, SiLU,
nearest-neighbour 2x upsampling; a 3x3 convolution to 3 channels at full resolution, cropped to
[Hh, Wh]. Channel 0 is the mask logit (Î^s = sigmoid(logit); the loss uses the logit), channels
1-2 the flow (du, dv) in pixels per window interval, as Batch.flow_m / flow_e.

Why convolve-then-upsample (a resize-convolution decoder, cf. Odena, Dumoulin & Olah 2016,
"Deconvolution and checkerboard artifacts"): the decoder runs on 2 (H+1) images per window, so
it dominates a training step; convolving at the lower resolution before each upsampling costs
~3.6x fewer multiply-adds than upsample-then-convolve with the default channels, and it was the
fastest of the three forms on XLA's CPU backend (benchmarks/RESULTS.md, "decoder forms").

Representation options (ModelConfig; the defaults above are the proposal's model, and a
checkpoint made before these options existed loads and computes the same):
  encoder="coordconv": two coordinate channels (x, y in [-1, 1], `nn.layers.coordinate_grid`)
    appended to the normalised input (Liu et al. 2018, CoordConv), then the same CNN.
  encoder="keypoints": a spatial-softmax keypoint encoder (Finn et al. 2016, "Deep spatial
    autoencoders"): coordinate channels, the CNN with stride 2 only in its first
    keypoint_downsample convolutions (a finer feature map), a 1x1 convolution to n_keypoints
    maps, a spatial softmax with a learnt temperature, the expected (x, y) of each map, and a
    Dense from those 2 n_keypoints numbers to 2 * latent_dim. A position in the image is then a
    smooth function of the latents' inputs instead of something the flatten + Dense must learn.
  decoder="broadcast": a spatial broadcast decoder (Watters et al. 2019): the latent tiled over
    the low-resolution grid (ceil(Hh / 2^n), ceil(Wh / 2^n)) with two coordinate channels,
    broadcast_convs 3x3 convolutions to dec_channels[0] (SiLU), then the same conv-then-upsample
    stack and head. It replaces the Dense to the first feature map, whose weights had to store
    a separate map for every position.
  decoder_head="subpixel": the last upsampling and the full-resolution 3x3 convolution are
    replaced by a 3x3 convolution at half resolution to 12 channels and a depth-to-space
    rearrangement (Shi et al. 2016): each output pixel still sees a 3x3 neighbourhood of the
    half-resolution map, and no convolution runs at full resolution.
  latent_norm="layer": each of x_m and x_e standardised over its latent_dim components (zero
    mean, unit mean square, no learnt scale) at the encoder's output, so L^d cannot be lowered
    by shrinking the latents (the collapse of experiments/RESULTS.md, "Rollout-target
    ablation"); it removes two degrees of freedom per half."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from contactjax._types import Array, PRNGKey, PyTree
from contactjax.config import ModelConfig
from contactjax.nn import layers as nnl

_ACT = "silu"
_LATENT_EPS = 1e-5  # latent_norm="layer": keeps a constant half's gradient finite


def channel_count(channels: tuple[str, ...]) -> int:
    """Image channels of a RenderConfig.channels tuple: rgb 3, depth 1."""
    return sum(3 if c == "rgb" else 1 for c in channels)


def input_normalizer(cfg: ModelConfig, channels: tuple[str, ...]) -> tuple[tuple[float, ...],
                                                                           tuple[float, ...]]:
    """Per-channel (offset, scale) so that normalised = (frames - offset) / scale.

    Raises:
      ValueError: on an unknown channel name.
    """
    offset, scale = [], []
    for c in channels:
        if c == "rgb":
            offset += [0.5] * 3
            scale += [0.5] * 3
        elif c == "depth":
            offset.append(cfg.depth_center)
            scale.append(cfg.depth_scale)
        else:
            raise ValueError(f"channels={channels!r} has unknown channel {c!r}; expected 'rgb' "
                             "or 'depth'")
    return tuple(offset), tuple(scale)


def _encoder(cfg: ModelConfig) -> nnl.Layer:
    out = ("out", nnl.Dense(2 * cfg.latent_dim))
    if cfg.encoder == "keypoints":
        n = len(cfg.enc_channels)
        strides = (2,) * cfg.keypoint_downsample + (1,) * (n - cfg.keypoint_downsample)
        return nnl.serial(
            ("coords", nnl.CoordChannels()),
            ("conv", nnl.CNN(cfg.enc_channels, 3, strides, activation=_ACT)),
            ("maps", nnl.Conv2D(cfg.n_keypoints, 1)),
            ("keypoints", nnl.SpatialSoftmax()),
            ("flatten", nnl.Flatten()),
            out,
        )
    layers = [("conv", nnl.CNN(cfg.enc_channels, 3, 2, activation=_ACT)),
              ("flatten", nnl.Flatten()), out]
    if cfg.encoder == "coordconv":
        layers.insert(0, ("coords", nnl.CoordChannels()))
    return nnl.serial(*layers)


def _feature_hw(cfg: ModelConfig, hw: tuple[int, int]) -> tuple[int, int]:
    f = 2 ** len(cfg.dec_channels)
    return math.ceil(hw[0] / f), math.ceil(hw[1] / f)


def _decoder(cfg: ModelConfig, hw: tuple[int, int]) -> nnl.Layer:
    h0, w0 = _feature_hw(cfg, hw)
    c0 = cfg.dec_channels[0]
    if cfg.decoder == "broadcast":
        grid = nnl.serial(*[(name, layer) for i in range(cfg.broadcast_convs) for name, layer in (
            (f"conv{i}", nnl.Conv2D(c0, 3)), (f"{_ACT}{i}", nnl.Activation(_ACT)))])
        stem = [("tile", nnl.SpatialBroadcast(h0, w0)), ("coords", nnl.CoordChannels()),
                ("grid", grid)]
    else:
        stem = [("dense", nnl.Dense(h0 * w0 * c0)), ("reshape", nnl.Reshape((h0, w0, c0))),
                ("act", nnl.Activation(_ACT))]
    sub = cfg.decoder_head == "subpixel"
    up = [(name, layer) for i, c in enumerate(cfg.dec_channels) for name, layer in (
        (f"conv{i}", nnl.Conv2D(c, 3)), (f"{_ACT}{i}", nnl.Activation(_ACT)),
        (f"up{i}", nnl.Upsample2D(2)))]
    if not sub:
        return nnl.serial(*stem, ("up", nnl.serial(*up)), ("head", nnl.Conv2D(3, 3)))
    # the last upsampling is the head's: a convolution to 4 x 3 channels, then depth to space
    return nnl.serial(*stem, ("up", nnl.serial(*up[:-1])), ("head", nnl.Conv2D(12, 3)),
                      ("shuffle", nnl.DepthToSpace(2)))


def _normalize_latents(cfg: ModelConfig, x: Array) -> Array:
    """x [B, 2d] with each half standardised over its d components (latent_norm="layer")."""
    if cfg.latent_norm == "none":
        return x
    z = x.reshape(x.shape[0], 2, cfg.latent_dim)
    z = z - jnp.mean(z, axis=-1, keepdims=True)
    z = z * jax.lax.rsqrt(jnp.mean(jnp.square(z), axis=-1, keepdims=True) + _LATENT_EPS)
    return z.reshape(x.shape)


def init_autoencoder(key: PRNGKey, cfg: ModelConfig, frame_shape: tuple[int, int, int, int]
                     ) -> PyTree:
    """Encoder and decoder parameters.

    Args:
      key: PRNG key.
      cfg: model config (latent_dim, enc_channels, dec_channels and the representation
        options encoder, decoder, n_keypoints, keypoint_downsample, broadcast_convs).
      frame_shape: (K, Hh, Wh, C) of one encoder input.

    Returns:
      {"encoder": ..., "decoder": ...} nested dicts of float32 arrays.
    """
    k, h, w, c = frame_shape
    k_enc, k_dec = jax.random.split(key)
    _, enc = _encoder(cfg).init(k_enc, (-1, h, w, k * c))
    out_shape, dec = _decoder(cfg, (h, w)).init(k_dec, (-1, cfg.latent_dim))
    h0, w0 = _feature_hw(cfg, (h, w))
    f = 2 ** len(cfg.dec_channels)
    if out_shape[1:] != (h0 * f, w0 * f, 3):  # decoder geometry is ours: a bug, not user input
        raise RuntimeError(f"decoder output {out_shape} != expected {(h0 * f, w0 * f, 3)}")
    return {"encoder": enc, "decoder": dec}


def encode(params: PyTree, cfg: ModelConfig, channels: tuple[str, ...], frames: Array) -> Array:
    """ψ: K frames -> x = [x_m, x_e].

    Args:
      params: `init_autoencoder` params.
      cfg: the model config.
      channels: RenderConfig.channels of the frames.
      frames: [B, K, Hh, Wh, C] float (rgb in [0, 1], depth in metres).

    Returns:
      [B, 2 * latent_dim] float32; x_m = x[:, :latent_dim], x_e = x[:, latent_dim:].
    """
    offset, scale = input_normalizer(cfg, channels)
    x = (frames.astype(jnp.float32) - jnp.asarray(offset)) / jnp.asarray(scale)
    b, k, h, w, c = x.shape
    x = jnp.moveaxis(x, 1, 3).reshape(b, h, w, k * c)
    return _normalize_latents(cfg, _encoder(cfg).apply(params["encoder"], x))


def decode(params: PyTree, cfg: ModelConfig, hw: tuple[int, int], z: Array
           ) -> tuple[Array, Array]:
    """φ: one latent half (x_m or x_e) -> mask logit and flow at full resolution.

    Args:
      params: `init_autoencoder` params.
      cfg: the model config.
      hw: (Hh, Wh), the image size.
      z: [B, latent_dim] float.

    Returns:
      mask_logits [B, Hh, Wh] and flow [B, Hh, Wh, 2] (pixels per window interval).
    """
    y = _decoder(cfg, hw).apply(params["decoder"], z)[:, : hw[0], : hw[1]]
    return y[..., 0], y[..., 1:3]


__all__ = ["channel_count", "decode", "encode", "init_autoencoder", "input_normalizer"]
