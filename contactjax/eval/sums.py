"""Per-batch metric sums (jitted) and their accumulation on the host into per-horizon means.

`rollout_sums` scores a rolled-out latent x_hat [B, H+1, 2d] against the encoded targets:
latent error (eq. 19), decoded masks and flow, the contact classifier and the pose probe, each
summed with its weight per horizon; `encoded_sums` scores the classifier and the probe on the
encoder's latents and keeps the moments of the latents' pooled spread. A rollout that becomes
non-finite (the ODE solver failed, or a baseline diverged) gets weight 0 and is counted in
`diverged_fraction`. `Sums` adds the batches up in float64; `finish_rollout` and
`finish_encoded` turn the sums into the rows' values.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._types import Array, PyTree
from contactjax.data.windows import Batch, batch_rest
from contactjax.eval import metrics as mt
from contactjax.eval import probes as pr
from contactjax.model import model as md
from contactjax.model.model import ModelSpec


def eval_spec(spec: ModelSpec, h_frames: int, per_interval: int) -> ModelSpec:
    """The spec with an ODE step budget sized for `h_frames` frame intervals."""
    ode = spec.ode
    budget = max(ode.max_steps, per_interval * h_frames)
    return dataclasses.replace(spec, ode=dataclasses.replace(ode, max_steps=budget))


encode_times = jax.jit(md.encode_times, static_argnames=("spec",))


@functools.partial(jax.jit, static_argnames=("spec", "stride", "hard_gate"))
def model_rollout(params: PyTree, spec: ModelSpec, x0: Array, u: Array, dt: Array, stride: int,
                  hard_gate: bool) -> tuple[Array, Array]:
    """The latent ODE from x0 under per-frame controls u [B, H*S, 5]: ([B, H+1, 2d], status)."""
    ts = jnp.arange(u.shape[1] + 1, dtype=jnp.float32) * dt
    res = md.rollout(params, spec, x0, u, ts, hard_gate=hard_gate)
    return res.x[:, ::stride], res.status


def _weighted_confusion(prob: Array, label: Array, w: Array) -> dict[str, Array]:
    """Confusion counts [H+1] weighted by w [B, H+1] (0 excludes a window)."""
    p, g = prob > 0.5, label > 0.5
    f = lambda a: jnp.sum(w * a.astype(jnp.float32), axis=0)
    return {"tp": f(p & g), "fp": f(p & ~g), "fn": f(~p & g), "tn": f(~p & ~g)}


REST_FLOW_PX = 0.05  # an untouched object moving less than this (px per frame) rests


@functools.partial(jax.jit, static_argnames=("spec", "yaw_symmetry", "rest_flow_px"))
def rollout_sums(params: PyTree, spec: ModelSpec, batch: Batch, targets: Array | None,
                 x_true: Array, x_hat: Array, probe: pr.LinearProbe | None, valid: Array,
                 yaw_symmetry: int = 1, rest_flow_px: float = REST_FLOW_PX) -> dict[str, Array]:
    """Per-horizon sums of every metric of a rolled-out latent x_hat [B, H+1, 2d].

    targets, probe: the probe's targets [B, H+1, 9] and the probe, or both None (no pose
    errors). valid: [B] 1 for real windows, 0 for the padding of a short last batch.
    yaw_symmetry: the object's `probes.yaw_symmetry` (as the targets were made).
    rest_flow_px: the resting object's flow bound of "latent_err_rest_e"
      (`data.windows.batch_rest`).

    Returns:
      {metric: [H+1] weighted sums, metric + "/w": [H+1] weights, "tp"/"fp"/"fn"/"tn": [H+1],
       "finite": [] windows whose rollout stayed finite, "windows": [] windows}.
    """
    finite = jnp.all(jnp.isfinite(x_hat), axis=(1, 2)).astype(jnp.float32) * valid  # [B]
    xs = jnp.where(finite[:, None, None] > 0, x_hat, 0.0)
    w = jnp.broadcast_to(finite[:, None], x_hat.shape[:2])
    out: dict[str, Array] = {}

    def add(name, v, weight=None):
        ww = w if weight is None else w * weight
        out[name] = jnp.sum(jnp.where(ww > 0, v, 0.0) * ww, axis=0)
        out[name + "/w"] = jnp.sum(ww, axis=0)

    err = mt.latent_rollout_error(x_true, xs)
    add("latent_err", err)
    # the proposal's question: does the gate help where it should, in contact or in free motion?
    # (split by the ground-truth contact label at each window time)
    add("latent_err_contact", err, batch.contact)
    add("latent_err_free", err, 1.0 - batch.contact)
    # what the object half does where nothing moves the object (the drift of f_e, eq. 11)
    d = spec.latent_dim
    add("latent_err_rest_e", mt.latent_rollout_error(x_true[..., d:], xs[..., d:]),
        batch_rest(batch, rest_flow_px))
    dec = md.decode(params, spec, xs)
    for s in ("m", "e"):
        r = mt.reconstruction_metrics(dec[f"mask_{s}"], dec[f"flow_{s}"],
                                      getattr(batch, f"mask_{s}"), getattr(batch, f"flow_{s}"))
        add(f"mask_ce_{s}", r.mask_ce)
        add(f"iou_{s}", r.mask_iou)
        add(f"flow_mse_{s}", r.flow_mse, r.flow_weight)
        add(f"epe_{s}", r.flow_epe, r.flow_weight)
    prob = jax.nn.sigmoid(md.contact_logits(params, spec, xs))
    out.update(_weighted_confusion(prob, batch.contact, w))
    # the gate's calibration: its mean value at free-motion and at contact times
    add("gate_free", prob, 1.0 - batch.contact)
    add("gate_contact", prob, batch.contact)
    if probe is not None:
        for k, v in pr.pose_errors(pr.apply_probe(probe, xs), targets, yaw_symmetry).items():
            add(k, v)
    out["finite"] = jnp.sum(finite)
    out["windows"] = jnp.sum(valid)
    return out


@functools.partial(jax.jit, static_argnames=("spec", "yaw_symmetry"))
def encoded_sums(params: PyTree, spec: ModelSpec, batch: Batch, targets: Array | None,
                 x_true: Array, probe: pr.LinearProbe | None, valid: Array,
                 yaw_symmetry: int = 1) -> dict[str, Array]:
    """Sums over all (valid) window times of the classifier and probe on encoder latents, and
    the latents' weighted mean "x_mean" [2d] and summed squared distance from it "x_m2" [] for
    the pooled spread (`metrics.pooled_spread`)."""
    w = jnp.broadcast_to(valid[:, None], x_true.shape[:2])
    prob = jax.nn.sigmoid(md.contact_logits(params, spec, x_true))
    c = _weighted_confusion(prob.reshape(-1, 1), batch.contact.reshape(-1, 1),
                            w.reshape(-1, 1))
    out = {k: v[0] for k, v in c.items()}
    out["contact_pos"] = jnp.sum(w * batch.contact)
    out["n_times"] = jnp.sum(w)
    if probe is not None:
        errs = pr.pose_errors(pr.apply_probe(probe, x_true), targets, yaw_symmetry)
        for k in ("object_pos_cm", "object_yaw_deg", "pusher_pos_cm"):
            out[k] = jnp.sum(w * errs[k])
    mean, m2 = mt.weighted_moments(x_true, w)
    out["x_mean"], out["x_m2"] = mean, m2
    return out


# ---------------------------------------------------------------------------- accumulation


class Sums:
    """Host float64 sums of per-batch metric dicts; the spread's moments are kept per batch."""

    def __init__(self) -> None:
        self.total: dict[str, np.ndarray] = {}
        self.moments: list[tuple[np.ndarray, float, float]] = []

    def add(self, new: dict[str, Array]) -> None:
        new = {k: np.asarray(v, np.float64) for k, v in jax.device_get(new).items()}
        if "x_mean" in new:
            self.moments.append((new.pop("x_mean"), float(new.pop("x_m2")),
                                 float(new["n_times"])))
        for k, v in new.items():
            self.total[k] = self.total[k] + v if k in self.total else v

    def spread(self) -> float:
        means, m2, counts = zip(*self.moments, strict=True)
        return mt.pooled_spread(np.stack(means), np.asarray(m2), np.asarray(counts))


