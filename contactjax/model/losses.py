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
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from contactjax._types import Array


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


__all__ = [
    "ROLLOUT_SCALES", "ROLLOUT_TARGETS", "contact_loss", "flow_loss", "mask_loss",
    "rollout_loss", "sigmoid_cross_entropy",
]
