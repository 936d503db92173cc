"""The model's config (contactjax/model): autoencoder, contact classifier, latent dynamics."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from contactjax.config._fields import check_fields, choice, fail, integer, real, sizes


@dataclass(frozen=True)
class ModelConfig:
    """Autoencoder, contact classifier and latent dynamics (residual or black-box)."""

    kind: Literal["residual", "blackbox"] = choice("residual")
    latent_dim: int = integer(8, ge=1, le=4096)  # size of each of x_m and x_e
    enc_channels: tuple[int, ...] = sizes((16, 32, 64))
    dec_channels: tuple[int, ...] = sizes((64, 32, 16))
    mlp_width: int = integer(64, ge=1, le=1 << 16)
    mlp_depth: int = integer(2, ge=1, le=64)
    classifier_width: int = integer(64, ge=1, le=1 << 16)
    # 0: chosen to match the residual model's parameter count
    blackbox_width: int = integer(0, ge=0, le=1 << 16)
    control_dim: int = integer(5, ge=1, le=1 << 16)  # size of u (the pusher's 5 actuators)
    # Encoder input normalisation: rgb in [0, 1] -> 2 rgb - 1; depth (m) -> (d - centre) / scale.
    depth_center: float = real(0.8, ge=-1e3, le=1e3)
    depth_scale: float = real(0.25, gt=0.0, le=1e3)
    # Gradient of L^d through the gate c_hat inside the vector field: "full" or "stop".
    gate_grad: Literal["full", "stop"] = choice("full")
    # Gradient of L^c into the encoder: "full" (the proposal) or "stop" (ĉ learns from the
    # latents the other terms shape, so the encoder cannot memorise contact labels).
    contact_grad: Literal["full", "stop"] = choice("full")
    # L^d target: "grad" (the proposal's literal loss) or "stop" (stop_gradient on the
    # encoder's target: lower scale-free rollout error in a small CPU ablation, but L^d itself
    # can then rise while the latents spread; see experiments/RESULTS.md).
    rollout_target: Literal["grad", "stop"] = choice("grad")
    # L^d scale: "none" (the proposal) or "variance" (divided by the targets' variance).
    rollout_scale: Literal["none", "variance"] = choice("none")
    # L^s, L^f at every recon_every-th window time t_0, t_e, t_2e, ... (1: all, the proposal).
    # Windows start at uniformly random frames, so a fixed subset of window times still covers
    # every frame; it cuts the decoder's cost (2 decodes per time) by ~recon_every.
    recon_every: int = integer(1, ge=1, le=1 << 16)
    # Representation (contactjax/model/autoencoder.py; the defaults are the proposal's model).
    # encoder: "conv", "coordconv" (coordinate channels on the input, Liu et al. 2018) or
    # "keypoints" (spatial-softmax keypoints, Finn et al. 2016: n_keypoints maps after a
    # CoordConv CNN whose first keypoint_downsample convs have stride 2, the rest stride 1).
    encoder: Literal["conv", "coordconv", "keypoints"] = choice("conv")
    n_keypoints: int = integer(16, ge=1, le=4096)
    # only the keypoint encoder reads it; its default must not refuse a shallow conv encoder
    keypoint_downsample: int = integer(
        2, ge=0, le=lambda c: len(c.enc_channels) if c.encoder == "keypoints" else 1 << 8)
    # decoder: "upsample" or "broadcast" (spatial broadcast, Watters et al. 2019: the latent
    # tiled over the low-resolution grid with coordinate channels, broadcast_convs 3x3 convs).
    decoder: Literal["upsample", "broadcast"] = choice("upsample")
    broadcast_convs: int = integer(2, ge=1, le=64)
    # decoder_head: "upsample" (the last upsampling, then a 3x3 convolution at full
    # resolution) or "subpixel" (the convolution at half resolution to 4x the channels, then
    # `nn.layers.DepthToSpace`: the same receptive field and fewer full-resolution pixels to
    # convolve, the decoder's costliest layer on a CPU; benchmarks/RESULTS.md).
    decoder_head: Literal["upsample", "subpixel"] = choice("upsample")
    # latent_norm: "none" or "layer" (x_m and x_e each standardised over their components).
    latent_norm: Literal["none", "layer"] = choice("none")

    def __post_init__(self):
        check_fields(self)
        if self.latent_norm == "layer" and self.latent_dim < 2:
            fail("ModelConfig", "latent_dim", self.latent_dim, ">= 2 with latent_norm='layer' "
                 "(one standardised component is always 0)")