_SHORT = {"accuracy": "acc"}


def finish_rollout(acc: dict[str, np.ndarray], latent_scale: float
                    ) -> tuple[dict[str, list[float]], dict[str, float]]:
    """(per-horizon means, scalars) of a variant's sums."""
    ph: dict[str, list[float]] = {}
    for k in acc:
        if k.endswith("/w"):
            name = k[:-2]
            # NaN where no window defines the value (e.g. every rollout diverged)
            ph[name] = np.where(acc[k] > 0, acc[name] / np.maximum(acc[k], 1e-12),
                                np.nan).tolist()
    for k in ("", "_contact", "_free", "_rest_e"):
        ph[f"latent_err_rel{k}"] = (np.asarray(ph[f"latent_err{k}"])
                                    / max(latent_scale, 1e-12)).tolist()
    conf = mt.Confusion(*(jnp.asarray(acc[k]) for k in ("tp", "fp", "fn", "tn")))
    counted = sum(acc[k] for k in ("tp", "fp", "fn", "tn")) > 0
    for k, v in mt.classification_scores(conf).items():
        # no finite window at a horizon: no score (not the empty confusion's conventions)
        ph[f"contact_{_SHORT.get(k, k)}"] = np.where(counted, np.asarray(v), np.nan).tolist()
    sc = {"diverged_fraction": float(1.0 - acc["finite"] / max(acc["windows"], 1.0)),
          "n_windows": float(acc["windows"])}
    return ph, sc


def finish_encoded(acc: dict[str, np.ndarray], latent_scale: float) -> dict[str, float]:
    """The scalars of the encoded-latent sums (classifier, probe, contact rate, spread)."""
    conf = mt.Confusion(*(jnp.asarray(acc[k]) for k in ("tp", "fp", "fn", "tn")))
    sc = {f"contact_{_SHORT.get(k, k)}_encoded": float(v)
          for k, v in mt.classification_scores(conf).items()}
    n = max(float(acc["n_times"]), 1.0)
    sc["contact_rate"] = float(acc["contact_pos"]) / n
    for k in ("object_pos_cm", "object_yaw_deg", "pusher_pos_cm"):
        if k in acc:
            sc[f"{k}_encoded"] = float(acc[k]) / n
    sc["latent_scale"] = latent_scale
    return sc


__all__ = ["REST_FLOW_PX", "Sums", "encode_times", "encoded_sums", "eval_spec", "finish_encoded",
           "finish_rollout", "model_rollout", "rollout_sums"]
