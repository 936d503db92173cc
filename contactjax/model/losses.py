"""The training losses of the proposal, equations 14-20, on plain arrays.

Every term is a *negative* log-likelihood or a squared error that we **minimise**. The proposal
writes the cross-entropies of equations 14 and 16 without the minus sign (as log-likelihoods); the
terms here are their negatives, so each term is >= 0 and the total of equation 20 is minimised.

Normalisation (chosen so that a term's size does not depend on the image size, batch size, window
length or latent size, and so that weights transfer between presets):

- mask cross-entropy (eq. 14): mean over every pixel of every image (batch, time, rows, columns)
  of  -[I^s ln s(z) + (1 - I^s) ln(1 - s(z))],  computed from the logit z as
  softplus(z) - I^s z, which is exact and never evaluates ln(0) (no clipping of probabilities).
- masked flow error (eq. 15): for each pixel the squared Euclidean norm of the 2-vector
  I^s (I^f - Î^f), summed over the 2 flow components (du, dv), then the mean over every pixel
  (masked-out pixels count as zeros in the mean: this is eq. 15 divided by the number of pixels,
  not by the number of masked pixels, so a frame where the body is small weighs less; the masks
  themselves are learnt by eq. 14). Flow is in pixels per window interval (Batch.flow_*).
- contact cross-entropy (eq. 16): as the mask term, mean over batch and time, from the logit.
- rollout loss (eq. 19): for each window and each future time t_i (i = 1..H) the squared norm
  ||x(t_i) - x̂(t_i)||^2 over all 2*latent_dim components, divided by 2*latent_dim (mean over
  components), then the mean over windows and times. Optionally divided by the (stop-gradient)
  variance of the targets, see `rollout_loss`.

The full objective (`loss_terms`, eq. 20) on a training window `Batch` (CONTRACTS.md):
- the encoder sees the K frames of every window time t_0..t_H (frames[:, i:i+K]), giving
  x(t_0..t_H); the reconstruction terms (eqs. 14, 15) apply at every one of those H+1 times
  (or, with ModelConfig.recon_every = e > 1, at t_0, t_e, t_2e, ...: windows start at random
  frames, so the subset's mean estimates the same per-frame loss at ~1/e of the decoder's
  cost), for both x_m and x_e (one shared decoder); the contact term (eq. 16) at every time;
- the rollout (eq. 18) starts from the encoder's x(t_0) and integrates under Batch.u, held on each
  frame interval dt (so a window interval S*dt holds S control switches); L^d (eq. 19) compares it
  with the encoder's x(t_1..t_H);
- the rollout target and scale follow ModelConfig.rollout_target / rollout_scale:
  "grad" + "none" is the proposal's literal loss. Latent collapse (L^d alone is minimised by
  shrinking every latent towards a constant) is resisted by the decoder terms, which need
  informative latents; "variance" removes the incentive altogether by making L^d scale-free, and
  "stop" removes the encoder's gradient through the target (the encoder is then moved by L^d
  only through the rollout's start). In a small ablation (experiments/rollout_target.py,
  experiments/RESULTS.md) "stop" + "none" gave the lowest scale-free held-out rollout error,
  and "variance" collapsed the latents with either target, its 1/variance gradients
  outweighing the decoder terms. With "stop", L^d in absolute terms is not minimised by the
  encoder and can rise while the latents spread out, so "every term falls" holds for "grad"
  only. The default stays the proposal's "grad" + "none"; "stop" is the option to try first
  when latents collapse.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from contactjax._types import Array, PyTree
from contactjax.config import LossWeights
from contactjax.data.windows import batch_rest
from contactjax.model import model
from contactjax.model.model import ModelSpec

if TYPE_CHECKING:
    from contactjax.data.windows import Batch


def sigmoid_cross_entropy(logits: Array, labels: Array) -> Array:
    """Elementwise -[y ln s(z) + (1 - y) ln(1 - s(z))] from logits z; stable for any |z|.

    softplus(z) - y z = ln(1 + e^z) - y z; jnp.logaddexp(0, z) never overflows.
    """
    return jnp.logaddexp(0.0, logits) - labels * logits


def mask_loss(mask_logits: Array, mask: Array) -> Array:
    """Equation 14 (negated): mean binary cross-entropy of a segmentation mask.

    Args:
      mask_logits: [..., Hh, Wh] float, decoder logits of Î^s (Î^s = sigmoid(logit)).
      mask: [..., Hh, Wh] float in {0, 1} (soft labels in [0, 1] are also valid), I^s.

    Returns:
      scalar float, the mean over all pixels.
    """
    return jnp.mean(sigmoid_cross_entropy(mask_logits, mask))


def flow_loss(flow_pred: Array, flow: Array, mask: Array) -> Array:
    """Equation 15: mask-weighted flow squared error ||I^s (I^f - Î^f)||^2, mean over pixels.

    Args:
      flow_pred: [..., Hh, Wh, 2] float, Î^f.
      flow: [..., Hh, Wh, 2] float, I^f (pixels per window interval).
      mask: [..., Hh, Wh] float in {0, 1}, I^s (the ground-truth mask, not the decoded one).

    Returns:
      scalar float: sum over the 2 components, mean over all pixels (masked-out pixels add 0).
    """
    err = mask[..., None] * (flow - flow_pred)
    return jnp.mean(jnp.sum(err * err, axis=-1))


def contact_loss(contact_logits: Array, contact: Array) -> Array:
    """Equation 16 (negated): mean binary cross-entropy of the contact classifier ĉ.

    Args:
      contact_logits: [...] float, logit of ĉ(x_m, x_e).
      contact: [...] float in {0, 1}, the contact label c.

    Returns:
      scalar float, the mean over all entries.
    """
    return jnp.mean(sigmoid_cross_entropy(contact_logits, contact))


ROLLOUT_TARGETS = ("grad", "stop")
ROLLOUT_SCALES = ("none", "variance")


def rollout_loss(x_hat: Array, x_target: Array, *, target: str = "grad", scale: str = "none",
                 eps: float = 1e-6) -> Array:
    """Equation 19: ||x(t) - x̂(t)||^2 between the ODE rollout and the encoder's latents.

    Args:
      x_hat: [B, H, D] float, the rollout x̂(t_1..t_H) from x(t_0) (D = 2 * latent_dim).
      x_target: [B, H, D] float, the encoder's x(t_1..t_H).
      target: "grad" (the proposal: the encoder gets gradients through the target as well as
        through x(t_0)) or "stop" (stop_gradient on the target; the encoder only gets gradients
        through the rollout's start x(t_0), as in a Siamese/BYOL-style target).
      scale: "none" (the proposal) or "variance": divide by the mean over components of the
        target's variance across the batch and times (computed under stop_gradient), so that
        shrinking every latent by a factor no longer lowers the loss: the term becomes a relative
        error and cannot be minimised by collapsing the latent space. Needs B * H >= 2.
      eps: added to the variance (gradient-safe division when the latents are constant).

    Returns:
      scalar float: mean over windows, times and components of the squared error (divided by the
      variance when scale == "variance").

    Raises:
      ValueError: unknown `target` or `scale`, or mismatched shapes.
    """
    if target not in ROLLOUT_TARGETS:
        raise ValueError(f"target={target!r} is invalid; expected one of {ROLLOUT_TARGETS}")
    if scale not in ROLLOUT_SCALES:
        raise ValueError(f"scale={scale!r} is invalid; expected one of {ROLLOUT_SCALES}")
    if x_hat.shape != x_target.shape:
        raise ValueError(f"x_hat has shape {x_hat.shape} but x_target has shape "
                         f"{x_target.shape}; expected equal shapes [B, H, D]")
    if target == "stop":
        x_target = jax.lax.stop_gradient(x_target)
    err = jnp.mean(jnp.square(x_target - x_hat))
    if scale == "variance":
        flat = jax.lax.stop_gradient(x_target).reshape(-1, x_target.shape[-1])
        var = jnp.mean(jnp.var(flat, axis=0))
        err = err / (var + eps)
    return err


TERM_NAMES = ("mask_m", "mask_e", "flow_m", "flow_e", "contact", "dynamics")


def loss_terms(params: PyTree, spec: ModelSpec, batch: Batch, *,
               stats: bool = False) -> dict[str, Array]:
    """The unweighted terms of eq. 20 on a training window batch.

    Args:
      params: `model.init_params` params.
      spec: the model spec (K, image size, channels, ModelConfig, ODEConfig).
      batch: a `contactjax.data.windows.Batch` (frames [B, K+H, Hh, Wh, C], masks and flows at
        t_0..t_H, contact [B, H+1], u [B, H*S, control_dim], dt []).
      stats: also return diagnostics (float32 scalars): "ode_status" (0 = success),
        "ode_steps", "ode_error" (the largest solver step's scaled error norm: > 1 means the
        fixed-step solve exceeded its tolerance), "latent_std" (mean std of the encoder's
        latents over the batch: watch it for collapse), "contact_acc" (accuracy of ĉ > 0.5
        at t_0..t_H).

    Returns:
      {"mask_m", "mask_e", "flow_m", "flow_e", "contact", "dynamics"}: [] float32 each
      (the LossWeights field names), plus the diagnostics when `stats`. If the ODE solve fails
      inside jit the unreached rollout times are NaN, so "dynamics" is NaN (the trainer skips
      such steps).

    Raises:
      ValueError: batch shapes inconsistent with the spec (checked at trace time).
    """
    cfg = spec.model
    H, S = _window_sizes(spec, batch)
    x = model.encode_times(params, spec, batch.frames)  # [B, H+1, 2d]
    terms = _reconstruction_terms(params, spec, batch, x, cfg.recon_every)
    x_c = jax.lax.stop_gradient(x) if cfg.contact_grad == "stop" else x
    c_logits = model.contact_logits(params, spec, x_c)
    with jax.named_scope("classifier"):
        terms["contact"] = contact_loss(c_logits, batch.contact)

    ts = jnp.arange(H * S + 1, dtype=jnp.float32) * jnp.asarray(batch.dt, jnp.float32)
    roll = model.rollout(params, spec, x[:, 0], batch.u, ts)
    x_hat = roll.x[:, S::S]  # the window times t_1..t_H
    with jax.named_scope("ode"):
        terms["dynamics"] = rollout_loss(x_hat, x[:, 1:], target=cfg.rollout_target,
                                         scale=cfg.rollout_scale)
    if stats:
        terms["ode_status"] = roll.status.astype(jnp.float32)
        terms["ode_steps"] = roll.num_steps.astype(jnp.float32)
        terms["ode_error"] = roll.max_error.astype(jnp.float32)
        terms["latent_std"] = jnp.mean(jnp.std(x.reshape(-1, spec.state_dim), axis=0))
        terms["contact_acc"] = jnp.mean(((c_logits > 0) == (batch.contact > 0.5))
                                        .astype(jnp.float32))
    return terms


def _window_sizes(spec: ModelSpec, batch: Batch) -> tuple[int, int]:
    """(H, S): the batch's window intervals and frames per interval, checked against the spec.

    Raises:
      ValueError: batch shapes inconsistent with the spec.
    """
    B, n_frames = batch.frames.shape[:2]
    n_times = batch.mask_m.shape[1]
    H = n_times - 1
    if batch.frames.shape[2:] != (spec.height, spec.width, spec.n_channels):
        raise ValueError(f"batch.frames has shape {batch.frames.shape}; expected "
                         f"[B, K+H, {spec.height}, {spec.width}, {spec.n_channels}]")
    if H < 1 or n_frames != spec.K + H:
        raise ValueError(f"batch.frames has {n_frames} frames and the labels {n_times} times; "
                         f"expected K + H = {spec.K} + {H} frames and H >= 1")
    if batch.u.ndim != 3 or batch.u.shape[0] != B or batch.u.shape[1] % H \
            or batch.u.shape[2] != spec.control_dim:
        raise ValueError(f"batch.u has shape {batch.u.shape}; expected [B={B}, H*S (a multiple "
                         f"of H={H}), {spec.control_dim}]")
    return H, batch.u.shape[1] // H


def _reconstruction_terms(params: PyTree, spec: ModelSpec, batch: Batch, x: Array,
                          every: int) -> dict[str, Array]:
    """Eqs. 14 and 15 for both halves of x [B, H+1, 2d] at every `every`-th window time."""
    sel = slice(None, None, every)  # the decoded window times
    dec = model.decode(params, spec, x[:, sel])
    mask_m, mask_e = batch.mask_m[:, sel], batch.mask_e[:, sel]
    # each term under its part's scope, as the model's functions (profiles group by scope)
    with jax.named_scope("decoder"):
        return {
            "mask_m": mask_loss(dec["mask_m"], mask_m),
            "mask_e": mask_loss(dec["mask_e"], mask_e),
            "flow_m": flow_loss(dec["flow_m"], batch.flow_m[:, sel], mask_m),
            "flow_e": flow_loss(dec["flow_e"], batch.flow_e[:, sel], mask_e),
        }


AUTOENCODER_TERMS = ("mask_m", "mask_e", "flow_m", "flow_e", "contact")


def latent_rest_term(x: Array, rest: Array, latent_dim: int, eps: float = 1e-6) -> Array:
    """The encoder's resting-object prior: the object half's squared change from each window
    time to the next where the object rests untouched at both, over the half's variance.

    Args:
      x: [B, H+1, 2d] encoder latents at the window times.
      rest: [B, H+1] float in {0, 1}, `data.windows.batch_rest`.
      latent_dim: d.
      eps: added to the variance.

    Returns:
      [] float32: mean over resting steps and the d components of (x_e(t_{i+1}) - x_e(t_i))^2,
      divided by the (stop-gradient) variance of x_e over the batch, so that shrinking the
      latents does not lower it; 0 when nothing rests.
    """
    x_e = x[..., latent_dim:]
    w = rest[:, 1:] * rest[:, :-1]
    step = jnp.mean(jnp.square(x_e[:, 1:] - x_e[:, :-1]), axis=-1)  # [B, H]
    var = jnp.mean(jnp.var(jax.lax.stop_gradient(x_e).reshape(-1, latent_dim), axis=0))
    return jnp.sum(w * step) / jnp.maximum(jnp.sum(w), 1.0) / (var + eps)


def autoencoder_terms(params: PyTree, spec: ModelSpec, batch: Batch, *,
                      rest_flow_px: float = 0.05, stats: bool = False) -> dict[str, Array]:
    """Eq. 20 without L^d (staged training's first stage): AUTOENCODER_TERMS on a Batch, and
    "rest".

    Every window time is encoded and decoded (ModelConfig.recon_every is not applied: these
    windows are short); the contact classifier reads stop-gradient latents, whatever
    ModelConfig.contact_grad says, so the encoder is shaped by the images alone. "rest" is
    `latent_rest_term` (an object resting untouched keeps its latent; its weight is
    LossWeights.rest, and the stage trains it only when that is > 0) with
    `data.windows.batch_rest`'s labels at `rest_flow_px`.

    Args:
      params: {"autoencoder": ..., "dynamics": {"classifier": ...}} (a full model's params
        also do: the vector field is not read).
      spec, batch: as `loss_terms`.
      rest_flow_px: the resting object's flow bound (pixels per frame).
      stats: also return "latent_std" and "contact_acc" (see `loss_terms`).

    Returns:
      {name: [] float32} for AUTOENCODER_TERMS and "rest" (and the diagnostics).
    """
    if batch.frames.shape[2:] != (spec.height, spec.width, spec.n_channels):
        raise ValueError(f"batch.frames has shape {batch.frames.shape}; expected "
                         f"[B, K+H, {spec.height}, {spec.width}, {spec.n_channels}]")
    x = model.encode_times(params, spec, batch.frames)  # [B, H+1, 2d]
    terms = _reconstruction_terms(params, spec, batch, x, 1)
    c_logits = model.contact_logits(params, spec, jax.lax.stop_gradient(x))
    with jax.named_scope("classifier"):
        terms["contact"] = contact_loss(c_logits, batch.contact)
    terms["rest"] = latent_rest_term(x, batch_rest(batch, rest_flow_px), spec.latent_dim)
    if stats:
        terms["latent_std"] = jnp.mean(jnp.std(x.reshape(-1, spec.state_dim), axis=0))
        terms["contact_acc"] = jnp.mean(((c_logits > 0) == (batch.contact > 0.5))
                                        .astype(jnp.float32))
    return terms


LATENT_TERMS = ("dynamics", "contact", "rest")


def latent_terms(params: PyTree, spec: ModelSpec, x: Array, u: Array, contact: Array,
                 rest: Array, dt: Array, *, stats: bool = False) -> dict[str, Array]:
    """Staged training's second stage: L^d, L^c and the resting-object prior on cached latents.

    Args:
      params: {"dynamics": ...} (a full model's params also do: the autoencoder is not read).
      spec: the model spec.
      x: [B, H+1, 2d] float, the encoder's latents at the window times t_0..t_H (S frames
        apart), fixed targets: eq. 19 has nothing to move but the vector field.
      u: [B, H*S, control_dim] float, the controls of the frame intervals.
      contact: [B, H+1] float in {0, 1}, the contact labels at the window times.
      rest: [B, H+1] float in {0, 1}, 1 where the object rests untouched (StagedConfig).
      dt: [] float, seconds per frame.
      stats: also return "ode_steps", "ode_error" and "contact_acc".

    Returns:
      {"dynamics": eq. 19 from x(t_0); "contact": eq. 16 at every time; "rest": the mean over
      resting times t_0..t_{H-1} of the squared object-half displacement that the vector field
      predicts over one window interval, (S dt dx_e/dt)^2 averaged over the d components (0 when
      nothing rests)}, [] float32 each.
    """
    n_times = x.shape[1]
    H = n_times - 1
    if x.ndim != 3 or x.shape[-1] != spec.state_dim or H < 1:
        raise ValueError(f"x has shape {x.shape}; expected [B, H+1 >= 2, {spec.state_dim}]")
    if u.ndim != 3 or u.shape[0] != x.shape[0] or u.shape[1] % H or u.shape[2] != spec.control_dim:
        raise ValueError(f"u has shape {u.shape}; expected [B={x.shape[0]}, H*S (a multiple of "
                         f"H={H}), {spec.control_dim}]")
    S = u.shape[1] // H
    dt = jnp.asarray(dt, jnp.float32)
    ts = jnp.arange(H * S + 1, dtype=jnp.float32) * dt
    roll = model.rollout(params, spec, x[:, 0], u, ts)
    with jax.named_scope("ode"):
        terms = {"dynamics": rollout_loss(roll.x[:, S::S], x[:, 1:])}
    c_logits = model.contact_logits(params, spec, x)
    with jax.named_scope("classifier"):
        terms["contact"] = contact_loss(c_logits, contact)
    d = spec.latent_dim
    f_e = model.vector_field(params, spec, x[:, :H], u[:, ::S])[..., d:]  # [B, H, d]
    w = rest[:, :H].astype(jnp.float32)
    drift = jnp.mean(jnp.square(S * dt * f_e), axis=-1)
    terms["rest"] = jnp.sum(w * drift) / jnp.maximum(jnp.sum(w), 1.0)
    if stats:
        terms["ode_steps"] = roll.num_steps.astype(jnp.float32)
        terms["ode_error"] = roll.max_error.astype(jnp.float32)
        terms["contact_acc"] = jnp.mean(((c_logits > 0) == (contact > 0.5)).astype(jnp.float32))
    return terms


def total_loss(terms: dict[str, Array], weights: LossWeights) -> Array:
    """Eq. 20 with per-term weights: sum over TERM_NAMES of weights.<name> * terms[name]."""
    return sum(getattr(weights, n) * terms[n] for n in TERM_NAMES)


__all__ = [
    "AUTOENCODER_TERMS", "LATENT_TERMS", "ROLLOUT_SCALES", "ROLLOUT_TARGETS", "TERM_NAMES",
    "autoencoder_terms", "contact_loss", "flow_loss", "latent_rest_term", "latent_terms",
    "loss_terms", "mask_loss",
    "rollout_loss",
    "sigmoid_cross_entropy", "total_loss",
]
