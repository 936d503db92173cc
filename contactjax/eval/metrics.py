"""Evaluation metrics on held-out windows, as pure jnp functions (jit / vmap-able).

Every metric is computed per window and per horizon step, `[B, H+1]`, together with a weight
`[B, H+1]` saying whether the value is defined (an empty ground-truth mask has no flow error), so
that windows from several batches and seeds can be pooled exactly with `weighted_mean`. Counts
(true/false positives) are returned as counts, never as per-batch ratios, for the same reason.

The metrics are the proposal's (section IV-E): the dynamical rollout loss, eq. 19, between the
latent rolled out from x(t_0) alone and the encoder's latent at each t_i; the reconstruction error
of the decoded rollout phi(x_hat) against the ground-truth mask (eq. 14's cross-entropy, plus IoU)
and flow (eq. 15's masked squared error, plus end-point error); and the contact classifier's
confusion counts.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._types import Array

_EPS = 1e-7


# ---------------------------------------------------------------------------- pooling


def weighted_mean(values: Array, weights: Array, axis: int | tuple[int, ...] | None = 0) -> Array:
    """Mean of `values` over `axis` weighted by `weights`; 0 where all weights are 0.

    Args:
      values, weights: broadcast-compatible arrays; weights >= 0 (1 = defined, 0 = undefined).
      axis: the axes to reduce.

    Returns:
      sum(w * v) / sum(w) with an undefined value (weight 0, possibly NaN) contributing nothing.
    """
    w = jnp.asarray(weights, jnp.float32)
    v = jnp.where(w > 0, values, 0.0)
    total = jnp.sum(w, axis=axis)
    return jnp.sum(w * v, axis=axis) / jnp.maximum(total, _EPS)


# ---------------------------------------------------------------------------- latent rollout


def latent_rollout_error(x_true: Array, x_hat: Array) -> Array:
    """The dynamical rollout loss of eq. 19 per window and horizon.

    Args:
      x_true: [B, H+1, D] latents from the encoder at t_0..t_H (D = 2 * latent_dim: x_m, x_e).
      x_hat: [B, H+1, D] latents rolled out from x_true[:, 0] only.

    Returns:
      [B, H+1] squared Euclidean distance ||x(t_i) - x_hat(t_i)||^2 (summed over latent dims).
    """
    return jnp.sum(jnp.square(x_true - x_hat), axis=-1)


def latent_scale(x_true: Array) -> Array:
    """Mean squared distance of the encoder's latents from their mean, a scalar.

    Dividing the rollout error by this makes models with differently scaled latent spaces
    comparable (an encoder could otherwise shrink its latents to shrink eq. 19).

    Args:
      x_true: [..., D] encoder latents.
    """
    flat = x_true.reshape(-1, x_true.shape[-1])
    return jnp.mean(jnp.sum(jnp.square(flat - jnp.mean(flat, axis=0)), axis=-1))


def weighted_moments(x: Array, w: Array) -> tuple[Array, Array]:
    """A group's weighted mean and summed squared distance from it, two-pass (no cancellation).

    Args:
      x: [..., D] latents; w: [...] weights (1 counts a latent, 0 leaves it out).

    Returns:
      (mean [D], m2 []): sum(w x) / sum(w) and sum(w ||x - mean||^2); `pooled_spread` joins
      groups into `latent_scale` of their union.
    """
    flat, wf = x.reshape(-1, x.shape[-1]), w.reshape(-1, 1).astype(x.dtype)
    mean = jnp.sum(wf * flat, axis=0) / jnp.maximum(jnp.sum(wf), _EPS)
    return mean, jnp.sum(wf * jnp.square(flat - mean))


def pooled_spread(means: np.ndarray, m2: np.ndarray, counts: np.ndarray) -> float:
    """`latent_scale` of the union of groups, from each group's `weighted_moments` and weight.

    Host float64 (Chan, Golub & LeVeque 1979's pairwise update): the between-group term is
    added to the within-group sums, so nothing subtracts E|x|^2 - |E x|^2.

    Args:
      means: [G, D]; m2: [G]; counts: [G] each group's summed weight.

    Raises:
      ValueError: if the groups hold no weight.
    """
    means, m2 = np.asarray(means, np.float64), np.asarray(m2, np.float64)
    counts = np.asarray(counts, np.float64)
    total = counts.sum()
    if not total > 0:
        raise ValueError("pooled_spread: the groups hold no latents (total weight 0)")
    grand = (counts[:, None] * means).sum(axis=0) / total
    between = np.sum(counts * np.sum(np.square(means - grand), axis=-1))
    return float((m2.sum() + between) / total)


# ---------------------------------------------------------------------------- masks and flow


def mask_cross_entropy(logits: Array, mask: Array) -> Array:
    """Per-image mean binary cross-entropy of eq. 14 (with the sign that makes it a loss).

    Args:
      logits: [..., Hh, Wh] decoder mask logits.
      mask: [..., Hh, Wh] ground truth in {0, 1}.

    Returns:
      [...] mean over pixels of -(m log p + (1 - m) log(1 - p)), p = sigmoid(logits),
      computed stably from logits.
    """
    m = mask.astype(jnp.float32)
    # log(sigmoid(z)) = -softplus(-z), log(1 - sigmoid(z)) = -softplus(z)
    ce = m * jax.nn.softplus(-logits) + (1.0 - m) * jax.nn.softplus(logits)
    return jnp.mean(ce, axis=(-2, -1))


def mask_iou(pred: Array, mask: Array) -> Array:
    """Intersection over union of two binary masks per image; 1 where both are empty.

    Args:
      pred: [..., Hh, Wh] predicted mask (bool, or {0, 1}).
      mask: [..., Hh, Wh] ground-truth mask in {0, 1}.

    Returns:
      [...] |pred & mask| / |pred | mask|, and 1.0 when the union is empty (both say "nothing
      here", which is correct).
    """
    p = pred.astype(bool)
    g = mask.astype(bool)
    inter = jnp.sum(p & g, axis=(-2, -1)).astype(jnp.float32)
    union = jnp.sum(p | g, axis=(-2, -1)).astype(jnp.float32)
    return jnp.where(union > 0, inter / jnp.maximum(union, 1.0), 1.0)


def masked_flow_errors(flow_hat: Array, flow: Array, mask: Array) -> tuple[Array, Array, Array]:
    """Flow errors on the ground-truth mask: eq. 15 per pixel, and the end-point error.

    Args:
      flow_hat: [..., Hh, Wh, 2] decoded flow (pixels per window interval).
      flow: [..., Hh, Wh, 2] ground-truth flow, same units.
      mask: [..., Hh, Wh] ground-truth mask in {0, 1}.

    Returns:
      (mse, epe, weight), each [...]: mse = mean over mask pixels of ||f - f_hat||^2 (px^2),
      epe = mean over mask pixels of ||f - f_hat|| (px; Baker et al. 2011), weight = 1 where the
      mask has a pixel, else 0 (both errors are then 0 and undefined).
    """
    m = mask.astype(jnp.float32)
    sq = jnp.sum(jnp.square(flow_hat - flow), axis=-1)
    # gradient-safe norm: sqrt only where the value is positive
    pos = sq > 0
    norm = jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
    n = jnp.sum(m, axis=(-2, -1))
    denom = jnp.maximum(n, 1.0)
    mse = jnp.sum(m * sq, axis=(-2, -1)) / denom
    epe = jnp.sum(m * norm, axis=(-2, -1)) / denom
    return mse, epe, (n > 0).astype(jnp.float32)


class Reconstruction(NamedTuple):
    """Decoded-rollout reconstruction metrics for one of x_m / x_e, each [B, H+1]."""

    mask_ce: Array
    mask_iou: Array
    flow_mse: Array
    flow_epe: Array
    flow_weight: Array  # 1 where the ground-truth mask is non-empty


def reconstruction_metrics(mask_logits: Array, flow_hat: Array, mask: Array,
                           flow: Array) -> Reconstruction:
    """Mask cross-entropy and IoU, masked flow MSE and end-point error, per image.

    Args:
      mask_logits: [B, H+1, Hh, Wh] decoder logits of phi(x_hat).
      flow_hat: [B, H+1, Hh, Wh, 2] decoded flow.
      mask: [B, H+1, Hh, Wh] ground-truth mask in {0, 1}.
      flow: [B, H+1, Hh, Wh, 2] ground-truth flow.

    Returns:
      Reconstruction of [B, H+1] arrays. IoU thresholds the decoded probability at 0.5.
    """
    mse, epe, w = masked_flow_errors(flow_hat, flow, mask)
    return Reconstruction(
        mask_ce=mask_cross_entropy(mask_logits, mask),
        mask_iou=mask_iou(mask_logits > 0.0, mask),
        flow_mse=mse,
        flow_epe=epe,
        flow_weight=w,
    )


# ---------------------------------------------------------------------------- contact


class Confusion(NamedTuple):
    """Confusion counts of a binary classifier (float32 so they sum and vmap cleanly)."""

    tp: Array
    fp: Array
    fn: Array
    tn: Array


def confusion_counts(prob: Array, label: Array, axis: int | tuple[int, ...] | None = None,
                     threshold: float = 0.5) -> Confusion:
    """Counts of a thresholded classifier against {0, 1} labels, reduced over `axis`.

    Args:
      prob: [...] predicted probabilities of contact.
      label: [...] ground truth in {0, 1}.
      axis: axes summed over (None: all).
      threshold: predict contact where prob > threshold.
    """
    p = prob > threshold
    g = label > 0.5
    f = lambda a: jnp.sum(a.astype(jnp.float32), axis=axis)
    return Confusion(tp=f(p & g), fp=f(p & ~g), fn=f(~p & g), tn=f(~p & ~g))


def classification_scores(c: Confusion) -> dict[str, Array]:
    """Accuracy, precision, recall and F1 from counts, defined when a class is empty.

    Conventions (documented because sklearn's `zero_division` differs): with no predicted
    positives, precision is 1 if there was nothing to find (fn = 0) else 0; with no actual
    positives, recall is 1 if nothing was falsely flagged (fp = 0) else 0; F1 = 2tp / (2tp + fp +
    fn), 1 when there are neither predicted nor actual positives. Accuracy of no samples is 0.

    Returns:
      {"accuracy", "precision", "recall", "f1"} arrays of the counts' shape.
    """
    tp, fp, fn, tn = c
    n = tp + fp + fn + tn
    acc = (tp + tn) / jnp.maximum(n, 1.0)
    prec = jnp.where(tp + fp > 0, tp / jnp.maximum(tp + fp, 1.0), jnp.where(fn > 0, 0.0, 1.0))
    rec = jnp.where(tp + fn > 0, tp / jnp.maximum(tp + fn, 1.0), jnp.where(fp > 0, 0.0, 1.0))
    d = 2 * tp + fp + fn
    f1 = jnp.where(d > 0, 2 * tp / jnp.maximum(d, 1.0), 1.0)
    return {"accuracy": acc, "precision": prec, "recall": rec, "f1": f1}


# ---------------------------------------------------------------------------- poses


def wrap_angle(a: Array) -> Array:
    """Angle wrapped to [-pi, pi)."""
    return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


def yaw_from_quat(quat: Array) -> Array:
    """Heading about world z of a MuJoCo quaternion (w, x, y, z), [..., 4] -> [...] radians."""
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def position_error_cm(p_hat: Array, p: Array) -> Array:
    """Euclidean distance in centimetres between positions in metres, [..., n] -> [...]."""
    return 100.0 * jnp.sqrt(jnp.sum(jnp.square(p_hat - p), axis=-1))


def angle_error_deg(a_hat: Array, a: Array) -> Array:
    """Absolute wrapped angle difference in degrees, [...] radians -> [...] degrees."""
    return jnp.degrees(jnp.abs(wrap_angle(a_hat - a)))


__all__ = [
    "Confusion", "Reconstruction", "angle_error_deg", "classification_scores",
    "confusion_counts", "latent_rollout_error", "latent_scale", "mask_cross_entropy",
    "mask_iou", "masked_flow_errors", "pooled_spread", "position_error_cm",
    "reconstruction_metrics", "weighted_mean", "weighted_moments", "wrap_angle", "yaw_from_quat",
]
